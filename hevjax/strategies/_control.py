"""Controllers: the on-line strategies, all driving the same powertrain step.

A controller is an ``eqx.Module`` whose array fields are its calibration
parameters (sweepable, differentiable) with two methods:

* ``init(params) -> controller state`` (any pytree; ``None`` when stateless);
* ``step(params, state, controller_state, demand) -> (Control, controller_state)``,
  deciding the control of one step of one cycle from the powertrain state.

``prepare(params)`` returns the vehicle the strategy drives (the default: unchanged).

``step_table(params, demand)`` returns what the controller evaluates at a step that depends
neither on the powertrain state nor on the controller state: the :class:`~hevjax._powertrain.CandidateTable`
of its candidates (the drive stage of each, :func:`hevjax.drive_stage`), or ``None`` (the
default). The simulator evaluates it for blocks of steps before the loop over time,
vectorised over steps and candidates, and hands each step its table in ``demand.candidates``;
:func:`hevjax._powertrain.candidate_table` takes it from there, or builds it in the step when
there is none (a direct call of ``step``, or the simulator's ``precompute=False``): the same
numbers either way, to rounding (XLA may round a batch and a single evaluation differently).

Driveability rules (:mod:`hevjax._driveability`) wrap a controller and call
``step_constrained(..., constraint)`` with an :class:`EngineConstraint` (force the
engine off or on, cap its torque). The default implementation takes the
controller's own control and, where it breaks the constraint, the admissible
candidate nearest to it within the constraint; optimising strategies (ECMS, PMP,
SDP) override it to re-optimise within the constraint.
"""

from __future__ import annotations

import abc
import typing

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxtyping import Array, Float

from ..model._interp import interp1d
from ..model._params import VehicleParams
from ..model._powertrain import (
    CandidateTable,
    Control,
    Demand,
    PowertrainState,
    Status,
    StepResult,
    DrivePoint,
    _candidate,
    _point_axes,
    battery_stage,
    candidate_table,
    drive_stage,
    engine_candidates,
    engine_torque_limit,
    engine_optimal_torque,
    engine_speed,
    engine_torque_for_demand,
    full_torque_candidates,
    step,
    wheel_demand,
)

_UNMET = Status.DEMAND_UNMET
FREE, OFF, ON = -1, 0, 1  # EngineConstraint.force


class EngineConstraint(eqx.Module):
    """What driveability rules impose on one step: ``force`` (-1 free, 0 engine off,
    1 engine on) and ``torque_cap`` (N m, ``inf``: none) on the engine torque."""

    force: Array
    torque_cap: Array

    @classmethod
    def free(cls):
        return cls(force=jnp.asarray(FREE, jnp.int32), torque_cap=jnp.asarray(jnp.inf))

    @property
    def active(self):
        return (self.force != FREE) | jnp.isfinite(self.torque_cap)

    def allows(self, engine_on, torque):
        """Whether a control satisfies the constraint (broadcasts over candidates)."""
        state_ok = (self.force == FREE) | (engine_on == (self.force == ON))
        return state_ok & (~engine_on | (torque <= self.torque_cap * (1 + 1e-12) + 1e-9))

    def combine(self, inner: "EngineConstraint") -> "EngineConstraint":
        """This (outer) constraint over ``inner``: the outer force wins where it is set."""
        return EngineConstraint(force=jnp.where(self.force != FREE, self.force, inner.force).astype(jnp.int32),
                                torque_cap=jnp.minimum(self.torque_cap, inner.torque_cap))


class Decision(Control):
    """A :class:`~hevjax.Control` with its step: ``result`` is :func:`hevjax.step` of the control at the
    state and demand it was chosen for. Optimising controllers evaluate their candidates anyway;
    returning the chosen one's result spares the simulator evaluating the step again (it takes
    ``result`` unless ``precompute=False``). Use it as any control: only the simulator reads ``result``."""

    result: StepResult


