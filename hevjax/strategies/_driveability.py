"""Driveability rules on top of any on-line strategy (thesis chapter 4; MODEL.md section 7).

Each rule is a wrapper ``Rule(inner, ...)`` that is itself an
:class:`~hevjax.AbstractController`, so rules compose:
``DecelerationRule(HighSpeedRule(NoiseRules(MinimumDwell(ecms))))``. A rule does not
change its inner strategy's control after the fact: it computes an
:class:`~hevjax._control.EngineConstraint` (engine forced off/on, a torque cap) and
the innermost strategy chooses within it (ECMS, PMP and SDP re-optimise; the
others take the nearest admissible control). Where rules conflict, the outer one
(added later) wins. If no admissible control satisfies the constraint (e.g. the
motor alone cannot meet the demand), the rule gives way and the strategy's
admissible choice stands.

Rules and their overrides (the thesis's "major force reasons"):

* :class:`MinimumDwell`: no engine state change before ``min_dwell`` seconds in
  the present state; suspended when the SOC is within ``soc_margin`` of a bound of
  the window, at zero speed, or when the motor alone cannot meet the demand; a
  deceleration of at least ``steep_deceleration`` forces the engine off.
* :class:`NoiseRules`: engine off below ``off_below`` (20 km/h); between it and
  ``cap_until`` (50 km/h) the engine torque at most the line joining the engine
  torques needed at those two speeds with ``reference_acceleration`` (1 m/s^2) on a
  flat road; both suspended when the SOC is near a bound or the powertrain could
  not meet the demand under the rule.
* :class:`HighSpeedRule`: engine on above ``on_above`` (100 km/h) until the speed
  falls below ``release_below`` (80 km/h).
* :class:`DecelerationRule`: engine off once the wheel torque has been negative
  for ``after`` (3 s) consecutive seconds.

Every rule counts, per cycle, the steps where it imposed something and the
overrides that fired (``Summary.rules``, names in each class's ``COUNTERS``);
:class:`MinimumDwell` attributes every engine event that ends a dwell shorter than
``min_dwell`` to the override that allowed it, so ``short dwells = sum of the
short_* counters``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._control import FREE, OFF, ON, AbstractController, EngineConstraint
from ..model._powertrain import (
    CandidateTable,
    Control,
    Demand,
    engine_torque_for_demand,
    model_gear,
    step,
    wheel_demand,
)

KMH = 1 / 3.6


def _motor_alone_fails(params, state, demand):
    """The engine-off control (candidate 0 of :func:`hevjax.engine_candidates`, from the step's precomputed
    table when there is one) reports a Status bit."""
    if isinstance(demand.candidates, CandidateTable):
        return demand.candidates.result(params, state.soc, 0).status != 0
    off = Control(engine_on=jnp.zeros((), bool), engine_torque=jnp.zeros((), params.soc_target.dtype))
    return step(params, state, off, demand).status != 0


def _soc_near_bound(params, state, margin):
    b = params.battery
    return (state.soc < b.soc_min + margin) | (state.soc > b.soc_max - margin)


def _counts(names, values):
    return {n: jnp.asarray(v, jnp.int32) for n, v in zip(names, values)}


class _Rule(AbstractController):
    inner: AbstractController

    def prepare(self, params):
        return self.inner.prepare(params)

    def step_table(self, params, demand):
        return self.inner.step_table(params, demand)

    def rule_counts(self, controller_state):
        inner_state, own = controller_state[0], controller_state[-1]
        return {**self.inner.rule_counts(inner_state), **own}


class MinimumDwell(_Rule):
    """Minimum dwell time between engine events, with the thesis's overrides (module docstring).

    ``min_dwell`` [s], ``soc_margin`` [SOC fraction], ``steep_deceleration`` [m/s^2, > 0]."""

    min_dwell: Float[Array, ""]
    soc_margin: Float[Array, ""]
    steep_deceleration: Float[Array, ""]

    COUNTERS = ("dwell_held_steps", "dwell_steep_off_steps", "short_by_steep_deceleration", "short_by_outer_rule",
                "short_by_motor_alone", "short_by_soc_bound", "short_by_standstill", "short_by_no_admissible")

    def init(self, params):
        return (self.inner.init(params), jnp.asarray(jnp.inf, params.soc_target.dtype),
                _counts(self.COUNTERS, [0] * len(self.COUNTERS)))

    def constraint(self, params, state, since, demand, motor_alone_fails):
        """The rule's own constraint at ``state`` after ``since`` seconds in its engine state:
        the engine forced off at a steep deceleration, else held in its state while
        ``since < min_dwell`` unless an override fires (SOC near a bound, standstill, or
        ``motor_alone_fails``: the engine-off control reports a Status bit). Returns the
        :class:`EngineConstraint` and the flags ``(within, steep, soc, standstill, hold)``;
        also the transition model of :func:`hevjax.dp_solve_cycles_dwell`."""
        within = since < self.min_dwell
        steep = demand.acceleration <= -self.steep_deceleration
        soc = _soc_near_bound(params, state, self.soc_margin)
        standstill = demand.speed <= 0
        hold = within & ~(soc | standstill | motor_alone_fails) & ~steep
        current = jnp.where(state.engine_on, ON, OFF)
        own = EngineConstraint(force=jnp.where(steep, OFF, jnp.where(hold, current, FREE)).astype(jnp.int32),
                               torque_cap=jnp.asarray(jnp.inf, params.soc_target.dtype))
        return own, (within, steep, soc, standstill, hold)

    def step_constrained(self, params, state, controller_state, demand, constraint):
        constraint = EngineConstraint.free() if constraint is None else constraint  # an outer rule's, or none
        inner_state, since, counts = controller_state
        motor = _motor_alone_fails(params, state, demand)
        own, (within, steep, soc, standstill, hold) = self.constraint(params, state, since, demand, motor)
        control, inner_state = self.inner.step_constrained(params, state, inner_state, demand, constraint.combine(own))
        event = control.engine_on != state.engine_on
        short = event & within
        outer = constraint.force != FREE
        reasons = [steep, outer & ~steep, motor, soc, standstill]
        taken = jnp.zeros((), bool)
        attributed = []
        for r in reasons:
            attributed.append(short & r & ~taken)
            taken = taken | r
        attributed.append(short & ~taken)
        add = [hold & ~outer, steep & ~outer] + attributed
        counts = {k: counts[k] + a.astype(jnp.int32) for k, a in zip(self.COUNTERS, add)}
        since = jnp.where(event, params.time_step, since + params.time_step)
        return control, (inner_state, since, counts)


class NoiseRules(_Rule):
    """The two noise rules (module docstring). Speeds in m/s, acceleration in m/s^2."""

    off_below: Float[Array, ""]
    cap_until: Float[Array, ""]
    reference_acceleration: Float[Array, ""]
    soc_margin: Float[Array, ""]

    COUNTERS = ("noise_off_steps", "noise_capped_steps", "noise_suspended_steps")

    def init(self, params):
        return (self.inner.init(params), _counts(self.COUNTERS, [0, 0, 0]))

    def torque_cap(self, params, speed):
        """The rule-2 cap at ``speed`` (m/s): the line through the engine torques needed at
        ``off_below`` and ``cap_until`` with ``reference_acceleration`` on a flat road."""
        def needed(v):
            a = self.reference_acceleration
            d = Demand(speed=v, acceleration=a, slope=jnp.zeros_like(v), gear=model_gear(params, v, a))
            return engine_torque_for_demand(params, d)

        lo, hi = needed(self.off_below), needed(self.cap_until)
        w = jnp.clip((speed - self.off_below) / (self.cap_until - self.off_below), 0.0, 1.0)
        return lo + w * (hi - lo)

    def capped_control(self, params, demand) -> Control:
        """The engine on at the rule-2 cap of the step's speed."""
        return Control(engine_on=jnp.ones((), bool), engine_torque=self.torque_cap(params, demand.speed))

    def constraint(self, params, state, demand, motor_alone_fails, cap_fails):
        """The rule's constraint at ``state``: engine off at low speed, the torque capped at mid
        speed, each suspended with the SOC near a bound or where the powertrain fails under it
        (``motor_alone_fails``: the engine-off control, ``cap_fails``: :meth:`capped_control`,
        report a Status bit). Returns the constraint and the flags ``(force_off, apply_cap,
        suspended)``; also the transition model of :func:`hevjax.dp_solve_cycles_dwell`."""
        v = demand.speed
        soc = _soc_near_bound(params, state, self.soc_margin)
        low = (v > 0) & (v < self.off_below)
        mid = (v >= self.off_below) & (v < self.cap_until)
        cap_fails = cap_fails & (wheel_demand(params, demand)[0] > 0)
        suspend_off = low & (soc | motor_alone_fails)
        suspend_cap = mid & (soc | cap_fails)
        force_off = low & ~suspend_off
        apply_cap = mid & ~suspend_cap
        own = EngineConstraint(force=jnp.where(force_off, OFF, FREE).astype(jnp.int32),
                               torque_cap=jnp.where(apply_cap, self.torque_cap(params, v), jnp.inf))
        return own, (force_off, apply_cap, suspend_off | suspend_cap)

    def step_constrained(self, params, state, controller_state, demand, constraint):
        constraint = EngineConstraint.free() if constraint is None else constraint  # an outer rule's, or none
        inner_state, counts = controller_state
        cap_fails = step(params, state, self.capped_control(params, demand), demand).status != 0
        own, (force_off, apply_cap, suspended) = self.constraint(
            params, state, demand, _motor_alone_fails(params, state, demand), cap_fails)
        control, inner_state = self.inner.step_constrained(params, state, inner_state, demand, constraint.combine(own))
        add = [force_off, apply_cap & control.engine_on, suspended]
        counts = {k: counts[k] + a.astype(jnp.int32) for k, a in zip(self.COUNTERS, add)}
        return control, (inner_state, counts)


