"""The optimal benchmarks on hevjax's vehicle: DP (thesis 2.26-2.33) and PMP (2.20-2.25).

Both choose, at every step, among the same controls: engine off, or engine on
at ``n_torques`` torques evenly spaced on ``[0, T_max]`` at the step's engine
speed (:func:`hevjax.engine_candidates`), evaluated by the one powertrain step.
A control is admissible when the step reports no Status bit; where no control
can meet the wheel demand at all (engine and motor at their limits), the
full-torque controls are admitted with the demand unmet (counted, as for every
strategy).

DP: state SOC on a grid over the SOC window, final SOC within
``target +- soc_tolerance`` (generic solver :mod:`hevjax.dp`, level-set boundary
by default, the window one grid cell either side; the strict boundary needs
several cells: near a stop the SOC moves by less than a cell per step whatever
the control, and each such step narrows its reachable set by one cell). The
model is a :class:`hevjax.dp.SplitModel` of the one step (drive per candidate,
battery per SOC node). The optimal control sequence is replayed through
:func:`hevjax.simulate`, so DP is judged by the same forward simulation as
every strategy.

PMP: ``H = fuel - lambda I_eff dt / Q`` minimised at every step, ``lambda``
constant per cycle and found by bisection on the final SOC, vectorised over
cycles with a fixed number of iterations. The equivalent ECMS factor
``s = -lambda LHV / (Q V_oc(x_target))`` converts it to ``H = fuel + s P dt / LHV``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._programs import cached_program
from ._control import (
    AbstractController,
    EngineConstraint,
    admissible,
    constrained_minimum,
    demand_impossible,
    enforce,
)
from ._dp import SplitModel, Strict, UniformGrid, boundary_method, dp_solve
from ._powertrain import (
    CandidateTable,
    Control,
    battery_stage,
    drive_stage,
    Status,
    candidate_count,
    engine_candidates,
    open_circuit_voltage,
    soc_derivative_current,
)
from ._packing import pack_cycles
from ._results import DPSolution, PMPSolution, PsiMatch
from ._simulate import bucket_threads, length_buckets, map_buckets, simulate_per_cycle

_UNMET = Status.DEMAND_UNMET
__all__ = ["admissible", "demand_impossible"]  # re-exported from hevjax._control


def _minimise(params, state, demand, n_torques, score, constraint=None) -> Control:
    """The admissible candidate of :func:`hevjax.engine_candidates` with the lowest
    ``score(results, controls)`` (within ``constraint`` when given); the least unmet demand when
    none is admissible (:func:`hevjax._control.least_unmet`)."""
    constraint = EngineConstraint.free() if constraint is None else constraint
    return constrained_minimum(params, state, demand, n_torques, score, constraint)


PMP_CANDIDATES = ("all", "grid", "pinned")


class PMP(AbstractController):
    """Pontryagin's minimum principle with a constant co-state ``costate`` (kg per unit SOC, < 0).

    ``candidates`` (static) chooses among :func:`hevjax.engine_candidates`: ``"all"`` (the
    default); ``"grid"``, without the exact-demand torque (the candidate set before it was
    added; for sensitivity studies); ``"pinned"``, engine off or exactly meeting the wheel
    demand alone (full torque where that saturates): the optimum without load-point
    shifting, to measure what shifting is worth."""

    costate: Float[Array, ""]
    n_torques: int = eqx.field(static=True, default=41)
    candidates: str = eqx.field(static=True, default="all")

    def __check_init__(self):
        if self.candidates not in PMP_CANDIDATES:
            raise ValueError(f"PMP.candidates = {self.candidates!r}; allowed: {', '.join(PMP_CANDIDATES)}")

    def step_table(self, params, demand):
        return CandidateTable.build(params, demand, self.n_torques)

    def step_constrained(self, params, state, controller_state, demand, constraint):
        n = self.n_torques

        def hamiltonian(r, controls):
            h = r.fuel + self.costate * (r.soc - state.soc)
            index = jnp.arange(candidate_count(n))
            if self.candidates == "grid":
                return jnp.where(index == n + 1, jnp.inf, h)
            if self.candidates == "pinned":
                saturated = controls.engine_torque[n + 1] >= controls.engine_torque[n]
                return jnp.where((index == 0) | (index == n + 1) | ((index == n) & saturated), h, jnp.inf)
            return h

        return _minimise(params, state, demand, n, hamiltonian, constraint), controller_state


class Replay(AbstractController):
    """Replays a control sequence: candidate index per step into :func:`hevjax.engine_candidates`."""

    choice: Int[Array, " n_steps"]
    n_torques: int = eqx.field(static=True, default=41)

    def init(self, params):
        return jnp.zeros((), jnp.int32)

    def step_constrained(self, params, state, k, demand, constraint):
        controls = engine_candidates(params, demand, self.n_torques)
        i = jnp.clip(self.choice[k], 0, candidate_count(self.n_torques) - 1)
        control = Control(engine_on=controls.engine_on[i], engine_torque=controls.engine_torque[i])
        return enforce(params, state, demand, control, constraint), k + 1


def equivalence_factor(params, costate):
    """ECMS factor s equivalent to the PMP co-state (dimensionless)."""
    voc = open_circuit_voltage(params.battery, params.soc_target)
    return -np.asarray(costate) * float(params.fuel_lhv) / (float(params.battery.capacity) * float(voc))


def pmp_solve(params, cycles: list, *, n_torques: int = 41, iterations: int = 16, costate_range=(-2.0, 0.0),
              soc_tolerance: float = 0.002, bucket_steps: int = 1200, candidates: str = "all",
              progress=None, threads: int | None = None, pack: bool = True) -> PMPSolution:
    """Co-state per cycle by bisection on the final SOC (a :class:`hevjax.PMPSolution`).

    ``candidates``: see :class:`PMP`. ``threads``: the length buckets' bisections run side by side
    on this many threads (:func:`hevjax.map_buckets`; default one per CPU core; the result does
    not depend on it). ``progress(bucket, iteration)`` may be called from those threads.
    ``pack``: the cycles laid end to end in lanes (:func:`hevjax.pack_cycles`, one part per thread)
    instead of length buckets of ``bucket_steps``.

    ``reachable``: the target lies between the final SOCs at the two ends of
    ``costate_range``; ``converged``: the final SOC is within ``soc_tolerance``.
    """
    from ._cycles import check_time_step

    check_time_step(cycles, params)
    target = float(params.soc_target)
    n = len(cycles)
    lam = np.zeros(n)
    final = np.zeros(n)
    reachable = np.zeros(n, bool)
    if pack:
        buckets = pack_cycles(cycles, parts=bucket_threads(len(cycles), threads))
    else:
        buckets = length_buckets(cycles, bucket_steps)
    number = {int(idx[0]): b for b, (idx, _) in enumerate(buckets)}

    def bisect(idx, batch):  # one bucket's bisection (the buckets run side by side: map_buckets)
        b, m = number[int(idx[0])], len(idx)
        extra = batch.n_steps.shape[0] - m  # a packed part's unused padding cycles

        def run(values):
            values = np.concatenate([values, np.full(extra, values[0])]) if extra else values
            s = simulate_per_cycle(params, PMP(costate=jnp.asarray(values), n_torques=n_torques,
                                               candidates=candidates), batch).summary
            return np.asarray(s.soc_final)[:m]

        lo = np.full(m, costate_range[0])  # most negative: charges most, highest final SOC
        hi = np.full(m, costate_range[1])
        x_lo, x_hi = run(lo), run(hi)
        ok = (x_lo >= target) & (x_hi <= target)
        for it in range(iterations):
            mid = 0.5 * (lo + hi)
            x_mid = run(mid)
            above = x_mid >= target
            lo = np.where(above, mid, lo)
            x_lo = np.where(above, x_mid, x_lo)
            hi = np.where(above, hi, mid)
            x_hi = np.where(above, x_hi, x_mid)
            if progress is not None:
                progress(b, it)
        pick_lo = np.abs(x_lo - target) <= np.abs(x_hi - target)
        return np.where(pick_lo, lo, hi), np.where(pick_lo, x_lo, x_hi), ok

    for (idx, _), (lam_b, final_b, ok_b) in zip(buckets, map_buckets(bisect, buckets, threads)):
        lam[idx], final[idx], reachable[idx] = lam_b, final_b, ok_b
    return PMPSolution(costate=lam, equivalence_factor=equivalence_factor(params, lam), soc_final=final,
                       reachable=reachable, converged=reachable & (np.abs(final - target) <= soc_tolerance))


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
    from ._powertrain import cycle_demand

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
    from ._cycles import check_time_step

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
    _dp_into(out, params, cycles, np.arange(n), n_soc, n_torques, soc_tolerance, event_cost, bucket_steps, chunk,
             boundary, memory_mb, progress)
    retry = np.flatnonzero(~out["feasible"])
    if refine_infeasible and retry.size:
        fine = 2 * n_soc - 1
        _dp_into(out, params, cycles, retry, fine, n_torques, soc_tolerance, event_cost, bucket_steps, chunk,
                 boundary, memory_mb, progress)
        out["soc_points"][retry] = fine
    return DPSolution(**out)


def _dp_into(out, params, cycles, which, n_soc, n_torques, soc_tolerance, event_cost, bucket_steps, chunk, boundary,
             memory_mb, progress):
    from ._limits import check_memory, dp_memory_bytes

    b = params.battery
    longest = max(cycles[i].n_steps for i in which)
    states = n_soc * (1 if event_cost is None else 2)
    check_memory(dp_memory_bytes(min(chunk, len(which)), longest, states, candidate_count(n_torques))
                 + memory_mb * 2**20,
                 f"the DP of {min(chunk, len(which))} cycle(s) of up to {longest} steps on {states} states with "
                 f"{candidate_count(n_torques)} controls", "use fewer SOC points or torques, or a smaller chunk")
    soc_grid = UniformGrid(b.soc_min, b.soc_max, n_soc)
    subset = [cycles[i] for i in which]
    for idx_local, batch in length_buckets(subset, bucket_steps):
        idx = which[idx_local]
        for start in range(0, len(idx), chunk):
            sel = slice(start, start + chunk)
            # pad the chunk to its longest cycle, rounded up to half a bucket (not a whole one)
            half = max(1, bucket_steps // 2)
            length = min(batch.speed.shape[1] - 1, -(-int(np.max(batch.n_steps[sel])) // half) * half)
            n_in = len(idx[sel])
            # per cycle: blocks of steps of at most 16 MB (larger blocks are slower: cache)
            us, cost, ok, xf = _dp_batch(params, batch.speed[sel, : length + 1], batch.slope[sel, : length + 1],
                                         batch.n_steps[sel], soc_grid, n_torques, jnp.asarray(soc_tolerance),
                                         None if event_cost is None else jnp.asarray(event_cost), boundary,
                                         min(16.0, memory_mb / n_in))
            for j, i in enumerate(idx[sel]):
                out["choice"][i] = np.asarray(us[j])[: cycles[i].n_steps]
                out["fuel"][i] = float(cost[j])
                out["feasible"][i] = bool(ok[j])
                out["soc_final"][i] = float(xf[j])
            if progress is not None:
                progress(int(idx[sel][-1]))


class ECMS(AbstractController):
    """Adaptive ECMS (thesis 2.34-2.38): minimise ``H = fuel + psi (e_{k+1} - e_k)^2 + s_k P dt / LHV``
    over the candidates (engine off included), ``s_k = s0 - kp (x_k - x_target)``.

    ``P`` is the battery's internal (chemical) power ``V_oc I_eff`` (> 0 discharging), with the
    charging current times the faradaic efficiency: the power that changes the SOC, so that for
    a constant ``s`` the Hamiltonian is PMP's (:func:`equivalence_factor`). ``e`` is the engine
    state of the powertrain state. ``psi`` in kg per engine event; ``psi = 0`` is unconstrained ECMS.
    """

    s0: Float[Array, ""]
    kp: Float[Array, ""]
    psi: Float[Array, ""]
    n_torques: int = eqx.field(static=True, default=41)

    def step_table(self, params, demand):
        return CandidateTable.build(params, demand, self.n_torques)

    def equivalent_fuel(self, params, soc, engine_on, results, controls):
        """H (kg) of every candidate at SOC ``soc`` with the engine in state ``engine_on``.

        ``engine_on`` may be a probability in [0, 1] (the relaxation of
        :mod:`hevjax._calibrate`): the event term is then the probability of an event,
        ``on (1 - p) + (1 - on) p``, which is the indicator for ``p`` in {0, 1}."""
        s = self.s0 - self.kp * (soc - params.soc_target)
        dtype = results.fuel.dtype
        on, before = controls.engine_on.astype(dtype), jnp.asarray(engine_on).astype(dtype)
        event = on * (1 - before) + (1 - on) * before
        chemical = results.open_circuit_voltage * soc_derivative_current(params.battery, results.battery_current)
        return results.fuel + self.psi * event + s * chemical * params.time_step / params.fuel_lhv

    def step_constrained(self, params, state, controller_state, demand, constraint):
        """Minimises H over the candidates the driveability constraint allows."""
        def equivalent_fuel(r, controls):
            return self.equivalent_fuel(params, state.soc, state.engine_on, r, controls)

        return _minimise(params, state, demand, self.n_torques, equivalent_fuel, constraint), controller_state


def default_ecms_factor(params, cycles=None) -> float:
    """s0: the mean PMP-equivalent factor over reference cycles (default: every shipped cycle)."""
    from ._cycles import reference_cycles

    r = pmp_solve(params, reference_cycles() if cycles is None else cycles)
    return float(np.mean(r.equivalence_factor[r.reachable]))


def match_psi(params, cycles: list, target_events, *, s0: float, kp: float, n_torques: int = 41,
              psi_range=(1e-7, 1e-2), grid_points: int = 12, iterations: int = 16, jump_tolerance: float = 1e-4,
              bucket_steps: int = 1200, progress=None) -> PsiMatch:
    """Per cycle, the ECMS event cost psi that gives ``target_events`` engine events (thesis 3.2.2).

    The event count is a step function of psi, not always monotone: a single decision that
    flips at some psi changes the SOC trajectory from there on, and with it the count by
    more than two events. The search therefore (1) evaluates ``grid_points`` log-spaced psi
    in ``psi_range``, (2) brackets the target per cycle between the last grid psi above it and
    the next one, (3) bisects ``iterations`` times on log psi inside the bracket, vectorised
    over cycles, and (4) keeps the evaluated psi (psi = 0 included) whose count is closest to
    the target. Each evaluation is one compiled run over every cycle.

    Returns a :class:`hevjax.PsiMatch`, NumPy arrays per cycle:

    * ``psi`` [kg/event] and ``events``: the chosen value and its event count;
    * ``in_range``: the target lies between the counts at psi = 0 and at ``psi_range[1]``;
    * ``jump``: in range, but the count jumps across the target inside a bracket narrower
      than ``jump_tolerance`` (relative) — no psi there gives the target, so it is
      unreachable by psi (``jump_psi`` is that psi, ``jump_events`` the counts either side);
    * ``reachable`` = ``in_range & ~jump``; ``matched``: within one event of the target.
    """
    from ._simulate import simulate_cycles

    target = np.asarray(target_events, float)
    n = len(cycles)
    if target.shape != (n,):
        raise ValueError(f"target_events has shape {target.shape}; allowed: one value per cycle ({n},)")
    if not (0 < psi_range[0] < psi_range[1]):
        raise ValueError(f"psi_range {psi_range!r}; allowed: 0 < low < high (kg per event)")
    if grid_points < 2:
        raise ValueError(f"grid_points {grid_points}; allowed: an integer >= 2")

    def events(psi):
        ctrl = ECMS(s0=jnp.full(n, s0), kp=jnp.full(n, kp), psi=jnp.asarray(psi, float), n_torques=n_torques)
        s = simulate_cycles(params, ctrl, cycles, per_cycle=True, bucket_steps=bucket_steps)
        return np.asarray(s.engine_events, float)

    return _search_psi(events, target, psi_range, grid_points, iterations, jump_tolerance, progress)


def _search_psi(events, target, psi_range, grid_points, iterations, jump_tolerance, progress=None) -> PsiMatch:
    """The search of :func:`match_psi` for any ``events(psi (n,)) -> counts (n,)``."""
    n = target.shape[0]
    rows = np.arange(n)
    total = 1 + grid_points + iterations
    tried_psi, tried_events = [np.zeros(n)], [events(np.zeros(n))]
    grid = np.log(np.geomspace(psi_range[0], psi_range[1], grid_points))
    grid_events = []
    for i, g in enumerate(grid):
        grid_events.append(events(np.full(n, np.exp(g))))
        tried_psi.append(np.full(n, np.exp(g)))
        tried_events.append(grid_events[-1])
        if progress is not None:
            progress(i + 2, total)
    grid_events = np.stack(grid_events)                     # (grid, cycle)
    e_free, e_max = tried_events[0], grid_events[-1]
    in_range = (target <= e_free) & (target >= e_max)
    # bracket: the first grid point whose count is at or below the target, and the one before it
    at_or_below = grid_events <= target
    first = np.where(at_or_below.any(0), np.argmax(at_or_below, axis=0), grid_points - 1)
    hi = grid[first]
    lo = np.where(first > 0, grid[np.maximum(first - 1, 0)], np.log(psi_range[0]) - 1.0)
    e_lo = np.where(first > 0, grid_events[np.maximum(first - 1, 0), rows], e_free)
    e_hi = grid_events[first, rows]
    for it in range(iterations):
        mid = 0.5 * (lo + hi)
        e_mid = events(np.exp(mid))
        tried_psi.append(np.exp(mid))
        tried_events.append(e_mid)
        above = e_mid > target
        lo, e_lo = np.where(above, mid, lo), np.where(above, e_mid, e_lo)
        hi, e_hi = np.where(above, hi, mid), np.where(above, e_hi, e_mid)
        if progress is not None:
            progress(grid_points + 2 + it, total)
    tried_psi, tried_events = np.stack(tried_psi), np.stack(tried_events)
    miss = np.abs(tried_events - target)
    best = np.argmin(miss + 1e-9 * tried_psi, axis=0)      # ties: the smallest psi
    got = tried_events[best, rows]
    matched = np.abs(got - target) <= 1.0
    narrow = (hi - lo) <= np.log1p(jump_tolerance)
    jump = in_range & ~matched & narrow & (e_lo > target + 1) & (e_hi < target - 1)
    return PsiMatch(psi=tried_psi[best, rows], events=got, in_range=in_range, jump=jump,
                    jump_psi=np.where(jump, np.exp(0.5 * (lo + hi)), np.nan),
                    jump_events=np.stack([np.where(jump, e_lo, np.nan), np.where(jump, e_hi, np.nan)], axis=-1),
                    reachable=in_range & ~jump, matched=matched)
