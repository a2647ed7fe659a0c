"""Gradient-based calibration of the on-line strategies: a differentiable relaxation, optax, an
augmented Lagrangian. ECMS here; the rule-based strategy's thresholds the same way
(:func:`calibrate_heuristic_gradient`, :func:`relaxed_heuristic_step`).

The exact ECMS (:class:`hevjax.ECMS`) picks, every step, the candidate of lowest
``H``: a piecewise-constant function of its parameters, with no useful gradient.
The relaxation replaces that choice by a soft minimum with temperature ``tau``
(kg): every admissible candidate ``i`` gets the weight
``w_i = softmax(-H_i / tau)``, and the step's fuel, next SOC and engine state are
the weighted means of the candidates' (the engine state becomes a probability,
and ``H``'s event term the probability of an event). As ``tau -> 0`` the relaxed
rollout is the exact one. The candidates, their physics and their admissibility
are those of the one powertrain step; the Hamiltonian is :meth:`ECMS.equivalent_fuel`.

Calibration problem (thesis 3.2.2), on a cycle set (``random100`` by default)::

    minimise   F(theta) = fuel - c (x_N - x_0), summed over cycles      (l/100 km)
    subject to x_N >= 0.40 + m_final                 on every cycle
               0.30 + m_window <= x_k <= 0.70 - m_window   on every cycle, every step

with ``theta = (s0, k_p, psi)``; ``c`` (kg per unit SOC) is the PMP-equivalent value
of stored charge (from the default ``s0``, fixed), so ``F`` is a first-order
SOC-corrected fuel. The constraints enter an augmented Lagrangian, one multiplier
per cycle and constraint; optax's Adam minimises it for a few steps, then the
multipliers are updated (``mu <- max(0, mu + rho g)``) and the temperature lowered.
``k_p`` and ``psi`` are projected onto ``>= 0`` after every step. The result is then
judged by the exact ECMS (:func:`hevjax._study.calibrate_ecms`: the same figures,
SOC correction and constraint checks as the grid sweep); if it misses a constraint
the margins are widened and the optimisation continues (``restorations``).

A strategy evaluation is one run of one setting over the whole cycle set from one
initial SOC: a relaxed run inside a value-and-gradient (``gradient_evaluations`` times
``runs_per_gradient``: one for ECMS, three for the heuristic, whose objective is the
three-run regression-corrected fuel) or an exact simulation (``exact_evaluations``;
three per judged setting, for the SOC correction).
"""

from __future__ import annotations

import abc
import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._control import admissible, demand_impossible, least_unmet
from .._derived import cached_ecms_factor
from .._io import strict_json
from .._results import Result
from ._ecms import ECMS
from ..model._powertrain import (
    PowertrainState,
    candidate_count,
    cycle_demand,
    engine_candidates,
    evaluate_candidates,
    full_torque_candidates,
    mean_speed,
)
from .._sharding import sharding_mesh
from .._simulate import length_buckets

PSI_SCALE = 1e-4  # kg per event: psi = PSI_SCALE * z[2]
TIE_BREAK = 1e-12  # kg per candidate index: far below any temperature in use, far above rounding
S0_SCALE = 0.02  # s0 = s0_start + S0_SCALE * z[0]: H is very sensitive to s0, so its unit step is small


class RelaxedTotals(eqx.Module):
    """Per-cycle totals of a relaxed rollout (leading axis: cycle)."""

    fuel: jax.Array  # kg
    distance: jax.Array  # m
    soc_final: jax.Array
    soc_min: jax.Array
    soc_max: jax.Array
    engine_events: jax.Array  # expected engine events (sum of |p_{k+1} - p_k| bounds it below)