class HighSpeedRule(_Rule):
    """Engine on above ``on_above`` until below ``release_below`` (m/s; hysteresis)."""

    on_above: Float[Array, ""]
    release_below: Float[Array, ""]

    COUNTERS = ("high_speed_on_steps",)

    def init(self, params):
        return (self.inner.init(params), jnp.zeros((), bool), _counts(self.COUNTERS, [0]))

    def advance(self, active, demand):
        """Whether the rule holds the engine on at this step, from whether it did at the last."""
        v = demand.speed
        return (v > self.on_above) | (active & (v >= self.release_below))

    @staticmethod
    def constraint(params, active):
        return EngineConstraint(force=jnp.where(active, ON, FREE).astype(jnp.int32),
                                torque_cap=jnp.asarray(jnp.inf, params.soc_target.dtype))

    def step_constrained(self, params, state, controller_state, demand, constraint):
        constraint = EngineConstraint.free() if constraint is None else constraint  # an outer rule's, or none
        inner_state, active, counts = controller_state
        active = self.advance(active, demand)
        own = self.constraint(params, active)
        control, inner_state = self.inner.step_constrained(params, state, inner_state, demand, constraint.combine(own))
        counts = {k: counts[k] + a.astype(jnp.int32) for k, a in zip(self.COUNTERS, [active])}
        return control, (inner_state, active, counts)


