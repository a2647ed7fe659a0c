"""Random driving cycles: the default benchmark set ``random100`` against the reference database.

Regenerate the numbers and figures of ``docs/cycles.md`` with::

    PYTHONPATH=. python experiments/cycles_report.py                 # tables on stdout, figures in docs/figures/
    PYTHONPATH=. python experiments/cycles_report.py --json cycles.json

What it does (see ``docs/cycles.md`` for the results):

1. KS distances of the pooled speed and acceleration samples of ``random100``
   against the reference database (``hevjax.compare_to_reference``); acceptance:
   acceleration <= 0.05, speed <= 0.10.
2. Statistics (``hevjax.cycle_statistics``) of the reference database, of
   ``random100`` and of each kind of it, with the distribution of the lengths of
   the standstill runs (interior runs only: the initial and the final standstill
   of each cycle are left out).
3. Figures ``figures/cycles_*.png``: speed, acceleration and stop-duration
   distributions, duration vs distance, three example cycles (one per kind) and
   the fitted transition P(a_{k+1} | v = 40 km/h, a_k) (thesis Figs 1.11-1.14).
4. The fitted driver model (``hevjax.describe_driver_model``).
5. The time of ``hevjax.generate_random100()``, called twice (the first call
   includes the fit of the driver model and the compilation); acceptance: the
   second under 10 s. Both calls must give the shipped set bit for bit.

Every file is written atomically (temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.colors as mcolors  # noqa: E402
import matplotlib.ticker  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import hevjax  # noqa: E402
hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)

KS_ACCELERATION_MAX = 0.05
KS_SPEED_MAX = 0.10
GENERATION_MAX_S = 10.0
KINDS = ("urban", "suburban", "mixed")
KIND_COLOURS = {"urban": "tab:green", "suburban": "tab:blue", "mixed": "tab:orange"}
REF_COLOUR = "k"
R100_COLOUR = "tab:red"
MARKOV_SPEED_KMH = 40.0


# ---------------------------------------------------------------- atomic writes

save_figure = hevjax.save_figure
save_json = hevjax.write_json


# ---------------------------------------------------------------- statistics

def interior_stop_runs(cycle) -> np.ndarray:
    """Lengths (s) of the standstill runs, leaving out a run that touches the first or the last sample."""
    stop = cycle.speed == 0
    edges = np.diff(np.concatenate([[0], stop.astype(int), [0]]))
    start, end = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # run = samples start..end-1
    keep = (start > 0) & (end < stop.size)
    return (end - start)[keep] * cycle.time_step


def pooled(cycles):
    """Pooled speed samples (km/h) and accelerations (m/s^2), as ``compare_to_reference`` pools them."""
    v = np.concatenate([c.speed for c in cycles]) * 3.6
    a = np.concatenate([np.diff(c.speed) / c.time_step for c in cycles])
    return v, a


def set_statistics(cycles) -> dict:
    st = [hevjax.cycle_statistics(c) for c in cycles]
    steps = sum(c.n_steps for c in cycles)
    zero = sum(int(np.sum(np.diff(c.speed) == 0)) for c in cycles)
    at_speed = [(c.speed[:-1] > 0) & (c.speed[1:] > 0) for c in cycles]
    n_at_speed = sum(int(m.sum()) for m in at_speed)
    hold_at_speed = sum(int(np.sum((np.diff(c.speed) == 0) & m)) for c, m in zip(cycles, at_speed))
    col = {k: np.array([s[k] for s in st], float) for k in st[0]}
    runs = np.concatenate([interior_stop_runs(c) for c in cycles])
    dist, dur = col["distance_km"], col["duration_s"]
    return dict(
        n_cycles=len(cycles),
        duration_mean_s=float(dur.mean()), duration_min_s=float(dur.min()), duration_max_s=float(dur.max()),
        duration_total_s=float(dur.sum()),
        distance_mean_km=float(dist.mean()), distance_min_km=float(dist.min()), distance_max_km=float(dist.max()),
        distance_total_km=float(dist.sum()),
        mean_speed_kmh_mean=float(col["mean_speed_kmh"].mean()),
        mean_speed_kmh_pooled=float(dist.sum() / dur.sum() * 3600.0),
        mean_moving_speed_kmh_mean=float(col["mean_moving_speed_kmh"].mean()),
        max_speed_kmh_mean=float(col["max_speed_kmh"].mean()), max_speed_kmh_max=float(col["max_speed_kmh"].max()),
        stop_share_mean=float(col["stop_share"].mean()),
        stop_share_pooled=float(np.sum(col["stop_share"] * np.array([c.speed.size for c in cycles]))
                                / sum(c.speed.size for c in cycles)),
        stops_per_cycle=float(col["stops"].mean()),
        interior_stops_per_cycle=float(runs.size / len(cycles)),
        rpa_m_s2_mean=float(col["rpa_m_s2"].mean()),
        rpa_m_s2_pooled=float(np.sum(col["rpa_m_s2"] * dist) / dist.sum()),
        max_acceleration_m_s2=float(col["max_acceleration_m_s2"].max()),
        max_deceleration_m_s2=float(col["max_deceleration_m_s2"].min()),
        zero_acceleration_share=zero / steps, hold_share_at_speed=hold_at_speed / n_at_speed,
        stop_runs=int(runs.size),
        stop_duration_median_s=float(np.median(runs)) if runs.size else float("nan"),
        stop_duration_p90_s=float(np.percentile(runs, 90)) if runs.size else float("nan"),
        stop_duration_max_s=float(runs.max()) if runs.size else float("nan"),
    )


# ---------------------------------------------------------------- figures

def _cdf(x):
    x = np.sort(np.asarray(x, float))
    return x, np.arange(1, x.size + 1) / x.size


def plot_speed(ref, r100, kinds, ks, path):
    vr, _ = pooled(ref)
    vg, _ = pooled(r100)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 4.8))
    bins = np.arange(0.0, 152.5 + 1e-9, 2.5)
    for v, colour, label in ((vr, REF_COLOUR, f"reference DB ({len(ref)} cycles, {vr.size} samples)"),
                             (vg, R100_COLOUR, f"random100 ({len(r100)} cycles, {vg.size} samples)")):
        ax0.hist(v, bins=bins, density=True, histtype="step", lw=1.6, color=colour, label=label)
    ax0.set_yscale("log")
    ax0.set_xlabel("speed, km/h (2.5 km/h bins; the first bin holds the standstill samples)")
    ax0.set_ylabel("density, 1/(km/h)")
    ax0.set_title("Pooled speed samples")
    ax0.set_xlim(0, 152.5)
    ax0.legend(fontsize=8)
    for v, colour, label, lw in ((vr, REF_COLOUR, "reference DB", 2.0), (vg, R100_COLOUR, "random100", 2.0)):
        x, f = _cdf(v)
        ax1.plot(x, f, color=colour, lw=lw, label=label)
    for kind in KINDS:
        sub = [c for c in r100 if kinds[c.name] == kind]
        x, f = _cdf(pooled(sub)[0])
        ax1.plot(x, f, color=KIND_COLOURS[kind], lw=1, ls="--", label=f"random100 {kind} ({len(sub)})")
    ax1.set_xlabel("speed, km/h")
    ax1.set_ylabel("cumulative share of samples")
    ax1.set_xlim(0, 152.5)
    ax1.set_ylim(0, 1)
    ax1.grid(alpha=0.3)
    ax1.set_title(f"CDF; KS distance random100 vs reference: {ks['ks_speed']:.4f} (limit {KS_SPEED_MAX})")
    ax1.legend(fontsize=8, loc="lower right")
    save_figure(fig, path)


def plot_acceleration(ref, r100, ks, path):
    _, ar = pooled(ref)
    _, ag = pooled(r100)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 4.8))
    bins = np.arange(-5.05, 5.05 + 1e-9, 0.1)
    for a, colour, label in ((ar, REF_COLOUR, f"reference DB ({ar.size} steps)"),
                             (ag, R100_COLOUR, f"random100 ({ag.size} steps)")):
        ax0.hist(a, bins=bins, density=True, histtype="step", lw=1.6, color=colour, label=label)
    ax0.set_yscale("log")
    ax0.set_xlim(-4.5, 4.5)
    ax0.set_xlabel("acceleration $a_k = (v_{k+1} - v_k)/\\Delta t$, m/s² (0.1 m/s² bins centred on 0)")
    ax0.set_ylabel("density, 1/(m/s²)")
    ax0.set_title("Pooled accelerations (standstill steps included)")
    ax0.legend(fontsize=8)
    for a, colour, label in ((ar, REF_COLOUR, "reference DB"), (ag, R100_COLOUR, "random100")):
        x, f = _cdf(a)
        ax1.plot(x, f, color=colour, lw=1.6, label=label)
    ax1.set_xlim(-3.5, 3.5)
    ax1.set_ylim(0, 1)
    ax1.grid(alpha=0.3)
    ax1.set_xlabel("acceleration, m/s²")
    ax1.set_ylabel("cumulative share of steps")
    ax1.set_title(f"CDF; KS distance: {ks['ks_acceleration']:.4f} (limit {KS_ACCELERATION_MAX})")
    ax1.legend(fontsize=8, loc="lower right")
    save_figure(fig, path)


def plot_stops(ref, r100, kinds, criteria, path):
    rr = np.concatenate([interior_stop_runs(c) for c in ref])
    rg = np.concatenate([interior_stop_runs(c) for c in r100])
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 4.8))
    top = max(rr.max(), rg.max())
    bins = np.arange(0.5, np.ceil(top / 5.0) * 5.0 + 5.0, 5.0)
    for x, colour, label in ((rr, REF_COLOUR, f"reference DB ({rr.size} stops)"),
                             (rg, R100_COLOUR, f"random100 ({rg.size} stops)")):
        ax0.hist(x, bins=bins, density=True, histtype="step", lw=1.6, color=colour, label=label)
    ax0.set_xlim(0, criteria.max_stop_s + 10)
    ax0.axvline(criteria.max_stop_s, color="0.4", ls=":", label=f"plausibility: max stop {criteria.max_stop_s:g} s")
    ax0.set_xlabel("standstill run length, s (5 s bins)")
    ax0.set_ylabel("density, 1/s")
    ax0.set_title("Stop durations (interior stops: initial and final standstill left out)")
    ax0.legend(fontsize=8)
    for x, colour, label, ls, lw in ((rr, REF_COLOUR, "reference DB", "-", 2.0),
                                     (rg, R100_COLOUR, "random100", "-", 2.0)):
        xs, f = _cdf(x)
        ax1.step(xs, f, where="post", color=colour, ls=ls, lw=lw, label=label)
    for kind in KINDS:
        x = np.concatenate([interior_stop_runs(c) for c in r100 if kinds[c.name] == kind])
        xs, f = _cdf(x)
        ax1.step(xs, f, where="post", color=KIND_COLOURS[kind], ls="--", lw=1, label=f"random100 {kind}")
    ax1.set_xscale("log")
    ax1.set_xlabel("standstill run length, s (log)")
    ax1.set_ylabel("cumulative share of stops")
    ax1.set_ylim(0, 1)
    ax1.grid(alpha=0.3, which="both")
    ax1.set_title("CDF of the interior stop durations")
    ax1.legend(fontsize=8, loc="lower right")
    save_figure(fig, path)


def plot_duration_distance(ref, r100, kinds, path):
    fig, ax = plt.subplots(figsize=(9, 6.5))
    for kind in KINDS:
        sub = [c for c in r100 if kinds[c.name] == kind]
        ax.scatter([c.duration for c in sub], [c.distance / 1e3 for c in sub], s=22, color=KIND_COLOURS[kind],
                   alpha=0.8, label=f"random100 {kind} ({len(sub)})")
    ax.scatter([c.duration for c in ref], [c.distance / 1e3 for c in ref], s=90, marker="*", color=REF_COLOUR,
               zorder=3, label=f"reference DB ({len(ref)})")
    # label offsets (points) where neighbours would overlap; near-duplicates go below
    offsets = {"wltc_class3a": (5, -10), "artemis_motorway130": (5, -10), "tsdc_trip42648_realworld": (-20, 8),
               "japan_10_15": (5, -3), "sc03": (-26, 2), "nycc": (5, -6), "us06": (-30, 2),
               "nedc": (-28, 2), "udds": (5, -7), "la92": (5, 0), "artemis_urban": (5, -8)}
    for c in ref:
        ax.annotate(c.name, (c.duration, c.distance / 1e3), xytext=offsets.get(c.name, (5, 3)),
                    textcoords="offset points", fontsize=7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("duration, s (log)")
    ax.set_ylabel("distance, km (log)")
    ticks = [300, 500, 1000, 2000, 3000]
    ax.set_xticks(ticks, [str(t) for t in ticks])
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    yt = [1, 2, 5, 10, 20, 50, 100]
    ax.set_yticks(yt, [str(t) for t in yt])
    ax.set_xlim(250, 4000)
    ax.set_ylim(1, 100)
    ax.grid(alpha=0.3, which="both")
    ax.set_title("Duration vs distance (kind: top speed ≤ 60 km/h urban, ≤ 100 suburban, above: mixed)")
    ax.legend(fontsize=8, loc="upper left")
    save_figure(fig, path)


def example_cycles(r100, kinds) -> dict:
    """Per kind, the cycle whose duration is nearest the kind's median duration (ties: the first)."""
    out = {}
    for kind in KINDS:
        sub = [c for c in r100 if kinds[c.name] == kind]
        med = np.median([c.duration for c in sub])
        out[kind] = min(sub, key=lambda c: abs(c.duration - med))
    return out


