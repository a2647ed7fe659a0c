"""The DP under the 20 s minimum dwell time (issue 19): SOC-grid convergence, then random100.

1. Convergence: three cycles solved on SOC grids of 51, 101, 201 and 401 nodes, the final SOC within
   0.5 +- 0.002 on every grid (so that the fuels compare), the change of fuel per refinement.
2. random100 on ``--n-soc`` nodes: fuel of the constrained optimum against the unconstrained DP
   (401 nodes, its default), engine events per minute, dwell statistics, the replay through the
   rule (with_driveability(Replay(choice), rules)) and its override counts. Wall times apart
   from the first (compiling) call.

    python experiments/dwell_dp_report.py --out /tmp/dwell_dp.json [--only convergence|random100] [--smoke]
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import hevjax  # noqa: E402

hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)

CONVERGENCE_CYCLES = ("nedc", "udds", "wltc_class3b")
GRIDS = (51, 101, 201, 401)
TOLERANCE = 0.002  # final SOC within 0.5 +- 0.002 on every grid


def dwell_rules(seconds=20.0):
    base = hevjax.load_strategy_config().driveability
    return dataclasses.replace(base, minimum_dwell=True, minimum_dwell_s=seconds, noise=False, high_speed=False,
                               deceleration=False)


def convergence(params, names, grids, n_torques, log) -> dict:
    cycles = [hevjax.load_cycle(n) for n in names]
    rows = []
    for n in grids:
        t = time.perf_counter()
        r = hevjax.dp_solve_cycles_dwell(params, cycles, dwell_rules(), n_soc=n, n_torques=n_torques,
                                         soc_tolerance=TOLERANCE)
        wall = time.perf_counter() - t
        rows.append(dict(n_soc=n, soc_points=r.soc_points.tolist(), fuel_kg=r.fuel.tolist(), feasible=r.feasible.tolist(),
                         soc_final=r.soc_final.tolist(), wall_s=wall))
        log(f"  {n} SOC nodes: fuel {np.round(r.fuel * 1e3, 2).tolist()} g, final SOC "
            f"{np.round(r.soc_final, 4).tolist()}, {wall:.1f} s (compilation included)")
    for a, b in zip(rows, rows[1:]):
        b["change_pct"] = (100 * (np.array(b["fuel_kg"]) / np.array(a["fuel_kg"]) - 1)).tolist()
    return dict(cycles=list(names), tolerance=TOLERANCE, n_torques=n_torques, grids=rows)


def _dwell_stats(s) -> dict:
    dwells = np.asarray(s.dwell_histogram).sum(axis=0)
    events = int(np.asarray(s.engine_events).sum())
    return dict(engine_events_per_min=float(events / (np.asarray(s.duration).sum() / 60)),
                short_dwells=int(np.asarray(s.short_dwells).sum()), dwells=int(dwells.sum()),
                short_dwell_share=float(np.asarray(s.short_dwells).sum() / max(1, dwells.sum())))


def random100(params, cycles, n_soc, n_torques, log) -> dict:
    rules = dwell_rules()
    t = time.perf_counter()
    r = hevjax.dp_solve_cycles_dwell(params, cycles, rules, n_soc=n_soc, n_torques=n_torques,
                                     progress=lambda done, total: log(f"  dwell DP: {done}/{total} cycles"))
    dwell_s = time.perf_counter() - t
    t = time.perf_counter()
    free = hevjax.dp_solve_cycles(params, cycles, n_torques=n_torques)
    free_s = time.perf_counter() - t
    s = hevjax.simulate_cycles(params, hevjax.replay_under_rules(r, rules, n_torques), cycles, per_cycle=True)
    fuel, dist = np.asarray(s.fuel), np.asarray(s.distance)
    counts = {k: int(np.asarray(v).sum()) for k, v in s.rules.items()}
    short_by = sum(v for k, v in counts.items() if k.startswith("short_by_"))
    out = dict(n_soc=n_soc, n_torques=n_torques, steps=int(sum(c.n_steps for c in cycles)), wall_s=dwell_s,
               unconstrained_wall_s=free_s, feasible=int(r.feasible.sum()),
               fuel_l_per_100km=float(hevjax.fuel_l_per_100km(params, fuel.sum(), dist.sum())),
               unconstrained_fuel_l_per_100km=float(hevjax.fuel_l_per_100km(params, free.fuel.sum(), dist.sum())),
               replay_equals_dp=bool(np.allclose(fuel, r.fuel, rtol=1e-9)),
               cycles_below_unconstrained=int(np.sum(r.fuel < free.fuel - 1e-9)),
               rule_counts=counts, short_dwells_attributed=short_by, soc_min=float(np.asarray(s.soc_min).min()),
               soc_max=float(np.asarray(s.soc_max).max()), **_dwell_stats(s),
               per_cycle=[dict(cycle=c.name, fuel_kg=float(a), unconstrained_fuel_kg=float(b), feasible=bool(ok))
                          for c, a, b, ok in zip(cycles, r.fuel, free.fuel, r.feasible)])
    log(f"  random100: {out['fuel_l_per_100km']:.3f} l/100km under the dwell ({out['wall_s']:.0f} s), unconstrained "
        f"{out['unconstrained_fuel_l_per_100km']:.3f}; events/min {out['engine_events_per_min']:.2f}, short dwells "
        f"{out['short_dwells']} ({out['short_dwells_attributed']} attributed to overrides)")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--only", default="convergence,random100")
    ap.add_argument("--n-soc", type=int, default=201)
    ap.add_argument("--grids", default=None, help="comma list of SOC node counts for the convergence (default "
                                                  "51,101,201,401)")
    ap.add_argument("--smoke", action="store_true", help="the cheapest path: 300 s of NEDC, grids 11 and 21, "
                                                         "5 torques (tests)")
    args = ap.parse_args(argv)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    params = hevjax.load_vehicle()
    parts = set(args.only.split(","))
    out = dict(machine=dict(platform=platform.platform(), processor=platform.machine(), backend=jax.default_backend(),
                            jax=jax.__version__))
    n_torques = 5 if args.smoke else 41
    if "convergence" in parts:
        log("convergence ...")
        names, grids = (("nedc",), (51, 101)) if args.smoke else (CONVERGENCE_CYCLES, GRIDS)
        if args.grids:
            grids = tuple(int(g) for g in args.grids.split(","))
        out["convergence"] = convergence(params, names, grids, n_torques, log)
    if "random100" in parts:
        log("random100 ...")
        if args.smoke:
            c = hevjax.load_cycle("nedc")
            cycles, n_soc = [hevjax.Cycle("nedc_300", c.speed[:301], c.slope[:301])], 21
        else:
            cycles, n_soc = hevjax.load_random100(), args.n_soc
        out["random100"] = random100(params, cycles, n_soc, n_torques, log)
    hevjax.write_json(args.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
