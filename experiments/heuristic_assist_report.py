"""The heuristic's assist mode: what it keeps and what it costs (issue 19; docs/heuristic.md).

The rule-based strategy with Figure 2.3 as printed (``soc_assist: 1.0``) and with the assist mode
at several ``(soc_assist, assist_power_kw)``, on the cycle sets of generalisation_report.py and on
random100: SOC-corrected fuel, SOC range, lowest final SOC and the failing cycles (SOC within
1e-3 of a bound, or a final SOC below 0.40).

    python experiments/heuristic_assist_report.py --out /tmp/assist.json [--smoke]
"""

from __future__ import annotations

import argparse
import pathlib
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import yaml  # noqa: E402

import hevjax  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import generalisation_report as gen  # noqa: E402

hevjax.default_compilation_cache()

SETTINGS = (("Fig. 2.3 as printed (no assist)", 1.0, 0.0), ("assist 0.60, 5 kW", 0.60, 5.0),
            ("assist 0.60, 10 kW (shipped)", 0.60, 10.0), ("assist 0.60, 15 kW", 0.60, 15.0),
            ("assist 0.65, 10 kW", 0.65, 10.0))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--urban", type=int, default=10)
    ap.add_argument("--smoke", action="store_true", help="2 settings on 3 shipped cycles")
    args = ap.parse_args()
    params = hevjax.load_vehicle()
    t0 = time.perf_counter()
    shipped = [hevjax.load_cycle(n) for n in hevjax.shipped_cycles()]
    if args.smoke:
        sets, settings = {"shipped": shipped[:3]}, SETTINGS[:3:2]
    else:
        sets = {"shipped": shipped, "random100": hevjax.load_random100(),
                f"random, seed {args.seed}": gen.fresh_random(args.seed, 100),
                "slow urban": gen.slow_urban(args.seed, args.urban)}
        settings = SETTINGS
    rows = []
    print("| setting | cycle set | cycles | l/100 km corrected | SOC min | SOC max | final SOC min | failing |")
    print("|---|---|---|---|---|---|---|---|")
    for label, soc_assist, assist_kw in settings:
        cfg = yaml.safe_load(hevjax.default_strategies_path().read_text())
        cfg["heuristic"].update(soc_assist=soc_assist, assist_power_kw=assist_kw)
        for name, cycles in sets.items():
            r = dict(gen.judge(params, "heuristic", cycles, cfg), setting=label, set=name)
            rows.append(r)
            print(f"| {label} | {name} | {r['cycles']} | {r['fuel_l_per_100km_corrected']:.3f} | {r['soc_min']:.3f} | "
                  f"{r['soc_max']:.3f} | {r['final_soc_min']:.3f} | {len(r['failing'])}"
                  f"{': ' + ', '.join(r['failing'][:4]) if r['failing'] else ''} |", flush=True)
    report = dict(machine=f"{platform.machine()}, {jax.device_count()} device(s), jax {jax.__version__}",
                  wall_s=time.perf_counter() - t0, rows=rows)
    if args.out:
        hevjax.write_json(args.out, report)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
