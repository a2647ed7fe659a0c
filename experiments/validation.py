"""Validation of the hevjax vehicle model: pure-thermal fuel per cycle, engine-map fit, map figures.

Regenerate everything in ``docs/`` with::

    PYTHONPATH=. python experiments/validation.py            # figures in docs/figures/
    PYTHONPATH=. python experiments/validation.py --json validation.json

What it does (see ``docs/validation.md`` for the results):

1. ``hevjax.simulate(params, hevjax.Thermal(), batch)`` on every shipped cycle
   (the standard ones first), per cycle: l/100 km, distance, duration, steps
   whose wheel demand was not met (and how many of them the Annex 2 shift law
   has in neutral while the wheels ask for traction), engine-saturated steps;
   WLTC class 3b against the study's 7.406 l/100 km.
2. ``hevjax.engine_fit_report()``: the engine map's fuel-rate error against the
   scaled EPA test points (in sample and leave one speed out).
3. ``figures/bsfc_map_wltc.png``: BSFC of the model's engine map with the
   full-load curve, the scaled test points and the WLTC 3b operating points.
4. ``figures/motor_efficiency_map.png``: combined motor + inverter efficiency as
   the model evaluates it (``hevjax.motor_electric_power``) inside the torque limits.
5. ``figures/thermal_fuel_per_cycle.png``: l/100 km per cycle.

Every file is written atomically (temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import argparse
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import hevjax  # noqa: E402
hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)

STUDY_WLTC_L_PER_100KM = 7.406
TOLERANCE_PCT = 5.0
STANDARD_CYCLES = ["wltc_class3b", "wltc_class3a", "nedc", "udds", "ftp75_nosoak", "hwfet", "us06",
                   "artemis_urban", "artemis_rural", "artemis_motorway130", "artemis_motorway150"]
RPM = np.pi / 30.0  # rad/s per rpm
BSFC_RANGE = (230.0, 450.0)  # g/kWh, colour scale of the BSFC map


# ---------------------------------------------------------------- atomic writes

save_figure = hevjax.save_figure
save_json = hevjax.write_json


# ---------------------------------------------------------------- 1. pure thermal per cycle

def cycle_names() -> list[str]:
    shipped = hevjax.shipped_cycles()
    missing = [c for c in STANDARD_CYCLES if c not in shipped]
    if missing:
        raise SystemExit(f"validation: cycles {missing} are not shipped")
    return STANDARD_CYCLES + [c for c in shipped if c not in STANDARD_CYCLES]


def neutral_traction_steps(params, cycle) -> np.ndarray:
    """Steps where the Annex 2 shift law is in neutral while the wheels ask for traction."""
    demand = hevjax.cycle_demand(params, jnp.asarray(cycle.speed), jnp.asarray(cycle.slope))
    torque, _ = jax.vmap(hevjax.wheel_demand, in_axes=(None, 0))(params, demand)
    return np.asarray((demand.gear == 0) & (torque > 0))


def run_thermal(params, cycles):
    batch = hevjax.batch_cycles(cycles)
    controller = hevjax.Thermal()
    sol = hevjax.simulate(params, controller, batch)
    s = {k: np.asarray(v) for k, v in vars(sol.summary).items()}
    # the same run with the trajectory, for the operating points and the unmet-step breakdown
    sol_t = hevjax.simulate(params, controller, batch, trajectory=True)
    if not np.allclose(np.asarray(sol_t.summary.fuel), s["fuel"], rtol=1e-12, atol=0.0):
        raise SystemExit("validation: simulate with and without trajectory disagree on fuel")
    traj, mask = sol_t.trajectory, np.asarray(sol_t.mask)
    status = np.asarray(traj.status)
    thermal_params = controller.prepare(params)
    rows = {}
    for i, c in enumerate(cycles):
        n = c.n_steps
        unmet = (status[i, :n] & hevjax.Status.DEMAND_UNMET) != 0
        neutral = neutral_traction_steps(thermal_params, c)
        rows[c.name] = dict(
            fuel_l_per_100km=float(hevjax.fuel_l_per_100km(params, s["fuel"][i], s["distance"][i])),
            distance_km=float(s["distance"][i] / 1e3), duration_s=float(s["duration"][i]),
            fuel_kg=float(s["fuel"][i]), unmet_steps=int(s["unmet_steps"][i]),
            unmet_in_neutral=int(np.sum(unmet & neutral)), neutral_traction_steps=int(neutral.sum()),
            saturated_steps=int(s["saturated_steps"][i]),
            status=hevjax.Status.describe(int(s["status"][i])))
        if rows[c.name]["unmet_steps"] != int(unmet.sum()):
            raise SystemExit(f"validation: {c.name}: summary and trajectory disagree on unmet steps")
    i = [c.name for c in cycles].index("wltc_class3b")
    ok = mask[i] & (np.asarray(traj.engine_torque[i]) > 0)
    points = dict(speed_rpm=np.asarray(traj.engine_speed[i])[ok] / RPM, torque_nm=np.asarray(traj.engine_torque[i])[ok])
    return rows, points


# ---------------------------------------------------------------- 3. BSFC map

def scaled_test_points():
    spec = hevjax.load_config()
    raw = hevjax.read_engine_testpoints(spec.engine.map_path)
    return np.asarray(raw["speed_rpm"]), np.asarray(raw["torque_nm"]) * spec.engine.torque_scale


def plot_bsfc(params, points, path):
    speed_rpm = np.linspace(750.0, 6300.0, 300)
    t_top = float(params.engine.max_torque) * 1.02
    torque = np.linspace(0.0, t_top, 320)
    S, T = np.meshgrid(speed_rpm, torque)
    w = jnp.asarray(S * RPM)
    fuel = np.asarray(hevjax.engine_fuel_rate(params, w, jnp.asarray(T)))  # kg/s
    power = np.asarray(w) * T  # W
    t_max = np.asarray(hevjax.engine_max_torque(params, jnp.asarray(speed_rpm * RPM)))
    with np.errstate(divide="ignore", invalid="ignore"):
        bsfc = fuel * 3.6e9 / power  # g/kWh
    bsfc = np.ma.masked_where((T > t_max[None, :]) | (T <= 0) | ~np.isfinite(bsfc), bsfc)
    bsfc = np.ma.minimum(bsfc, BSFC_RANGE[1])

    fig, ax = plt.subplots(figsize=(9, 6))
    levels = np.arange(BSFC_RANGE[0], BSFC_RANGE[1] + 1e-9, 5.0)
    cf = ax.contourf(S, T, bsfc, levels=levels, cmap="viridis_r", extend="both")
    cl = ax.contour(S, T, bsfc, levels=[245, 250, 260, 280, 300, 350, 400], colors="k",
                    linewidths=0.5, alpha=0.6)
    ax.clabel(cl, fmt="%d", fontsize=7)
    cb = fig.colorbar(cf, ax=ax)
    cb.set_label(f"BSFC, g/kWh (clipped to {BSFC_RANGE[0]:.0f}-{BSFC_RANGE[1]:.0f})")
    ax.plot(speed_rpm, t_max, "k-", lw=2, label="full-load torque (304 N·m / 150 kW caps)")
    ts, tt = scaled_test_points()
    ax.plot(points["speed_rpm"], points["torque_nm"], "o", color="tab:red", ms=3, alpha=0.35, mec="none",
            label=f"WLTC 3b operating points, pure thermal ({points['speed_rpm'].size} steps with T > 0)")
    ax.plot(ts, tt, "o", color="k", mfc="white", mew=0.6, ms=2.5,
            label=f"EPA test points, torque scaled ×1.25 ({ts.size})")
    ax.set_xlim(750, 6300)
    ax.set_ylim(0, t_top)
    ax.set_xlabel("engine speed, rpm")
    ax.set_ylabel("engine torque, N·m")
    ax.set_title("Engine map (EPA 2013 Ford 1.6 L EcoBoost scaled to 2.0 L) and WLTC class 3b operation")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, fontsize=8, frameon=False)
    save_figure(fig, path)


# ---------------------------------------------------------------- 4. motor map

def plot_motor(params, path):
    """Efficiency on cell centres (never exactly at zero speed or torque, where it is undefined)."""
    top = float(params.motor.max_speed)
    speed_edges = np.linspace(0.0, top, 301)  # rad/s
    torque_edges = np.linspace(-140.0, 140.0, 281)  # N m, 1 N m cells
    speed = 0.5 * (speed_edges[1:] + speed_edges[:-1])
    torque = 0.5 * (torque_edges[1:] + torque_edges[:-1])
    W, T = np.meshgrid(speed, torque)
    p_elec = np.asarray(hevjax.motor_electric_power(params, jnp.asarray(W), jnp.asarray(T)))
    p_mech = W * T
    eta = np.where(T > 0, p_mech / p_elec, p_elec / p_mech)
    t_min, t_max = (np.asarray(x) for x in hevjax.motor_torque_limits(params, jnp.asarray(speed)))
    eta = np.ma.masked_where((T > t_max[None, :]) | (T < t_min[None, :]) | ~np.isfinite(eta), eta)

    rpm = speed / RPM
    fig, ax = plt.subplots(figsize=(9, 6))
    pc = ax.pcolormesh(speed_edges / RPM, torque_edges, eta, cmap="viridis", vmin=0.54, vmax=0.97, shading="flat",
                       rasterized=True)
    cl = ax.contour(rpm, torque, eta, levels=[0.7, 0.8, 0.85, 0.9, 0.92, 0.94, 0.95], colors="k",
                    linewidths=0.5, alpha=0.6)
    ax.clabel(cl, fmt="%.2f", fontsize=7)
    cb = fig.colorbar(pc, ax=ax)
    cb.set_label("motor + inverter efficiency η")
    fine = np.linspace(0.0, top, 1000)
    lo, hi = (np.asarray(x) for x in hevjax.motor_torque_limits(params, jnp.asarray(fine)))
    ax.plot(fine / RPM, hi, "k-", lw=2, label="torque limits (±140 N·m, 42 kW)")
    ax.plot(fine / RPM, lo, "k-", lw=2)
    t_map = np.asarray(params.motor.torque)
    ax.axhline(t_map.min(), color="tab:red", ls="--", lw=1,
               label=f"lowest map torque {t_map.min():.1f} N·m: η held constant below")
    ax.axhline(0.0, color="0.3", lw=0.5)
    ax.set_xlim(0, top / RPM)
    ax.set_ylim(-145, 145)
    ax.set_xlabel("motor speed, rpm")
    ax.set_ylabel("motor torque, N·m (< 0 generating)")
    ax.set_title("Motor + inverter map (ADVISOR Honda 49 kW PM, torque ×0.51, speed ×1.68)\n"
                 "η = P_mech/P_elec motoring, P_elec/P_mech generating, from hevjax.motor_electric_power",
                 fontsize=10)
    ax.legend(loc="lower right", fontsize=8, framealpha=0.9)
    save_figure(fig, path)


# ---------------------------------------------------------------- 5. bar chart

def plot_bars(rows, path):
    names = list(rows)
    values = [rows[n]["fuel_l_per_100km"] for n in names]
    fig, ax = plt.subplots(figsize=(8, 6.5))
    y = np.arange(len(names))[::-1]
    colors = ["tab:orange" if n == "wltc_class3b" else "tab:blue" for n in names]
    ax.barh(y, values, color=colors)
    for yi, v in zip(y, values):
        ax.text(v + 0.1, yi, f"{v:.2f}", va="center", fontsize=8)
    yw = y[names.index("wltc_class3b")]
    ax.plot([STUDY_WLTC_L_PER_100KM], [yw], "kD", ms=6, label=f"study, WLTC: {STUDY_WLTC_L_PER_100KM} l/100 km")
    ax.set_yticks(y, names, fontsize=9)
    ax.set_xlabel("fuel consumption, l/100 km")
    ax.set_xlim(0, max(values) * 1.12)
    ax.set_title("Pure-thermal vehicle, fuel per cycle")
    ax.legend(loc="lower right", fontsize=8)
    save_figure(fig, path)


# ---------------------------------------------------------------- main

def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs", help="output folder; figures go to OUT/figures (default: docs)")
    parser.add_argument("--json", default=None, metavar="FILE", help="also write the numbers as JSON ('-': stdout)")
    args = parser.parse_args(argv)

    params = hevjax.load_vehicle()
    cycles = hevjax.load_cycles(cycle_names())
    rows, points = run_thermal(params, cycles)
    wltc = rows["wltc_class3b"]["fuel_l_per_100km"]
    deviation = 100.0 * (wltc / STUDY_WLTC_L_PER_100KM - 1.0)
    fit = hevjax.engine_fit_report()

    figures = os.path.join(args.out, "figures")
    plot_bsfc(params, points, os.path.join(figures, "bsfc_map_wltc.png"))
    plot_motor(params, os.path.join(figures, "motor_efficiency_map.png"))
    plot_bars(rows, os.path.join(figures, "thermal_fuel_per_cycle.png"))

    out = sys.stderr if args.json == "-" else sys.stdout
    print("Pure-thermal vehicle (hevjax.Thermal), shipped vehicle configs/scenic.yaml", file=out)
    head = (f"| {'cycle':26s} | {'l/100km':>7s} | {'km':>7s} | {'s':>5s} | {'unmet':>5s} | "
            f"{'unmet in neutral':>16s} | {'saturated':>9s} |")
    print(head, file=out)
    print("|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|", file=out)
    for name, r in rows.items():
        print(f"| {name:26s} | {r['fuel_l_per_100km']:7.3f} | {r['distance_km']:7.3f} | {r['duration_s']:5.0f} | "
              f"{r['unmet_steps']:5d} | {r['unmet_in_neutral']:16d} | {r['saturated_steps']:9d} |", file=out)
    verdict = "within" if abs(deviation) <= TOLERANCE_PCT else "OUTSIDE"
    print(f"\nWLTC class 3b: {wltc:.3f} l/100 km vs study {STUDY_WLTC_L_PER_100KM} l/100 km: "
          f"{deviation:+.2f} % ({verdict} ±{TOLERANCE_PCT:.0f} %)", file=out)
    print(f"\nEngine map fuel-rate error |model/test - 1| over {fit['n_points']} scaled EPA test points",
          file=out)
    print(f"| {'evaluation':22s} | {'median':>7s} | {'p95':>7s} | {'max':>7s} |", file=out)
    print(f"|{'-' * 24}|{'-' * 9}|{'-' * 9}|{'-' * 9}|", file=out)
    for key, label in (("in_sample", "in sample"), ("leave_one_speed_out", "leave one speed out")):
        print(f"| {label:22s} | {100 * fit[key + '_median']:6.3f}% | {100 * fit[key + '_p95']:6.3f}% | "
              f"{100 * fit[key + '_max']:6.3f}% |", file=out)
    print(f"\nfigures written to {figures}/: bsfc_map_wltc.png, motor_efficiency_map.png, "
          "thermal_fuel_per_cycle.png", file=out)

    if args.json:
        save_json(args.json, dict(study_wltc_l_per_100km=STUDY_WLTC_L_PER_100KM,
                                  wltc_class3b_l_per_100km=wltc, wltc_deviation_pct=deviation,
                                  within_tolerance=abs(deviation) <= TOLERANCE_PCT, per_cycle=rows,
                                  engine_fit=fit))
    return 0


if __name__ == "__main__":
    sys.exit(main())