def relaxed_step(params, controller: ECMS, soc, p_on, demand, temperature):
    """One relaxed ECMS step at SOC ``soc`` with engine-on probability ``p_on``.

    Returns ``(fuel kg, next SOC, next engine-on probability, expected event)``: weighted
    means over the admissible candidates of :func:`hevjax.engine_candidates`, weights
    ``softmax(-H / temperature)``; :func:`~hevjax._control.least_unmet` when no candidate is
    admissible (as ECMS)."""
    n = controller.n_torques
    controls = engine_candidates(params, demand, n)
    r = evaluate_candidates(params, PowertrainState(soc=soc, engine_on=jnp.zeros((), bool)), controls, demand)
    full = full_torque_candidates(n)
    ok = admissible(r.status, full, demand_impossible(params, demand, n))
    ok = jnp.where(ok.any(), ok, jnp.arange(candidate_count(n)) == least_unmet(r))
    # ties (e.g. engine off or on at zero torque while braking, psi = 0) go to the lower index, as argmin's
    h = controller.equivalent_fuel(params, soc, p_on, r, controls) + TIE_BREAK * jnp.arange(candidate_count(n))
    h_min = jax.lax.stop_gradient(jnp.min(jnp.where(ok, h, jnp.inf)))
    logits = jnp.where(ok, -(jnp.where(ok, h, h_min) - h_min) / temperature, -jnp.inf)
    w = jax.nn.softmax(logits)
    on = controls.engine_on.astype(h.dtype)
    event = jnp.sum(w * (on * (1 - p_on) + (1 - on) * p_on))
    return jnp.sum(w * r.fuel), jnp.sum(w * r.soc), jnp.sum(w * on), event


def _relaxed_scan(params, relaxed_step_fn, soft0, speed, slope, n_steps, soc0) -> RelaxedTotals:
    """A relaxed run over one (padded) cycle: ``lax.scan`` over time, the body rematerialised in the
    backward pass (memory of one carry per step). ``relaxed_step_fn(soc, soft, demand) -> (fuel, next
    SOC, next soft state, expected event)``; ``soft0``: the strategy's soft state (a pytree) at the start."""
    demand = cycle_demand(params, speed, slope)
    valid = jnp.arange(speed.shape[0] - 1) < n_steps
    soc0 = jnp.asarray(soc0, params.soc_initial.dtype)
    zero = jnp.zeros_like(soc0)

    @jax.checkpoint
    def body(carry, x):
        soc, soft, fuel, lo, hi, events = carry
        d, ok = x
        f, soc_next, soft_next, event = relaxed_step_fn(soc, soft, d)
        soc_next = jnp.where(ok, soc_next, soc)
        soft_next = jax.tree_util.tree_map(lambda new, old: jnp.where(ok, new, old), soft_next, soft)
        return (soc_next, soft_next, fuel + jnp.where(ok, f, 0.0), jnp.minimum(lo, soc_next), jnp.maximum(hi, soc_next),
                events + jnp.where(ok, event, 0.0)), None

    (soc, _, fuel, lo, hi, events), _ = jax.lax.scan(body, (soc0, soft0, zero, soc0, soc0, zero), (demand, valid))
    distance = jnp.sum(jnp.where(valid, mean_speed(params, demand) * params.time_step, 0.0))
    return RelaxedTotals(fuel=fuel, distance=distance, soc_final=soc, soc_min=lo, soc_max=hi, engine_events=events)


def relaxed_rollout(params, controller: ECMS, speed, slope, n_steps, soc0, temperature) -> RelaxedTotals:
    """A relaxed ECMS run over one (padded) cycle (soft state: the engine-on probability, 0 at the start)."""
    def step_fn(soc, p_on, d):
        f, soc_next, p_next, event = relaxed_step(params, controller, soc, p_on, d, temperature)
        return f, soc_next, p_next, event

    return _relaxed_scan(params, step_fn, jnp.zeros((), params.soc_initial.dtype), speed, slope, n_steps, soc0)


def ecms_from_vector(z, s0_start, n_torques: int = 41) -> ECMS:
    """ECMS from the optimisation vector ``z = ((s0 - s0_start) / S0_SCALE, k_p, psi / PSI_SCALE)``:
    coordinates of order one, so that one learning rate suits them all."""
    return ECMS(s0=s0_start + S0_SCALE * z[0], kp=z[1], psi=z[2] * PSI_SCALE, n_torques=n_torques)


class Margins(eqx.Module):
    final: jax.Array  # x_N >= 0.40 + final
    window: jax.Array  # 0.30 + window <= x_k <= 0.70 - window


def constraint_values(params, totals: RelaxedTotals, margins: Margins, final_soc_min=0.40):
    """``g (cycle, 3) <= 0``: final SOC, lower window bound, upper window bound."""
    b = params.battery
    return jnp.stack([final_soc_min + margins.final - totals.soc_final,
                      b.soc_min + margins.window - totals.soc_min,
                      totals.soc_max - (b.soc_max - margins.window)], axis=-1)


