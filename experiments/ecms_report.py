"""ECMS calibration on random100, after thesis 3.2.2 (Figures 3.13, 3.14 and 3.16), by the
study's own phase (:func:`hevjax.study.ecms_grid`, the one ``hevjax reproduce`` runs).

1. One compiled sweep over k_p in ECMS_KPS x psi in BETAS (three initial SOCs for the
   SOC-corrected fuel); its slices are the analogues of Figure 3.13 (k_p at psi = 0.0005)
   and Figure 3.16 (psi at k_p = 1).
2. The smallest k_p meeting the SOC constraints on all cycles with psi = 0.0005 (the
   study's rule; ECMS_KPS_FINE when none of ECMS_KPS does), and with psi = 0.00025.
3. Figure 3.14: for each k_p, psi matched per cycle (bisection) to 2 engine events per
   minute; SOC-corrected fuel and final SOC.
Writes PNGs to ``--out``/figures and prints markdown tables.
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
from hevjax.study import ECMS_KPS, ECMS_KPS_FINE, ECMS_PSI_CAL, Study, ecms_grid, ecms_sweep_figures  # noqa: E402
from hevjax.study import smallest_meeting_soc, sweep_table  # noqa: E402

FIGURES = ("ecms_kp.png", "ecms_kp_matched.png", "ecms_psi.png")


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="docs")
    parser.add_argument("--json", default=None)
    parser.add_argument("--smoke", action="store_true", help="the cheapest path: NEDC instead of random100, s0 = "
                                                             "2.973 (tests)")
    args = parser.parse_args()
    cycles = hevjax.load_cycles("nedc") if args.smoke else None  # None: random100
    t0 = time.perf_counter()
    st = Study(print, cycles=cycles)
    try:
        grid = ecms_grid(st, s0=2.973 if args.smoke else None)  # None: PMP on the 17 reference cycles (cached)
    finally:
        st.close()
    wall_s = time.perf_counter() - t0
    print(f"s0 (mean PMP-equivalent factor, 17 reference cycles): {grid.s0:.4f}")
    print(f"{len(grid.table)}-setting sweep x 3 initial SOCs and Fig. 3.14's matching: {wall_s:.1f} s "
          f"(compilation included)\n")
    settings = (("k_p", "kp"), ("psi kg/event", "psi_kg_per_event"))
    print(sweep_table("ecms_grid", "k_p x psi sweep", list(grid.table.values()), settings).to_markdown())
    kp_min = {f"{ECMS_PSI_CAL:g}": grid.kp}
    print(f"\nk_p (the study's rule: smallest meeting the SOC constraints with psi = {ECMS_PSI_CAL:g}"
          f"{', on ECMS_KPS_FINE ' + str(ECMS_KPS_FINE) if grid.fine else ''}): {grid.kp:g}")
    if grid.fine:
        print("\n" + sweep_table("ecms_fine", f"beyond the grid, psi = {ECMS_PSI_CAL:g}", list(grid.fine),
                                 settings[:1]).to_markdown())
    kp_min["0.00025"] = smallest_meeting_soc([grid.table[(k, 2.5e-4)] for k in ECMS_KPS], "kp", None)
    print(f"smallest k_p of ECMS_KPS meeting the SOC constraints with psi = 0.00025: {kp_min['0.00025']}\n")

    print("| k_p | l/100km (SOC-corrected) | final SOC mean | reachable | matched within 1 event |")
    print("|---|---|---|---|---|")
    n = len(st.cycles)
    for r in grid.matched_kp:
        print(f"| {r['kp']:g} | {r['fuel']:.3f} | {r['final_soc']:.3f} | {r['reachable']}/{n} | {r['matched']}/{n} |")

    fig_dir = os.path.join(args.out, "figures")
    ecms_sweep_figures(fig_dir, grid, FIGURES)
    print(f"\nfigures written to {fig_dir}: {', '.join(FIGURES)}")
    if args.json:
        flat = lambda rows: [{k: v for k, v in r.to_json().items() if k != "per_cycle"} for r in rows]  # noqa: E731
        hevjax.write_json(args.json, dict(s0=grid.s0, wall_s=wall_s, kp_min=kp_min, grid=flat(grid.table.values()),
                                          fine=flat(grid.fine), matched=grid.matched_kp))


if __name__ == "__main__":
    main()
