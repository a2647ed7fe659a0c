"""The clutch-slip launch and the trace misses that remain: what docs/validation.md, "Launch", shows.

    python experiments/launch_report.py [--json launch.json] [--smoke]

1. Every step of the pure-thermal car whose wheel demand is still unmet (the shipped cycles and
   random100), with its cause: the gear the study's shift law holds, the engine speed and torque
   there, and whether a lower gear would have met the demand (the shift law reads speed only and
   does not kick down) or no gear could (beyond the engine's power).
2. The launch speed's sensitivity (it is a choice): pure-thermal fuel on WLTC class 3b and on
   random100, and the unmet seconds, for launch speeds from idle (no launch) to 2000 rpm.
"""

import argparse
import json
import math

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hevjax  # noqa: E402

RPM = math.pi / 30
LAUNCH_RPM = (750.0, 1000.0, 1250.0, 1500.0, 1750.0, 2000.0)


def misses(params, cycles):
    """One row per unmet step of Thermal() on ``cycles``."""
    thermal = params.without_motor()
    batch = hevjax.batch_cycles(cycles)
    sol = hevjax.simulate(params, hevjax.Thermal(), batch, trajectory=True)
    t = params.transmission
    rows = []
    for i, c in enumerate(cycles):
        unmet = np.flatnonzero(np.asarray(sol.trajectory.unmet_torque[i][: c.n_steps]) > 0)
        if not unmet.size:
            continue
        demand = hevjax.cycle_demand(params, jnp.asarray(c.speed), jnp.asarray(c.slope))
        for k in unmet:
            d = jax.tree_util.tree_map(lambda x: x[k], demand)
            wheel_torque, wheel_speed = (float(x) for x in hevjax.wheel_demand(params, d))
            gear = int(d.gear)
            meets = []
            for g in range(1, t.gear_ratios.shape[0] + 1):
                ratio, eff = (float(x) for x in hevjax.gear_ratio(params, jnp.int32(g)))
                w = wheel_speed * ratio
                if w > float(params.engine.max_speed):
                    continue
                limit = float(hevjax.engine_torque_limit(thermal, jnp.asarray(wheel_speed), jnp.int32(g)))
                if limit * ratio * eff >= wheel_torque:
                    meets.append(g)
            r = jax.tree_util.tree_map(lambda x: x[i, k], sol.trajectory)
            miss = hevjax.trace_miss_step(params, d, r)
            cause = (f"shift law: gear {gear} at full load, gear {max(g for g in meets if g < gear)} would meet it"
                     if any(g < gear for g in meets) else "beyond the engine's power in every gear")
            rows.append(dict(cycle=c.name, step=int(k), speed_kmh=round(float(d.speed) * 3.6, 1),
                             acceleration=round(float(d.acceleration), 2), gear=gear,
                             engine_rpm=round(float(r.engine_speed) / RPM), engine_torque_nm=round(float(r.engine_torque), 1),
                             unmet_wheel_torque_nm=round(float(r.unmet_torque), 1),
                             speed_shortfall_mps=round(float(miss["speed"]), 3), cause=cause))
    return rows


def sensitivity(params, wltc, random100, shipped, speeds=LAUNCH_RPM):
    """Thermal fuel and unmet seconds for each launch speed (one compilation per cycle set)."""
    out = []
    for rpm in speeds:
        p = eqx.tree_at(lambda q: q.engine.launch_speed, params, jnp.asarray(rpm * RPM))
        row = dict(launch_rpm=rpm)
        for name, cycles in (("wltc_class3b", wltc), ("random100", random100), ("shipped", shipped)):
            s = hevjax.simulate(p, hevjax.Thermal(), hevjax.batch_cycles(cycles)).summary
            fuel = float(hevjax.fuel_l_per_100km(p, jnp.sum(s.fuel), jnp.sum(s.distance)))
            row[name] = dict(fuel_l_per_100km=round(fuel, 4), unmet_s=int(np.sum(s.unmet_steps)),
                             cycles_with_unmet=int(np.sum(np.asarray(s.unmet_steps) > 0)),
                             slip_kj=round(float(np.sum(s.slip_energy)) / 1e3, 1))
        out.append(row)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--smoke", action="store_true", help="two shipped cycles and two random100 cycles, two launch speeds")
    args = ap.parse_args()
    params = hevjax.load_vehicle()
    shipped = hevjax.load_cycles("us06,nedc" if args.smoke else ",".join(hevjax.shipped_cycles()))
    random100 = hevjax.load_cycles("random100")[:2] if args.smoke else hevjax.load_cycles("random100")
    wltc = hevjax.load_cycles("wltc_class3b")
    rows = misses(params, shipped) + misses(params, random100)
    sens = sensitivity(params, wltc, random100, shipped, LAUNCH_RPM[::3] if args.smoke else LAUNCH_RPM)
    print("| cycle | step | km/h | m/s^2 | gear | engine rpm | engine N m | unmet wheel N m | speed shortfall m/s | cause |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['cycle']} | {r['step']} | {r['speed_kmh']} | {r['acceleration']} | {r['gear']} | {r['engine_rpm']} | "
              f"{r['engine_torque_nm']} | {r['unmet_wheel_torque_nm']} | {r['speed_shortfall_mps']} | {r['cause']} |")
    print()
    print("| launch speed rpm | WLTC 3b l/100km | random100 l/100km | random100 unmet s (cycles) | shipped unmet s (cycles) "
          "| random100 slip kJ |")
    print("|---|---|---|---|---|---|")
    for r in sens:
        w, rr, s = r["wltc_class3b"], r["random100"], r["shipped"]
        print(f"| {r['launch_rpm']:.0f}{' (idle: no launch)' if r['launch_rpm'] == 750 else ''} | "
              f"{w['fuel_l_per_100km']:.3f} | {rr['fuel_l_per_100km']:.3f} | {rr['unmet_s']} ({rr['cycles_with_unmet']}) | "
              f"{s['unmet_s']} ({s['cycles_with_unmet']}) | {rr['slip_kj']:.0f} |")
    if args.json:
        hevjax.write_json(args.json, dict(provenance=hevjax.provenance(params=params), misses=rows, sensitivity=sens))


if __name__ == "__main__":
    main()
