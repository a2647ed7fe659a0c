"""Gradient-based calibration of adaptive ECMS: a differentiable relaxation, optax, an augmented Lagrangian.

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
initial SOC: a relaxed value-and-gradient (``gradient_evaluations``) or an exact
simulation (``exact_evaluations``; three per judged setting, for the SOC correction).
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._control import admissible, demand_impossible
from ._optimal import ECMS, default_ecms_factor
from ._powertrain import PowertrainState, cycle_demand, engine_candidates, evaluate_candidates, mean_speed
from ._sharding import sharding_mesh
from ._simulate import length_buckets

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
    ``softmax(-H / temperature)``; engine off when no candidate is admissible (as ECMS)."""
    n = controller.n_torques
    controls = engine_candidates(params, demand, n)
    r = evaluate_candidates(params, PowertrainState(soc=soc, engine_on=jnp.zeros((), bool)), controls, demand)
    full = jnp.arange(n + 1) == n
    ok = admissible(r.status, full, demand_impossible(params, demand, n))
    ok = jnp.where(ok.any(), ok, jnp.arange(n + 1) == 0)
    # ties (e.g. engine off or on at zero torque while braking, psi = 0) go to the lower index, as argmin's
    h = controller.equivalent_fuel(params, soc, p_on, r, controls) + TIE_BREAK * jnp.arange(n + 1)
    h_min = jax.lax.stop_gradient(jnp.min(jnp.where(ok, h, jnp.inf)))
    logits = jnp.where(ok, -(jnp.where(ok, h, h_min) - h_min) / temperature, -jnp.inf)
    w = jax.nn.softmax(logits)
    on = controls.engine_on.astype(h.dtype)
    event = jnp.sum(w * (on * (1 - p_on) + (1 - on) * p_on))
    return jnp.sum(w * r.fuel), jnp.sum(w * r.soc), jnp.sum(w * on), event


def relaxed_rollout(params, controller: ECMS, speed, slope, n_steps, soc0, temperature) -> RelaxedTotals:
    """A relaxed ECMS run over one (padded) cycle: ``lax.scan`` over time, the body rematerialised
    in the backward pass (memory of one carry per step)."""
    demand = cycle_demand(params, speed, slope)
    valid = jnp.arange(speed.shape[0] - 1) < n_steps
    soc0 = jnp.asarray(soc0, params.soc_initial.dtype)
    zero = jnp.zeros_like(soc0)

    @jax.checkpoint
    def body(carry, x):
        soc, p_on, fuel, lo, hi, events = carry
        d, ok = x
        f, soc_next, p_next, event = relaxed_step(params, controller, soc, p_on, d, temperature)
        soc_next, p_next = jnp.where(ok, soc_next, soc), jnp.where(ok, p_next, p_on)
        return (soc_next, p_next, fuel + jnp.where(ok, f, 0.0), jnp.minimum(lo, soc_next), jnp.maximum(hi, soc_next),
                events + jnp.where(ok, event, 0.0)), None

    (soc, _, fuel, lo, hi, events), _ = jax.lax.scan(body, (soc0, zero, zero, soc0, soc0, zero), (demand, valid))
    distance = jnp.sum(jnp.where(valid, mean_speed(params, demand) * params.time_step, 0.0))
    return RelaxedTotals(fuel=fuel, distance=distance, soc_final=soc, soc_min=lo, soc_max=hi, engine_events=events)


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


@eqx.filter_jit
def _bucket_lagrangian(z, s0_start, params, speed, slope, n_steps, temperature, multipliers, rho, margins, charge_value,
                       fuel_scale, n_torques):
    """Augmented-Lagrangian terms of one length bucket; ``fuel_scale`` turns kg into l/100 km."""
    ctrl = ecms_from_vector(z, s0_start, n_torques)
    totals = jax.vmap(relaxed_rollout, in_axes=(None, None, 0, 0, 0, None, None))(
        params, ctrl, speed, slope, n_steps, params.soc_initial, temperature)
    corrected = totals.fuel - charge_value * (totals.soc_final - params.soc_initial)
    objective = fuel_scale * jnp.sum(corrected)
    g = constraint_values(params, totals, margins)
    penalty = jnp.sum((jnp.maximum(0.0, multipliers + rho * g) ** 2 - multipliers**2) / (2 * rho))
    return objective + penalty, (objective, g, totals)


_bucket_value_and_grad = eqx.filter_jit(eqx.filter_value_and_grad(_bucket_lagrangian, has_aux=True))


