"""Uses of the generic DP solver ``hevjax.dp`` without hevjax's vehicle.

1. ``reservoir``: a water reservoir (state: level, control: release, exogenous:
   inflow and demand), cost = squared shortfall, final level in a target band.
2. ``simple_hev``: a user's own parallel hybrid in ten lines: Willans-line
   engine, constant-efficiency motor, ideal battery; state SOC, control battery
   power, exogenous wheel power; final SOC back to its start.
3. ``three_state``: a cascade of three hydro reservoirs in series (three
   states, three release controls) selling power against a day's price curve.
4. ``gear_split_hybrid``: a user's own parallel hybrid with two controls, gear
   x motor power, an auxiliary load, on the WLTC class 3b speed trace, with a
   final SOC window of three grid cells; solved by each boundary method.

Run: ``python experiments/dp_examples.py`` (docs/dp.md has the output).
"""

import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hevjax  # noqa: E402
hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)
from hevjax import dp  # noqa: E402


def reservoir(n_steps=48, seed=0):
    rng = np.random.default_rng(seed)
    inflow = jnp.asarray(rng.uniform(0.0, 2.0, n_steps))
    demand = jnp.asarray(1.0 + 0.5 * np.sin(np.arange(n_steps) / 4.0))

    def model(x, u, exo):
        q_in, d = exo
        nxt = x + q_in - u
        return nxt, (u[0] - d) ** 2, (nxt[0] >= 0.0) & (nxt[0] <= 10.0)

    levels = jnp.linspace(0.0, 10.0, 101)
    releases = jnp.linspace(0.0, 3.0, 31)[:, None]
    return dp.dp_solve(model, (levels,), releases, (inflow, demand), (jnp.array([5.0]), jnp.array([10.0])),
                       jnp.array([5.0]))


def simple_hev(n_steps=600, seed=0):
    """Wheel power from a random speed trace; returns (DP solution, engine-only fuel in kg)."""
    rng = np.random.default_rng(seed)
    power = jnp.asarray(np.clip(np.convolve(rng.normal(5e3, 12e3, n_steps), np.ones(8) / 8, "same"), -20e3, 60e3))
    lhv, e_batt, eta_motor = 42.5e6, 1.5e3 * 3600, 0.9

    def fuel_rate(p_engine):  # Willans line: kg/s, zero when the engine is off (p <= 0)
        return jnp.where(p_engine > 0, (p_engine / 0.38 + 2.5e3) / lhv, 0.0)

    def model(x, u, p_wheel):
        p_batt = u[0]  # W, > 0 discharging
        p_motor = jnp.where(p_batt > 0, p_batt * eta_motor, p_batt / eta_motor)
        p_engine = p_wheel - p_motor
        ok = (p_engine >= 0) | (p_wheel < 0)  # braking: the excess goes to the brakes
        nxt = x - p_batt / e_batt
        return nxt, fuel_rate(jnp.maximum(p_engine, 0.0)), ok & (nxt[0] >= 0.3) & (nxt[0] <= 0.7)

    soc = jnp.linspace(0.3, 0.7, 201)
    controls = jnp.linspace(-20e3, 20e3, 41)[:, None]
    sol = dp.dp_solve(model, (soc,), controls, power, (jnp.array([0.49]), jnp.array([0.51])), jnp.array([0.5]))
    engine_only = float(jnp.sum(fuel_rate(jnp.maximum(power, 0.0))))
    return sol, engine_only


# ---------------------------------------------------------------------------------------------
# Three states: a hydro cascade