class Relaxation(eqx.Module):
    """A calibration problem's relaxed strategy: ``z`` (the optimisation vector, coordinates of
    order one) -> the exact controller, and the relaxed rollout of one cycle at temperature ``tau``."""

    @abc.abstractmethod
    def controller(self, z):
        """The exact controller with the parameters ``z``."""

    @abc.abstractmethod
    def rollout(self, params, z, speed, slope, n_steps, soc0, tau) -> RelaxedTotals:
        """The relaxed run of one cycle (``speed``, ``slope`` padded; ``n_steps`` valid) from ``soc0``."""


class ECMSRelaxation(Relaxation):
    """ECMS ``z = ((s0 - s0_start) / S0_SCALE, k_p, psi / PSI_SCALE)``, temperature ``tau`` in kg."""

    s0_start: jax.Array
    n_torques: int = eqx.field(static=True, default=41)

    def controller(self, z):
        return ecms_from_vector(z, self.s0_start, self.n_torques)

    def rollout(self, params, z, speed, slope, n_steps, soc0, tau):
        return relaxed_rollout(params, self.controller(z), speed, slope, n_steps, soc0, tau)


HEURISTIC_SCALES = (0.01, 0.01, 1e3, 0.1)  # z units: SOC 0.01, SOC 0.01, W 1000, m/s^2 0.1
HEURISTIC_WIDTHS = (0.01, 2e3, 0.2, 5.0)  # sigmoid and soft-nearest widths at tau = 1: SOC, W, m/s^2, N m


def heuristic_from_vector(z, base):
    """:class:`hevjax.Heuristic` ``base`` with ``z = (soc_low, soc_high, engine_min_power,
    acceleration_max) / HEURISTIC_SCALES``."""
    sc = HEURISTIC_SCALES
    return eqx.tree_at(lambda h: (h.soc_low, h.soc_high, h.engine_min_power, h.acceleration_max), base,
                       (z[0] * sc[0], z[1] * sc[1], z[2] * sc[2], z[3] * sc[3]))