class DecelerationRule(_Rule):
    """Engine off once the wheel torque has been negative for ``after`` seconds in a row."""

    after: Float[Array, ""]

    COUNTERS = ("deceleration_off_steps",)

    def init(self, params):
        return (self.inner.init(params), jnp.zeros((), params.soc_target.dtype), _counts(self.COUNTERS, [0]))

    def advance(self, params, negative_for, demand):
        """``(fire, negative_for)``: whether the rule forces the engine off at this step, and the
        time the wheel torque has been negative after it (s)."""
        negative = wheel_demand(params, demand)[0] < 0
        fire = negative & (negative_for >= self.after)
        return fire, jnp.where(negative, negative_for + params.time_step, 0.0)

    @staticmethod
    def constraint(params, fire):
        return EngineConstraint(force=jnp.where(fire, OFF, FREE).astype(jnp.int32),
                                torque_cap=jnp.asarray(jnp.inf, params.soc_target.dtype))

    def step_constrained(self, params, state, controller_state, demand, constraint):
        constraint = EngineConstraint.free() if constraint is None else constraint  # an outer rule's, or none
        inner_state, negative_for, counts = controller_state
        fire, negative_for = self.advance(params, negative_for, demand)
        control, inner_state = self.inner.step_constrained(params, state, inner_state, demand,
                                                           constraint.combine(self.constraint(params, fire)))
        counts = {k: counts[k] + a.astype(jnp.int32) for k, a in zip(self.COUNTERS, [fire])}
        return control, (inner_state, negative_for, counts)


def with_driveability(controller: AbstractController, spec=None) -> AbstractController:
    """Wrap ``controller`` in the rules switched on in ``spec`` (a
    :class:`~hevjax._config.DriveabilitySpec`; default: the shipped strategy config), in the
    thesis's order: dwell time, noise, high speed, deceleration."""
    if spec is None:
        from ..model._config import load_strategy_config

        spec = load_strategy_config().driveability
    f = lambda x: jnp.asarray(x, float)  # noqa: E731
    c = controller
    if spec.minimum_dwell:
        c = MinimumDwell(inner=c, min_dwell=f(spec.minimum_dwell_s), soc_margin=f(spec.soc_margin),
                         steep_deceleration=f(spec.steep_deceleration))
    if spec.noise:
        c = NoiseRules(inner=c, off_below=f(spec.noise_off_below), cap_until=f(spec.noise_cap_until),
                       reference_acceleration=f(spec.noise_reference_acceleration), soc_margin=f(spec.soc_margin))
    if spec.high_speed:
        c = HighSpeedRule(inner=c, on_above=f(spec.high_speed_on_above), release_below=f(spec.high_speed_release_below))
    if spec.deceleration:
        c = DecelerationRule(inner=c, after=f(spec.deceleration_after_s))
    return c