def plot_examples(examples, path):
    fig, axes = plt.subplots(3, 1, figsize=(11, 9), constrained_layout=True)
    for ax, (kind, c) in zip(axes, examples.items()):
        s = hevjax.cycle_statistics(c)
        t = np.arange(c.speed.size) * c.time_step
        ax.plot(t, c.speed * 3.6, color=KIND_COLOURS[kind], lw=1)
        ax.set_xlim(0, t[-1])
        ax.set_ylim(0, max(65.0, s["max_speed_kmh"] * 1.08))
        ax.set_ylabel("speed, km/h")
        ax.grid(alpha=0.3)
        ax.set_title(f"{kind}: {c.name} — {s['duration_s']:.0f} s, {s['distance_km']:.2f} km, "
                     f"mean {s['mean_speed_kmh']:.1f} km/h, max {s['max_speed_kmh']:.1f} km/h, "
                     f"stops {100 * s['stop_share']:.1f} % of the time", fontsize=10)
    axes[-1].set_xlabel("time, s")
    fig.suptitle("Randomly generated cycles of random100 (cf. thesis Figs 1.12-1.14)")
    save_figure(fig, path)


def plot_markov(model, path) -> dict:
    speed = np.asarray(model.speed)
    acc = np.asarray(model.acceleration)
    i = int(np.argmin(np.abs(speed * 3.6 - MARKOV_SPEED_KMH)))
    p = np.asarray(model.transition_matrix())[i]  # [a_k, a_{k+1}]
    count = np.asarray(model.count)[i]
    radius = np.asarray(model.fallback_radius)[i]
    hold = np.asarray(model.hold_probability)[i]
    step = acc[1] - acc[0]
    edges = np.concatenate([[acc[0] - step / 2], 0.5 * (acc[1:] + acc[:-1]), [acc[-1] + step / 2]])
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(14, 6), gridspec_kw=dict(width_ratios=[1.15, 1]))
    floor = 1e-4
    pc = ax0.pcolormesh(edges, edges, np.maximum(p.T, floor), shading="flat", cmap="viridis",
                        norm=mcolors.LogNorm(vmin=floor, vmax=1.0), rasterized=True)
    cb = fig.colorbar(pc, ax=ax0)
    cb.set_label("P(a$_{k+1}$ in cell | v, a$_k$)  (log; below 1e-4 shown as 1e-4)")
    own = radius == 0
    ax0.plot(acc[own], np.full(own.sum(), -3.85), "w|", ms=8, mew=1.5)
    ax0.plot([-4, 4], [-4, 4], color="w", lw=0.6, ls="--")
    ax0.set_xlim(-4.06, 4.06)
    ax0.set_ylim(-4.06, 4.06)
    ax0.set_xlabel("current acceleration a$_k$, m/s²")
    ax0.set_ylabel("next acceleration a$_{k+1}$, m/s²")
    ax0.set_title(f"P(a$_{{k+1}}$ | v = {speed[i] * 3.6:.0f} km/h, a$_k$), hevjax.reference_driver_model()\n"
                  f"white ticks at the bottom: a$_k$ nodes fitted on their own samples "
                  f"({int(own.sum())} of {acc.size}); others pooled", fontsize=10)
    shown = [a for a in (-1.5, -0.75, -0.25, 0.0, 0.25, 0.75, 1.5)]
    cmap = plt.get_cmap("coolwarm")
    for n, a in enumerate(shown):
        j = int(np.argmin(np.abs(acc - a)))
        colour = "k" if a == 0 else cmap(n / (len(shown) - 1))
        ax1.step(acc, p[j], where="mid", color=colour, lw=1.4,
                 label=f"a$_k$ = {acc[j]:+.2f}: n = {count[j]}, r = {radius[j]}, hold {hold[j]:.2f}")
    ax1.set_yscale("log")
    ax1.set_ylim(1e-4, 1.0)
    ax1.set_xlim(-2.5, 2.5)
    ax1.grid(alpha=0.3)
    ax1.set_xlabel("next acceleration a$_{k+1}$, m/s² (0.125 m/s² cells)")
    ax1.set_ylabel("probability of the cell")
    ax1.set_title("Slices (n: own samples at the node; r: fallback radius;\nhold: P(a$_{k+1}$ = 0 exactly))",
                  fontsize=10)
    ax1.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, frameon=False)
    save_figure(fig, path)
    nonzero = count > 0
    return dict(speed_node_kmh=float(speed[i] * 3.6), speed_index=i, samples=int(count.sum()),
                acceleration_nodes_with_samples=int(nonzero.sum()), acceleration_nodes_own_fit=int(own.sum()),
                acceleration_range_with_samples=[float(acc[nonzero].min()), float(acc[nonzero].max())],
                hold_probability_at_zero=float(hold[int(np.argmin(np.abs(acc)))]))