class GradientCalibration(eqx.Module):
    """Result of :func:`calibrate_ecms_gradient` (host-side values)."""

    s0: float
    kp: float
    psi: float
    exact: dict  # the exact ECMS's summary (as hevjax.calibrate_ecms), with soc_window_ok, final_soc_ok
    history: list  # per gradient step: objective, Lagrangian, max violation, temperature, z
    gradient_evaluations: int
    exact_evaluations: int
    restorations: int
    wall_s: float
    compile_s: float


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
    (default :func:`hevjax.default_ecms_factor`). ``optimise_s0=False`` keeps ``s0`` fixed (k_p and psi only, like the grid sweep).
    ``devices``: shard the cycle axis over JAX devices (as :func:`hevjax.simulate`; ``None``: all).
    ``progress(message)`` gets a line per gradient step.
    """
    from ._simulate import fuel_l_per_100km
    from ._study import calibrate_ecms

    if outer_iterations < 1 or inner_steps < 1:
        raise ValueError(f"outer_iterations {outer_iterations}, inner_steps {inner_steps}; allowed: integers >= 1")
    if not (temperature[0] > 0 and temperature[1] > 0):
        raise ValueError(f"temperature {temperature!r}; allowed: two positive values (kg), first and last")
    if kp < 0 or psi < 0:
        raise ValueError(f"start kp {kp}, psi {psi}; allowed: >= 0")
    from ._powertrain import open_circuit_voltage

    s0_default = default_ecms_factor(params) if s0_reference is None else float(s0_reference)
    s0 = s0_default if s0 is None else float(s0)
    t_start = time.perf_counter()  # the reference s0 (PMP on the reference cycles) is not counted: the grid needs it too

    voc = float(open_circuit_voltage(params.battery, params.soc_target))
    charge_value = s0_default * float(params.battery.capacity) * voc / float(params.fuel_lhv)  # kg per unit SOC
    buckets = length_buckets(cycles, bucket_steps)
    mesh = sharding_mesh(devices, params)
    if mesh is not None:  # the cycle axis over the devices; dummy cycles (no steps) cost and violate nothing
        from ._sharding import pad_cycles, padded_size, replicate, shard_leading

        params = replicate(params, mesh)
        buckets = [(np.pad(idx, (0, padded_size(len(idx), mesh.size) - len(idx)), mode="edge"),
                    shard_leading(pad_cycles(b, padded_size(len(idx), mesh.size)), mesh)) for idx, b in buckets]
    distance = sum(c.distance for c in cycles)  # m
    fuel_scale = float(fuel_l_per_100km(params, 1.0, distance))  # l/100 km per kg over the whole set
    z = jnp.asarray([0.0, kp, psi / PSI_SCALE], float)
    s0_of = lambda z: s0 + S0_SCALE * float(z[0])  # noqa: E731
    mask = jnp.asarray([1.0 if optimise_s0 else 0.0, 1.0, 1.0])
    multipliers = [jnp.zeros((len(idx), 3)) for idx, _ in buckets]
    margins = Margins(final=jnp.asarray(final_margin), window=jnp.asarray(window_margin))
    temps = np.geomspace(temperature[0], temperature[1], outer_iterations)
    history, n_grad, n_exact, restorations, compile_s = [], 0, 0, 0, 0.0
    say = progress or (lambda message: None)

    def lagrangian(z, tau):
        nonlocal compile_s
        total, objective, grads, gs = 0.0, 0.0, jnp.zeros(3), []
        for (idx, b), mu in zip(buckets, multipliers):
            t0 = time.perf_counter()
            (value, (obj, g, _)), grad = _bucket_value_and_grad(
                z, jnp.asarray(s0), params, b.speed, b.slope, b.n_steps, jnp.asarray(tau), mu, jnp.asarray(rho), margins,
                jnp.asarray(charge_value), jnp.asarray(fuel_scale), n_torques)
            value.block_until_ready()
            if not history:
                compile_s += time.perf_counter() - t0
            total, objective, grads = total + float(value), objective + float(obj), grads + grad
            gs.append(g)
        return total, objective, grads, gs

    # a short second-moment memory, so that the penalty's early large gradients do not damp later steps
    optimiser = optax.adam(learning_rate, b2=0.9)
    while True:
        for outer, tau in enumerate(temps):
            opt_state = optimiser.init(z)  # each outer iteration is a new subproblem: a fresh Adam
            for inner in range(inner_steps):
                value, objective, grad, gs = lagrangian(z, tau)
                n_grad += 1
                if not np.all(np.isfinite(np.asarray(grad))):
                    raise FloatingPointError(f"non-finite gradient {np.asarray(grad)} at z = {np.asarray(z)}; "
                                             "raise the temperature")
                violation = max(float(jnp.max(g)) for g in gs)
                history.append(dict(step=n_grad, objective_l_per_100km=objective, lagrangian=value,
                                    max_violation=violation, temperature_kg=float(tau), s0=s0_of(z),
                                    kp=float(z[1]), psi=float(z[2]) * PSI_SCALE))
                say(f"step {n_grad}: tau {tau:.1e} kg, objective {objective:.4f} l/100km, max violation "
                    f"{violation:+.4f}, s0 {s0_of(z):.4f}, kp {float(z[1]):.3f}, psi {float(z[2]) * PSI_SCALE:.2e}")
                updates, opt_state = optimiser.update(grad * mask, opt_state, z)
                z = optax.apply_updates(z, updates)
                z = z.at[1:].set(jnp.maximum(z[1:], 0.0))
            # multipliers from the constraint values at the last evaluated point
            multipliers = [jnp.maximum(0.0, mu + rho * g) for mu, g in zip(multipliers, gs)]
        exact = calibrate_ecms(params, cycles, [float(z[1])], [float(z[2]) * PSI_SCALE], s0=s0_of(z),
                               n_torques=n_torques, bucket_steps=bucket_steps, devices=devices)[0]
        n_exact += 3
        say(f"exact ECMS: {exact['fuel_l_per_100km_corrected']:.4f} l/100km corrected, window ok "
            f"{exact['soc_window_ok']}, final SOC >= 0.40 {exact['final_soc_ok']}")
        if (exact["soc_window_ok"] and exact["final_soc_ok"]) or restorations >= max_restorations:
            break
        restorations += 1
        margins = Margins(final=margins.final * 2 + 0.005, window=margins.window * 2)
        temps = temps[-1:]
        say(f"restoration {restorations}: margins final {float(margins.final):.3f}, window {float(margins.window):.3f}")
    return GradientCalibration(s0=s0_of(z), kp=float(z[1]), psi=float(z[2]) * PSI_SCALE, exact=exact,
                               history=history, gradient_evaluations=n_grad, exact_evaluations=n_exact,
                               restorations=restorations, wall_s=time.perf_counter() - t_start, compile_s=compile_s)