def _choose(which, a: Control, b: Control) -> Control:
    """``a`` where ``which``, else ``b``: a :class:`Decision` when both are, else a plain :class:`Control`."""
    pick = lambda x, y: jax.tree_util.tree_map(lambda u, v: jnp.where(which, u, v), x, y)  # noqa: E731
    control = Control(engine_on=jnp.where(which, a.engine_on, b.engine_on),
                      engine_torque=jnp.where(which, a.engine_torque, b.engine_torque))
    if isinstance(a, Decision) and isinstance(b, Decision):
        return Decision(engine_on=control.engine_on, engine_torque=control.engine_torque,
                        result=pick(a.result, b.result))
    return control


def demand_impossible(params, demand, n_torques):
    """True when even the full engine and motor torque cannot meet the step's wheel demand."""
    controls = engine_candidates(params, demand, n_torques)
    full = Control(engine_on=controls.engine_on[n_torques], engine_torque=controls.engine_torque[n_torques])
    state = PowertrainState(soc=params.soc_target, engine_on=jnp.ones((), bool))
    return (step(params, state, full, demand).status & _UNMET) != 0


def admissible(status, full, impossible) -> jax.Array:
    """Admissible candidates: no Status bit, or -- where the demand cannot be met at all --
    the full-torque candidate with only the demand unmet."""
    return (status == 0) | (impossible & (status == _UNMET) & full)


def least_unmet(results, allowed=None, *, best=None, any_allowed=None) -> jax.Array:
    """Index of the candidate leaving the least wheel torque unmet (ties: the least fuel, then the
    lowest index), among ``allowed`` when any is: the fallback when no candidate is admissible.
    The step keeps every candidate inside the SOC window, so the fallback does too.
    ``best`` (the least unmet torque of that pool) and ``any_allowed`` (``allowed.any()``): when the
    caller has them already."""
    unmet = results.unmet_torque
    if allowed is None:
        pool = jnp.ones(unmet.shape, bool)
    else:
        pool = jnp.where(allowed.any() if any_allowed is None else any_allowed, allowed, True)
    best = jnp.min(jnp.where(pool, unmet, jnp.inf)) if best is None else best
    tie = pool & (unmet <= best + 1e-9 * jnp.maximum(1.0, best))
    return jnp.argmin(jnp.where(tie, results.fuel, jnp.inf))


def _candidate_reduce(argmins=(), mins=(), anys=()):
    """Over the candidate axis (last): ``jnp.argmin`` of each of ``argmins`` (the lowest index among
    equal minima), ``jnp.min`` of each of ``mins``, ``jnp.any`` of each of ``anys`` (NaN-free keys).
    Plain min/any reductions, the argmin as the least index attaining the minimum (the index
    ``argmin`` gives); on random100 about as fast as one variadic reduction of all of them
    (docs/performance.md), and simpler."""
    n = jnp.shape((*argmins, *mins, *anys)[0])[-1]
    index = jnp.arange(n, dtype=jnp.int32)
    found = []
    for k in argmins:
        low = jnp.min(k, axis=-1, keepdims=True)
        found.append(jnp.min(jnp.where(k == low, index, n), axis=-1))
    return found, [jnp.min(k, axis=-1) for k in mins], [jnp.any(a, axis=-1) for a in anys]


