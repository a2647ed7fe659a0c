"""DP under the driveability rules: the optimum that an on-line strategy wrapped in
:class:`hevjax.MinimumDwell` (and the other rules) can reach at best (issue 19;
docs/driveability.md).

The state adds the engine state and the time spent in it to the SOC: a mode axis of ``2 D``
nodes, ``D = ceil(min_dwell / time_step)``; mode ``e D + t - 1`` is engine state ``e`` held for
``t`` steps (``t = D``: ``min_dwell`` or more, free; the start is engine off and free). The
transition is the rule's own (:meth:`MinimumDwell.constraint`): within the dwell the engine
keeps its state unless an override fires (SOC within ``soc_margin`` of a bound, standstill, the
motor alone unable to meet the demand); a steep deceleration forces it off. The noise,
high-speed and deceleration rules, where switched on, add their constraints by their own
``constraint`` methods (the last two depend on the cycle alone). The mode's next
value is always a node, so its interpolation is exact. Built on the generic solver
(:func:`hevjax.dp.dp_solve`, level-set boundary): the step is :func:`hevjax.drive_stage` per
control and :func:`hevjax.battery_stage` per node, as in the unconstrained vehicle DP. The
controls are replayed through the rule (``with_driveability(Replay(choice), rules)``), so
the rule, not the DP, has the last word. Where the rules would give way (no admissible control
within their constraint), the DP may take any admissible control, as the rules let an on-line
strategy do (:class:`hevjax.dp.Prefer`), so its optimum is a lower bound for every strategy
under the same rules; ``give_way=False`` solves the stricter problem without it.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .._programs import cached_program
from .._results import DPSolution
from ..model._powertrain import Control, PowertrainState, battery_stage, candidate_count, drive_stage, engine_candidates
from ..solvers._dp import Prefer, SplitModel, UniformGrid, boundary_method, dp_solve
from ._control import Thermal, admissible, demand_impossible
from ._driveability import DecelerationRule, HighSpeedRule
from ._vehicle_dp import choices_array, dp_controls, solve_in_chunks, solve_on_soc_grids


def hold_steps(min_dwell_s: float, time_step: float) -> int:
    """``D``: the steps after an engine event within which the engine state is held (>= 1)."""
    return max(1, math.ceil(float(min_dwell_s) / float(time_step) - 1e-9))


def dwell_rules(spec=None):
    """The rules of a :class:`~hevjax._config.DriveabilitySpec` (default: the shipped strategy
    config's) as :func:`hevjax.with_driveability` builds them, the minimum dwell always on:
    ``{rule class name: rule}``."""
    import dataclasses

    from ._driveability import _Rule, with_driveability

    if spec is None:
        from ..model._config import load_strategy_config

        spec = load_strategy_config().driveability
    chain, found = with_driveability(Thermal(), dataclasses.replace(spec, minimum_dwell=True)), {}
    while isinstance(chain, _Rule):
        found[type(chain).__name__] = chain
        chain = chain.inner
    return found


def dwell_dp_model(params, rules: dict, n_torques: int, n_hold: int, give_way: bool = True) -> SplitModel:
    """The generic DP's model of the vehicle under ``rules`` (:func:`dwell_rules`): state
    ``(SOC, mode)`` (module docstring), control the candidate index of
    :func:`hevjax.engine_candidates`, stage cost the fuel (kg). Infeasible: an inadmissible
    candidate, or one the rules do not allow (their constraints combined as
    :func:`hevjax.with_driveability` nests them: the outer wins). ``give_way`` (static): where
    the rules allow no admissible candidate at a state, every admissible one is feasible, as
    the rules give way for an on-line strategy (a :class:`hevjax.dp.Prefer`); ``False``: the
    stricter problem, no control there. The exogenous input of a step is
    :func:`dwell_exogenous`'s."""
    dwell = rules["MinimumDwell"]
    noise = rules.get("NoiseRules")

    def control_part(u, exogenous):
        demand = exogenous["demand"]
        controls = engine_candidates(params, demand, n_torques)
        control = Control(engine_on=controls.engine_on[u[0]], engine_torque=controls.engine_torque[u[0]])
        return drive_stage(params, control, demand), control, demand_impossible(params, demand, n_torques)

    def constraint(state, held, exogenous):
        """The rules' combined constraint at a node (not per control)."""
        demand = exogenous["demand"]
        motor_alone_fails = battery_stage(params, state.soc, exogenous["off"]).status != 0
        c, _ = dwell.constraint(params, state, held * params.time_step, demand, motor_alone_fails)
        if noise is not None:
            cap_fails = battery_stage(params, state.soc, exogenous["capped"]).status != 0
            c = noise.constraint(params, state, demand, motor_alone_fails, cap_fails)[0].combine(c)
        if "HighSpeedRule" in rules:
            c = HighSpeedRule.constraint(params, exogenous["high_speed"]).combine(c)
        if "DecelerationRule" in rules:
            c = DecelerationRule.constraint(params, exogenous["deceleration"]).combine(c)
        return c

    def state_part(x, u, m, exogenous):
        point, control, impossible = m
        soc, mode = x[0], jnp.round(x[1]).astype(jnp.int32)
        engine_on = mode >= n_hold
        held = mode - n_hold * engine_on + 1  # steps in the present engine state, capped at n_hold
        allowed = constraint(PowertrainState(soc=soc, engine_on=engine_on), held, exogenous)
        r = battery_stage(params, soc, point)
        ok = admissible(r.status, u[0] == n_torques, impossible)
        preferred = ok & allowed.allows(control.engine_on, control.engine_torque)
        event = point.engine_on != engine_on
        held_next = jnp.where(event, 1, jnp.minimum(held + 1, n_hold))
        mode_next = n_hold * point.engine_on + held_next - 1
        return (jnp.stack([r.soc, mode_next.astype(x.dtype)]), r.fuel,
                Prefer(preferred=preferred, feasible=ok) if give_way else preferred)

    return SplitModel(control_part, state_part)


def dwell_exogenous(params, rules: dict, demand) -> dict:
    """The exogenous series of :func:`dwell_dp_model`, per step: the demand, the drive stage of
    the engine-off control and (noise rules) of the capped control, computed once per step
    outside the per-node loop, and the states of the rules that depend on the cycle alone (the
    high-speed rule's hysteresis, the deceleration rule's firing)."""
    off = Control(engine_on=jnp.zeros((), bool), engine_torque=jnp.zeros((), params.soc_target.dtype))
    out = dict(demand=demand, off=jax.vmap(lambda d: drive_stage(params, off, d))(demand))
    if "NoiseRules" in rules:
        noise = rules["NoiseRules"]
        out["capped"] = jax.vmap(lambda d: drive_stage(params, noise.capped_control(params, d), d))(demand)
    if "HighSpeedRule" in rules:
        rule = rules["HighSpeedRule"]
        _, out["high_speed"] = jax.lax.scan(lambda a, d: (rule.advance(a, d),) * 2, jnp.zeros((), bool), demand)
    if "DecelerationRule" in rules:
        rule = rules["DecelerationRule"]

        def advance(negative_for, d):
            fire, negative_for = rule.advance(params, negative_for, d)
            return negative_for, fire

        _, out["deceleration"] = jax.lax.scan(advance, jnp.zeros((), params.soc_target.dtype), demand)
    return out


@cached_program
def _dwell_dp_batch(params, rules, speed, slope, n_steps, soc_grid, n_torques, n_hold, soc_tolerance, boundary,
                    memory_mb, give_way):
    from ..model._powertrain import cycle_demand

    model = dwell_dp_model(params, rules, n_torques, n_hold, give_way)
    eps = 1e-9  # grid nodes on the edge of the window belong to it
    dtype = params.soc_initial.dtype
    grids = (soc_grid, UniformGrid(jnp.zeros((), dtype), jnp.asarray(2 * n_hold - 1, dtype), 2 * n_hold))
    low = jnp.stack([params.soc_target - soc_tolerance - eps, jnp.asarray(-jnp.inf, dtype)])
    high = jnp.stack([params.soc_target + soc_tolerance + eps, jnp.asarray(jnp.inf, dtype)])
    x0 = jnp.stack([params.soc_initial, jnp.asarray(n_hold - 1, dtype)])  # engine off, free to start

    def one(v, th, n):
        exogenous = dwell_exogenous(params, rules, cycle_demand(params, v, th))
        mask = jnp.arange(v.shape[0] - 1) < n
        sol = dp_solve(model, grids, dp_controls(n_torques), exogenous, (low, high), x0, mask=mask,
                       boundary=boundary, memory_mb=memory_mb)
        return sol.controls, sol.total_cost, sol.feasible, sol.states[-1, 0]

    return jax.vmap(one)(speed, slope, n_steps)


def dp_solve_cycles_dwell(params, cycles: list, rules=None, *, n_soc: int = 201, n_torques: int = 41,
                          soc_tolerance: float | None = None, bucket_steps: int = 1200, chunk: int = 4,
                          refine_infeasible: bool = True, boundary="level_set", memory_mb: float = 2048.0,
                          give_way: bool = True, progress=None) -> DPSolution:
    """The fuel-optimal control of each cycle under the driveability rules of ``rules`` (a
    :class:`~hevjax._config.DriveabilitySpec`, default the shipped config's): the minimum dwell
    time always (``minimum_dwell_s``, with its overrides), and the noise, high-speed and
    deceleration rules where ``rules`` switches them on. A :class:`hevjax.DPSolution` as
    :func:`hevjax.dp_solve_cycles` gives (fuel in kg).

    ``n_soc`` SOC nodes over the window (coarser than the unconstrained DP's default: the state
    has ``2 D`` times as many nodes; docs/driveability.md shows the fuel against ``n_soc``);
    the final SOC within ``soc_target +- soc_tolerance`` (default one cell). ``give_way``: where
    the rules allow no admissible control, any admissible one, as the rules treat an on-line
    strategy (so the optimum bounds every strategy under them); ``False``: no control there (a
    stricter problem, which may have no feasible path). Replay the controls with
    ``with_driveability(Replay(choice), rules)``."""
    chain = dwell_rules(rules)
    fill = _dwell_filler(params, cycles, chain, n_torques, bucket_steps, chunk, memory_mb, give_way, progress)
    return solve_on_soc_grids(params, cycles, fill, n_soc=n_soc, soc_tolerance=soc_tolerance, boundary=boundary,
                              refine_infeasible=refine_infeasible)


def resolve_cycles_dwell(params, cycles: list, solution: DPSolution, which, rules=None, *, n_soc: int,
                         soc_tolerance: float, n_torques: int = 41, bucket_steps: int = 1200, chunk: int = 4,
                         boundary="level_set", memory_mb: float = 2048.0, give_way: bool = True,
                         progress=None) -> DPSolution:
    """``solution`` (of :func:`dp_solve_cycles_dwell` on ``cycles``) with the cycles ``which``
    (indices) solved again on ``n_soc`` SOC nodes, the final SOC window ``soc_target +-
    soc_tolerance`` kept (pass the tolerance the solution was solved with): a finer grid where
    it is needed only. The other settings as :func:`dp_solve_cycles_dwell`'s; the rest of
    ``solution`` is kept, ``soc_points`` says which grid each cycle was solved on."""
    from ..cycles._cycles import check_time_step

    which = np.unique(np.asarray(which, dtype=np.int64).reshape(-1))
    if len(solution.choice) != len(cycles):
        raise ValueError(f"solution has {len(solution.choice)} cycle(s), cycles {len(cycles)}; allowed: the cycles "
                         "the solution was solved on")
    if which.size and not (0 <= which.min() and which.max() < len(cycles)):
        raise ValueError(f"which {which.tolist()}; allowed: indices in [0, {len(cycles)})")
    if not (isinstance(n_soc, (int, np.integer)) and n_soc >= 2):
        raise ValueError(f"n_soc {n_soc!r}; allowed: an integer >= 2")
    if not soc_tolerance >= 0:
        raise ValueError(f"soc_tolerance {soc_tolerance!r}; allowed: a number >= 0")
    out = dict(choice=list(solution.choice), fuel=np.array(solution.fuel, float),
               feasible=np.array(solution.feasible, bool), soc_final=np.array(solution.soc_final, float),
               soc_points=np.array(solution.soc_points))
    if which.size:
        check_time_step(cycles, params)
        fill = _dwell_filler(params, cycles, dwell_rules(rules), n_torques, bucket_steps, chunk, memory_mb, give_way,
                             progress)
        fill(out, which, int(n_soc), soc_tolerance, boundary_method(boundary))
        out["soc_points"][which] = n_soc
    return DPSolution(**out)


def _dwell_filler(params, cycles, chain, n_torques, bucket_steps, chunk, memory_mb, give_way, progress):
    """``fill(out, which, n_soc, soc_tolerance, boundary)`` of :func:`solve_on_soc_grids` for the DP
    under the rules ``chain`` (:func:`dwell_rules`)."""
    from .._limits import check_memory, dp_memory_bytes

    n_hold = hold_steps(chain["MinimumDwell"].min_dwell, params.time_step)

    def fill(out, which, n, tolerance, method):
        longest = max(cycles[i].n_steps for i in which)
        states = n * 2 * n_hold
        check_memory(dp_memory_bytes(min(chunk, len(which)), longest, states, candidate_count(n_torques))
                     + memory_mb * 2**20,
                     f"the dwell-time DP of {min(chunk, len(which))} cycle(s) of up to {longest} steps on {states} "
                     f"states with {candidate_count(n_torques)} controls",
                     "use fewer SOC points or torques, or a smaller chunk")
        b = params.battery
        soc_grid = UniformGrid(b.soc_min, b.soc_max, n)

        def solve(speed, slope, n_steps, memory_per_cycle):
            return _dwell_dp_batch(params, chain, speed, slope, n_steps, soc_grid, n_torques, n_hold,
                                   jnp.asarray(tolerance), method, memory_per_cycle, give_way)

        solve_in_chunks(out, cycles, which, solve, bucket_steps, chunk, memory_mb, progress)

    return fill


def replay_under_rules(solution: DPSolution, rules, n_torques: int = 41):
    """The per-cycle controller that replays ``solution`` through the rules it was solved under
    (``with_driveability(Replay(choice), rules)`` with the minimum dwell on, as in
    :func:`dp_solve_cycles_dwell`; every leaf with a leading cycle axis: for
    ``simulate_cycles(..., per_cycle=True)``)."""
    import dataclasses

    from ._driveability import with_driveability
    from ._vehicle_dp import Replay

    if rules is None:
        from ..model._config import load_strategy_config

        rules = load_strategy_config().driveability
    rules = dataclasses.replace(rules, minimum_dwell=True)

    choice = jnp.asarray(choices_array(solution))
    n = choice.shape[0]
    ctrl = with_driveability(Replay(choice=choice, n_torques=n_torques), rules)
    return jax.tree_util.tree_map(lambda x: x if x is choice else jnp.broadcast_to(x, (n,) + jnp.shape(x)), ctrl)
