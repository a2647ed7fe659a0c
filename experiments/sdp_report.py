"""SDP calibration on random100, after thesis 3.2.1 (Figures 3.3, 3.8 and 3.9).

1. alpha sweep with beta = 0.001 (Figure 3.3, and the finer values below 10): the
   smallest alpha meeting the SOC constraints on every random100 cycle (no cycle
   at a bound of the SOC window, every final SOC >= 0.40).
2. beta sweep with alpha = 10 (Figure 3.8): the smallest beta meeting 2 engine
   events per minute on average; fuel against events (Figure 3.9).
Every map is solved on the default grid (hevjax.sdp_solve, one compilation for all
weights, each solve warm-started from the previous policy) and simulated on
random100 from three initial SOCs (SOC-corrected fuel). Prints markdown tables,
writes PNGs to ``--out``/figures and, with ``--json``, every figure.
"""

import argparse
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import hevjax  # noqa: E402
hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)
from hevjax import SOC_BOUND_MARGIN, run_strategy  # noqa: E402
from hevjax.study import (BETAS, EVENT_LIMIT, smallest_meeting_soc, smallest_within_events,  # noqa: E402
                          sweep_panels, sweep_table)
from hevjax.study import SDP_ALPHA_BETA as ALPHA_BETA, SDP_ALPHAS as ALPHAS  # noqa: E402

BETA_ALPHA = 10.0  # this report's alpha for the beta sweep (reproduce takes the calibrated one)


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="docs")
    parser.add_argument("--json", default=None)
    parser.add_argument("--smoke", action="store_true", help="the cheapest path: a tiny grid, NEDC instead of "
                                                             "random100 (tests)")
    args = parser.parse_args()
    params = hevjax.load_vehicle()
    model = hevjax.reference_driver_model()
    cycles = hevjax.load_cycles("nedc") if args.smoke else hevjax.load_random100()
    grid = (hevjax.sdp_grid(params, n_soc=5, speed_step=8.0, acceleration_step=1.0, acceleration_limit=2.0)
            if args.smoke else hevjax.sdp_grid(params))
    lo, hi = float(params.battery.soc_min), float(params.battery.soc_max)

    def solve(alphas, betas, label):
        t = time.perf_counter()
        maps, info = hevjax.sdp_solve(params, model, grid, alpha=list(alphas), beta=list(betas),
                                      progress=lambda i, n: print(f"  {label}: map {i}/{n} "
                                                                  f"({time.perf_counter() - t:.0f} s)", flush=True))
        print(f"{label}: {len(maps)} maps in {info['solve_s']:.1f} s (+ {info['build_s']:.1f} s tables), "
              f"iterations {[int(m.iterations) for m in maps]}, "
              f"results {[hevjax.PIResult.describe(m.result) for m in maps]}", flush=True)
        return maps, info

    def evaluate(m):
        r = dict(run_strategy(params, hevjax.SDP(map=m), cycles, name="sdp"))  # a flat copy of the summary
        r.pop("per_cycle")
        r["soc_window_ok"] = bool(r["soc_min"] > lo + SOC_BOUND_MARGIN and r["soc_max"] < hi - SOC_BOUND_MARGIN)
        r["final_soc_ok"] = bool(r["final_soc_min"] >= 0.40)
        r.update(alpha=float(m.alpha), beta=float(m.beta), iterations=int(m.iterations),
                 result=hevjax.PIResult.describe(m.result))
        return r

    alpha_maps, alpha_info = solve(ALPHAS, [ALPHA_BETA] * len(ALPHAS), "alpha sweep")
    beta_maps, beta_info = solve([BETA_ALPHA] * len(BETAS), BETAS, "beta sweep (7 values)")
    alpha_rows = [evaluate(m) for m in alpha_maps]
    beta_rows = [evaluate(m) for m in beta_maps]

    settings = (("alpha", "alpha"), ("beta", "beta"), ("PI iterations", "iterations"))
    print("\n" + sweep_table("alpha", f"alpha sweep, beta = {ALPHA_BETA:g}", alpha_rows, settings).to_markdown())
    alpha_min = smallest_meeting_soc(alpha_rows, "alpha", None)
    print(f"\nsmallest alpha meeting the SOC constraints: {alpha_min}")
    print(f"SOC inside [0.30, 0.70] on every cycle for every alpha > 0 tried: "
          f"{all(r['soc_min'] >= lo and r['soc_max'] <= hi for r in alpha_rows)}")
    print("\n" + sweep_table("beta", f"beta sweep, alpha = {BETA_ALPHA:g}", beta_rows, settings).to_markdown())
    beta_min = smallest_within_events(beta_rows, "beta", EVENT_LIMIT)
    print(f"\nsmallest beta meeting {EVENT_LIMIT:g} events/min: {beta_min}")
    events = [r["engine_events_per_min"] for r in beta_rows]
    print(f"events/min non-increasing in beta: {all(b <= a + 1e-9 for a, b in zip(events, events[1:]))}")
    print(f"\ntiming: alpha sweep {alpha_info['solve_s']:.1f} s for {len(ALPHAS)} maps; beta sweep "
          f"{beta_info['solve_s']:.1f} s for {len(BETAS)} maps (+ tables {beta_info['build_s']:.1f} s)")

    fig_dir = os.path.join(args.out, "figures")

    def panel(rows, key, xlabel, title, name, logx=False):
        sweep_panels(rows, key, xlabel, title, os.path.join(fig_dir, name), logx=logx)

    panel(alpha_rows, "alpha", "alpha, kg", f"SDP on random100, beta = {ALPHA_BETA:g} (thesis Fig. 3.3)", "sdp_alpha.png")
    panel(beta_rows, "beta", "beta, kg per event", f"SDP on random100, alpha = {BETA_ALPHA:g} (thesis Fig. 3.8)",
          "sdp_beta.png", logx=True)
    fig, ax = plt.subplots(figsize=(5, 3.6))
    ax.plot(events, [r["fuel_l_per_100km_corrected"] for r in beta_rows], "o-")
    for r in beta_rows:
        ax.annotate(f"{r['beta']:g}", (r["engine_events_per_min"], r["fuel_l_per_100km_corrected"]), fontsize=7)
    ax.set(xlabel="engine events per minute", ylabel="fuel, l/100 km (SOC-corrected)",
           title="SDP: fuel against engine events (thesis Fig. 3.9)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    hevjax.save_figure(fig, os.path.join(fig_dir, "sdp_events_fuel.png"))
    print(f"\nfigures written to {fig_dir}: sdp_alpha.png, sdp_beta.png, sdp_events_fuel.png")
    if args.json:
        hevjax.write_json(args.json, dict(alpha_sweep=alpha_rows, beta_sweep=beta_rows, alpha_min=alpha_min,
                                              beta_min=beta_min, alpha_solve_s=alpha_info["solve_s"],
                                              beta_solve_s=beta_info["solve_s"], build_s=beta_info["build_s"]))


if __name__ == "__main__":
    main()