def constrained_minimum(params, state, demand, n_torques, score, constraint: EngineConstraint,
                        table: CandidateTable | None = None) -> Decision:
    """The admissible candidate of :func:`hevjax.engine_candidates` with the lowest ``score(results,
    controls)`` among those the constraint allows; if the constraint leaves none, among all
    admissible ones (the rule gives way); when none is admissible, :func:`least_unmet` (within the
    constraint when it allows any).

    The candidates' results are :func:`hevjax.evaluate_candidates` at ``state``, from the step's
    :class:`~hevjax._powertrain.CandidateTable` (``table``; default
    :func:`~hevjax._powertrain.candidate_table`: the precomputed one in ``demand.candidates``); the
    chosen one comes back as a :class:`Decision` (its result among them)."""
    table = candidate_table(params, demand, n_torques) if table is None else table
    controls = table.controls
    r = table.results(params, state.soc)
    ok = admissible(r.status, full_torque_candidates(n_torques), table.impossible)
    allows = constraint.allows(controls.engine_on, controls.engine_torque)
    allowed = ok & allows
    s = score(r, controls)
    # The rule: among ``allowed`` if any, else among ``ok``; within that set the finite scores if any
    # (an infinite score excludes a candidate while others remain), the lowest score; the least unmet
    # demand if the set is empty. argmin(where(set, s, inf)) gives that choice in every case (all
    # infinite: index 0, as before), so one pass finds both minima, and the fallback's least unmet.
    (in_allowed, in_ok), (unmet_allowed, unmet_all), (any_allowed, any_ok, any_allows) = _candidate_reduce(
        argmins=(jnp.where(allowed, s, jnp.inf), jnp.where(ok, s, jnp.inf)),
        mins=(jnp.where(allows, r.unmet_torque, jnp.inf), r.unmet_torque), anys=(allowed, ok, allows))
    fallback = least_unmet(r, allows, best=jnp.where(any_allows, unmet_allowed, unmet_all), any_allowed=any_allows)
    i = jnp.where(any_allowed, in_allowed, jnp.where(any_ok, in_ok, fallback))
    return Decision(engine_on=controls.engine_on[i], engine_torque=controls.engine_torque[i],
                    result=jax.tree_util.tree_map(lambda a: a[i], r))


def enforce(params, state, demand, control: Control, constraint: EngineConstraint | None, n_torques: int = 20, *,
            keep: bool = True) -> Control:
    """``control`` made to satisfy ``constraint`` (``None``: no constraint) and be admissible.

    ``keep`` (static, the on-line strategies): ``control`` itself where ``constraint`` allows it;
    else the constraint's nearest control (engine forced on: the wanted torque if the engine was
    on, else the torque that meets the demand with the engine alone; capped), if admissible at
    the actual state, else the admissible candidate of :func:`hevjax.engine_candidates`
    (``n_torques``) nearest to it within the constraint (same engine state first; the least unmet
    demand if nothing is admissible). A :class:`Decision` when ``control`` is one (the result of
    whichever control it returns), else a plain :class:`Control`. ``keep=False`` (the
    map-reading controllers, :class:`hevjax.SDP` and the MLP policy): ``control`` is a wish, always
    passed through the fallback, and a plain :class:`Control` comes back."""
    if constraint is None:
        if keep:
            return control
        constraint = EngineConstraint.free()
    on = jnp.where(constraint.force == FREE, control.engine_on, constraint.force == ON)
    torque = jnp.where(control.engine_on, control.engine_torque, engine_torque_for_demand(params, demand))
    torque = jnp.where(on, jnp.minimum(torque, constraint.torque_cap), 0.0)
    table = candidate_table(params, demand, n_torques)
    target = Control(engine_on=on, engine_torque=torque)
    result = step(params, state, target, demand)
    if keep:
        target = Decision(engine_on=on, engine_torque=torque, result=result)
    target_ok = admissible(result.status, on & (torque >= table.controls.engine_torque[n_torques]), table.impossible)

    def distance(r, c):
        return jnp.abs(c.engine_torque - torque) + 1e6 * (c.engine_on != on)

    nearest = constrained_minimum(params, state, demand, n_torques, distance, constraint, table)
    fixed = _choose(target_ok, target, nearest)
    return _choose(constraint.allows(control.engine_on, control.engine_torque), control, fixed) if keep else fixed


