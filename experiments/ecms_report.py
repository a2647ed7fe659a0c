"""ECMS calibration on random100, after thesis 3.2.2 (Figures 3.13, 3.14 and 3.16).

1. One compiled sweep over k_p in {0.3, 1, 2, 3, 4, 5} x psi in {0, 5e-5, 1e-4,
   2.5e-4, 5e-4, 7.5e-4, 1e-3} (42 settings, three initial SOCs for the
   SOC-corrected fuel); its slices are the analogues of Figure 3.13 (k_p at
   psi = 0.0005) and Figure 3.16 (psi at k_p = 1).
2. The smallest k_p meeting the SOC constraints on all cycles with psi = 0.0005,
   on the grid and on a finer k_p grid beyond it (KPS_FINE).
3. Figure 3.14: for each k_p, psi matched per cycle (bisection) to 2 engine
   events per minute; fuel and final SOC.
Writes PNGs to ``--out``/figures and prints markdown tables.
"""

import argparse
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import hevjax  # noqa: E402
hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)
from hevjax import calibrate_ecms  # noqa: E402
from hevjax.study import BETAS as PSIS, ECMS_KPS as KPS, ECMS_KPS_FINE as KPS_FINE, smallest_meeting_soc  # noqa: E402
from hevjax.study import sweep_table  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="docs")
    parser.add_argument("--json", default=None)
    parser.add_argument("--smoke", action="store_true", help="the cheapest path: NEDC instead of random100, s0 = "
                                                             "2.973 (tests)")
    args = parser.parse_args()
    params = hevjax.load_vehicle()
    cycles = hevjax.load_cycles("nedc") if args.smoke else hevjax.load_random100()
    s0 = 2.973 if args.smoke else hevjax.default_ecms_factor(params)
    print(f"s0 (mean PMP-equivalent factor, 17 reference cycles): {s0:.4f}\n")

    t0 = time.perf_counter()
    grid = calibrate_ecms(params, cycles, KPS, PSIS, s0=s0)
    sweep_s = time.perf_counter() - t0
    table = {(r["kp"], r["psi_kg_per_event"]): r for r in grid}
    print(f"42-setting sweep x 3 initial SOCs: {sweep_s:.1f} s (compilation included)\n")
    settings = (("k_p", "kp"), ("psi kg/event", "psi_kg_per_event"))
    print(sweep_table("ecms_grid", "k_p x psi sweep", grid, settings).to_markdown())
    kp_min = {}
    for q in (5e-4, 2.5e-4):
        kp_min[q] = smallest_meeting_soc([table[(k, q)] for k in KPS], "kp", None)
        print(f"\nsmallest k_p meeting the SOC constraints (no cycle at a SOC bound, every final SOC >= 0.40) "
              f"with psi = {q:g}: {kp_min[q]}")
    fine = calibrate_ecms(params, cycles, KPS_FINE, (5e-4,), s0=s0)
    print("\n" + sweep_table("ecms_fine", "beyond the grid, psi = 0.0005", fine, settings[:1]).to_markdown())
    if kp_min[5e-4] is None:
        kp_min["5e-4 (finer grid)"] = smallest_meeting_soc(fine, "kp", None)
        print(f"\nsmallest k_p with psi = 0.0005 on the finer grid {KPS_FINE}: {kp_min['5e-4 (finer grid)']}")
    print()

    matched = []
    for k in KPS:
        target = 2.0 * np.array([c.duration for c in cycles]) / 60.0
        m = hevjax.match_psi(params, cycles, np.round(target), s0=s0, kp=k)
        ctrl = hevjax.ECMS(s0=jnp.full(len(cycles), s0), kp=jnp.full(len(cycles), k), psi=jnp.asarray(m.psi))
        s = hevjax.simulate_cycles(params, ctrl, cycles, per_cycle=True, bucket_steps=1200)
        fuel = float(hevjax.fuel_l_per_100km(params, s.fuel.sum(), s.distance.sum()))
        ev = float(s.engine_events.sum() / (s.duration.sum() / 60))
        matched.append(dict(kp=k, fuel_l_per_100km=fuel, events_per_min=ev, final_soc_mean=float(s.soc_final.mean()),
                            in_range=int(m.in_range.sum()), jump=int(m.jump.sum()),
                            reachable=int(m.reachable.sum()), matched=int(m.matched.sum()),
                            matched_reachable=int((m.matched & m.reachable).sum()),
                            jumps=[dict(cycle=cycles[i].name, target=float(np.round(target[i])),
                                        psi=float(m.jump_psi[i]), events_either_side=m.jump_events[i].tolist())
                                   for i in np.flatnonzero(m.jump)]))
    print("| k_p | l/100km (raw) | events/min | final SOC mean | target in range | jump across target | "
          "reachable | matched within 1 event | matched of reachable |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in matched:
        print(f"| {r['kp']:g} | {r['fuel_l_per_100km']:.3f} | {r['events_per_min']:.2f} | {r['final_soc_mean']:.3f} | "
              f"{r['in_range']}/100 | {r['jump']} | {r['reachable']} | {r['matched']}/100 | "
              f"{r['matched_reachable']}/{r['reachable']} |")
    for r in matched:
        for j in r["jumps"]:
            print(f"k_p {r['kp']:g}: {j['cycle']} target {j['target']:g}: the count jumps "
                  f"{j['events_either_side'][0]:g} -> {j['events_either_side'][1]:g} at psi = {j['psi']:.6g}")

    fig_dir = os.path.join(args.out, "figures")
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.4))
    rows = [table[(k, 5e-4)] for k in KPS]
    ax[0].plot(KPS, [r["fuel_l_per_100km_corrected"] for r in rows], "o-")
    ax[0].set(xlabel="k_p", ylabel="fuel, l/100 km (SOC-corrected)")
    ax[1].plot(KPS, [r["engine_events_per_min"] for r in rows], "o-")
    ax[1].set(xlabel="k_p", ylabel="engine events per minute")
    ax[2].plot(KPS, [100 * r["final_soc_mean"] for r in rows], "o-", label="mean")
    ax[2].plot(KPS, [100 * r["final_soc_min"] for r in rows], "s--", label="min")
    ax[2].set(xlabel="k_p", ylabel="final SOC, %")
    ax[2].legend()
    fig.suptitle("ECMS on random100, psi = 0.0005 kg per event (thesis Fig. 3.13)")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    hevjax.save_figure(fig, os.path.join(fig_dir, "ecms_kp.png"))

    fig, ax = plt.subplots(1, 2, figsize=(8.5, 3.4))
    ax[0].plot(KPS, [r["fuel_l_per_100km"] for r in matched], "o-")
    ax[0].set(xlabel="k_p", ylabel="fuel, l/100 km")
    ax[1].plot(KPS, [100 * r["final_soc_mean"] for r in matched], "o-")
    ax[1].set(xlabel="k_p", ylabel="mean final SOC, %")
    fig.suptitle("ECMS on random100, psi matched per cycle to 2 events/min (thesis Fig. 3.14)")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    hevjax.save_figure(fig, os.path.join(fig_dir, "ecms_kp_matched.png"))

    fig, ax = plt.subplots(1, 3, figsize=(12, 3.4))
    rows = [table[(1.0, q)] for q in PSIS]
    ax[0].plot(PSIS, [r["fuel_l_per_100km_corrected"] for r in rows], "o-")
    ax[0].set(xlabel="psi, kg per event", ylabel="fuel, l/100 km (SOC-corrected)")
    ax[1].plot(PSIS, [r["engine_events_per_min"] for r in rows], "o-")
    ax[1].set(xlabel="psi, kg per event", ylabel="engine events per minute")
    ax[2].plot(PSIS, [100 * r["final_soc_mean"] for r in rows], "o-")
    ax[2].set(xlabel="psi, kg per event", ylabel="mean final SOC, %")
    fig.suptitle("ECMS on random100, k_p = 1 (thesis Fig. 3.16)")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    hevjax.save_figure(fig, os.path.join(fig_dir, "ecms_psi.png"))
    print(f"\nfigures written to {fig_dir}: ecms_kp.png, ecms_kp_matched.png, ecms_psi.png")
    if args.json:
        hevjax.write_json(args.json, dict(s0=s0, sweep_s=sweep_s, kp_min={str(k): v for k, v in kp_min.items()},
                                              grid=[{k: v for k, v in r.items() if k != "per_cycle"} for r in grid],
                                              matched=matched))


if __name__ == "__main__":
    main()