def relaxed_heuristic_step(params, h, soc, mode, p_on, optimal_line, demand, tau):
    """One relaxed step of the rule-based :class:`hevjax.Heuristic`: its thresholds become sigmoids
    of width ``tau * HEURISTIC_WIDTHS`` (the modes probabilities ``mode = [charge, assist]``: charge
    set below ``soc_low``, reset above ``soc_high``; assist set above ``soc_assist``, reset below
    ``soc_high``), and its "admissible candidate nearest to the target" a soft-nearest (weights
    ``softmax(-distance / (tau * 5 N m))``), for the engine-on and the engine-off target mixed by
    the probability of the engine being on.

    Returns ``(fuel kg, next SOC, next mode probabilities (2,), next engine-on probability,
    expected event)``; as ``tau -> 0`` the exact strategy's step."""
    from ..model._powertrain import Control

    w_soc, w_power, w_acc, w_torque = (tau * w for w in HEURISTIC_WIDTHS)
    power, engaged, t_max, t_opt, t_dem = h.rule_inputs(params, demand, optimal_line)
    low = jax.nn.sigmoid((h.soc_low - soc) / w_soc)
    above_high = jax.nn.sigmoid((soc - h.soc_high) / w_soc)
    high = jax.nn.sigmoid((soc - h.soc_assist) / w_soc)
    c = low + (1 - low) * (1 - above_high) * mode[0]          # exact: soc_low wins, then the reset, else keep
    a = (1 - low) * (high + (1 - high) * above_high * mode[1])  # then soc_assist, then the reset, else keep
    on_electric = jax.nn.sigmoid((power - h.engine_min_power) / w_power)
    on_assist = jax.nn.sigmoid((power - h.assist_power - h.engine_min_power) / w_power)
    full = jax.nn.sigmoid((demand.acceleration - h.acceleration_max) / w_acc)
    gate = (engaged & (power >= 0)).astype(soc.dtype)
    p_charge, p_electric, p_assist = c, (1 - c) * (1 - a) * on_electric, (1 - c) * a * on_assist
    p_rule = full + (1 - full) * (p_charge + p_electric + p_assist)  # engine on, before the gate
    wanted_on = gate * p_rule
    t_assist = jnp.minimum(t_dem * h.assist_engine_share(power), t_max)
    torque = (full * t_max + (1 - full) * (p_charge * jnp.maximum(t_opt, t_dem)
                                           + p_electric * jnp.minimum(t_dem, t_max)
                                           + p_assist * t_assist)) / jnp.maximum(p_rule, 1e-12)
    torque = jnp.minimum(torque, t_max)
    grid = engine_candidates(params, demand, h.candidates)
    controls = Control(engine_on=jnp.concatenate([jnp.array([True, False]), grid.engine_on]),
                       engine_torque=jnp.concatenate([jnp.stack([torque, jnp.zeros_like(torque)]), grid.engine_torque]))
    r = evaluate_candidates(params, PowertrainState(soc=soc, engine_on=jnp.zeros((), bool)), controls, demand)
    ok = r.feasible & (r.motor_power <= h.discharge_power_max) & (r.motor_power >= -h.charge_power_max)
    index = jnp.arange(controls.engine_on.shape[0])
    on = controls.engine_on

    def soft_nearest(target_on, target_torque, own):
        # the exact rule: the admissible candidate nearest to the target, else the nearest feasible one,
        # else the target itself; ``own``: the target's index (the other target is not a candidate)
        member = index != (1 - own)
        pool = jnp.where((ok & member).any(), ok & member,
                         jnp.where((r.feasible & member).any(), r.feasible & member, index == own))
        distance = jnp.abs(controls.engine_torque - target_torque) + 1e4 * (on != target_on)
        d_min = jax.lax.stop_gradient(jnp.min(jnp.where(pool, distance, jnp.inf)))
        return jax.nn.softmax(jnp.where(pool, -(jnp.where(pool, distance, d_min) - d_min) / w_torque, -jnp.inf))

    w = wanted_on * soft_nearest(True, torque, 0) + (1 - wanted_on) * soft_nearest(False, 0.0, 1)
    on_f = on.astype(soc.dtype)
    event = jnp.sum(w * (on_f * (1 - p_on) + (1 - on_f) * p_on))
    return jnp.sum(w * r.fuel), jnp.sum(w * r.soc), jnp.stack([c, a]), jnp.sum(w * on_f), event


class HeuristicRelaxation(Relaxation):
    """The rule-based strategy's thresholds ``z = (soc_low, soc_high, engine_min_power,
    acceleration_max) / HEURISTIC_SCALES``; ``tau`` scales the widths (dimensionless, 1: HEURISTIC_WIDTHS)."""

    base: object  # hevjax.Heuristic: the fields not calibrated (power limits, candidates)

    def controller(self, z):
        return heuristic_from_vector(z, self.base)

    def rollout(self, params, z, speed, slope, n_steps, soc0, tau):
        h = self.controller(z)
        _, optimal_line = h.init(params)

        def step_fn(soc, soft, d):  # soft state: (mode probabilities [charge, assist], engine-on probability)
            f, soc_next, m_next, p_next, event = relaxed_heuristic_step(params, h, soc, soft[0], soft[1],
                                                                        optimal_line, d, tau)
            return f, soc_next, (m_next, p_next), event

        zero = jnp.zeros((), params.soc_initial.dtype)
        return _relaxed_scan(params, step_fn, (jnp.zeros(2, zero.dtype), zero), speed, slope, n_steps, soc0)