def three_state(n_steps=24, seed=0):
    """Three hydro reservoirs in series over one day (hourly steps, default level-set method).

    States: the levels of reservoirs 1, 2, 3 (hm^3, each on ``[0, 10]``, a
    :class:`UniformGrid` of 21 nodes: 9261 grid nodes). Controls: the releases
    of the three (0, 1, 2 or 3 hm^3/h each: ``product_grid``, 64 candidates).
    Water released by reservoir 1 flows into 2, by 2 into 3; reservoir 1 gets a
    random natural inflow, reservoir 2 a smaller one. Each release turns a
    turbine: revenue ``price_k * sum_i head_i * r_i`` (heads 1.0, 0.8, 1.2), the
    stage cost is minus the revenue. A level outside ``[0, 10]`` is infeasible
    (no spillway). Target: every final level at least its initial level (5), so
    the day's sales come from the day's inflow, timed against the price peaks.

    Returns the DPSolution. After a call, ``three_state.baseline`` is the
    run-of-river revenue (every reservoir passes on its inflow as it comes: no
    storage) and ``three_state.seconds`` the time of a second, compiled solve.
    """
    rng = np.random.default_rng(seed)
    hours = np.arange(n_steps)
    price = jnp.asarray(40.0 + 25.0 * np.exp(-((hours - 18.5) / 2.5) ** 2) + 12.0 * np.exp(-((hours - 8.0) / 2.0) ** 2))
    inflow1 = jnp.asarray(rng.uniform(0.5, 1.5, n_steps))
    inflow2 = jnp.asarray(rng.uniform(0.0, 0.6, n_steps))
    head = jnp.array([1.0, 0.8, 1.2])

    def model(x, r, exo):
        p, q1, q2 = exo
        nxt = x + jnp.array([q1 - r[0], q2 + r[0] - r[1], r[1] - r[2]])
        return nxt, -p * jnp.dot(head, r), jnp.all((nxt >= 0.0) & (nxt <= 10.0))

    grids = tuple(dp.UniformGrid(0.0, 10.0, 21) for _ in range(3))
    releases = dp.product_grid(*(jnp.arange(4.0),) * 3)
    x0 = jnp.array([5.0, 5.0, 5.0])
    target = (x0, jnp.full(3, 10.0))
    solve = jax.jit(lambda exo: dp.dp_solve(model, grids, releases, exo, target, x0))
    sol = jax.block_until_ready(solve((price, inflow1, inflow2)))
    t0 = time.perf_counter()  # a second, compiled call
    jax.block_until_ready(solve((price, inflow1, inflow2)))
    three_state.seconds = time.perf_counter() - t0
    # without storage every reservoir passes on what reaches it: revenue of the inflows as they come
    three_state.baseline = float(jnp.sum(price * (inflow1 * head.sum() + inflow2 * head[1:].sum())))
    return sol


# ---------------------------------------------------------------------------------------------
# Two controls: gear x torque split, with an auxiliary load


