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
import jax.numpy as jnp

from ._params import VehicleParams
from ._powertrain import Control, Demand, PowertrainState, engine_torque_for_demand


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