@eqx.filter_jit
def _bucket_lagrangian(z, relaxation, params, speed, slope, n_steps, temperature, multipliers, rho, margins,
                       charge_value, fuel_scale, soc_offsets):
    """Augmented-Lagrangian terms of one length bucket; ``fuel_scale`` turns kg into l/100 km.

    ``soc_offsets`` empty: one run, fuel corrected at ``charge_value`` kg per unit SOC; else runs
    from the initial SOC plus each offset too, and the study's regression correction
    (:func:`hevjax._metrics.soc_corrected_fuel`) through them. Constraints from the nominal run."""
    socs = params.soc_initial + jnp.concatenate([jnp.zeros(1), jnp.asarray(soc_offsets, params.soc_initial.dtype)])
    totals = jax.vmap(lambda x0: jax.vmap(relaxation.rollout, in_axes=(None, None, 0, 0, 0, None, None))(
        params, z, speed, slope, n_steps, x0, temperature))(socs)
    if socs.shape[0] == 1:
        corrected = totals.fuel[0] - charge_value * (totals.soc_final[0] - params.soc_initial)
    else:
        d = totals.soc_final - socs[:, None]
        dm, fm = d.mean(0), totals.fuel.mean(0)
        var, cov = ((d - dm) ** 2).sum(0), ((d - dm) * (totals.fuel - fm)).sum(0)
        ok = var > 1e-18
        corrected = fm - jnp.where(ok, cov / jnp.where(ok, var, 1.0), 0.0) * dm
    objective = fuel_scale * jnp.sum(corrected)
    nominal = jax.tree_util.tree_map(lambda x: x[0], totals)
    g = constraint_values(params, nominal, margins)
    penalty = jnp.sum((jnp.maximum(0.0, multipliers + rho * g) ** 2 - multipliers**2) / (2 * rho))
    return objective + penalty, (objective, g, nominal)


_lagrangian_value_and_grad = eqx.filter_value_and_grad(_bucket_lagrangian, has_aux=True)
_bucket_value_and_grad = eqx.filter_jit(_lagrangian_value_and_grad)

# which arguments of _bucket_lagrangian carry the cycle axis (split over the devices)
_SPLIT = (False, False, False, True, True, True, False, True, False, False, False, False, False)


def _shard_value_and_grad(z, *args):
    """One device's part of :func:`_bucket_value_and_grad`, for :func:`hevjax._sharding.per_shard`:
    the value, the objective and the gradient over its own cycles as partial sums (leading axis 1),
    the constraint values per cycle. The host adds the partial sums (no all-reduce)."""
    (value, (objective, g, _)), grad = _lagrangian_value_and_grad(z, *args)
    return value[None], objective[None], g, grad[None]


def _value_and_grad(mesh, z, *args):
    """``(value, objective, constraint values, gradient)`` of :func:`_bucket_lagrangian` as host
    values (the constraint values as a NumPy ``(cycles, 3)`` array); with a mesh, the cycle axis
    is split over its devices and the devices' partial sums added here."""
    if mesh is None:
        (value, (objective, g, _)), grad = _bucket_value_and_grad(z, *args)
        return float(value), float(objective), np.asarray(g), grad
    from .._sharding import per_shard

    value, objective, g, grad = per_shard(_shard_value_and_grad, mesh, _SPLIT, z, *args)
    return (float(np.sum(np.asarray(value))), float(np.sum(np.asarray(objective))), np.asarray(g),
            jnp.asarray(np.sum(np.asarray(grad), axis=0)))


@dataclasses.dataclass(frozen=True, eq=False)
class GradientCalibration(Result):
    """Result of :func:`calibrate_ecms_gradient` / :func:`calibrate_heuristic_gradient` (host values);
    ``to_json()`` leaves out the controller (a pytree) and adds ``strategy_evaluations``."""

    parameters: dict  # the calibrated parameters, SI (ECMS: s0, kp, psi; heuristic: its thresholds)
    controller: object  # the exact controller with them
    exact: dict  # the exact strategy's summary (as hevjax.calibrate_ecms), with soc_window_ok, final_soc_ok
    history: list  # per gradient step: objective, Lagrangian, max violation, temperature, parameters
    gradient_evaluations: int  # relaxed value-and-gradients
    exact_evaluations: int  # exact runs of one setting over the cycle set from one initial SOC
    restorations: int
    wall_s: float
    compile_s: float
    runs_per_gradient: int = 1  # relaxed runs (initial SOCs) per value-and-gradient

    @property
    def strategy_evaluations(self) -> int:
        """Runs of one setting over the whole cycle set from one initial SOC, relaxed or exact."""
        return self.gradient_evaluations * self.runs_per_gradient + self.exact_evaluations

    def to_json(self) -> dict:
        out = {k: getattr(self, k) for k in self.keys() if k != "controller"}
        return strict_json(dict(out, strategy_evaluations=self.strategy_evaluations))

    def __getattr__(self, name):  # r.s0, r.kp, r.psi, r.soc_low, ...
        parameters = self.__dict__.get("parameters", {})
        if name in parameters:
            return parameters[name]
        raise AttributeError(name)