def gear_split_hybrid(boundary="level_set", cycle="wltc_class3b", soc_window=(0.499, 0.501), store="cost_to_go"):
    """A user's own parallel hybrid with a 5-speed gearbox on a real speed trace.

    State: SOC on ``[0.40, 0.60]`` with cells of 0.001 (201 nodes). Controls
    (``product_grid``, 5 x 41 = 205): the gear (1..5) and the motor's electrical
    power (-20..20 kW by 1 kW, > 0 driving). Exogenous: speed and acceleration of
    each 1-s step of ``hevjax.load_cycle(cycle)`` (WLTC class 3b: 1800 steps,
    stops of 12, 39, 6, 67, 3, 34, 41, 27 and 6 s). Physics, the user's own:
    road load of a 1400 kg car; engine behind the gearbox at
    ``omega = max(omega_gear, omega_idle)`` (the clutch slips below idle, so the
    engine makes its torque at idle speed), a gear whose ``omega_gear`` exceeds
    5500 rpm infeasible, torque up to 140 N m, Willans-line fuel
    ``(T + T_friction) * omega / (e * LHV)`` when it delivers power, none when
    off; motor at the wheels with a constant efficiency 0.9; ideal 1.5 kWh
    battery that also feeds a 400 W auxiliary load, standstill included (the
    engine is off at standstill and the motor idle, so the SOC falls by
    7.4e-5, less than a cell, every stopped second). Target: final SOC in
    ``[0.499, 0.501]`` (nodes 0.499, 0.500, 0.501) from 0.5.

    ``soc_window`` and ``store`` are passed on (the defaults are the documented
    case). Returns ``(DPSolution, seconds of a second, compiled call)``.
    """
    c = hevjax.load_cycle(cycle)
    v = np.asarray(c.speed, float)
    v_mid = jnp.asarray(0.5 * (v[1:] + v[:-1]))
    accel = jnp.asarray(np.diff(v))  # 1-s steps
    mass, crr, cda, rho, r_wheel, g = 1400.0, 0.009, 0.6, 1.2, 0.3, 9.81
    ratios = jnp.array([3.6, 2.1, 1.4, 1.0, 0.78]) * 3.9  # gearbox x final drive
    w_idle, w_max, t_max, t_fric, e_willans, lhv = 1000 * np.pi / 30, 5500 * np.pi / 30, 140.0, 12.0, 0.4, 42.5e6
    eta_m, e_batt, p_aux = 0.9, 1.5e3 * 3600, 400.0

    def model(x, u, exo):
        speed, acc = exo
        gear, p_m = u[0].astype(jnp.int32), u[1]
        moving = speed > 0.01
        p_wheel = (mass * acc + 0.5 * rho * cda * speed**2 + jnp.where(moving, mass * g * crr, 0.0)) * speed
        p_mech = jnp.where(p_m > 0, p_m * eta_m, p_m / eta_m)
        p_eng = p_wheel - p_mech                        # what the engine must deliver (< 0: brakes)
        w_gear = speed / r_wheel * ratios[gear]
        torque = p_eng / jnp.maximum(w_gear, 1e-3)      # at the clutch; the engine turns at >= idle
        w_eng = jnp.maximum(w_gear, w_idle)
        on = p_eng > 0
        fuel = jnp.where(on, (torque + t_fric) * w_eng / (e_willans * lhv), 0.0)
        ok = jnp.where(moving, (w_gear <= w_max) & (torque <= t_max) & ((p_wheel > 0) | (p_eng <= 0))
                       & ((p_wheel <= 0) | (p_eng >= 0)),
                       p_m == 0.0)                      # standstill: engine off, motor idle
        return x - (p_m + p_aux) / e_batt, fuel, ok

    soc = dp.UniformGrid(0.40, 0.60, 201)
    controls = dp.product_grid(jnp.arange(5.0), jnp.linspace(-20e3, 20e3, 41))
    target = (jnp.array([soc_window[0]]), jnp.array([soc_window[1]]))
    solve = jax.jit(lambda exo: dp.dp_solve(model, (soc,), controls, exo, target, jnp.array([0.5]),
                                            boundary=boundary, store=store))
    jax.block_until_ready(solve((v_mid, accel)))  # compile
    t0 = time.perf_counter()
    sol = jax.block_until_ready(solve((v_mid, accel)))
    return sol, time.perf_counter() - t0


def _result_name(result):
    for name in ("successful", "infeasible_step", "outside_grid", "missed_target"):
        if bool(result == getattr(dp.DPResult, name)):
            return name
    return "?"


if __name__ == "__main__":
    r = reservoir()
    print(f"reservoir: feasible {bool(r.feasible)}, cost {float(r.total_cost):.3f}, "
          f"final level {float(r.states[-1, 0]):.2f}")
    hev, engine_only = simple_hev()
    print(f"simple HEV: feasible {bool(hev.feasible)}, fuel {float(hev.total_cost):.4f} kg "
          f"(engine only {engine_only:.4f} kg), final SOC {float(hev.states[-1, 0]):.4f}")
    if "--smoke" in sys.argv[1:]:  # the cheapest path (tests): the first two examples
        sys.exit(0)
    t0 = time.perf_counter()
    h = three_state()
    t_all = time.perf_counter() - t0
    print(f"three-state hydro cascade (21^3 nodes, 64 controls, 24 h, level_set): {_result_name(h.result)}, "
          f"revenue {-float(h.total_cost):.1f} (run-of-river {three_state.baseline:.1f}), final levels "
          f"{', '.join(f'{s:.2f}' for s in np.asarray(h.states[-1]))}; {three_state.seconds:.2f} s "
          f"({t_all:.1f} s for compilation and two calls)")
    print("gear x split hybrid, WLTC class 3b (1800 steps), SOC cell 0.001, 5 x 41 controls, 400 W aux, "
          "target [0.499, 0.501]:")
    print(f"{'method':<10} {'result':<16} {'total_cost kg':>13} {'path_cost kg':>12} {'final SOC':>9} {'time s':>7}")
    for method in ("strict", "level_set", "penalty"):
        sol, secs = gear_split_hybrid(method)
        print(f"{method:<10} {_result_name(sol.result):<16} {float(sol.total_cost):>13.4f} "
              f"{float(sol.path_cost):>12.4f} {float(sol.states[-1, 0]):>9.5f} {secs:>7.2f}")
