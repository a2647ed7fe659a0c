"""The forward simulator: ``lax.scan`` over time, ``vmap`` over cycles.

Batching lives here and only here: :func:`simulate` maps over the leading
(cycle) axis of a :class:`~hevjax.CycleBatch`; vehicle parameters and the
controller are shared (``in_axes=None``). To sweep a controller parameter, ``vmap``
:func:`simulate` over a controller whose array field carries a leading axis.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._control import AbstractController
from ._cycles import CycleBatch
from ._params import VehicleParams
from ._powertrain import PowertrainState, Status, StepResult, cycle_demand, mean_speed, step


class Summary(eqx.Module):
    """Per-cycle totals (leading axis: cycle). Masked (padding) steps count for nothing."""

    fuel: Float[Array, "..."]  # kg
    distance: Float[Array, "..."]  # m
    duration: Float[Array, "..."]  # s
    soc_final: Float[Array, "..."]
    soc_min: Float[Array, "..."]
    soc_max: Float[Array, "..."]
    engine_events: Int[Array, "..."]  # engine state changes (the engine starts off)
    unmet_steps: Int[Array, "..."]  # steps whose wheel demand was not met
    infeasible_steps: Int[Array, "..."]  # steps whose applied control had any Status bit
    saturated_steps: Int[Array, "..."]  # steps with engine torque saturated
    status: Int[Array, "..."]  # OR of every step's Status bits


class Solution(eqx.Module):
    summary: Summary
    trajectory: StepResult | None  # per step (leading axes: cycle, step) when asked for
    mask: Bool[Array, "batch n_steps"]


def _simulate_one(params, controller, speed, slope, n_steps, trajectory):
    demand = cycle_demand(params, speed, slope)
    n = speed.shape[0] - 1
    valid = jnp.arange(n) < n_steps
    zero_i = jnp.zeros((), jnp.int32)
    state0 = PowertrainState(soc=params.soc_initial, engine_on=jnp.zeros((), bool))
    acc0 = dict(fuel=jnp.zeros_like(params.soc_initial), distance=jnp.zeros_like(params.soc_initial),
                soc_min=params.soc_initial, soc_max=params.soc_initial, events=zero_i, unmet=zero_i,
                infeasible=zero_i, saturated=zero_i, status=zero_i)

    def body(carry, x):
        state, cstate, acc = carry
        d, ok = x
        control, cstate_new = controller.step(params, state, cstate, d)
        r = step(params, state, control, d)
        new = PowertrainState(soc=r.soc, engine_on=r.engine_on)
        keep = lambda a, b: jnp.where(ok, a, b)  # noqa: E731
        state_next = jax.tree_util.tree_map(keep, new, state)
        cstate_next = jax.tree_util.tree_map(keep, cstate_new, cstate)
        oki = ok.astype(jnp.int32)
        acc = dict(fuel=acc["fuel"] + jnp.where(ok, r.fuel, 0.0),
                   distance=acc["distance"] + jnp.where(ok, mean_speed(params, d) * params.time_step, 0.0),
                   soc_min=jnp.minimum(acc["soc_min"], state_next.soc),
                   soc_max=jnp.maximum(acc["soc_max"], state_next.soc),
                   events=acc["events"] + oki * (r.engine_on != state.engine_on),
                   unmet=acc["unmet"] + oki * ((r.status & Status.DEMAND_UNMET) != 0),
                   infeasible=acc["infeasible"] + oki * (r.status != 0),
                   saturated=acc["saturated"] + oki * r.engine_saturated,
                   status=acc["status"] | jnp.where(ok, r.status, 0))
        return (state_next, cstate_next, acc), (r if trajectory else None)

    (state, _, acc), traj = jax.lax.scan(body, (state0, controller.init(params), acc0), (demand, valid))
    summary = Summary(fuel=acc["fuel"], distance=acc["distance"], duration=n_steps * params.time_step,
                      soc_final=state.soc, soc_min=acc["soc_min"], soc_max=acc["soc_max"],
                      engine_events=acc["events"], unmet_steps=acc["unmet"], infeasible_steps=acc["infeasible"],
                      saturated_steps=acc["saturated"], status=acc["status"])
    return summary, traj, valid


@eqx.filter_jit
def simulate(params: VehicleParams, controller: AbstractController, cycles: CycleBatch,
             trajectory: bool = False) -> Solution:
    """Run ``controller`` on every cycle of ``cycles``; one compilation per shape.

    ``trajectory`` (static) also returns every step's :class:`StepResult`, shape
    ``(batch, n_steps)``; by default only the :class:`Summary` is kept.
    """
    params = controller.prepare(params)
    summary, traj, mask = jax.vmap(_simulate_one, in_axes=(None, None, 0, 0, 0, None))(
        params, controller, cycles.speed, cycles.slope, cycles.n_steps, trajectory)
    return Solution(summary=summary, trajectory=traj, mask=mask)


def fuel_l_per_100km(params: VehicleParams, fuel_kg, distance_m):
    """Fuel consumption in l/100 km from fuel mass (kg) and distance (m)."""
    litres = fuel_kg / params.fuel_density * 1e3
    return litres / (distance_m / 1e5)
