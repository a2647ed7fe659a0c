"""ECMS with a look-ahead engine state (issue 19; the thesis's footnote 25; docs/driveability.md).

ECMS decides the engine state by the present step alone, and a minimum dwell then holds it for
20 s whatever comes. :class:`PredictiveECMS` keeps ECMS's torque choice but decides the engine
state ``e`` by the expected equivalent cost of holding it over the dwell window::

    J(e) = H*_e(now) + lambda E[sum_{t=1}^{D-1} H*_e(v_{k+t}, a_{k+t})] + psi [e != e_k]

``H*_e`` is ECMS's Hamiltonian (fuel + s P_chem dt / LHV, :meth:`hevjax.ECMS.equivalent_fuel`
without its event term) minimised over the candidates with engine state ``e``, at the present
SOC correction ``s = s0 - k_p (x_k - x_target)``. The expectation is over the driver chain that
SDP uses (:func:`hevjax.reference_driver_model`, on the SDP grid), from the present ``(v, a)``:
the occupation weights ``sum_t P^t`` of the chain, computed once (:func:`lookahead_table`), with
the SOC held at its present value. The controller sees only the present and the chain.
``lambda = 0`` is ECMS itself; ``lambda`` (``lookahead_weight``) is calibrated with ``k_p`` and
``psi``.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..model._powertrain import (
    CandidateTable,
    PowertrainState,
    candidate_table,
    engine_candidates,
    evaluate_candidates,
    full_torque_candidates,
    grid_demand,
)
from ._control import (FREE, OFF, ON, AbstractController, EngineConstraint, admissible, constrained_minimum,
                       demand_impossible)
from ._ecms import ECMS

FACTOR_GRID = tuple(np.round(np.linspace(0.0, 8.0, 41), 10))  # s of the table (dimensionless, clipped)


class LookaheadTable(eqx.Module):
    """``expected[e, i_x, i_v, i_a, i_s]`` (kg): the expected sum of ``H*_e`` over the next
    ``horizon_steps - 1`` steps of the driver chain from ``(speed[i_v], acceleration[i_a])``, at SOC
    ``soc[i_x]`` and equivalence factor ``factor[i_s]``; ``e`` 0 off, 1 on. Grids in SI (m/s,
    m/s^2); read multilinearly (:meth:`expected_cost`), clamped to the grids."""

    soc: Float[Array, " nx"]
    speed: Float[Array, " nv"]
    acceleration: Float[Array, " na"]
    factor: Float[Array, " ns"]
    expected: Float[Array, "2 nx nv na ns"]
    horizon_steps: int = eqx.field(static=True)

    def expected_cost(self, soc, speed, acceleration, factor):
        """``(off, on)``: the table read at one state (scalars)."""
        from ._sdp import _axis_weights

        axes = [_axis_weights(g, x) for g, x in ((self.soc, soc), (self.speed, speed),
                                                (self.acceleration, acceleration), (self.factor, factor))]
        total = jnp.zeros((2,), self.expected.dtype)
        for corner in range(16):
            index, weight = [], jnp.ones((), self.expected.dtype)
            for k, (i, w) in enumerate(axes):
                up = (corner >> k) & 1
                index.append(i + up)
                weight = weight * (w if up else 1 - w)
            total = total + weight * self.expected[(slice(None),) + tuple(index)]
        return total[0], total[1]


def _node_costs(params, grid, factor, n_torques):
    """``H*_e`` per engine state, SOC node, (v, a) node and factor: ``(2, nx, nv, na, ns)``.

    Where a state has no admissible candidate it takes the other state's cost (the rules'
    overrides let the engine change there); where neither has, 0 (no preference)."""
    full = full_torque_candidates(n_torques)
    # ECMS's own H at each factor of the table (k_p = 0, psi = 0: H is fuel + s * chemical fuel)
    hamiltonian = ECMS(s0=factor[:, None], kp=jnp.zeros((), factor.dtype), psi=jnp.zeros((), factor.dtype),
                       n_torques=n_torques)

    def at_va(v, a):
        d = grid_demand(params, v, a)
        controls = engine_candidates(params, d, n_torques)
        impossible = demand_impossible(params, d, n_torques)

        def at_x(x):
            r = evaluate_candidates(params, PowertrainState(soc=x, engine_on=jnp.zeros((), bool)), controls, d)
            ok = admissible(r.status, full, impossible)
            h = hamiltonian.equivalent_fuel(params, x, jnp.zeros((), bool), r, controls)  # (ns, nu)
            on = controls.engine_on[None, :]
            h_on = jnp.min(jnp.where(ok & on, h, jnp.inf), axis=-1)
            h_off = jnp.min(jnp.where(ok & ~on, h, jnp.inf), axis=-1)
            h_on, h_off = jnp.where(jnp.isfinite(h_on), h_on, h_off), jnp.where(jnp.isfinite(h_off), h_off, h_on)
            none = ~jnp.isfinite(h_on)
            return jnp.stack([jnp.where(none, 0.0, h_off), jnp.where(none, 0.0, h_on)])  # (2, ns)

        return jax.vmap(at_x)(grid.soc)                                       # (nx, 2, ns)

    c = jax.vmap(jax.vmap(at_va, in_axes=(None, 0)), in_axes=(0, None))(grid.speed, grid.acceleration)
    return jnp.transpose(c, (3, 2, 0, 1, 4))  # (nv, na, nx, 2, ns) -> (2, nx, nv, na, ns)


@functools.partial(jax.jit, static_argnames=("horizon_steps", "n_torques"))
def _expected_table(params, grid, moving, launch, key_off, factor, horizon_steps, n_torques):
    from ._sdp import driver_chain

    p_va, _, _, _ = driver_chain(params, grid, moving, launch, key_off)
    c = _node_costs(params, grid, factor, n_torques)                          # (2, nx, nv, na, ns)
    shape = c.shape
    flat = jnp.moveaxis(c, (2, 3), (0, 1)).reshape(shape[2] * shape[3], -1)   # (nva, 2 nx ns)

    def add_step(_, acc):  # E_{t+1} = P (C + E_t): sum_{t=1}^{D-1} P^t C after D - 1 steps
        return p_va @ (flat + acc)

    expected = jax.lax.fori_loop(0, horizon_steps - 1, add_step, jnp.zeros_like(flat))
    expected = expected.reshape(shape[2], shape[3], shape[0], shape[1], shape[4])
    return jnp.moveaxis(expected, (0, 1), (2, 3))


def lookahead_table(params, model=None, *, horizon_s: float = 20.0, soc_points: int = 5, n_torques: int = 21,
                    factor=FACTOR_GRID, speed_step: float = 1.0, acceleration_step: float = 0.25,
                    acceleration_limit: float = 4.0) -> LookaheadTable:
    """The :class:`LookaheadTable` of ``model`` (default :func:`hevjax.reference_driver_model`) on
    the SDP grid of these steps (:func:`hevjax.sdp_grid`) with ``soc_points`` SOC nodes over the
    window, ``horizon_s`` (the window, s; ``D = ceil(horizon_s / dt)`` steps, the present one
    included) and ``n_torques`` engine torques per node."""
    from ._dwell_dp import hold_steps
    from ._sdp import grid_transitions, sdp_grid

    if model is None:
        from ..cycles._generate import reference_driver_model

        model = reference_driver_model()
    if not (np.isfinite(horizon_s) and horizon_s > 0):
        raise ValueError(f"horizon_s = {horizon_s!r}; allowed: a positive number of seconds")
    factor = np.asarray(factor, float)
    if factor.ndim != 1 or factor.size < 2 or not np.all(np.diff(factor) > 0):
        raise ValueError(f"factor grid {factor!r}; allowed: a strictly increasing 1-D grid of >= 2 values")
    grid = sdp_grid(params, n_soc=soc_points, speed_step=speed_step, acceleration_step=acceleration_step,
                    acceleration_limit=acceleration_limit)
    steps = hold_steps(horizon_s, float(params.time_step))
    moving, launch, key_off = grid_transitions(model, grid)
    f = jnp.asarray(factor, grid.soc.dtype)
    expected = _expected_table(params, grid, moving, launch, key_off, f, steps, int(n_torques))
    return LookaheadTable(soc=grid.soc, speed=grid.speed, acceleration=grid.acceleration, factor=f,
                          expected=expected, horizon_steps=steps)


class PredictiveECMS(AbstractController):
    """ECMS (``s0``, ``kp``, ``psi`` as :class:`hevjax.ECMS`) whose engine state is chosen by the
    look-ahead of the module docstring (``lookahead_weight`` lambda >= 0, dimensionless; 0: ECMS);
    the torque is ECMS's choice within that state. Rules wrapped around it (:func:`hevjax.with_driveability`)
    win: their forced state stands, and the look-ahead decides only where they leave it free."""

    s0: Float[Array, ""]
    kp: Float[Array, ""]
    psi: Float[Array, ""]
    lookahead_weight: Float[Array, ""]
    table: LookaheadTable
    n_torques: int = eqx.field(static=True, default=41)

    def ecms(self) -> ECMS:
        return ECMS(s0=self.s0, kp=self.kp, psi=self.psi, n_torques=self.n_torques)

    def step_table(self, params, demand):
        return CandidateTable.build(params, demand, self.n_torques)

    def engine_choice(self, params, state, demand, constraint, table):
        """``(force, J)``: the engine state of the look-ahead (``FREE`` when neither state is allowed)
        and ``J (2,)`` (kg, off and on)."""
        n = self.n_torques
        ecms = self.ecms()
        r = table.results(params, state.soc)
        controls = table.controls
        allowed = admissible(r.status, full_torque_candidates(n), table.impossible) & \
            constraint.allows(controls.engine_on, controls.engine_torque)
        h = ecms.equivalent_fuel(params, state.soc, state.engine_on, r, controls)  # psi [event] included
        h_on = jnp.min(jnp.where(allowed & controls.engine_on, h, jnp.inf))
        h_off = jnp.min(jnp.where(allowed & ~controls.engine_on, h, jnp.inf))
        s = self.s0 - self.kp * (state.soc - params.soc_target)
        future_off, future_on = self.table.expected_cost(state.soc, demand.speed, demand.acceleration, s)
        j = jnp.stack([h_off + self.lookahead_weight * future_off, h_on + self.lookahead_weight * future_on])
        best = jnp.where(j[1] < j[0], ON, OFF)
        force = jnp.where(jnp.isfinite(jnp.min(j)), best, FREE).astype(jnp.int32)
        return force, j

    def step_constrained(self, params, state, controller_state, demand, constraint):
        constraint = EngineConstraint.free() if constraint is None else constraint
        table = candidate_table(params, demand, self.n_torques)
        force, _ = self.engine_choice(params, state, demand, constraint, table)
        own = EngineConstraint(force=force, torque_cap=jnp.asarray(jnp.inf, params.soc_target.dtype))
        ecms = self.ecms()

        def equivalent_fuel(r, controls):
            return ecms.equivalent_fuel(params, state.soc, state.engine_on, r, controls)

        decision = constrained_minimum(params, state, demand, self.n_torques, equivalent_fuel,
                                       constraint.combine(own), table=table)
        return decision, controller_state