# ---------------------------------------------------------------- printing

def md_table(head, rows, out):
    cells = [[str(h) for h in head]] + [[str(x) for x in r] for r in rows]
    widths = [max(len(r[k]) for r in cells) for k in range(len(head))]
    fmt = lambda r: "| " + " | ".join(x.ljust(w) if k == 0 else x.rjust(w) for k, (x, w) in enumerate(zip(r, widths))) + " |"  # noqa: E731
    print(fmt(cells[0]), file=out)
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|", file=out)
    for r in cells[1:]:
        print(fmt(r), file=out)


# ---------------------------------------------------------------- main

def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs", help="output folder; figures go to OUT/figures (default: docs)")
    parser.add_argument("--json", default=None, metavar="FILE", help="also write the numbers as JSON ('-': stdout)")
    parser.add_argument("--smoke", action="store_true", help="the cheapest path: random100 is not generated again "
                                                             "(its timing reads 0) (tests)")
    args = parser.parse_args(argv)
    out = sys.stderr if args.json == "-" else sys.stdout

    ref = hevjax.reference_cycles()
    r100 = hevjax.load_random100()
    kinds = hevjax.random100_kinds()
    criteria = hevjax.Plausibility()

    # 5. timing first, so that the first call really includes the compilation
    timing = [0.0, 0.0] if args.smoke else []
    regenerated_ok = True
    rounds = [0] if args.smoke else []
    for n in range(0 if args.smoke else 2):
        t0 = time.perf_counter()
        cycles, gen_kinds = hevjax.generate_random100(progress=(lambda r, got, total: rounds.append(r)) if n == 0
                                                      else None)
        timing.append(time.perf_counter() - t0)
        regenerated_ok &= (len(cycles) == len(r100)
                           and all(a.name == b.name and np.array_equal(a.speed, b.speed) for a, b in zip(cycles, r100))
                           and gen_kinds == [kinds[c.name] for c in r100])

    # 1. KS distances
    ks = hevjax.compare_to_reference(r100, ref)
    ks_ok = dict(acceleration=ks["ks_acceleration"] <= KS_ACCELERATION_MAX, speed=ks["ks_speed"] <= KS_SPEED_MAX)

    # 2. statistics
    sets = {"reference DB": ref, "random100": r100}
    for kind in KINDS:
        sets[f"random100 {kind}"] = [c for c in r100 if kinds[c.name] == kind]
    stats = {name: set_statistics(cs) for name, cs in sets.items()}

    # 4. driver model
    model = hevjax.reference_driver_model()
    summary = hevjax.describe_driver_model(model)

    # 3. figures
    figures = os.path.join(args.out, "figures")
    plot_speed(ref, r100, kinds, ks, os.path.join(figures, "cycles_speed_distribution.png"))
    plot_acceleration(ref, r100, ks, os.path.join(figures, "cycles_acceleration_distribution.png"))
    plot_stops(ref, r100, kinds, criteria, os.path.join(figures, "cycles_stop_durations.png"))
    plot_duration_distance(ref, r100, kinds, os.path.join(figures, "cycles_duration_distance.png"))
    examples = example_cycles(r100, kinds)
    plot_examples(examples, os.path.join(figures, "cycles_examples.png"))
    markov40 = plot_markov(model, os.path.join(figures, "cycles_markov_40kmh.png"))

    # ---- stdout
    print(f"random100 ({len(r100)} cycles, seed {hevjax.RANDOM100_SEED}, mix {hevjax.RANDOM100_MIX}) "
          f"vs the reference database ({len(ref)} shipped cycles)\n", file=out)
    print("KS distance of the pooled samples (hevjax.compare_to_reference)", file=out)
    md_table(["quantity", "KS distance", "limit", "verdict"],
             [["acceleration", f"{ks['ks_acceleration']:.4f}", f"{KS_ACCELERATION_MAX:.2f}",
               "pass" if ks_ok["acceleration"] else "FAIL"],
              ["speed", f"{ks['ks_speed']:.4f}", f"{KS_SPEED_MAX:.2f}", "pass" if ks_ok["speed"] else "FAIL"]], out)

    print("\nReference database (hevjax.reference_cycles(); class: the top-speed rule of hevjax.classify)", file=out)
    ref_rows = []
    for c in ref:
        st = hevjax.cycle_statistics(c)
        ref_rows.append([c.name, f"{st['duration_s']:.0f}", f"{st['distance_km']:.3f}", f"{st['mean_speed_kmh']:.1f}",
                         f"{st['max_speed_kmh']:.1f}", f"{st['stop_share']:.3f}", st["stops"],
                         f"{st['rpa_m_s2']:.3f}", hevjax.classify(c)])
    md_table(["cycle", "s", "km", "mean km/h", "max km/h", "stop share", "stops", "RPA m/s²", "class"], ref_rows, out)

    print("\nCycle statistics (hevjax.cycle_statistics; 'mean' = mean over the cycles of the set, "
          "'pooled' = total over the set)", file=out)
    md_table(["set", "cycles", "duration mean s", "min s", "max s", "distance mean km", "min km", "max km",
              "total km"],
             [[n, s["n_cycles"], f"{s['duration_mean_s']:.0f}", f"{s['duration_min_s']:.0f}",
               f"{s['duration_max_s']:.0f}", f"{s['distance_mean_km']:.2f}", f"{s['distance_min_km']:.2f}",
               f"{s['distance_max_km']:.2f}", f"{s['distance_total_km']:.1f}"] for n, s in stats.items()], out)
    print(file=out)
    md_table(["set", "mean speed km/h (mean)", "(pooled)", "max speed km/h (mean)", "(max)", "stop share (mean)",
              "(pooled)", "RPA m/s² (mean)", "(pooled)", "max a m/s²", "min a m/s²"],
             [[n, f"{s['mean_speed_kmh_mean']:.1f}", f"{s['mean_speed_kmh_pooled']:.1f}",
               f"{s['max_speed_kmh_mean']:.1f}", f"{s['max_speed_kmh_max']:.1f}", f"{s['stop_share_mean']:.3f}",
               f"{s['stop_share_pooled']:.3f}", f"{s['rpa_m_s2_mean']:.3f}", f"{s['rpa_m_s2_pooled']:.3f}",
               f"{s['max_acceleration_m_s2']:.2f}", f"{s['max_deceleration_m_s2']:.2f}"]
              for n, s in stats.items()], out)
    print("\nExact holds: share of the steps with a_k = 0 exactly (all steps, standstill included; and among the "
          "steps at speed, v_k > 0 and v_k+1 > 0)", file=out)
    md_table(["set", "a = 0, all steps", "a = 0, steps at speed"],
             [[n, f"{s['zero_acceleration_share']:.3f}", f"{s['hold_share_at_speed']:.3f}"] for n, s in stats.items()],
             out)
    print("\nStops: 'stops/cycle' counts every standstill run (hevjax.cycle_statistics 'stops', initial and "
          "final standstill included);\nthe stop-duration columns use the interior runs only (a run touching "
          "the first or last sample is left out)", file=out)
    md_table(["set", "stops/cycle", "interior stops/cycle", "interior stops", "median s", "p90 s", "max s"],
             [[n, f"{s['stops_per_cycle']:.1f}", f"{s['interior_stops_per_cycle']:.1f}", s["stop_runs"],
               f"{s['stop_duration_median_s']:.0f}", f"{s['stop_duration_p90_s']:.1f}",
               f"{s['stop_duration_max_s']:.0f}"] for n, s in stats.items()], out)

    print("\nDriver model fitted on the reference database (hevjax.describe_driver_model(hevjax.reference_driver_model()))",
          file=out)
    md_table(["quantity", "value"],
             [["speed nodes", f"{summary['speed_nodes']} (0..150 km/h, 5 km/h)"],
              ["acceleration nodes", f"{summary['acceleration_nodes']} (-4..4 m/s², 0.125 m/s²)"],
              ["moving samples", summary["samples"]],
              ["nodes with own fit (radius 0)",
               f"{summary['nodes_with_own_fit']} of {summary['speed_nodes'] * summary['acceleration_nodes']}"],
              ["nodes without any sample", int((np.asarray(model.count) == 0).sum())],
              ["max fallback radius", summary["max_fallback_radius"]],
              ["key-off probability per standstill s", f"{summary['key_off_probability']:.5f}"],
              ["take-off probability per standstill s", f"{summary['take_off_probability']:.5f}"],
              ["launch ln(a) mean (a in m/s²)", f"{summary['launch_log_mean']:.4f}"],
              ["launch ln(a) std", f"{summary['launch_log_std']:.4f}"],
              ["launch median exp(mean), m/s²", f"{np.exp(summary['launch_log_mean']):.3f}"]], out)
    m = markov40
    print(f"\nAt the speed node {m['speed_node_kmh']:.0f} km/h (figure cycles_markov_40kmh.png): {m['samples']} samples, "
          f"a_k nodes with samples {m['acceleration_nodes_with_samples']} "
          f"({m['acceleration_range_with_samples'][0]:+.3f}..{m['acceleration_range_with_samples'][1]:+.3f} m/s²), "
          f"with own fit {m['acceleration_nodes_own_fit']}; P(hold | a_k = 0) = {m['hold_probability_at_zero']:.3f}",
          file=out)

    print(f"\nGeneration time, hevjax.generate_random100() (fit of the driver model + sampling + plausibility "
          f"+ quota), {platform.machine()} CPU x{os.cpu_count()}, jax {jax.__version__}, "
          f"backend {jax.default_backend()}", file=out)
    md_table(["call", "wall s", "limit s", "verdict", "= shipped set bit for bit"],
             [["1st (with compilation)", f"{timing[0]:.2f}", "", "", ""],
              ["2nd (after compilation)", f"{timing[1]:.2f}", f"{GENERATION_MAX_S:.0f}",
               "pass" if timing[1] < GENERATION_MAX_S else "FAIL", "yes" if regenerated_ok else "NO"]], out)

    print(f"({rounds[-1]} rounds of 256 candidate traces of at most 3600 samples each were needed; "
          "cf. docs/performance.md)", file=out)

    print("\nExample cycles (per kind, the cycle whose duration is nearest the kind's median): "
          + ", ".join(f"{k} {c.name}" for k, c in examples.items()), file=out)
    print(f"\nfigures written to {figures}/: cycles_speed_distribution.png, cycles_acceleration_distribution.png, "
          "cycles_stop_durations.png, cycles_duration_distance.png, cycles_examples.png, cycles_markov_40kmh.png",
          file=out)

    if args.json:
        save_json(args.json, dict(
            ks=ks, ks_limits=dict(acceleration=KS_ACCELERATION_MAX, speed=KS_SPEED_MAX), ks_pass=ks_ok,
            statistics=stats, stop_duration_runs="interior: initial and final standstill runs excluded",
            driver_model=summary, markov_40kmh=markov40,
            plausibility=dataclasses.asdict(criteria),
            mix=hevjax.RANDOM100_MIX, seed=hevjax.RANDOM100_SEED,
            generation_s=dict(first_with_compilation=timing[0], after_compilation=timing[1], rounds=rounds[-1],
                              limit=GENERATION_MAX_S, regenerated_bit_for_bit=regenerated_ok,
                              backend=jax.default_backend(), cpu_count=os.cpu_count()),
            examples={k: c.name for k, c in examples.items()},
            reference_cycles={c.name: dict(hevjax.cycle_statistics(c), kind=hevjax.classify(c)) for c in ref}))
    ok = all(ks_ok.values()) and timing[1] < GENERATION_MAX_S and regenerated_ok
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
