"""Stochastic dynamic programming (thesis 2.3.5, 2.39-2.41, 3.2.1).

The driver is the Markov chain of :class:`hevjax.DriverModel`; the problem is an
infinite-horizon stochastic shortest path over the state ``(x, v, a, e)`` (SOC,
speed m/s, acceleration m/s^2 of the coming step, engine state), solved off-line
by policy iteration (:func:`hevjax.policy_iteration`) into a time-invariant map
``u*(x, v, a, e)`` that the :class:`SDP` controller reads on-line.

Model of one step from ``(x, v, a, e)`` with control ``u`` (engine off, or one of
``n_torques`` engine torques on ``[0, T_max]``, :func:`hevjax.engine_candidates`):

* the powertrain step at the demand ``(v, a)`` on flat road, in the gear of
  :func:`model_gear` (the shift law has a memory the map cannot carry: the lowest
  gear below its up-shift speed when accelerating, the highest above its
  down-shift speed otherwise; neutral at standstill), gives the fuel and ``x'``;
* stage cost ``fuel + beta (e' - e)^2`` (thesis 2.39), ``e'`` = engine on;
* ``v' = v + a dt`` (``a`` is first limited to ``-v/dt``: a grid state cannot
  reverse). If ``v' = 0`` the car is stopped: the key goes off with the model's
  per-second probability ``p_off``, ending the trip with the terminal cost
  ``alpha (x' - x_target)^2`` (thesis 2.40); otherwise it takes off (the
  log-normal launch law) or stays. If ``v' > 0``,
  ``a' ~ P(a' | v, a)`` of the model's nearest node, binned on the SDP grid;
* the cost-to-go at ``(x', v')`` is interpolated linearly between grid nodes.

Controls with any Status bit (SOC window, component limits) are inadmissible;
where the wheel demand cannot be met at all the full-torque control is admitted
with the demand unmet (as in DP and PMP); a state with no admissible control keeps
its least-violating one (the smallest SOC overshoot), and such states are counted.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.special as jsp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._cache import cache_dir  # noqa: F401 -- where solved maps are cached (re-exported)
from .._artefact import (
    BOOL,
    FLOAT,
    INT,
    ArtefactError,
    Field,
    check_fingerprint,
    increasing,
    integer,
    is_text,
    load_tree,
    module_skeleton,
    one_of,
    read_cached,
    save_tree,
    static_fields,
    within,
    write_cached,
)
from ._control import AbstractController, admissible, enforce
from .._limits import check_memory, sdp_memory_bytes
from .._results import SDPSolveInfo
from ..cycles._markov import DriverModel
from ._pmp import _UNMET
from ..solvers._policy_iteration import AbstractMDP, PIResult, PISolution, pi_result, policy_iteration, result_code
from ..model._powertrain import (
    Control,
    PowertrainState,
    candidate_count,
    engine_candidates,
    evaluate_candidates,
    full_torque_candidates,
    grid_demand,
    model_gear as model_gear,
    step,
)

MAP_FORMAT = "hevjax.SDPMap/4"  # /2: exact-demand torque candidate; /3: a checksum; /4: a pytree artefact
SDP_EVALUATION = "krylov"  # policy evaluation of sdp_solve (hevjax._policy_iteration.EVALUATIONS)
SDP_KRYLOV_RESTART = 30  # "krylov": Krylov dimension of one GMRES cycle in a policy evaluation
SDP_KRYLOV_CYCLES = 20  # "krylov": GMRES cycles at most per evaluation
SDP_GMRES_RESTART = 40  # "jax-gmres" (the method before issue 17): Krylov dimension of one cycle
SDP_GMRES_CYCLES = 6  # "jax-gmres": GMRES cycles at most per evaluation
SDP_SOLVER = f"policy-iteration/{SDP_EVALUATION}/{SDP_KRYLOV_RESTART}x{SDP_KRYLOV_CYCLES}"  # in the map cache key


class SDPGrid(eqx.Module):
    """State grids: ``soc`` (fraction), ``speed`` (m/s, from 0), ``acceleration`` (m/s^2, around 0).

    Uniform SOC and speed grids; the acceleration grid must contain 0."""

    soc: Float[Array, " nx"]
    speed: Float[Array, " nv"]
    acceleration: Float[Array, " na"]

    @property
    def shape(self):
        return (self.soc.shape[0], self.speed.shape[0], self.acceleration.shape[0], 2)


def sdp_grid(params, *, n_soc: int = 41, top_speed: float | None = None, speed_step: float = 1.0,
             acceleration_step: float = 0.25, acceleration_limit: float = 4.0) -> SDPGrid:
    """The SDP grid: ``n_soc`` points over the SOC window; speeds 0..``top_speed`` (m/s;
    default the top speed of the reference cycles, rounded up) in ``speed_step``;
    accelerations ``-limit..limit`` in ``acceleration_step``."""
    if int(n_soc) < 3:
        raise ValueError(f"n_soc {n_soc}; allowed: an integer >= 3")
    for name, value in (("speed_step", speed_step), ("acceleration_step", acceleration_step),
                        ("acceleration_limit", acceleration_limit)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} {value!r}; allowed: a positive number")
    if top_speed is None:
        from ..cycles._cycles import reference_cycles

        top_speed = max(float(np.max(c.speed)) for c in reference_cycles())
    if not (np.isfinite(top_speed) and top_speed > speed_step):
        raise ValueError(f"top_speed {top_speed!r} m/s; allowed: a number above speed_step ({speed_step})")
    n_v = int(math.ceil(top_speed / speed_step - 1e-9)) + 1
    n_a = int(round(acceleration_limit / acceleration_step))
    soc = np.linspace(float(params.battery.soc_min), float(params.battery.soc_max), int(n_soc))
    return SDPGrid(soc=jnp.asarray(soc), speed=jnp.asarray(np.arange(n_v) * speed_step),
                   acceleration=jnp.asarray(np.arange(-n_a, n_a + 1) * acceleration_step))


def _normal_cells(edges, mean, std):
    z = (edges - mean[..., None]) / std[..., None]
    cdf = 0.5 * (1 + jsp.erf(z / math.sqrt(2)))
    zeros = jnp.zeros(cdf.shape[:-1] + (1,), cdf.dtype)
    return jnp.diff(jnp.concatenate([zeros, cdf, jnp.ones_like(zeros)], axis=-1), axis=-1)


def grid_transitions(model: DriverModel, grid: SDPGrid):
    """Driver transitions on the SDP grid.

    Returns ``moving[v, a, a']`` (P(a' | v, a) of the model's nearest node, binned on the
    grid's cells; rows sum to 1), ``launch[a']`` (a' given a stop that does not end the
    trip: stay at 0 or take off; sums to 1) and ``key_off`` (per stop-second).
    """
    a = grid.acceleration
    edges = 0.5 * (a[1:] + a[:-1])
    iv, ia = jax.vmap(jax.vmap(model.node, in_axes=(None, 0)), in_axes=(0, None))(grid.speed, a)
    cells = _normal_cells(edges, model.mean[iv, ia], model.std[iv, ia])
    zero = jnp.argmin(jnp.abs(a))
    hold = jnp.zeros_like(a).at[zero].set(1.0)
    p = model.hold_probability[iv, ia][..., None]
    moving = (1 - p) * cells + p * hold
    # launch: log-normal take-off acceleration, on cells above 0
    pos_edges = jnp.maximum(edges, 1e-12)
    cdf = 0.5 * (1 + jsp.erf((jnp.log(pos_edges) - model.launch_log_mean) / (model.launch_log_std * math.sqrt(2))))
    cdf = jnp.where(edges > 0, cdf, 0.0)
    take = jnp.diff(jnp.concatenate([jnp.zeros(1, cdf.dtype), cdf, jnp.ones(1, cdf.dtype)]))
    not_positive = jnp.arange(a.shape[0]) <= zero
    take = jnp.where(not_positive, 0.0, take).at[zero + 1].add(jnp.sum(jnp.where(not_positive, take, 0.0)))  # a > 0
    stay_share = 1 - model.key_off_probability - model.take_off_probability
    launch = (model.take_off_probability * take + stay_share * hold) / (1 - model.key_off_probability)
    return moving, launch, model.key_off_probability


class StageTables(eqx.Module):
    """Per grid state ``(x, v, a)`` and control ``u`` (index into :func:`hevjax.engine_candidates`)."""

    fuel: Float[Array, "nx nv na nu"]  # kg over the step
    soc_next: Float[Array, "nx nv na nu"]  # within the window for admissible controls
    admissible: Bool[Array, "nx nv na nu"]
    fallback: Bool[Array, "nx nv na"]  # no admissible control: the least-violating one kept
    torque: Float[Array, "nv na nu"]  # N m requested
    engine_on: Bool[Array, " nu"]


def stage_tables(params, grid: SDPGrid, n_torques: int) -> StageTables:
    """Evaluate every control at every grid state with the one powertrain step."""

    def at_va(v, a):
        d = grid_demand(params, v, a)
        controls = engine_candidates(params, d, n_torques)
        full = full_torque_candidates(n_torques)
        impossible = (step(params, PowertrainState(soc=params.soc_target, engine_on=jnp.ones((), bool)),
                           Control(engine_on=controls.engine_on[n_torques], engine_torque=controls.engine_torque[n_torques]),
                           d).status & _UNMET) != 0

        def at_x(x):
            r = evaluate_candidates(params, PowertrainState(soc=x, engine_on=jnp.zeros((), bool)), controls, d)
            return r.fuel, r.soc, admissible(r.status, full, impossible)

        fuel, soc, ok = jax.vmap(at_x)(grid.soc)
        return fuel, soc, ok, controls.engine_torque, controls.engine_on

    fuel, soc, ok, torque, on = jax.vmap(jax.vmap(at_va, in_axes=(None, 0)), in_axes=(0, None))(
        grid.speed, grid.acceleration)
    # (nv, na, nx, nu) -> (nx, nv, na, nu)
    fuel, soc, ok = (jnp.moveaxis(z, 2, 0) for z in (fuel, soc, ok))
    lo, hi = params.battery.soc_min, params.battery.soc_max
    none = ~ok.any(-1)
    overshoot = jnp.maximum(lo - soc, 0) + jnp.maximum(soc - hi, 0)
    least = jnp.argmin(overshoot, axis=-1)
    ok = ok | (none[..., None] & (jnp.arange(ok.shape[-1]) == least[..., None]))
    return StageTables(fuel=fuel, soc_next=jnp.clip(soc, lo, hi), admissible=ok, fallback=none,
                       torque=torque, engine_on=on[0, 0])


class HybridSDP(AbstractMDP):
    """The SDP of the module docstring as an :class:`~hevjax.AbstractMDP` on ``grid.shape``
    (``e`` last: 0 off, 1 on). ``alpha`` [kg per unit SOC^2], ``beta`` [kg per event]
    are array leaves: ``jax.vmap`` over them solves a batch of maps. ``coarse``: the coarse
    space of :meth:`preconditioner` (``"constant"`` or ``"linear"`` in the SOC)."""

    tables: StageTables
    soc_grid: Float[Array, " nx"]
    soc_target: Float[Array, ""]
    next_speed_index: Int[Array, "nv na"]
    next_speed_weight: Float[Array, "nv na"]
    stopped: Bool[Array, "nv na"]
    moving: Float[Array, "nv na na2"]
    launch: Float[Array, " na"]
    key_off: Float[Array, ""]
    exogenous_chain: Float[Array, "nva nva"]  # P_va: the driver chain alone, (v, a) flattened
    exogenous_inverse: Float[Array, "nva nva"]  # (I - P_va)^-1
    alpha: Float[Array, ""]
    beta: Float[Array, ""]
    coarse: str = eqx.field(static=True, default="constant")

    def zero_cost_to_go(self):
        return jnp.zeros(self.soc_grid.shape + self.stopped.shape + (2,), self.tables.fuel.dtype)

    def expected_next(self, cost_to_go):
        """``W[i, v, a, e']``: the expected cost-to-go after a step from ``(v, a)`` that ends at
        SOC node ``i`` with engine state ``e'`` (key-off term excluded)."""
        j = cost_to_go
        j0 = j[:, self.next_speed_index]              # (nx, nv, na, na', 2)
        j1 = j[:, jnp.minimum(self.next_speed_index + 1, j.shape[1] - 1)]
        w = self.next_speed_weight[None, :, :, None, None]
        moving = jnp.einsum("vab,xvabe->xvae", self.moving, (1 - w) * j0 + w * j1)
        stand = jnp.einsum("b,xbe->xe", self.launch, j[:, 0])
        stand = (1 - self.key_off) * stand
        return jnp.where(self.stopped[None, :, :, None], stand[:, None, None, :], moving)

    def _continuation(self, w, soc_next, e_next, vi, ai):
        nx = self.soc_grid.shape[0]
        dx = self.soc_grid[1] - self.soc_grid[0]
        pos = (soc_next - self.soc_grid[0]) / dx
        i0 = jnp.clip(jnp.floor(pos).astype(jnp.int32), 0, nx - 2)
        wx = jnp.clip(pos - i0, 0.0, 1.0)
        return (1 - wx) * w[i0, vi, ai, e_next] + wx * w[i0 + 1, vi, ai, e_next]

    def _terminal(self, soc_next, stopped):
        return stopped * self.key_off * self.alpha * (soc_next - self.soc_target) ** 2

    def q_values(self, cost_to_go):
        t = self.tables
        w = self.expected_next(cost_to_go)            # (nx, nv, na, 2)
        e_next = t.engine_on.astype(jnp.int32)
        vi = jnp.arange(w.shape[1])[None, :, None, None]
        ai = jnp.arange(w.shape[2])[None, None, :, None]
        cont = self._continuation(w, t.soc_next, e_next, vi, ai)
        terminal = self._terminal(t.soc_next, self.stopped[None, :, :, None])
        q0 = jnp.where(t.admissible, t.fuel + terminal + cont, jnp.inf)      # (nx, nv, na, nu)
        event = self.beta * (t.engine_on[None, :] != jnp.array([False, True])[:, None])  # (2, nu)
        return q0[:, :, :, None, :] + event                                     # (nx, nv, na, 2, nu)

    def apply_policy(self, cost_to_go, policy):
        t = self.tables
        w = self.expected_next(cost_to_go)
        pick = lambda z: jnp.take_along_axis(z[:, :, :, None, :], policy[..., None], axis=-1)[..., 0]  # noqa: E731
        soc_next, fuel, ok = pick(jnp.broadcast_to(t.soc_next, t.fuel.shape)), pick(t.fuel), pick(t.admissible)
        e_next = t.engine_on[policy]
        vi = jnp.arange(w.shape[1])[None, :, None, None]
        ai = jnp.arange(w.shape[2])[None, None, :, None]
        cont = self._continuation(w, soc_next, e_next.astype(jnp.int32), vi, ai)
        terminal = self._terminal(soc_next, self.stopped[None, :, :, None])
        event = self.beta * (e_next != jnp.array([False, True]))
        return jnp.where(ok, fuel + terminal + cont + event, jnp.inf)

    def preconditioner(self, policy):
        """Two-level preconditioner for GMRES, of the kind ``coarse`` names: the residual passes
        unchanged but for its projection on a coarse space of functions of ``(v, a)``, where the
        problem is solved exactly.

        ``"constant"`` (default): functions constant in the SOC and the engine state. Every
        policy maps them by the driver chain alone (the SOC interpolation keeps constants and
        the chain does not depend on the SOC or the control), so the coarse operator is
        ``I - P_va`` for every policy and its inverse is precomputed (:func:`build_sdp`): one
        product with a 1 419 x 1 419 matrix per application, nothing to factorise per policy.

        ``"linear"`` (the preconditioner before issue 17): constant or linear in the SOC; see
        :meth:`linear_preconditioner`."""
        if self.coarse == "linear":
            return self.linear_preconditioner(policy)
        if self.coarse != "constant":
            raise ValueError(f"coarse {self.coarse!r}; allowed: 'constant', 'linear'")
        nv, na = self.stopped.shape
        inverse = self.exogenous_inverse

        def apply(r):
            r0 = r.mean(axis=(0, 3)).reshape(-1)
            return r + (inverse @ r0 - r0).reshape(1, nv, na, 1)

        return apply

    def linear_preconditioner(self, policy):
        """Two-level preconditioner for GMRES. Coarse space: functions of ``(v, a)`` that are
        constant or linear in the SOC and equal for both engine states, where the policy's
        operator is known in closed form (the driver chain ``P_va`` times the mean SOC drift
        per ``(v, a)``): the coarse problem is solved exactly (an LU factorisation of a
        1 419 x 1 419 matrix per policy), the rest passes unchanged."""
        nv, na = self.stopped.shape
        xs = self.soc_grid
        sigma = jnp.sqrt(jnp.mean((xs - xs.mean()) ** 2))
        xt = ((xs - xs.mean()) / sigma)[:, None, None, None]
        soc_next = jnp.take_along_axis(jnp.broadcast_to(self.tables.soc_next, self.tables.fuel.shape)[:, :, :, None, :],
                                       policy[..., None], axis=-1)[..., 0]
        drift = soc_next - xs[:, None, None, None]
        d0 = drift.mean(axis=(0, 3)).reshape(-1) / sigma
        d1 = (drift * xt).mean(axis=(0, 3)).reshape(-1) / sigma
        eye = jnp.eye(nv * na, dtype=xs.dtype)
        p_va = self.exogenous_chain
        lu = jax.scipy.linalg.lu_factor(eye - p_va - d1[:, None] * p_va)

        def apply(r):
            r0 = r.mean(axis=(0, 3)).reshape(-1)
            r1 = (r * xt).mean(axis=(0, 3)).reshape(-1)
            c1 = jax.scipy.linalg.lu_solve(lu, r1)
            c0 = self.exogenous_inverse @ (r0 + d0 * (p_va @ c1))
            shape = (1, nv, na, 1)
            return r + (c0 - r0).reshape(shape) + xt * (c1 - r1).reshape(shape)

        return apply


def driver_chain(params, grid: SDPGrid, moving, launch, key_off):
    """The driver's (v, a) chain on the grid (:func:`grid_transitions`' ``moving``, ``launch``,
    ``key_off``), with ``v_{k+1} = v_k + a_k dt`` split linearly between its two speed nodes.

    Returns ``P (nv na, nv na)`` ((v, a) flattened, speed major; a standstill row sums to
    ``1 - key_off``: the trip may end), the lower speed node ``idx (nv, na)`` of ``v_{k+1}``, the
    weight of the upper one, and ``stopped (nv, na)`` (``v_{k+1} = 0``)."""
    dt = params.time_step
    v, a = grid.speed[:, None], grid.acceleration[None, :]
    v_next = jnp.clip(v + jnp.maximum(a, -v / dt) * dt, 0.0, grid.speed[-1])
    dv = grid.speed[1] - grid.speed[0]
    idx = jnp.clip(jnp.floor(v_next / dv).astype(jnp.int32), 0, grid.speed.shape[0] - 2)
    weight = jnp.clip(v_next / dv - idx, 0.0, 1.0)
    stopped = v_next <= 1e-9
    nv, na = stopped.shape
    rows = jnp.arange(nv * na)
    p_va = jnp.zeros((nv * na, nv * na), moving.dtype)
    flat_moving = moving.reshape(nv * na, na)
    cols0 = (idx.reshape(-1, 1) * na + jnp.arange(na)[None, :])
    p_va = p_va.at[rows[:, None], cols0].add(((1 - weight).reshape(-1, 1)) * flat_moving)
    p_va = p_va.at[rows[:, None], cols0 + na].add(weight.reshape(-1, 1) * flat_moving)
    standstill_row = jnp.zeros(nv * na, moving.dtype).at[jnp.arange(na)].set((1 - key_off) * launch)
    p_va = jnp.where(stopped.reshape(-1, 1), standstill_row[None, :], p_va)
    return p_va, idx, weight, stopped


def build_sdp(params, model: DriverModel, grid: SDPGrid, *, n_torques: int = 21, alpha=10.0, beta=5e-4,
              tables: StageTables | None = None) -> HybridSDP:
    """Assemble the SDP (stage tables from the powertrain step, transitions from ``model``)."""
    if tables is None:
        tables = jax.jit(stage_tables, static_argnums=2)(params, grid, n_torques)
    moving, launch, key_off = grid_transitions(model, grid)
    p_va, idx, weight, stopped = driver_chain(params, grid, moving, launch, key_off)
    nv, na = stopped.shape
    inverse = jnp.linalg.inv(jnp.eye(nv * na, dtype=moving.dtype) - p_va)
    f = jnp.asarray
    return HybridSDP(exogenous_chain=p_va, exogenous_inverse=inverse, tables=tables, soc_grid=grid.soc, soc_target=f(params.soc_target, grid.soc.dtype),
                     next_speed_index=idx, next_speed_weight=weight, stopped=stopped,
                     moving=moving, launch=launch, key_off=f(key_off, grid.soc.dtype),
                     alpha=f(alpha, grid.soc.dtype), beta=f(beta, grid.soc.dtype))


# ---------------------------------------------------------------------------------------------
# fingerprints, the map artefact, solving


def fingerprint(tree) -> str:
    """SHA-256 (16 hex digits) of every array leaf of ``tree`` (floats rounded to float32, so
    that the same model in float32 or float64 has the same fingerprint)."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        a = np.asarray(leaf)
        a = a.astype(np.float32) if np.issubdtype(a.dtype, np.floating) else a.astype(np.int64)
        h.update(jax.tree_util.keystr(path).encode())
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


class SDPMap(eqx.Module):
    """The solved SDP: the time-invariant map ``u*(x, v, a, e)`` (thesis Figure 2.4) and its
    provenance. Arrays have the grid's shape ``(nx, nv, na, 2)`` (``e`` last: 0 off, 1 on).

    ``engine_on``/``engine_torque`` [N m]: the optimal control; ``cost_to_go`` [kg];
    ``fallback``: states without an admissible control; ``result``: a :class:`PIResult` item
    (stored in the file as its integer code, :func:`~hevjax.solvers._policy_iteration.result_code`).
    """

    grid: SDPGrid
    engine_on: Bool[Array, "nx nv na 2"]
    engine_torque: Float[Array, "nx nv na 2"]
    cost_to_go: Float[Array, "nx nv na 2"]
    fallback: Bool[Array, "nx nv na"]
    alpha: Float[Array, ""]
    beta: Float[Array, ""]
    result: PIResult
    iterations: Int[Array, ""]
    improvement_history: Float[Array, " max_iterations"]
    n_torques: int = eqx.field(static=True)
    vehicle_fingerprint: str = eqx.field(static=True)
    model_fingerprint: str = eqx.field(static=True)

    def check(self, params, model: DriverModel | None = None) -> "SDPMap":
        """Raise ``ValueError`` unless the map was solved for ``params`` (and ``model``)."""
        check_fingerprint("SDP map solved for", "vehicle", self.vehicle_fingerprint, fingerprint(params),
                          "re-solve the map for this vehicle (hevjax sdp solve)")
        if model is not None:
            check_fingerprint("SDP map solved for", "driver model", self.model_fingerprint, fingerprint(model),
                              "re-solve the map for this driver model", noun="model")
        return self


def sdp_map_from_solution(params, model, grid, tables, sol: PISolution, alpha, beta, n_torques) -> SDPMap:
    on = tables.engine_on[sol.policy]
    vi = jnp.arange(grid.speed.shape[0])[None, :, None, None]
    ai = jnp.arange(grid.acceleration.shape[0])[None, None, :, None]
    torque = jnp.where(on, tables.torque[vi, ai, sol.policy], 0.0)
    return SDPMap(grid=grid, engine_on=on, engine_torque=torque, cost_to_go=sol.cost_to_go, fallback=tables.fallback,
                  alpha=jnp.asarray(alpha), beta=jnp.asarray(beta), result=sol.result, iterations=sol.iterations,
                  improvement_history=sol.improvement_history, n_torques=n_torques,
                  vehicle_fingerprint=fingerprint(params), model_fingerprint=fingerprint(model))


def sdp_policy_iteration(mdp: HybridSDP, *, evaluation: str = SDP_EVALUATION, max_iterations: int = 40,
                         tolerance: float = 1e-6, initial_policy=None, progress=None,
                         progress_args: tuple = ()) -> PISolution:
    """:func:`hevjax.policy_iteration` on the SDP with the settings of :func:`sdp_solve`:
    evaluation residual at most ``max(10 tolerance, 1e-8)`` at the end; ``evaluation``
    ``"krylov"`` (default: hevjax's GMRES stopped on the max-norm Bellman residual,
    :data:`SDP_KRYLOV_RESTART` x :data:`SDP_KRYLOV_CYCLES`, the ``"constant"`` coarse space)
    or ``"jax-gmres"`` (the solver before issue 17: ``jax.scipy`` GMRES,
    :data:`SDP_GMRES_RESTART` x :data:`SDP_GMRES_CYCLES`, the ``"linear"`` coarse space)."""
    if evaluation == "jax-gmres":
        mdp, restart, cycles = dataclasses.replace(mdp, coarse="linear"), SDP_GMRES_RESTART, SDP_GMRES_CYCLES
    elif evaluation == "krylov":
        mdp, restart, cycles = dataclasses.replace(mdp, coarse="constant"), SDP_KRYLOV_RESTART, SDP_KRYLOV_CYCLES
    else:
        raise ValueError(f"evaluation {evaluation!r}; allowed: 'krylov', 'jax-gmres'")
    return policy_iteration(mdp, max_iterations=max_iterations, tolerance=tolerance, restart=restart,
                            max_restarts=cycles, evaluation_tolerance=max(10 * tolerance, 1e-8),
                            initial_policy=initial_policy, progress=progress, progress_args=progress_args,
                            evaluation=evaluation)


_PROGRESS: dict = {}  # token -> the progress callback of an sdp_solve under way (0: none)
_PROGRESS_TOKENS = itertools.count(1)


def _report_progress(token, iteration, improvement) -> None:
    callback = _PROGRESS.get(int(token))
    if callback is not None:
        callback(iteration, improvement)


def _solve_weights(mdp, alpha, beta, pi0, token, evaluation, max_iterations, tolerance, report):
    """Policy iteration for one ``(alpha, beta)``: the problem and the weights are arguments (one
    program for every weight and every grid of one shape); ``report``: call the progress callback
    that ``token`` names."""
    m = eqx.tree_at(lambda m: (m.alpha, m.beta), mdp, (alpha, beta))
    return sdp_policy_iteration(m, evaluation=evaluation, max_iterations=max_iterations, tolerance=tolerance,
                                initial_policy=pi0, progress=_report_progress if report else None,
                                progress_args=(token,) if report else ())


_SOLVE_STATICS = ("evaluation", "max_iterations", "tolerance", "report")
_solve_one = jax.jit(_solve_weights, static_argnames=_SOLVE_STATICS)
_solve_batch = jax.jit(jax.vmap(_solve_weights, in_axes=(None, 0, 0, None, None, None, None, None, None)),
                       static_argnums=(5, 6, 7, 8))
_build_sdp = jax.jit(build_sdp, static_argnames="n_torques")
_initial_policy = jax.jit(lambda m: m.initial_policy())


def _solve_sequentially(mdp, a_arr, b_arr, pi0, dtype, statics, progress, batch):
    """One compiled solve per weight pair, each warm-started from the previous policy. A single
    solve reports its iterations to ``progress`` through a traced token; a batch reports per map."""
    report = progress is not None and not batch
    token = next(_PROGRESS_TOKENS) if report else 0
    if report:
        _PROGRESS[token] = progress
    token_arg = jnp.asarray(token, jnp.int32)
    try:
        sols = []
        for i, (a, b) in enumerate(zip(a_arr, b_arr)):
            sols.append(jax.block_until_ready(_solve_one(mdp, jnp.asarray(a, dtype), jnp.asarray(b, dtype), pi0,
                                                         token_arg, report=report, **statics)))
            pi0 = sols[-1].policy  # warm start: neighbouring weights have close policies
            if progress is not None and batch:
                progress(i + 1, a_arr.size)
    finally:
        _PROGRESS.pop(token, None)
    return sols


def sdp_solve(params, model: DriverModel | None = None, grid: SDPGrid | None = None, *, alpha=10.0, beta=5e-4,
              n_torques: int = 21, max_iterations: int = 40, tolerance: float = 1e-6, batch_mode: str = "sequential",
              progress=None, memory_limit_gb: float | None = None, evaluation: str = SDP_EVALUATION):
    """Solve the SDP for one ``(alpha, beta)`` or a batch of them (1-D sequences, broadcast).

    The stage tables and the driver chain are built once; policy iteration is compiled
    once (alpha and beta are traced). A batch runs ``"sequential"``-ly, each solve
    warm-started from the previous policy (fastest on a CPU), or as one ``"vmap"``-ed call.
    ``tolerance``: the cost improvement (kg) at which policy iteration stops.
    ``evaluation``: the policy-evaluation method (:func:`sdp_policy_iteration`).

    Before anything is allocated the memory the grid needs is estimated and checked against
    ``memory_limit_gb`` (default ``$HEVJAX_MEMORY_LIMIT_GB`` or 8 GiB; :mod:`hevjax._limits`).

    Returns ``(maps, info)``: an :class:`SDPMap` (a list for a batch); ``info`` is a
    :class:`hevjax.SDPSolveInfo`: ``build_s``, ``solve_s`` (compilation included), ``states``,
    ``controls``, ``fallback_states``, ``evaluation`` and ``products`` (sweeps under a policy, per
    map; -1 where not counted).
    """
    import time

    if evaluation not in ("krylov", "jax-gmres"):
        raise ValueError(f"evaluation {evaluation!r}; allowed: 'krylov', 'jax-gmres'")

    if model is None:
        from ..cycles._generate import reference_driver_model

        model = reference_driver_model()
    grid = sdp_grid(params) if grid is None else grid
    a_arr, b_arr = np.atleast_1d(np.asarray(alpha, float)), np.atleast_1d(np.asarray(beta, float))
    batch = np.ndim(alpha) > 0 or np.ndim(beta) > 0
    a_arr, b_arr = np.broadcast_arrays(a_arr, b_arr)
    if a_arr.ndim != 1:
        raise ValueError(f"alpha/beta shapes {np.shape(alpha)}, {np.shape(beta)}; allowed: scalars or 1-D sequences")
    for name, arr in (("alpha", a_arr), ("beta", b_arr)):
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"{name} {arr.tolist()!r}; allowed: finite numbers >= 0 (kg)")
    nx, nv, na = (int(z.shape[0]) for z in (grid.soc, grid.speed, grid.acceleration))
    check_memory(sdp_memory_bytes(nx, nv, na, candidate_count(n_torques)),
                 f"the SDP on a {nx} x {nv} x {na} x 2 grid with {candidate_count(n_torques)} controls",
                 "use fewer SOC points, coarser speed or acceleration steps or fewer torques", memory_limit_gb)
    t0 = time.perf_counter()
    mdp = _build_sdp(params, model, grid, n_torques=n_torques)
    tables = mdp.tables
    jax.block_until_ready(mdp)
    build_s = time.perf_counter() - t0

    t1 = time.perf_counter()
    dtype = grid.soc.dtype
    pi0 = _initial_policy(mdp)
    statics = dict(evaluation=evaluation, max_iterations=int(max_iterations), tolerance=float(tolerance))
    if a_arr.size == 1 or batch_mode == "sequential":
        sols = _solve_sequentially(mdp, a_arr, b_arr, pi0, dtype, statics, progress, batch)
    elif batch_mode == "vmap":
        stacked = _solve_batch(mdp, jnp.asarray(a_arr, dtype), jnp.asarray(b_arr, dtype), pi0,
                               jnp.asarray(0, jnp.int32), evaluation, int(max_iterations), float(tolerance), False)
        sols = [jax.tree_util.tree_map(lambda z, i=i: z[i], stacked) for i in range(a_arr.size)]
    else:
        raise ValueError(f"batch_mode {batch_mode!r}; allowed: 'sequential', 'vmap'")
    jax.block_until_ready(sols)
    solve_s = time.perf_counter() - t1
    maps = [sdp_map_from_solution(params, model, grid, tables, s, a, b, n_torques)
            for s, a, b in zip(sols, a_arr, b_arr)]
    info = SDPSolveInfo(build_s=build_s, solve_s=solve_s, states=int(np.prod(grid.shape)),
                        controls=candidate_count(n_torques), fallback_states=int(np.asarray(tables.fallback).sum()),
                        evaluation=evaluation, products=[int(s.products) for s in sols])
    return (maps if batch else maps[0]), info


def save_sdp_map(sdp_map: SDPMap, path: "str | os.PathLike") -> None:
    """Write the map (atomically, with a checksum: :func:`hevjax._artefact.save_tree`): its
    arrays (``result`` as its integer code), and its static fields (``n_torques``, the
    fingerprints) as metadata."""
    stored = eqx.tree_at(lambda m: m.result, sdp_map, np.asarray(result_code(sdp_map.result), np.int32))
    save_tree(path, MAP_FORMAT, stored, static_fields(sdp_map))


_STATE = ("nx", "nv", "na", 2)
MAP_SCHEMA = {  # what load_sdp_map checks, in this order (the leaves of SDPMap)
    "grid.soc": Field(FLOAT, ("nx",), finite=True, check=increasing),
    "grid.speed": Field(FLOAT, ("nv",), finite=True, check=increasing),
    "grid.acceleration": Field(FLOAT, ("na",), finite=True, check=increasing),
    "engine_on": Field(BOOL, _STATE),
    "engine_torque": Field(FLOAT, _STATE, finite=True, check=within(0.0)),
    "cost_to_go": Field(FLOAT, _STATE),  # finite unless result is not_finite: checked in load_sdp_map
    "fallback": Field(BOOL, _STATE[:3]),
    "alpha": Field(FLOAT, (), finite=True, check=within(0.0)),
    "beta": Field(FLOAT, (), finite=True, check=within(0.0)),
    "result": Field(INT, (), check=one_of(*range(len(PIResult)))),  # the PIResult item's integer code
    "iterations": Field(INT, (), check=within(0)),
    "improvement_history": Field(FLOAT, ("max_iterations",)),  # nan past the iterations
}
MAP_METADATA = {"n_torques": integer(1), "vehicle_fingerprint": is_text, "model_fingerprint": is_text}


def load_sdp_map(path: "str | os.PathLike", params=None, model: DriverModel | None = None) -> SDPMap:
    """Read a map written by :func:`save_sdp_map`; with ``params`` (and ``model``) it must have
    been solved for them (``ValueError`` otherwise).

    Verified first (``ValueError`` naming the file and the problem, see
    :mod:`hevjax._artefact`): the file reads, its format is :data:`MAP_FORMAT` (older maps:
    re-solve), its checksum matches, its metadata (:data:`MAP_METADATA`) is valid, and every leaf
    of :data:`MAP_SCHEMA` is present with its dtype and a shape consistent with the grids (``(len(soc), len(speed), len(acceleration), 2)``),
    the grids strictly increasing, the torques finite and ``>= 0``, and the cost-to-go finite
    unless the solver's ``result`` says it is not (``PIResult.not_finite``)."""
    p = os.fspath(path)
    m, _, f = load_tree(p, "SDP map", MAP_FORMAT, MAP_SCHEMA, lambda meta, leaves: module_skeleton(SDPMap, leaves, meta),
                        metadata=MAP_METADATA, remedy="re-solve the map (hevjax sdp solve)")
    result = pi_result(int(f["result"]))
    m = eqx.tree_at(lambda m: m.result, m, result)
    bad = int(np.size(f["cost_to_go"]) - np.count_nonzero(np.isfinite(f["cost_to_go"])))
    if bad and not bool(result == PIResult.not_finite):
        raise ArtefactError("SDP map", p, f"has {bad} non-finite value{'s' if bad > 1 else ''} in array "
                                          f"'cost_to_go' (result {PIResult[result]!r})")
    if params is not None:
        m.check(params, model)
    return m


def _map_cache_key(params, spec, model: DriverModel) -> str:
    """16 hex digits naming the cache entry of :func:`cached_sdp_map`."""
    return hashlib.sha256(repr((fingerprint(params), fingerprint(model), MAP_FORMAT, SDP_SOLVER, spec.alpha, spec.beta,
                                spec.soc_points, spec.speed_step, spec.acceleration_step, spec.acceleration_limit,
                                spec.torques)).encode()).hexdigest()[:16]


def cached_sdp_map(params, spec=None, model: DriverModel | None = None, progress=None) -> tuple[SDPMap, str, bool]:
    """The map for ``params`` and an :class:`~hevjax._config.SdpSpec` (default: the shipped
    strategy config), solved on first use and cached, keyed by the fingerprints of the
    vehicle, the driver model, the map format, the solver (:data:`SDP_SOLVER`: maps of another
    solving method are not reused), the grid and the weights. Returns ``(map, path, was_cached)``.

    A cache entry that cannot be read or fails the checks of :func:`load_sdp_map` is a miss
    with a :class:`~hevjax._artefact.CacheWarning`; one solved for other fingerprints is a
    quiet miss. Either way the map is solved again and the entry replaced atomically."""
    if spec is None:
        from ..model._config import load_strategy_config

        spec = load_strategy_config().sdp
    if model is None:
        from ..cycles._generate import reference_driver_model

        model = reference_driver_model()
    path = os.path.join(cache_dir(), f"sdp-{_map_cache_key(params, spec, model)}.eqx")
    m = read_cached(path, load_sdp_map, "solving again", lambda m: m.check(params, model))
    if m is not None:
        return m, path, True
    grid = sdp_grid(params, n_soc=spec.soc_points, speed_step=spec.speed_step,
                    acceleration_step=spec.acceleration_step, acceleration_limit=spec.acceleration_limit)
    m, _ = sdp_solve(params, model, grid, alpha=spec.alpha, beta=spec.beta, n_torques=spec.torques, progress=progress)
    write_cached(path, "SDP map", lambda p: save_sdp_map(m, p), "the map")
    return m, path, False


# ---------------------------------------------------------------------------------------------
# the on-line controller


def _axis_weights(grid, value):
    n = grid.shape[0]
    value = jnp.clip(value, grid[0], grid[-1])
    i = jnp.clip(jnp.searchsorted(grid, value, side="right") - 1, 0, n - 2)
    w = jnp.clip((value - grid[i]) / (grid[i + 1] - grid[i]), 0.0, 1.0)
    return i, w


class SDP(AbstractController):
    """On-line SDP: reads the map at the current state ``(x_k, v_k, a_k, e_k)``.

    Interpolation (multilinear over the 8 grid neighbours in ``(x, v, a)``, at the current
    engine state ``e_k``, which is on the grid): the engine is on when the weights of the
    engine-on neighbours sum to at least 1/2; its torque is the weighted mean over the
    engine-on neighbours only, so an engine-off neighbour (torque 0) never drags the torque
    of a running engine towards zero. Feasibility fallback: when that control is not
    admissible at the actual state (SOC window, component limits), the admissible candidate
    of :func:`hevjax.engine_candidates` with the same engine state and the nearest torque is
    used (the other engine state if none; the least unmet demand if nothing is admissible).
    """

    map: SDPMap

    def map_control(self, state, demand) -> Control:
        """The interpolated map control at the state (no feasibility check)."""
        m = self.map
        g = m.grid
        ix, wx = _axis_weights(g.soc, state.soc)
        iv, wv = _axis_weights(g.speed, demand.speed)
        ia, wa = _axis_weights(g.acceleration, demand.acceleration)
        e = state.engine_on.astype(jnp.int32)
        corners = jnp.array([(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        wts = jnp.where(corners[:, 0] == 1, wx, 1 - wx) * jnp.where(corners[:, 1] == 1, wv, 1 - wv) \
            * jnp.where(corners[:, 2] == 1, wa, 1 - wa)
        xi, vi, ai = ix + corners[:, 0], iv + corners[:, 1], ia + corners[:, 2]
        on = m.engine_on[xi, vi, ai, e]
        p_on = jnp.sum(wts * on)
        engine_on = p_on >= 0.5
        torque = jnp.where(engine_on, jnp.sum(wts * on * m.engine_torque[xi, vi, ai, e]) / jnp.maximum(p_on, 1e-12),
                           0.0)
        wanted = Control(engine_on=engine_on, engine_torque=torque)
        return wanted

    def step_constrained(self, params, state, controller_state, demand, constraint):
        """The map's control (the constraint applied to it), or the admissible candidate nearest
        to it within the constraint (see the class docstring)."""
        return enforce(params, state, demand, self.map_control(state, demand), constraint, self.map.n_torques,
                       keep=False), controller_state
