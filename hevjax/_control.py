"""Controllers: the on-line strategies, all driving the same powertrain step.

A controller is an ``eqx.Module`` whose array fields are its calibration
parameters (sweepable, differentiable) with two methods:

* ``init(params) -> controller state`` (any pytree; ``None`` when stateless);
* ``step(params, state, controller_state, demand) -> (Control, controller_state)``,
  deciding the control of one step of one cycle from the powertrain state.

``prepare(params)`` returns the vehicle the strategy drives (the default: unchanged).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxtyping import Array, Float

from ._interp import interp1d
from ._params import VehicleParams
from ._powertrain import (
    Control,
    Demand,
    PowertrainState,
    engine_candidates,
    engine_max_torque,
    engine_optimal_torque,
    engine_torque_for_demand,
    evaluate_candidates,
    wheel_demand,
)


class AbstractController(eqx.Module):
    """Base class of the on-line strategies."""

    def prepare(self, params: VehicleParams) -> VehicleParams:
        return params

    def init(self, params: VehicleParams):
        return None

    @abc.abstractmethod
    def step(self, params: VehicleParams, state: PowertrainState, controller_state, demand: Demand):
        raise NotImplementedError


class Thermal(AbstractController):
    """Pure thermal baseline: engine always on, no motor; the engine alone meets the demand.

    The engine idles at standstill, is in fuel cut-off when the wheels brake, and the
    brakes take every braking torque.
    """

    def prepare(self, params: VehicleParams) -> VehicleParams:
        return params.without_motor()

    def step(self, params, state, controller_state, demand):
        torque = engine_torque_for_demand(params, demand)
        return Control(engine_on=jnp.ones((), bool), engine_torque=torque), controller_state


def _f(x):
    return jnp.asarray(x, dtype=float)


class Heuristic(AbstractController):
    """Rule-based strategy after thesis Figure 2.3, with SOC hysteresis.

    Modes: *charge* from ``soc_low`` until ``soc_high``: engine on at
    ``max(P_opt, P_pwt)`` (``P_opt`` on the optimal BSFC line at the current
    engine speed), the motor takes the rest (charging). *Electric first* from
    ``soc_high`` until ``soc_low``: engine off while ``P_pwt <= P_eng,min``, else
    the engine alone meets the demand, up to full power, the motor the rest.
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
    candidates: int = eqx.field(static=True, default=16)

    @classmethod
    def from_config(cls, source=None) -> "Heuristic":
        """From the ``heuristic`` section of a strategy config (default: the shipped one)."""
        from ._config import load_strategy_config

        h = load_strategy_config(source).heuristic
        return cls(soc_low=_f(h.soc_low), soc_high=_f(h.soc_high), engine_min_power=_f(h.engine_min_power),
                   acceleration_max=_f(h.acceleration_max), charge_power_max=_f(h.charge_power_max),
                   discharge_power_max=_f(h.discharge_power_max), candidates=h.candidates)

    def init(self, params):
        # (charge mode, optimal-line torque at each node of the engine map's speed axis)
        speeds = params.engine.speed
        return jnp.zeros((), bool), jax.vmap(lambda w: engine_optimal_torque(params, w, 256))(speeds)

    def target(self, params, state, controller_state, demand):
        """The rule's engine state and torque, and the next controller state."""
        charging, optimal_line = controller_state
        t = params.transmission
        wheel_torque, wheel_speed = wheel_demand(params, demand)
        power = wheel_torque * wheel_speed
        engaged = (demand.gear > 0) & (wheel_speed > 0)
        gi = jnp.clip(demand.gear - 1, 0, t.gear_ratios.shape[0] - 1)
        speed = jnp.maximum(wheel_speed * t.gear_ratios[gi] * t.differential_ratio, params.engine.idle_speed)
        t_max = engine_max_torque(params, speed)
        t_opt = jnp.minimum(interp1d(speed, params.engine.speed, optimal_line), t_max)
        t_dem = engine_torque_for_demand(params, demand)
        charging = jnp.where(state.soc <= self.soc_low, True, jnp.where(state.soc >= self.soc_high, False, charging))
        on_electric = power > self.engine_min_power
        torque_electric = jnp.minimum(t_dem, t_max)
        on = jnp.where(charging, True, on_electric)
        torque = jnp.where(charging, jnp.maximum(t_opt, t_dem), torque_electric)
        full = demand.acceleration >= self.acceleration_max
        on = (on | full) & engaged & (power >= 0)
        torque = jnp.where(full, t_max, torque)
        return on, jnp.where(on, jnp.minimum(torque, t_max), 0.0), (charging, optimal_line)

    def step(self, params, state, controller_state, demand):
        on, torque, controller_state = self.target(params, state, controller_state, demand)
        grid = engine_candidates(params, demand, self.candidates)
        controls = Control(engine_on=jnp.concatenate([on[None], grid.engine_on]),
                           engine_torque=jnp.concatenate([torque[None], grid.engine_torque]))
        r = evaluate_candidates(params, state, controls, demand)
        admissible = r.feasible & (r.motor_power <= self.discharge_power_max) & (r.motor_power >= -self.charge_power_max)
        distance = jnp.abs(controls.engine_torque - torque) + 1e4 * (controls.engine_on != on)
        big = jnp.inf
        best_admissible = jnp.argmin(jnp.where(admissible, distance, big))
        best_feasible = jnp.argmin(jnp.where(r.feasible, distance, big))
        pick = jnp.where(admissible.any(), best_admissible, jnp.where(r.feasible.any(), best_feasible, 0))
        chosen = Control(engine_on=controls.engine_on[pick], engine_torque=controls.engine_torque[pick])
        return chosen, controller_state