def _check_schedule(outer_iterations, inner_steps, temperature):
    if outer_iterations < 1 or inner_steps < 1:
        raise ValueError(f"outer_iterations {outer_iterations}, inner_steps {inner_steps}; allowed: integers >= 1")
    if not (temperature[0] > 0 and temperature[1] > 0):
        raise ValueError(f"temperature {temperature!r}; allowed: two positive values, first and last")


def _charge_value(params, s0_reference):
    """kg of fuel per unit SOC stored, at the PMP-equivalent factor ``s0_reference``."""
    from ..model._powertrain import open_circuit_voltage

    voc = float(open_circuit_voltage(params.battery, params.soc_target))
    return s0_reference * float(params.battery.capacity) * voc / float(params.fuel_lhv)


def _descend(params, cycles, relaxation, z, *, describe, project, judge, mask=None, charge_value,
             outer_iterations, inner_steps, learning_rate, temperature, rho, final_margin, window_margin,
             max_restorations, bucket_steps, devices, progress, unit, soc_offsets=()):
    """The augmented-Lagrangian descent of the module docstring, for any :class:`Relaxation`.

    ``describe(z) -> dict`` of named parameters; ``project(z) -> z`` after every step;
    ``judge(z) -> exact summary`` (three exact runs); ``soc_offsets``: see :func:`_bucket_lagrangian`
    (each value-and-gradient then costs ``1 + len(soc_offsets)`` strategy evaluations)."""
    import optax  # imported here: its import takes 0.1 s, and few commands need it
    from .._simulate import fuel_l_per_100km

    t_start = time.perf_counter()
    buckets = length_buckets(cycles, bucket_steps)
    mesh = sharding_mesh(devices, params)
    if mesh is not None:  # the cycle axis over the devices; dummy cycles (no steps) cost and violate nothing
        from .._sharding import pad_cycles, padded_size, replicate, shard_leading

        params = replicate(params, mesh)
        buckets = [(np.pad(idx, (0, padded_size(len(idx), mesh.size) - len(idx)), mode="edge"),
                    shard_leading(pad_cycles(b, padded_size(len(idx), mesh.size)), mesh)) for idx, b in buckets]
    distance = sum(c.distance for c in cycles)  # m
    fuel_scale = float(fuel_l_per_100km(params, 1.0, distance))  # l/100 km per kg over the whole set
    mask = jnp.ones_like(z) if mask is None else mask
    multipliers = [jnp.zeros((len(idx), 3)) for idx, _ in buckets]
    margins = Margins(final=jnp.asarray(final_margin), window=jnp.asarray(window_margin))
    temps = np.geomspace(temperature[0], temperature[1], outer_iterations)
    history, n_grad, n_exact, restorations, compile_s = [], 0, 0, 0, 0.0
    say = progress or (lambda message: None)

    def lagrangian(z, tau):
        nonlocal compile_s
        total, objective, grads, gs = 0.0, 0.0, jnp.zeros_like(z), []
        for (idx, b), mu in zip(buckets, multipliers):
            t0 = time.perf_counter()
            value, obj, g, grad = _value_and_grad(
                mesh, z, relaxation, params, b.speed, b.slope, b.n_steps, jnp.asarray(tau), mu, jnp.asarray(rho),
                margins, jnp.asarray(charge_value), jnp.asarray(fuel_scale), jnp.asarray(soc_offsets, float))
            if not history:
                compile_s += time.perf_counter() - t0
            total, objective, grads = total + value, objective + obj, grads + grad
            gs.append(g)
        return total, objective, grads, gs

    # a short second-moment memory, so that the penalty's early large gradients do not damp later steps
    optimiser = optax.adam(learning_rate, b2=0.9)
    while True:
        for tau in temps:
            opt_state = optimiser.init(z)  # each outer iteration is a new subproblem: a fresh Adam
            for _ in range(inner_steps):
                value, objective, grad, gs = lagrangian(z, tau)
                n_grad += 1
                if not np.all(np.isfinite(np.asarray(grad))):
                    raise FloatingPointError(f"non-finite gradient {np.asarray(grad)} at z = {np.asarray(z)}; "
                                             "raise the temperature")
                violation = max(float(np.max(g)) for g in gs)
                named = describe(z)
                history.append(dict(step=n_grad, objective_l_per_100km=objective, lagrangian=value,
                                    max_violation=violation, temperature=float(tau), **named))
                say(f"step {n_grad}: tau {tau:.1e}{unit}, objective {objective:.4f} l/100km, max violation "
                    f"{violation:+.4f}, " + ", ".join(f"{k} {v:.4g}" for k, v in named.items()))
                updates, opt_state = optimiser.update(grad * mask, opt_state, z)
                z = project(optax.apply_updates(z, updates))
            # multipliers from the constraint values at the last evaluated point
            multipliers = [jnp.maximum(0.0, mu + rho * g) for mu, g in zip(multipliers, gs)]
        exact = judge(z)
        n_exact += 3
        say(f"exact strategy: {exact['fuel_l_per_100km_corrected']:.4f} l/100km corrected, window ok "
            f"{exact['soc_window_ok']}, final SOC >= 0.40 {exact['final_soc_ok']}")
        if (exact["soc_window_ok"] and exact["final_soc_ok"]) or restorations >= max_restorations:
            break
        restorations += 1
        margins = Margins(final=margins.final * 2 + 0.005, window=margins.window * 2)
        temps = temps[-1:]
        say(f"restoration {restorations}: margins final {float(margins.final):.3f}, window {float(margins.window):.3f}")
    return GradientCalibration(parameters=describe(z), controller=relaxation.controller(z), exact=exact,
                               history=history, gradient_evaluations=n_grad, exact_evaluations=n_exact,
                               restorations=restorations, wall_s=time.perf_counter() - t_start, compile_s=compile_s,
                               runs_per_gradient=1 + len(soc_offsets))


