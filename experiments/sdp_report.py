"""SDP calibration on random100, after thesis 3.2.1 (Figures 3.3, 3.8 and 3.9), by the study's
own phase (:func:`hevjax.study.sdp_calibration`, the one ``hevjax reproduce`` runs).

1. alpha sweep with beta = 0.001 (Figure 3.3): the smallest alpha meeting the SOC constraints
   on every random100 cycle (no cycle at a bound of the SOC window, every final SOC >= 0.40).
2. beta sweep at that alpha (Figure 3.8): the smallest beta meeting 2 engine events per
   minute on average; fuel against events (Figure 3.9).
Every map is solved on the default grid and simulated on random100 from three initial SOCs
(SOC-corrected fuel). Prints markdown tables, writes PNGs to ``--out``/figures and, with
``--json``, every figure.
"""

import argparse
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")

import hevjax  # noqa: E402
hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)
from hevjax.study import EVENT_LIMIT, SDP_ALPHA_BETA, Study, sdp_calibration, sdp_sweep_figures  # noqa: E402
from hevjax.study import sweep_table  # noqa: E402

FIGURES = ("sdp_alpha.png", "sdp_beta.png", "sdp_events_fuel.png")


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="docs")
    parser.add_argument("--json", default=None)
    parser.add_argument("--smoke", action="store_true", help="the cheapest path: a tiny grid, NEDC instead of "
                                                             "random100 (tests)")
    args = parser.parse_args()
    params = hevjax.load_vehicle()
    cycles = hevjax.load_cycles("nedc") if args.smoke else None  # None: random100
    grid = (hevjax.sdp_grid(params, n_soc=5, speed_step=8.0, acceleration_step=1.0, acceleration_limit=2.0)
            if args.smoke else None)  # None: the shipped config's grid
    t0 = time.perf_counter()
    st = Study(print, cycles=cycles, grid=grid)
    try:
        alpha_rows, alpha, beta_rows, beta = sdp_calibration(st)
    finally:
        st.close()
    wall_s = time.perf_counter() - t0
    lo, hi = float(params.battery.soc_min), float(params.battery.soc_max)

    settings = (("alpha", "alpha"), ("beta", "beta"), ("PI iterations", "map_iterations"))
    print("\n" + sweep_table("alpha", f"alpha sweep, beta = {SDP_ALPHA_BETA:g}", alpha_rows, settings).to_markdown())
    print(f"\nsmallest alpha meeting the SOC constraints: {alpha:g}")
    print(f"SOC inside [{lo:.2f}, {hi:.2f}] on every cycle for every alpha tried: "
          f"{all(r['soc_min'] >= lo and r['soc_max'] <= hi for r in alpha_rows)}")
    print("\n" + sweep_table("beta", f"beta sweep, alpha = {alpha:g}", beta_rows, settings).to_markdown())
    print(f"\nsmallest beta meeting {EVENT_LIMIT:g} events/min: {beta:g}")
    events = [r["engine_events_per_min"] for r in beta_rows]
    print(f"events/min non-increasing in beta: {all(b <= a + 1e-9 for a, b in zip(events, events[1:]))}")
    print(f"\ntiming: {len(alpha_rows) + len(beta_rows)} maps solved and simulated in {wall_s:.1f} s")

    fig_dir = os.path.join(args.out, "figures")
    sdp_sweep_figures(fig_dir, alpha_rows, beta_rows, alpha, FIGURES)
    print(f"\nfigures written to {fig_dir}: {', '.join(FIGURES)}")
    if args.json:
        flat = lambda rows: [{k: v for k, v in r.to_json().items() if k != "per_cycle"} for r in rows]  # noqa: E731
        hevjax.write_json(args.json, dict(alpha_sweep=flat(alpha_rows), beta_sweep=flat(beta_rows), alpha_min=alpha,
                                          beta_min=beta, wall_s=wall_s))


if __name__ == "__main__":
    main()
