"""DP on hevjax's vehicle (thesis 2.26-2.33), and :class:`Replay` of its controls.

State SOC on a grid over the SOC window, final SOC within ``target +- soc_tolerance`` (the
generic solver :mod:`hevjax.dp`, level-set boundary by default, the window one grid cell either
side; the strict boundary needs several cells: near a stop the SOC moves by less than a cell per
step whatever the control, and each such step narrows its reachable set by one cell). The model
is a :class:`hevjax.dp.SplitModel` of the one step (drive per candidate, battery per SOC node).
The controls are the candidates of :func:`hevjax.engine_candidates`, as PMP's. The optimal
control sequence is replayed through :func:`hevjax.simulate`, so DP is judged by the same
forward simulation as every strategy.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int

from .._programs import cached_program
from .._results import DPSolution
from .._simulate import length_buckets
from ..model._powertrain import (
    Control,
    battery_stage,
    candidate_count,
    drive_stage,
    engine_candidates,
)
from ..solvers._dp import SplitModel, Strict, UniformGrid, boundary_method, dp_solve
from ._control import AbstractController, admissible, constrained_minimum, demand_impossible


class Replay(AbstractController):
    """Replays a control sequence: candidate index per step into :func:`hevjax.engine_candidates`."""

    choice: Int[Array, " n_steps"]
    n_torques: int = eqx.field(static=True, default=41)

    def init(self, params):
        return jnp.zeros((), jnp.int32)

    def step_constrained(self, params, state, k, demand, constraint):
        """The candidate of the sequence; under a constraint, the candidate nearest to it among
        those the constraint allows, as :func:`~hevjax._control.constrained_minimum` chooses (so
        where the rule gives way, the sequence's own admissible candidate)."""
        i = jnp.clip(self.choice[k], 0, candidate_count(self.n_torques) - 1)
        if constraint is None:
            controls = engine_candidates(params, demand, self.n_torques)
            return Control(engine_on=controls.engine_on[i], engine_torque=controls.engine_torque[i]), k + 1

        def distance(r, c):
            own = jnp.arange(c.engine_on.shape[0]) == i
            return jnp.where(own, 0.0, 1.0 + jnp.abs(c.engine_torque - c.engine_torque[i])
                             + 1e6 * (c.engine_on != c.engine_on[i]))

        return constrained_minimum(params, state, demand, self.n_torques, distance, constraint), k + 1


def vehicle_dp_model(params, n_torques, event_cost=None):
    """HEV model for the generic DP: state (SOC,) or, with an event cost, (SOC, engine on).

    A :class:`hevjax.dp.SplitModel`: the drive (:func:`hevjax.drive_stage`: engine, fuel,
    motor power) once per control and step, the battery (:func:`hevjax.battery_stage`)
    per SOC node; together they are :func:`hevjax.step`."""

    def control_part(u, demand):
        i = u[0]
        controls = engine_candidates(params, demand, n_torques)
        control = Control(engine_on=controls.engine_on[i], engine_torque=controls.engine_torque[i])
        return drive_stage(params, control, demand), demand_impossible(params, demand, n_torques)

    def state_part(x, u, m, demand):
        point, impossible = m
        r = battery_stage(params, x[0], point)
        ok = admissible(r.status, u[0] == n_torques, impossible)
        if event_cost is None:
            return r.soc[None], r.fuel, ok
        on_after = point.engine_on.astype(x.dtype)
        cost = r.fuel + event_cost * (on_after - x[1]) ** 2  # thesis 2.16
        return jnp.stack([r.soc, on_after]), cost, ok

    return SplitModel(control_part, state_part)


def dp_controls(n_torques: int):
    """The DP's control grid: every candidate index of :func:`hevjax.engine_candidates`."""
    return jnp.arange(candidate_count(n_torques), dtype=jnp.int32)[:, None]


@cached_program
def _dp_batch(params, speed, slope, n_steps, soc_grid, n_torques, soc_tolerance, event_cost, boundary, memory_mb):
    from ..model._powertrain import cycle_demand

    model = vehicle_dp_model(params, n_torques, event_cost)
    eps = 1e-9  # grid nodes on the edge of the window belong to it
    low = (params.soc_target - soc_tolerance - eps)[None]
    high = (params.soc_target + soc_tolerance + eps)[None]
    grids = (soc_grid,)
    x0 = params.soc_initial[None]
    if event_cost is not None:  # engine state: a two-node axis, free at the end, off at the start
        grids = (soc_grid, jnp.array([0.0, 1.0], x0.dtype))
        low, high = jnp.concatenate([low, jnp.zeros(1)]), jnp.concatenate([high, jnp.ones(1)])
        x0 = jnp.concatenate([x0, jnp.zeros(1)])

    def one(v, th, n):
        demand = cycle_demand(params, v, th)
        mask = jnp.arange(v.shape[0] - 1) < n
        sol = dp_solve(model, grids, dp_controls(n_torques), demand, (low, high), x0, mask=mask, boundary=boundary,
                       memory_mb=memory_mb)
        return sol.controls, sol.total_cost, sol.feasible, sol.states[-1, 0]

    return jax.vmap(one)(speed, slope, n_steps)


def dp_solve_cycles(params, cycles: list, *, n_soc: int = 401, n_torques: int = 41, soc_tolerance: float | None = None,
                    event_cost: float | None = None, bucket_steps: int = 1200, chunk: int = 25,
                    refine_infeasible: bool = True, boundary="level_set", memory_mb: float = 2048.0,
                    progress=None) -> DPSolution:
    """HEV DP on each cycle (a :class:`hevjax.DPSolution`): optimal candidate index per step, cost
    (kg; fuel plus the event cost
    ``event_cost`` in kg per engine start or stop when given), feasibility, final SOC.

    The SOC grid spans the SOC window with ``n_soc`` points; the final SOC must lie
    within ``soc_target +- soc_tolerance``. ``boundary``: the boundary method of
    :func:`hevjax.dp.dp_solve`. The default, the level set, allows the tightest window,
    one grid cell either side (the default ``soc_tolerance`` then: 0.001 on the default
    grid, thesis: final SOC = 0.50); the strict method needs several cells at the end of
    a cycle, where the car stops and the SOC moves by less than a cell per step (its
    default ``soc_tolerance``: 0.005, 11 nodes). With
    ``event_cost`` the state adds the engine state (thesis 2.16). ``memory_mb`` bounds
    the candidate evaluation of one chunk of ``chunk`` cycles.

    ``refine_infeasible``: cycles with no feasible path on the grid are solved once
    more on a grid twice as fine; ``soc_points`` says which grid each cycle was solved
    on, and cycles still without a feasible path stay ``feasible=False``."""

    def fill(out, which, n, tolerance, method):
        _dp_into(out, params, cycles, which, n, n_torques, tolerance, event_cost, bucket_steps, chunk, method,
                 memory_mb, progress)

    return solve_on_soc_grids(params, cycles, fill, n_soc=n_soc, soc_tolerance=soc_tolerance, boundary=boundary,
                              refine_infeasible=refine_infeasible)


def solve_on_soc_grids(params, cycles: list, fill, *, n_soc: int, soc_tolerance, boundary,
                       refine_infeasible: bool) -> DPSolution:
    """What the vehicle DPs share: the checks, the default ``soc_tolerance`` (one cell for the
    level set, 0.005 for the strict boundary), and the second solve on a grid twice as fine of
    the cycles without a feasible path. ``fill(out, which, n_soc, soc_tolerance, boundary)``
    solves the cycles ``which`` into ``out`` (see :func:`solve_in_chunks`)."""
    from ..cycles._cycles import check_time_step

    check_time_step(cycles, params)
    boundary = boundary_method(boundary)
    if soc_tolerance is None:
        cell = float(params.battery.soc_max - params.battery.soc_min) / (n_soc - 1)
        soc_tolerance = 0.005 if isinstance(boundary, Strict) else cell
    if not soc_tolerance >= 0:
        raise ValueError(f"soc_tolerance {soc_tolerance!r}; allowed: a number >= 0")
    n = len(cycles)
    out = dict(choice=[None] * n, fuel=np.zeros(n), feasible=np.zeros(n, bool), soc_final=np.zeros(n),
               soc_points=np.full(n, n_soc))
    fill(out, np.arange(n), n_soc, soc_tolerance, boundary)
    retry = np.flatnonzero(~out["feasible"])
    if refine_infeasible and retry.size:
        fine = 2 * n_soc - 1
        fill(out, retry, fine, soc_tolerance, boundary)
        out["soc_points"][retry] = fine
    return DPSolution(**out)


def _dp_into(out, params, cycles, which, n_soc, n_torques, soc_tolerance, event_cost, bucket_steps, chunk, boundary,
             memory_mb, progress):
    from .._limits import check_memory, dp_memory_bytes

    b = params.battery
    longest = max(cycles[i].n_steps for i in which)
    states = n_soc * (1 if event_cost is None else 2)
    check_memory(dp_memory_bytes(min(chunk, len(which)), longest, states, candidate_count(n_torques))
                 + memory_mb * 2**20,
                 f"the DP of {min(chunk, len(which))} cycle(s) of up to {longest} steps on {states} states with "
                 f"{candidate_count(n_torques)} controls", "use fewer SOC points or torques, or a smaller chunk")
    soc_grid = UniformGrid(b.soc_min, b.soc_max, n_soc)

    def solve(speed, slope, n_steps, memory_per_cycle):
        return _dp_batch(params, speed, slope, n_steps, soc_grid, n_torques, jnp.asarray(soc_tolerance),
                         None if event_cost is None else jnp.asarray(event_cost), boundary, memory_per_cycle)

    solve_in_chunks(out, cycles, which, solve, bucket_steps, chunk, memory_mb, progress)


def solve_in_chunks(out, cycles, which, solve, bucket_steps, chunk, memory_mb, progress=None) -> None:
    """Fill ``out`` (``choice``, ``fuel``, ``feasible``, ``soc_final``) for the cycles ``which``:
    by length bucket, in chunks of ``chunk`` cycles padded to their longest rounded up to half a
    bucket. ``solve(speed, slope, n_steps, memory_mb_per_cycle)`` solves one chunk and returns
    the controls ``(chunk, N)``, the costs, the feasibility and the final SOCs.
    ``progress(done, total)`` after each chunk: the cycles of ``which`` solved so far."""
    subset = [cycles[i] for i in which]
    done = 0
    for idx_local, batch in length_buckets(subset, bucket_steps):
        idx = which[idx_local]
        for start in range(0, len(idx), chunk):
            sel = slice(start, start + chunk)
            # pad the chunk to its longest cycle, rounded up to half a bucket (not a whole one)
            half = max(1, bucket_steps // 2)
            length = min(batch.speed.shape[1] - 1, -(-int(np.max(batch.n_steps[sel])) // half) * half)
            n_in = len(idx[sel])
            # per cycle: blocks of steps of at most 16 MB (larger blocks are slower: cache)
            us, cost, ok, xf = solve(batch.speed[sel, : length + 1], batch.slope[sel, : length + 1],
                                     batch.n_steps[sel], min(16.0, memory_mb / n_in))
            for j, i in enumerate(idx[sel]):
                out["choice"][i] = np.asarray(us[j])[: cycles[i].n_steps]
                out["fuel"][i] = float(cost[j])
                out["feasible"][i] = bool(ok[j])
                out["soc_final"][i] = float(xf[j])
            done += n_in
            if progress is not None:
                progress(done, len(which))


def choices_array(solution: DPSolution) -> np.ndarray:
    """The per-cycle control sequences of a vehicle DP padded into one ``(n_cycles, longest)``
    int32 array (for :class:`hevjax.Replay`)."""
    longest = max(ch.size for ch in solution.choice)
    out = np.zeros((len(solution.choice), longest), np.int32)
    for i, ch in enumerate(solution.choice):
        out[i, : ch.size] = ch
    return out