def calibrate_ecms_gradient(params, cycles: list, *, s0=None, kp: float = 1.0, psi: float = 5e-4,
                            n_torques: int = 41, outer_iterations: int = 5, inner_steps: int = 8,
                            learning_rate: float = 0.25, temperature=(1e-5, 2e-6), rho: float = 1e3,
                            final_margin: float = 0.005, window_margin: float = 0.01, max_restorations: int = 2,
                            optimise_s0: bool = True, s0_reference=None, bucket_steps: int = 1200, devices=None,
                            progress=None) -> GradientCalibration:
    """Calibrate ECMS ``(s0, k_p, psi)`` by gradient descent on the relaxed strategy, then judge the
    result with the exact strategy (see the module docstring).

    ``kp``, ``psi`` (kg/event) and ``s0`` (default :func:`hevjax.default_ecms_factor`) are the
    starting point; ``temperature = (first, last)`` in kg, lowered geometrically over the outer
    iterations; ``rho``: the penalty weight (l/100 km per unit SOC^2 of violation);
    ``final_margin`` / ``window_margin``: SOC kept from the constraints in the relaxed problem.
    ``s0_reference``: the PMP-equivalent factor that prices stored charge in the objective
    (default :func:`hevjax.default_ecms_factor`). ``optimise_s0=False`` keeps ``s0`` fixed (k_p and
    psi only, like the grid sweep).
    ``devices``: shard the cycle axis over JAX devices (as :func:`hevjax.simulate`; ``None``: all).
    ``progress(message)`` gets a line per gradient step. Parameters of the result: ``s0``, ``kp``, ``psi``.
    """
    from ..study._runs import calibrate_ecms

    _check_schedule(outer_iterations, inner_steps, temperature)
    if kp < 0 or psi < 0:
        raise ValueError(f"start kp {kp}, psi {psi}; allowed: >= 0")
    # the reference s0 (PMP on the reference cycles) is not timed: the grid needs it too
    s0_default = cached_ecms_factor(params)[0] if s0_reference is None else float(s0_reference)
    s0 = s0_default if s0 is None else float(s0)
    relaxation = ECMSRelaxation(s0_start=jnp.asarray(s0), n_torques=n_torques)

    def describe(z):
        return dict(s0=s0 + S0_SCALE * float(z[0]), kp=float(z[1]), psi=float(z[2]) * PSI_SCALE)

    def judge(z):
        d = describe(z)
        return calibrate_ecms(params, cycles, [d["kp"]], [d["psi"]], s0=d["s0"], n_torques=n_torques,
                              bucket_steps=bucket_steps, devices=devices)[0]

    return _descend(params, cycles, relaxation, jnp.asarray([0.0, kp, psi / PSI_SCALE], float), describe=describe,
                    project=lambda z: z.at[1:].set(jnp.maximum(z[1:], 0.0)), judge=judge,
                    mask=jnp.asarray([1.0 if optimise_s0 else 0.0, 1.0, 1.0]),
                    charge_value=_charge_value(params, s0_default), outer_iterations=outer_iterations,
                    inner_steps=inner_steps, learning_rate=learning_rate, temperature=temperature, rho=rho,
                    final_margin=final_margin, window_margin=window_margin, max_restorations=max_restorations,
                    bucket_steps=bucket_steps, devices=devices, progress=progress, unit=" kg")


