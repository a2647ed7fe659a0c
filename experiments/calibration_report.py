"""Gradient-based against grid calibration of adaptive ECMS on random100 (docs/calibration.md).

Grid: the 6 x 7 (k_p, psi) sweep of the ECMS issue (`hevjax calibrate ecms`), judged by the
exact strategy with the SOC correction (3 initial SOCs per setting); the best setting is the
one of lowest SOC-corrected fuel among those meeting both SOC constraints.
Gradient: `hevjax.calibrate_ecms_gradient` from the study's calibration (k_p = 1,
psi = 5e-4), s0 free, then judged by the same exact evaluation.

Both start after s0 is known (PMP on the reference cycles, not counted in either wall time).
Writes --out (JSON) and prints the table of docs/calibration.md.

    python experiments/calibration_report.py --out /tmp/calibration.json [--plot docs/figures/calibration_gradient.png]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import hevjax  # noqa: E402
hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)
from hevjax import save_figure, write_json  # noqa: E402

from hevjax.study import BETAS as PSIS, ECMS_KPS as KPS, lowest_fuel_meeting_soc, meets_soc_constraints  # noqa: E402


def heuristic_part(params, cycles, s0, log, schedule=None) -> dict:
    """The rule-based strategy: the shipped thresholds against the gradient-calibrated ones (exact)."""
    start = hevjax.Heuristic.from_config()
    t0 = time.perf_counter()
    base = hevjax.sweep(params, cycles, [start], name="heuristic", bucket_steps=1200)[0]
    base_s = time.perf_counter() - t0
    g = hevjax.calibrate_heuristic_gradient(params, cycles, start=start, s0_reference=s0,
                                            progress=lambda m: log("  " + m), **(schedule or {}))
    keys = ("fuel_l_per_100km", "fuel_l_per_100km_corrected", "engine_events_per_min", "final_soc_min",
            "soc_min", "soc_max", "soc_window_ok", "final_soc_ok")
    names = ("soc_low", "soc_high", "engine_min_power", "acceleration_max")
    rows = [("shipped thresholds", {k: float(getattr(start, k)) for k in names}, base, 3, base_s),
            ("gradient", g.parameters, g.exact, g.strategy_evaluations, g.wall_s)]
    print("| heuristic | soc_low | soc_high | P_eng,min kW | a_max m/s2 | l/100km | corrected | events/min | "
          "final SOC min | SOC min | SOC max | constraints met | strategy evaluations | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, p, r, n, wall in rows:
        print(f"| {name} | {p['soc_low']:.4f} | {p['soc_high']:.4f} | {p['engine_min_power'] / 1e3:.3f} | "
              f"{p['acceleration_max']:.3f} | {r['fuel_l_per_100km']:.3f} | {r['fuel_l_per_100km_corrected']:.3f} | "
              f"{r['engine_events_per_min']:.2f} | {r['final_soc_min']:.3f} | {r['soc_min']:.3f} | "
              f"{r['soc_max']:.3f} | {r['soc_window_ok'] and r['final_soc_ok']} | {n} | {wall:.1f} |")
    gain = 100 * (g.exact["fuel_l_per_100km_corrected"] / base["fuel_l_per_100km_corrected"] - 1)
    print(f"heuristic: gradient vs shipped thresholds {gain:+.2f} % (corrected fuel); restorations {g.restorations}, "
          f"compile {g.compile_s:.1f} s")
    return dict(start=dict(parameters={k: float(getattr(start, k)) for k in names}, **{k: base[k] for k in keys}),
                gradient=dict(parameters=g.parameters, gradient_evaluations=g.gradient_evaluations,
                              runs_per_gradient=g.runs_per_gradient, exact_evaluations=g.exact_evaluations,
                              strategy_evaluations=g.strategy_evaluations, restorations=g.restorations,
                              wall_s=g.wall_s, compile_s=g.compile_s, history=g.history,
                              **{k: g.exact[k] for k in keys}),
                change_pct=gain)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--plot", default=None, help="PNG of the gradient history")
    ap.add_argument("--cycles", default="random100")
    ap.add_argument("--only", default="ecms,heuristic", help="comma list of ecms, heuristic")
    ap.add_argument("--smoke", action="store_true", help="the cheapest path: s0 = 2.973, a 2 x 2 grid, one outer "
                                                         "iteration of 2 steps (tests)")
    args = ap.parse_args()
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    params = hevjax.load_vehicle()
    cycles = hevjax.load_cycles(args.cycles)
    s0 = 2.973 if args.smoke else hevjax.default_ecms_factor(params)
    kps, psis = (KPS[:2], PSIS[:2]) if args.smoke else (KPS, PSIS)
    schedule = dict(outer_iterations=1, inner_steps=2) if args.smoke else {}
    log(f"s0 (PMP on the reference cycles) {s0:.4f}")
    parts = set(args.only.split(","))
    out = dict(machine=dict(platform=platform.platform(), processor=platform.machine(),
                            backend=jax.default_backend(), devices=[str(d) for d in jax.devices()]),
               cycles=args.cycles, s0_reference=s0)
    if "heuristic" in parts:
        out["heuristic"] = heuristic_part(params, cycles, s0, log, schedule)
    if "ecms" not in parts:
        write_json(args.out, out)
        return 0

    t0 = time.perf_counter()
    grid = hevjax.calibrate_ecms(params, cycles, kps, psis, s0=s0)
    grid_s = time.perf_counter() - t0
    ok = [r for r in grid if meets_soc_constraints(r)]
    best = lowest_fuel_meeting_soc(grid)  # the study's rule (none meeting the constraints: the lowest fuel)
    log(f"grid: {len(grid)} settings in {grid_s:.1f} s; best meeting the constraints k_p {best['kp']}, psi "
        f"{best['psi_kg_per_event']}: {best['fuel_l_per_100km_corrected']:.4f} l/100km corrected")

    g = hevjax.calibrate_ecms_gradient(params, cycles, s0=s0, s0_reference=s0, kp=1.0, psi=5e-4,
                                       progress=lambda m: log("  " + m), **schedule)
    e = g.exact
    gap = 100 * (e["fuel_l_per_100km_corrected"] / best["fuel_l_per_100km_corrected"] - 1)

    def row(r):
        return dict(fuel_l_per_100km=r["fuel_l_per_100km"], fuel_l_per_100km_corrected=r["fuel_l_per_100km_corrected"],
                    engine_events_per_min=r["engine_events_per_min"], final_soc_min=r["final_soc_min"],
                    soc_min=r["soc_min"], soc_max=r["soc_max"], soc_window_ok=r["soc_window_ok"],
                    final_soc_ok=r["final_soc_ok"])

    out.update(grid=dict(settings=len(grid), strategy_evaluations=3 * len(grid), wall_s=grid_s,
                         meeting_constraints=len(ok), best=dict(kp=best["kp"], psi=best["psi_kg_per_event"], s0=s0,
                                                                **row(best))),
               gradient=dict(start=dict(kp=1.0, psi=5e-4, s0=s0), s0=g.s0, kp=g.kp, psi=g.psi,
                             gradient_evaluations=g.gradient_evaluations, exact_evaluations=g.exact_evaluations,
                             strategy_evaluations=g.strategy_evaluations,
                             restorations=g.restorations, wall_s=g.wall_s, compile_s=g.compile_s, **row(e),
                             history=g.history),
               fuel_gap_vs_grid_best_pct=gap)
    write_json(args.out, out)
    print("| method | setting | l/100km | corrected | events/min | final SOC min | SOC min | SOC max | "
          "constraints met | strategy evaluations | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r, setting, n, wall in (
            ("grid 6 x 7", best, f"k_p {best['kp']:g}, psi {best['psi_kg_per_event']:g}, s0 {s0:.4f}",
             3 * len(grid), grid_s),
            ("gradient", e, f"k_p {g.kp:.3f}, psi {g.psi:.2e}, s0 {g.s0:.4f}",
             g.gradient_evaluations + g.exact_evaluations, g.wall_s)):
        print(f"| {name} | {setting} | {r['fuel_l_per_100km']:.3f} | {r['fuel_l_per_100km_corrected']:.3f} | "
              f"{r['engine_events_per_min']:.2f} | {r['final_soc_min']:.3f} | {r['soc_min']:.3f} | "
              f"{r['soc_max']:.3f} | {r['soc_window_ok'] and r['final_soc_ok']} | {n} | {wall:.1f} |")
    print(f"gradient vs best grid setting: {gap:+.2f} % (corrected fuel); gradient compile {g.compile_s:.1f} s, "
          f"restorations {g.restorations}")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        h = g.history
        fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
        steps = [x["step"] for x in h]
        ax[0].plot(steps, [x["objective_l_per_100km"] for x in h], label="relaxed objective")
        ax[0].axhline(best["fuel_l_per_100km_corrected"], color="k", ls="--", label="grid best (exact)")
        ax[0].axhline(e["fuel_l_per_100km_corrected"], color="C3", ls=":", label="gradient result (exact)")
        ax[0].set(xlabel="gradient step", ylabel="SOC-corrected fuel, l/100 km")
        ax[0].legend(fontsize=8)
        ax[1].plot(steps, [x["max_violation"] for x in h])
        ax[1].axhline(0, color="k", lw=0.5)
        ax[1].set(xlabel="gradient step", ylabel="max constraint g (<= 0: met)")
        ax[2].plot(steps, [x["kp"] for x in h], label="k_p")
        ax[2].plot(steps, [x["psi"] * 1e4 for x in h], label="psi, 1e-4 kg/event")
        ax[2].plot(steps, [(x["s0"] - s0) * 100 for x in h], label="(s0 - s0_ref) x 100")
        ax[2].set(xlabel="gradient step")
        ax[2].legend(fontsize=8)
        fig.suptitle("Gradient-based ECMS calibration on random100 (relaxed strategy, augmented Lagrangian)")
        save_figure(fig, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
