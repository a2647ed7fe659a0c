"""Sensitivity of the optimum to the electric path and the candidate set (docs/validation.md).

    python experiments/sensitivity.py [--json out.json]

For each vehicle variant: PMP (co-state bisected to final SOC = initial) on WLTC class 3b
and on Artemis urban, its gain against pure thermal (SOC-corrected fuel), Z_direct on
WLTC, and the worth of load-point shifting on WLTC: PMP with the engine pinned to the
wheel demand (off, or the engine alone meeting it; ``PMP(candidates="pinned")``) minus
free PMP, in % of thermal fuel. The pure-thermal WLTC anchor (7.406 l/100 km in the
study) does not depend on the electric path.

Rows: ``base`` is the vehicle before issue 14 (ADVISOR NIMH6 spiral module, 50 x 6 Ah
scaled to 5 Ah, faradaic 0.905, no exact-demand candidate); each change alone on top of
it; ``all`` (the shipped vehicle); then the choices of the shipped vehicle varied one
at a time. Each variant is a dict edit of the shipped ``configs/scenic.yaml``.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import hevjax  # noqa: E402
hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)
from hevjax import add_gains, run_strategy  # noqa: E402

STUDY_THERMAL_WLTC = 7.406
CYCLES = ("wltc_class3b", "artemis_urban")
NIMH6 = dict(map="battery_advisor_ess_nimh6_panasonic_spiral_6p5ah", modules_in_series=50, module_capacity_ah=6.0)
NIMH7 = dict(map="battery_advisor_ess_nimh7_panasonic_prismatic_6p5ah_rc", modules_in_series=53,
             module_capacity_ah=6.5)


def shipped() -> dict:
    import yaml

    with open(hevjax.default_config_path(), encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def variant(battery=None, motor=None) -> dict:
    raw = copy.deepcopy(shipped())
    raw["battery"].update(battery or {})
    raw["motor"].update(motor or {})
    return raw


# name -> (vehicle config, PMP candidate set)
BASE = dict(**NIMH6, faradaic_efficiency=0.905)
VARIANTS = {
    "base": (variant(BASE), "grid"),
    "battery NIMH7 alone": (variant({**BASE, **NIMH7}), "grid"),
    "faradaic 0.99 alone": (variant({**BASE, "faradaic_efficiency": 0.99}), "grid"),
    "exact candidate alone": (variant(BASE), "all"),
    "all (shipped)": (variant(), "all"),
    "all, faradaic 0.95": (variant({"faradaic_efficiency": 0.95}), "all"),
    "all, faradaic 0.905": (variant({"faradaic_efficiency": 0.905}), "all"),
    "all, 48 modules": (variant({"modules_in_series": 48}), "all"),
    "all, 58 modules": (variant({"modules_in_series": 58}), "all"),
    "all, motor PM58": (variant(motor=dict(map="motor_advisor_mc_pm58_58kw", torque_scale=140 / 403.0,
                                           speed_scale=14280 / 4000.0)), "all"),
    "all, motor Prius JPN": (variant(motor=dict(map="motor_advisor_mc_prius_jpn_30kw", torque_scale=140 / 305.0,
                                                speed_scale=14280 / 6000.0)), "all"),
    "all, motor PM25": (variant(motor=dict(map="motor_advisor_mc_pm25_sachs_25kw_hybrid", torque_scale=140 / 128.0,
                                           speed_scale=14280 / 6000.0)), "all"),
}


MOTORS = ("all (shipped)", "all, motor PM58", "all, motor Prius JPN", "all, motor PM25")
BATTERIES = ("base", "all (shipped)")


def motor_generating_efficiency(raw: dict) -> dict:
    """Motor + inverter efficiency while braking on a flat road at 10, 20 and 50 km/h with a
    deceleration of 1 and 2 m/s^2, the motor taking all it can (its torque and power limits),
    as the model evaluates it (``hevjax.motor_electric_power``)."""
    import jax.numpy as jnp

    params = hevjax.load_vehicle(raw)
    t = params.transmission
    ratio = float(t.motor_coupling_ratio * t.differential_ratio)
    eff = float(t.motor_coupling_efficiency * t.differential_efficiency)
    out = {}
    for kmh in (10, 20, 50):
        for decel in (1.0, 2.0):
            v = kmh / 3.6
            d = hevjax.Demand(speed=jnp.asarray(v + 0.5 * decel), acceleration=jnp.asarray(-decel),
                              slope=jnp.asarray(0.0), gear=jnp.asarray(0, jnp.int32))  # mean speed v
            wheel_torque, wheel_speed = hevjax.wheel_demand(params, d)
            speed = float(wheel_speed) * ratio
            lo, _ = hevjax.motor_torque_limits(params, jnp.asarray(speed))
            torque = max(float(wheel_torque) * eff / ratio, float(lo))
            p = float(hevjax.motor_electric_power(params, jnp.asarray(speed), jnp.asarray(torque)))
            out[f"{kmh}kmh_{decel:g}"] = dict(torque_nm=torque, efficiency=p / (torque * speed))
    return out


def battery_figures(raw: dict) -> dict:
    """Pack resistance, matched-load power and discharge efficiency at 10 kW over SOC 0.3-0.7."""
    import jax.numpy as jnp

    from hevjax import interp1d
    from hevjax import battery_current, open_circuit_voltage

    b = hevjax.load_vehicle(raw).battery
    socs = np.linspace(0.3, 0.7, 41)
    voc = np.array([float(open_circuit_voltage(b, x)) for x in socs])
    r = np.array([float(interp1d(jnp.asarray(x), b.soc, b.discharge_resistance)) for x in socs])
    eta = np.array([1e4 / (v * float(battery_current(b, jnp.asarray(x), jnp.asarray(1e4))[0]))
                    for v, x in zip(voc, socs)])
    mid = 20
    return dict(r_discharge_ohm_at_0p5=r[mid], r_charge_ohm_at_0p5=float(interp1d(jnp.asarray(0.5), b.soc,
                                                                                   b.charge_resistance)),
                matched_power_kw_min=float((voc**2 / (4 * r)).min() / 1e3),
                matched_power_kw_at_0p5=float(voc[mid] ** 2 / (4 * r[mid]) / 1e3),
                discharge_efficiency_10kw_min=float(eta.min()), faradaic=float(b.faradaic_efficiency),
                voc_v_at_0p5=voc[mid], energy_kwh_ocv=float(voc[mid] * float(b.capacity) / 3.6e6))


def evaluate(raw: dict, candidates: str) -> dict:
    params = hevjax.load_vehicle(raw)
    cycles = hevjax.load_cycles(",".join(CYCLES))
    thermal = run_strategy(params, hevjax.Thermal(), cycles, name="thermal", per_cycle=False)
    out = {"thermal": thermal}
    for name, cands in (("pmp", candidates), ("pinned", "pinned")):
        r = hevjax.pmp_solve(params, cycles, candidates=cands)
        ctrl = hevjax.PMP(costate=np.asarray(r.costate), candidates=cands)
        out[name] = run_strategy(params, ctrl, cycles, name=name, per_cycle=True,
                                 soc_offsets=()).annotate(converged=r.converged.tolist())
    add_gains(out)
    pc = {k: v["per_cycle"] for k, v in out.items()}
    w, u = CYCLES
    th_w = pc["thermal"][w]["fuel_l_per_100km_corrected"]
    return dict(
        thermal_wltc=th_w,
        pmp_wltc=pc["pmp"][w]["fuel_l_per_100km_corrected"],
        gain_wltc=pc["pmp"][w]["gain_vs_thermal_pct"],
        gain_urban=pc["pmp"][u]["gain_vs_thermal_pct"],
        z_direct_wltc=pc["pmp"][w]["z_direct"],
        pinned_wltc=pc["pinned"][w]["fuel_l_per_100km_corrected"],
        shifting_worth_pct=100.0 * (pc["pinned"][w]["fuel_l_per_100km_corrected"]
                                    - pc["pmp"][w]["fuel_l_per_100km_corrected"]) / th_w,
        converged=bool(all(out["pmp"]["converged"]) and all(out["pinned"]["converged"])),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the rows as JSON (atomically)")
    ap.add_argument("--only", help="row names separated by semicolons")
    args = ap.parse_args(argv)
    names = list(VARIANTS) if not args.only else args.only.split(";")
    rows = {}
    head = ("| variant | thermal WLTC l/100km | PMP WLTC l/100km | gain WLTC % | gain Artemis urban % | "
            "Z_direct WLTC % | pinned WLTC l/100km | shifting worth % of thermal |")
    print(head)
    print("|" + "---|" * 8)
    for name in names:
        t0 = time.perf_counter()
        r = evaluate(*VARIANTS[name])
        r["wall_s"] = time.perf_counter() - t0
        rows[name] = r
        z = "-" if r["z_direct_wltc"] is None else f"{100 * r['z_direct_wltc']:.1f}"
        print(f"| {name} | {r['thermal_wltc']:.3f} | {r['pmp_wltc']:.3f} | {r['gain_wltc']:.1f} | "
              f"{r['gain_urban']:.1f} | {z} | {r['pinned_wltc']:.3f} | {r['shifting_worth_pct']:.2f} |"
              + ("" if r["converged"] else " (PMP not converged)"), flush=True)
    print("\nMotor + inverter efficiency braking on a flat road (motor torque N m / efficiency)")
    print("| motor | " + " | ".join(f"{k} km/h, -{d} m/s²" for k in (10, 20, 50) for d in (1, 2)) + " |")
    print("|" + "---|" * 7)
    motors = {}
    for name in MOTORS:
        m = motor_generating_efficiency(VARIANTS[name][0])
        motors[name] = m
        print(f"| {name} | " + " | ".join(f"{x['torque_nm']:.0f} / {x['efficiency']:.3f}" for x in m.values()) + " |")
    print("\nBattery pack (SOC 0.3-0.7)")
    print("| vehicle | R dis / ch at 0.5, ohm | V_oc at 0.5, V | matched-load kW at 0.5 (min) | "
          "discharge efficiency at 10 kW, min | faradaic |")
    print("|" + "---|" * 6)
    packs = {}
    for name in BATTERIES:
        b = battery_figures(VARIANTS[name][0])
        packs[name] = b
        print(f"| {name} | {b['r_discharge_ohm_at_0p5']:.3f} / {b['r_charge_ohm_at_0p5']:.3f} | "
              f"{b['voc_v_at_0p5']:.1f} | {b['matched_power_kw_at_0p5']:.1f} ({b['matched_power_kw_min']:.1f}) | "
              f"{b['discharge_efficiency_10kw_min']:.4f} | {b['faradaic']:.3f} |")
    a = rows.get("all (shipped)")
    if a is not None:
        dev = 100 * (a["thermal_wltc"] / STUDY_THERMAL_WLTC - 1)
        print(f"\nthermal WLTC anchor: {a['thermal_wltc']:.3f} l/100 km vs study {STUDY_THERMAL_WLTC}: {dev:+.2f} %")
    if args.json:
        hevjax.write_json(args.json, dict(rows=rows, motors=motors, batteries=packs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