def calibrate_heuristic_gradient(params, cycles: list, *, start=None, outer_iterations: int = 5,
                                 inner_steps: int = 8, learning_rate: float = 0.25, temperature=(0.5, 0.01),
                                 rho: float = 1e3, final_margin: float = 0.005, window_margin: float = 0.01,
                                 max_restorations: int = 2, s0_reference=None, bucket_steps: int = 1200,
                                 devices=None, progress=None) -> GradientCalibration:
    """Calibrate the rule-based strategy's thresholds (``soc_low``, ``soc_high``,
    ``engine_min_power`` W, ``acceleration_max`` m/s^2) by gradient descent on its relaxation
    (:func:`relaxed_heuristic_step`), then judge them with the exact strategy.

    ``start``: a :class:`hevjax.Heuristic` (default: the shipped config's), whose power limits and
    candidates stay fixed; ``temperature = (first, last)`` scales the relaxation's widths
    (1: ``HEURISTIC_WIDTHS``). Projection after every step: ``0.30 <= soc_low``,
    ``soc_low + 0.01 <= soc_high <= 0.70``, ``engine_min_power >= 0``, ``acceleration_max >= 0``.
    The objective is the study's SOC-corrected fuel itself (runs from three initial SOCs and the
    regression through them, so each value-and-gradient is three strategy evaluations): the
    rule-based strategy's marginal cost of charge is not PMP's, so the one-run first-order
    correction of ECMS would misprice its final SOC. Other arguments as :func:`calibrate_ecms_gradient`."""
    from ._control import Heuristic
    from ..study._runs import SOC_CORRECTION_OFFSETS, sweep

    _check_schedule(outer_iterations, inner_steps, temperature)
    base = Heuristic.from_config() if start is None else start
    s0_default = cached_ecms_factor(params)[0] if s0_reference is None else float(s0_reference)
    sc = np.asarray(HEURISTIC_SCALES)
    z0 = jnp.asarray([float(base.soc_low), float(base.soc_high), float(base.engine_min_power),
                      float(base.acceleration_max)]) / sc
    lo_soc, hi_soc = float(params.battery.soc_min) / sc[0], float(params.battery.soc_max) / sc[1]

    def project(z):
        low = jnp.clip(z[0], lo_soc, hi_soc - 1.0)
        return jnp.stack([low, jnp.clip(z[1], low + 1.0, hi_soc), jnp.maximum(z[2], 0.0), jnp.maximum(z[3], 0.0)])

    def describe(z):
        v = np.asarray(z) * sc
        return dict(soc_low=float(v[0]), soc_high=float(v[1]), engine_min_power=float(v[2]),
                    acceleration_max=float(v[3]))

    def judge(z):
        info = dict(describe(z))
        return sweep(params, cycles, [heuristic_from_vector(z, base)], [info], name="heuristic",
                     bucket_steps=bucket_steps, devices=devices)[0]

    return _descend(params, cycles, HeuristicRelaxation(base=base), project(z0), describe=describe, project=project,
                    judge=judge, charge_value=_charge_value(params, s0_default), outer_iterations=outer_iterations,
                    inner_steps=inner_steps, learning_rate=learning_rate, temperature=temperature, rho=rho,
                    final_margin=final_margin, window_margin=window_margin, max_restorations=max_restorations,
                    bucket_steps=bucket_steps, devices=devices, progress=progress, unit="",
                    soc_offsets=SOC_CORRECTION_OFFSETS)