class AbstractController(eqx.Module):
    """Base class of the on-line strategies: implement :meth:`step_constrained` (and ``init``,
    ``prepare``, ``step_table``, ``rule_counts`` where needed); :meth:`step` is final.

    A strategy written against the older interface, which overrides ``step`` alone, keeps
    working: its ``step_constrained`` is its ``step`` with the constraint applied by
    :func:`enforce` (what the base class did before)."""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "step" in cls.__dict__ and getattr(cls.step_constrained, "__isabstractmethod__", False):
            own_step = cls.__dict__["step"]

            def step_constrained(self, params, state, controller_state, demand, constraint):
                control, controller_state = own_step(self, params, state, controller_state, demand)
                return enforce(params, state, demand, control, constraint), controller_state

            cls.step_constrained = step_constrained

    def prepare(self, params: VehicleParams) -> VehicleParams:
        return params

    def init(self, params: VehicleParams):
        return None

    def step_table(self, params: VehicleParams, demand: Demand) -> CandidateTable | None:
        """The state-independent part of one step, read by :meth:`step` from ``demand.candidates``
        (see the module docstring); ``None``: nothing to precompute."""
        return None

    @abc.abstractmethod
    def step_constrained(self, params: VehicleParams, state: PowertrainState, controller_state, demand: Demand,
                         constraint: EngineConstraint | None):
        """``(control, next controller state)`` under the driveability ``constraint`` (``None``: none;
        see the module docstring): the one method a strategy implements (:func:`enforce` applies a
        constraint to a control chosen without it)."""
        raise NotImplementedError

    @typing.final
    def step(self, params: VehicleParams, state: PowertrainState, controller_state, demand: Demand):
        """``(control, next controller state)`` without a constraint: :meth:`step_constrained` with ``None``."""
        return self.step_constrained(params, state, controller_state, demand, None)

    def rule_counts(self, controller_state) -> dict:
        """Counters of driveability rules in ``controller_state`` (name -> int32 scalar); none here."""
        return {}


class Thermal(AbstractController):
    """Pure thermal baseline: engine always on, no motor; the engine alone meets the demand.

    The engine idles at standstill, is in fuel cut-off when the wheels brake, and the
    brakes take every braking torque.
    """

    def prepare(self, params: VehicleParams) -> VehicleParams:
        return params.without_motor()

    def step_constrained(self, params, state, controller_state, demand, constraint):
        torque = engine_torque_for_demand(params, demand)
        control = Control(engine_on=jnp.ones((), bool), engine_torque=torque)
        return enforce(params, state, demand, control, constraint), controller_state


def _f(x):
    return jnp.asarray(x, dtype=float)


