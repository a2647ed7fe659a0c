"""Do the shipped calibrations generalise? (issue 19, "calibrations that generalise")

The shipped calibrations of the heuristic, ECMS, ecms-predictive and SDP (configs/strategies.yaml;
SDP's default map), each run on three cycle sets it was not calibrated on:

1. every shipped cycle (the reference database and the regulatory cycles);
2. 100 fresh random cycles from another seed (``--seed``, the random100 mix and criteria);
3. long slow urban driving: generated urban cycles (top speed <= 60 km/h) of at least 40 minutes
   with a mean speed below 20 km/h, from the same driver chain (``--urban`` of them).

A cycle passes when its SOC stays inside [0.30, 0.70] (never within 1e-3 of a bound, as the study's
calibrations judge it) and its final SOC is >= 0.40. The table gives, per set and strategy, the
SOC-corrected fuel, the lowest SOC, the lowest final SOC and the failing cycles.

    python experiments/generalisation_report.py --out /tmp/generalisation.json [--smoke]
"""

from __future__ import annotations

import argparse
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import hevjax  # noqa: E402

hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0

STRATEGIES = ("heuristic", "ecms", "ecms-predictive", "sdp")
SOC_MARGIN = 1e-3  # as the study's calibrations: closer than this to a bound counts as hitting it
FINAL_SOC_MIN = 0.40
URBAN_MIN_S = 2400.0
URBAN_MEAN_KMH = 20.0


def fresh_random(seed: int, n: int):
    mix = hevjax.RANDOM100_MIX if n == 100 else None
    cycles, _ = hevjax.generate_cycles(hevjax.reference_driver_model(), n if mix is None else None, seed=seed,
                                       mix=mix, prefix=f"seed{seed}", criteria=hevjax.random100_criteria())
    return cycles


def slow_urban(seed: int, n: int):
    """Long slow urban driving: urban cycles generated from the chain (top speed <= 60 km/h; the
    random100 criteria), chained in their order into drives of at least URBAN_MIN_S (a stop
    between them, as at a key-off and restart); only drives with a mean speed below
    URBAN_MEAN_KMH are kept. The chain alone rarely drives 40 minutes before its key-off."""
    pieces, _ = hevjax.generate_cycles(hevjax.reference_driver_model(), seed=seed, mix={"urban": 12 * n},
                                       prefix=f"urban{seed}", criteria=hevjax.random100_criteria())
    out, speed, dt = [], [], pieces[0].time_step
    for c in pieces:
        speed.append(np.asarray(c.speed) if not speed else np.asarray(c.speed)[1:])  # both end and start at rest
        v = np.concatenate(speed)
        if (len(v) - 1) * dt >= URBAN_MIN_S:
            drive = hevjax.Cycle(name=f"slow_urban_{len(out):02d}", speed=v, slope=np.zeros_like(v), time_step=dt)
            if drive.distance / drive.duration * 3.6 < URBAN_MEAN_KMH:
                out.append(drive)
            speed = []
            if len(out) == n:
                break
    return out


def judge(params, name, cycles, strategy_config=None):
    ctrl, per_cycle, info = hevjax.build_strategy(name, params, cycles, strategy_config)
    r = hevjax.run_strategy(params, ctrl, cycles, name=name, per_cycle=per_cycle, info=info)
    lo, hi = float(params.battery.soc_min), float(params.battery.soc_max)
    failing = [c for c, row in r["per_cycle"].items()
               if not (row["soc_min"] > lo + SOC_MARGIN and row["soc_max"] < hi - SOC_MARGIN
                       and row["soc_final"] >= FINAL_SOC_MIN)]
    return dict(strategy=name, cycles=len(cycles), fuel_l_per_100km_corrected=r["fuel_l_per_100km_corrected"],
                soc_min=r["soc_min"], soc_max=r["soc_max"], final_soc_min=r["final_soc_min"],
                failing=failing, wall_s=r["wall_s"])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--seed", type=int, default=7, help="seed of the fresh random cycles (random100 is seed 0)")
    ap.add_argument("--urban", type=int, default=10, help="long slow urban cycles")
    ap.add_argument("--strategies", default=",".join(STRATEGIES))
    ap.add_argument("--smoke", action="store_true", help="3 shipped, 3 random and 1 urban cycle")
    args = ap.parse_args()
    params = hevjax.load_vehicle()
    t0 = time.perf_counter()
    shipped = [hevjax.load_cycle(n) for n in hevjax.shipped_cycles()]
    sets = {"shipped cycles": shipped[:3] if args.smoke else shipped,
            f"100 random cycles, seed {args.seed}": fresh_random(args.seed, 3 if args.smoke else 100),
            "long slow urban": slow_urban(args.seed, 1 if args.smoke else args.urban)}
    for label, cycles in sets.items():
        d = np.array([c.duration for c in cycles])
        v = np.array([c.distance / c.duration * 3.6 for c in cycles])
        print(f"{label}: {len(cycles)} cycles, {d.min():.0f}-{d.max():.0f} s, mean speed {v.min():.1f}-{v.max():.1f} "
              f"km/h (generated in {time.perf_counter() - t0:.0f} s so far)", flush=True)
    rows = []
    print("\n| cycle set | strategy | cycles | l/100 km corrected | SOC min | SOC max | final SOC min | failing |")
    print("|---|---|---|---|---|---|---|---|")
    for label, cycles in sets.items():
        for name in args.strategies.split(","):
            row = dict(judge(params, name, cycles), set=label)
            rows.append(row)
            print(f"| {label} | {name} | {row['cycles']} | {row['fuel_l_per_100km_corrected']:.3f} | "
                  f"{row['soc_min']:.3f} | {row['soc_max']:.3f} | {row['final_soc_min']:.3f} | "
                  f"{len(row['failing'])}{': ' + ', '.join(row['failing'][:4]) if row['failing'] else ''} |",
                  flush=True)
    report = dict(machine=f"{platform.machine()}, {jax.device_count()} device(s), jax {jax.__version__}",
                  wall_s=time.perf_counter() - t0, rows=rows,
                  sets={k: [c.name for c in v] for k, v in sets.items()})
    if args.out:
        hevjax.write_json(args.out, report)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