class Heuristic(AbstractController):
    """Rule-based strategy after thesis Figure 2.3, with SOC hysteresis.

    Modes: *charge* from ``soc_low`` until ``soc_high``: engine on at
    ``max(P_opt, P_pwt)`` (``P_opt`` on the optimal BSFC line at the current
    engine speed), the motor takes the rest (charging). *Electric first* from
    ``soc_high`` until ``soc_low``: engine off while ``P_pwt <= P_eng,min``, else
    the engine alone meets the demand, up to full power, the motor the rest.
    *Assist* (hevjax's extension, docs/heuristic.md; ``soc_assist >= 1``: never) from
    ``soc_assist`` until ``soc_high``: electric first with the motor taking
    ``assist_power`` (W) of ``P_pwt`` (the engine off while ``P_pwt - assist_power
    <= P_eng,min``), so that regeneration cannot carry the SOC to the top of the window.
    In any mode: full engine power at ``a >= a_max``; braking (``P_pwt < 0``) is
    regenerative with the engine off; no engine without an engaged gear.

    Battery power limits and feasibility (SOC window, pack limit) are enforced
    by evaluating the rule's target together with ``candidates`` engine
    torques through the powertrain step and taking the admissible candidate
    nearest to the target (same engine state first); when none is admissible,
    the nearest feasible one; when none is feasible, the target itself (and the
    step reports why).
    """

    soc_low: Float[Array, ""]
    soc_high: Float[Array, ""]
    engine_min_power: Float[Array, ""]  # W
    acceleration_max: Float[Array, ""]  # m/s^2
    charge_power_max: Float[Array, ""]  # W
    discharge_power_max: Float[Array, ""]  # W
    soc_assist: Float[Array, ""] = eqx.field(default=1.0, converter=lambda x: jnp.asarray(x, float))
    assist_power: Float[Array, ""] = eqx.field(default=0.0, converter=lambda x: jnp.asarray(x, float))  # W
    candidates: int = eqx.field(static=True, default=16)

    @classmethod
    def from_config(cls, source=None) -> "Heuristic":
        """From the ``heuristic`` section of a strategy config (default: the shipped one)."""
        from ..model._config import load_strategy_config

        h = load_strategy_config(source).heuristic
        return cls(soc_low=_f(h.soc_low), soc_high=_f(h.soc_high), engine_min_power=_f(h.engine_min_power),
                   acceleration_max=_f(h.acceleration_max), charge_power_max=_f(h.charge_power_max),
                   discharge_power_max=_f(h.discharge_power_max), soc_assist=_f(h.soc_assist),
                   assist_power=_f(h.assist_power), candidates=h.candidates)

    def init(self, params):
        # (mode: 0 charge, 1 electric first, 2 assist; optimal-line torque at each node of the engine
        # map's speed axis)
        return jnp.ones((), jnp.int32), _optimal_line(params)

    @staticmethod
    def rule_inputs(params, demand, optimal_line):
        """What the rule reads at a step: ``(P_pwt W, engaged, T_max, T_opt, T_dem)`` (torques N m at the
        step's engine speed, idle speed at least; ``T_dem``: the engine alone meeting the demand)."""
        wheel_torque, wheel_speed = wheel_demand(params, demand)
        power = wheel_torque * wheel_speed
        engaged = (demand.gear > 0) & (wheel_speed > 0)
        speed = engine_speed(params, wheel_speed, demand.gear)
        t_max = engine_torque_limit(params, wheel_speed, demand.gear)  # at the launch speed when pulling away
        t_opt = jnp.minimum(interp1d(speed, params.engine.speed, optimal_line), t_max)
        return power, engaged, t_max, t_opt, engine_torque_for_demand(params, demand)

    def mode_targets(self, params, demand, optimal_line) -> Control:
        """The rule's engine state and torque in each mode, leading axis 3: ``[charge, electric first,
        assist]`` (the mode is the only thing the SOC decides)."""
        power, engaged, t_max, t_opt, t_dem = self.rule_inputs(params, demand, optimal_line)
        full = demand.acceleration >= self.acceleration_max

        def finish(on, torque):
            on = (on | full) & engaged & (power >= 0)
            torque = jnp.where(full, t_max, torque)
            return on, jnp.where(on, jnp.minimum(torque, t_max), 0.0)

        charge = finish(jnp.ones((), bool), jnp.maximum(t_opt, t_dem))
        electric = finish(power > self.engine_min_power, jnp.minimum(t_dem, t_max))
        assist = finish(power - self.assist_power > self.engine_min_power,
                        jnp.minimum(t_dem * self.assist_engine_share(power), t_max))
        return Control(engine_on=jnp.stack([charge[0], electric[0], assist[0]]),
                       engine_torque=jnp.stack([charge[1], electric[1], assist[1]]))

    def assist_engine_share(self, power):
        """The engine's share of the drive power ``power`` (W) in assist mode, in [0, 1]."""
        return jnp.clip(1.0 - self.assist_power / jnp.where(power > 0, power, 1.0), 0.0, 1.0)

    def target(self, params, state, controller_state, demand):
        """The rule's engine state and torque, and the next controller state."""
        mode, optimal_line = controller_state
        mode = _next_mode(self, state.soc, mode)
        targets = self.mode_targets(params, demand, optimal_line)
        return targets.engine_on[mode], targets.engine_torque[mode], (mode, optimal_line)

    def rule_table(self, params, demand, optimal_line) -> "RuleTable":
        """The step's :class:`RuleTable` (what :meth:`step` evaluates that the SOC does not change)."""
        targets = self.mode_targets(params, demand, optimal_line)
        points = jax.vmap(drive_stage, in_axes=(None, 0, None), out_axes=_point_axes(0))(params, targets, demand)
        return RuleTable(targets=targets, points=points, grid=CandidateTable.build(params, demand, self.candidates))

    def step_table(self, params, demand):
        return self.rule_table(params, demand, _optimal_line(params))

    def step_constrained(self, params, state, controller_state, demand, constraint):
        decision, controller_state = self._decide(params, state, controller_state, demand)
        return enforce(params, state, demand, decision, constraint), controller_state

    def _decide(self, params, state, controller_state, demand):
        """The rule's decision without a constraint (a :class:`Decision`, the chosen candidate's step with it)."""
        mode, optimal_line = controller_state
        table = demand.candidates
        if not (isinstance(table, RuleTable) and table.grid.n_torques == self.candidates):
            table = self.rule_table(params, demand, optimal_line)
        j = mode = _next_mode(self, state.soc, mode)
        on, torque = table.targets.engine_on[j], table.targets.engine_torque[j]
        grid = table.grid
        controls = Control(engine_on=jnp.concatenate([on[None], grid.controls.engine_on]),
                           engine_torque=jnp.concatenate([torque[None], grid.controls.engine_torque]))
        r = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]),
                                   battery_stage(params, state.soc, _candidate(table.points, j)),
                                   grid.results(params, state.soc))
        admissible = r.feasible & (r.motor_power <= self.discharge_power_max) & (r.motor_power >= -self.charge_power_max)
        distance = jnp.abs(controls.engine_torque - torque) + 1e4 * (controls.engine_on != on)
        big = jnp.inf
        (best_admissible, best_feasible), _, (any_admissible, any_feasible) = _candidate_reduce(
            argmins=(jnp.where(admissible, distance, big), jnp.where(r.feasible, distance, big)),
            anys=(admissible, r.feasible))
        pick = jnp.where(any_admissible, best_admissible, jnp.where(any_feasible, best_feasible, 0))
        # the chosen candidate's step comes with it (the rule's target's too: its drive stage is in the table)
        return Decision(engine_on=controls.engine_on[pick], engine_torque=controls.engine_torque[pick],
                        result=jax.tree_util.tree_map(lambda a: a[pick], r)), (mode, optimal_line)


def _optimal_line(params):
    """Optimal-BSFC-line torque (N m) at each node of the engine map's speed axis."""
    return jax.vmap(lambda w: engine_optimal_torque(params, w, 256))(params.engine.speed)


def _next_mode(h: Heuristic, soc, mode):
    """The mode after the SOC hystereses (0 charge, 1 electric first, 2 assist): charge from
    ``soc_low`` until ``soc_high``, assist from ``soc_assist`` until ``soc_high``."""
    keep = jnp.where(mode == 0, soc < h.soc_high, jnp.where(mode == 2, soc > h.soc_high, True))
    mode = jnp.where(keep, mode, 1)
    return jnp.where(soc <= h.soc_low, 0, jnp.where(soc >= h.soc_assist, 2, mode)).astype(jnp.int32)


class RuleTable(eqx.Module):
    """:class:`Heuristic`'s step table: the rule's target in each mode (``targets``, leading axis 3:
    charge, electric first, assist) with its drive stage (``points``, per-step fields stored once), and the
    :class:`~hevjax._powertrain.CandidateTable` of its ``candidates`` grid torques (``grid``)."""

    targets: Control
    points: DrivePoint
    grid: CandidateTable

