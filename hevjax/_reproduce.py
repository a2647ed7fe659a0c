"""``hevjax reproduce``: the study end to end on random100 (thesis chapters 3 and 4).

Every calibration is recomputed here with the study's rules (never copied from the
thesis): SDP's alpha (smallest meeting the SOC constraints) and beta (smallest
meeting 2 events per minute); ECMS's k_p (smallest meeting the SOC constraints with
psi = 0.0005) and psi per cycle (matched to SDP's event count); with a 20 s minimum
dwell time, beta and psi re-chosen for the lowest fuel and k_p re-checked against
the SOC constraints. Writes ``table_*.json`` (a ``rows`` list) and ``table_*.md`` for
Tables 3.1, 3.2 and 4.1-4.6, the figures as PNGs, and ``calibration.json``.

Phases that do not depend on each other run two at a time in threads (the baselines and
ECMS's k_p x psi grid beside SDP's sweeps; ECMS's psi matching and dwell sweeps beside SDP's;
the eight runs of Tables 4.3-4.6 and the figures' trajectories), so that one compiles while the
other computes; every result is that of the phases run one after the other (the same bytes).
"""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from ._generate import KINDS
from ._io import save_figure, write_atomic, write_json
from ._metrics import DWELL_BIN_EDGES_S
from ._study import gain_pct

SDP_ALPHAS = (1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 40.0, 50.0)
SDP_ALPHA_BETA = 0.001
BETAS = (0.0, 5e-5, 1e-4, 2.5e-4, 5e-4, 7.5e-4, 1e-3)
ECMS_KPS = (0.3, 1.0, 2.0, 3.0, 4.0, 5.0)
ECMS_KPS_FINE = (5.5, 6.0, 7.0, 8.0, 10.0, 15.0)
ECMS_PSI_CAL = 5e-4
DWELL_BETAS = (0.0, 1e-4, 5e-4, 1e-3, 1e-2)
DWELL_TIMES = (10.0, 20.0)
EVENT_LIMIT = 2.0


def _row(name, r, thermal=None):
    """A table row of result ``r``; ``thermal``: the pure-thermal result the gains are taken against."""
    corr, mean = "fuel_l_per_100km_corrected", "fuel_l_per_100km_corrected_cycle_mean"
    gain = None if thermal is None else gain_pct(r[corr], thermal[corr])
    gain_mean = None if thermal is None else gain_pct(r[mean], thermal[mean])
    return dict(strategy=name, fuel_l_per_100km=r[corr], fuel_l_per_100km_cycle_mean=r[mean],
                fuel_l_per_100km_raw=r["fuel_l_per_100km"], engine_events_per_min=r["engine_events_per_min"],
                final_soc_pct=100 * r["final_soc_mean"], final_soc_min_pct=100 * r["final_soc_min"],
                soc_min_pct=100 * r["soc_min"], soc_max_pct=100 * r["soc_max"], gain_vs_thermal_pct=gain,
                gain_vs_thermal_pct_cycle_mean=gain_mean,
                short_dwell_share_pct=100 * r["short_dwell_share"], rule_counts=r.get("rule_counts", {}))


def _markdown(title, rows, columns):
    head = "| " + " | ".join(c for c, _ in columns) + " |"
    sep = "|" + "---|" * len(columns)
    lines = [f"# {title}", "", head, sep]
    for r in rows:
        cells = []
        for _, key in columns:
            v = r.get(key)
            cells.append("-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v)))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


MAIN_COLUMNS = [("strategy", "strategy"), ("fuel l/100km (SOC-corrected, total/total)", "fuel_l_per_100km"),
                ("fuel l/100km (SOC-corrected, mean of cycles)", "fuel_l_per_100km_cycle_mean"),
                ("fuel l/100km (raw, total/total)", "fuel_l_per_100km_raw"),
                ("engine events/min", "engine_events_per_min"), ("final SOC %", "final_soc_pct"),
                ("gain vs thermal % (total/total)", "gain_vs_thermal_pct"),
                ("gain vs thermal % (mean of cycles)", "gain_vs_thermal_pct_cycle_mean")]


def sweep_panels(rows, xkey, xlabel, title, path, logx=False) -> None:
    """A sweep's three panels (thesis Figs. 3.3, 3.8, 3.13): SOC-corrected fuel, engine events per
    minute and final SOC (mean, min) against ``row[xkey]``; PNG to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(12, 3.4))
    x = [r[xkey] for r in rows]
    ax[0].plot(x, [r["fuel_l_per_100km_corrected"] for r in rows], "o-")
    ax[0].set(xlabel=xlabel, ylabel="fuel, l/100 km (SOC-corrected)")
    ax[1].plot(x, [r["engine_events_per_min"] for r in rows], "o-")
    ax[1].set(xlabel=xlabel, ylabel="engine events per minute")
    ax[2].plot(x, [100 * r["final_soc_mean"] for r in rows], "o-", label="mean")
    ax[2].plot(x, [100 * r["final_soc_min"] for r in rows], "s--", label="min")
    ax[2].set(xlabel=xlabel, ylabel="final SOC, %")
    ax[2].legend()
    for a in ax:
        a.grid(alpha=0.3)
        if logx:
            a.set_xscale("symlog", linthresh=5e-5)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)


def reproduce(out_dir, *, progress=print) -> dict:
    """Run the study; returns the tables (also written under ``out_dir``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._config import load_strategy_config
    from ._cycles import load_random100
    from ._driveability import with_driveability
    from ._generate import reference_driver_model
    from ._derived import cached_ecms_factor
    from ._optimal import ECMS, match_psi
    from ._params import load_vehicle
    from ._programs import clear_memory
    from ._sdp import SDP, sdp_grid, sdp_solve
    from ._control import Thermal
    from ._cycles import batch_cycles
    from ._simulate import simulate, simulate_per_cycle, stack_controllers
    from ._study import _sweep_summaries, build_strategy, calibrate_ecms, run_strategy

    t_start = time.perf_counter()
    os.makedirs(os.path.join(out_dir, "figures"), exist_ok=True)
    fig_dir = os.path.join(out_dir, "figures")

    def log(msg, new_phase=True):
        if progress is not None:
            progress(f"[{time.perf_counter() - t_start:6.0f} s] {msg}")

    def release():
        # compiled programs pile up over the phases (hundreds of executables, each memory-mapped):
        # release them between phases, where no job runs (the maps of a batch share their program)
        jax.clear_caches()
        clear_memory()

    # independent phases run in two threads, so that one compiles while the other computes (2 cores);
    # each phase's results are those of running it alone
    pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="hevjax-reproduce")

    def result(job):
        try:
            return job.result()
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)  # the other jobs are not waited for
            raise

    params = load_vehicle()
    cycles = load_random100()
    model = reference_driver_model()
    spec = load_strategy_config()
    grid = sdp_grid(params, n_soc=spec.sdp.soc_points, speed_step=spec.sdp.speed_step,
                    acceleration_step=spec.sdp.acceleration_step, acceleration_limit=spec.sdp.acceleration_limit)
    n_t = spec.sdp.torques

    # --- baselines ------------------------------------------------------------------------------
    def baselines():
        log("pure thermal and PMP ...")
        out = {}
        for name in ("thermal", "pmp"):
            ctrl, per_cycle, info = build_strategy(name, params, cycles)
            out[name] = run_strategy(params, ctrl, cycles, name=name, per_cycle=per_cycle, info=info)
        return out

    # --- ECMS calibration (3.2.2): what needs nothing from SDP ---------------------------------
    def ecms_calibration():
        log("ECMS: k_p x psi grid ...")
        s0 = cached_ecms_factor(params)[0]
        psis = sorted(set(BETAS) | {ECMS_PSI_CAL})
        ecms_grid = calibrate_ecms(params, cycles, ECMS_KPS, psis, s0=s0)
        table = {(r["kp"], r["psi_kg_per_event"]): r for r in ecms_grid}
        ok = [k for k in ECMS_KPS
              if table[(k, ECMS_PSI_CAL)]["soc_window_ok"] and table[(k, ECMS_PSI_CAL)]["final_soc_ok"]]
        if not ok:
            fine = calibrate_ecms(params, cycles, ECMS_KPS_FINE, (ECMS_PSI_CAL,), s0=s0)
            ok = [r["kp"] for r in fine if r["soc_window_ok"] and r["final_soc_ok"]]
        kp = min(ok) if ok else max(ECMS_KPS_FINE)
        log(f"ECMS: s0 = {s0:.4f}, k_p = {kp:g}; psi matched to 2 events/min for each k_p (Fig. 3.14) ...")
        if kp not in ECMS_KPS:
            for r in calibrate_ecms(params, cycles, (kp,), psis, s0=s0):
                table[(kp, r["psi_kg_per_event"])] = r
        matched_kp = []
        for k in ECMS_KPS:  # Figure 3.14: psi matched per cycle to 2 events/min
            tgt = np.round(2.0 * np.array([c.duration for c in cycles]) / 60.0)
            mk = match_psi(params, cycles, tgt, s0=s0, kp=k, grid_points=8, iterations=10)
            ck = ECMS(s0=jnp.full(len(cycles), s0), kp=jnp.full(len(cycles), k), psi=jnp.asarray(mk["psi"]))
            rk = run_strategy(params, ck, cycles, name="ecms", per_cycle=True)
            matched_kp.append(dict(kp=k, fuel=rk["fuel_l_per_100km_corrected"], final_soc=rk["final_soc_mean"],
                                   matched=int(mk["matched"].sum()), reachable=int(mk["reachable"].sum())))
        return s0, psis, table, kp, matched_kp

    baseline_job = pool.submit(baselines)
    ecms_job = pool.submit(ecms_calibration)

    # --- SDP calibration (3.2.1) ---------------------------------------------------------------
    maps = {}

    def solve(pairs, label):
        todo = [p for p in pairs if p not in maps]
        if todo:
            t = time.perf_counter()
            ms, _ = sdp_solve(params, model, grid, alpha=[a for a, _ in todo], beta=[b for _, b in todo], n_torques=n_t,
                              progress=lambda i, n: log(f"  {label}: map {i}/{n}", new_phase=False))
            maps.update(dict(zip(todo, ms)))
            log(f"  {label}: {len(todo)} maps in {time.perf_counter() - t:.0f} s, results "
                f"{sorted({int(m.result) for m in ms})} (0 = converged)")
        return [maps[p] for p in pairs]

    def sdp_runs(pairs, rules=None, label="sdp"):
        ms = solve(pairs, label)
        ctrls = stack_controllers([SDP(map=m) if rules is None else with_driveability(SDP(map=m), rules) for m in ms])
        infos = [dict(alpha=a, beta=b, map_result=int(m.result), map_iterations=int(m.iterations))
                 for (a, b), m in zip(pairs, ms)]
        return _sweep_summaries(params, cycles, ctrls, infos, "sdp", (-0.05, 0.05), 1200, None)

    log("SDP: alpha sweep ...")  # here, beside the two jobs above
    alpha_rows = sdp_runs([(a, SDP_ALPHA_BETA) for a in SDP_ALPHAS], label="alpha sweep")
    ok = [r["alpha"] for r in alpha_rows if r["soc_window_ok"] and r["final_soc_ok"]]
    alpha = min(ok) if ok else max(SDP_ALPHAS)
    log(f"SDP: alpha = {alpha:g}; beta sweep ...")
    beta_rows = sdp_runs([(alpha, b) for b in BETAS], label="beta sweep")
    ok = [r["beta"] for r in beta_rows if r["engine_events_per_min"] <= EVENT_LIMIT]
    beta = min(ok) if ok else max(BETAS)
    sdp_free, sdp_cal = beta_rows[BETAS.index(0.0)], beta_rows[BETAS.index(beta)]
    log(f"SDP: beta = {beta:g}")

    res = result(baseline_job)
    thermal = res["thermal"]
    s0, psis, table, kp, matched_kp = result(ecms_job)
    release()

    # --- ECMS after SDP: psi matched to SDP's events per cycle (3.2.2), then the minimum dwell time
    # (4.1.3-4.1.4), in a job beside SDP's dwell sweeps ----------------------------------------
    base_rules = dataclasses.replace(spec.driveability, minimum_dwell=False, noise=False, high_speed=False,
                                     deceleration=False)
    rules20 = dataclasses.replace(base_rules, minimum_dwell=True, minimum_dwell_s=20.0)

    def ecms_runs(k, psis_, rules):
        ctrls = stack_controllers([with_driveability(ECMS(s0=jnp.asarray(s0), kp=jnp.asarray(k), psi=jnp.asarray(q)),
                                                     rules) for q in psis_])
        return _sweep_summaries(params, cycles, ctrls, [dict(kp=k, psi=q) for q in psis_], "ecms", (-0.05, 0.05),
                                1200, None)

    def ecms_after_sdp():
        log(f"ECMS: k_p = {kp:g}; psi matched to SDP's events per cycle ...")
        target = np.array([sdp_cal["per_cycle"][c.name]["engine_events"] for c in cycles], float)
        m = match_psi(params, cycles, target, s0=s0, kp=kp)
        ecms_ctrl = ECMS(s0=jnp.full(len(cycles), s0), kp=jnp.full(len(cycles), kp), psi=jnp.asarray(m["psi"]))
        ecms_cal = run_strategy(params, ecms_ctrl, cycles, name="ecms", per_cycle=True)
        log("minimum dwell time: ECMS (k_p re-checked against the SOC constraints) ...")
        kp_dwell = None
        for k in sorted({kp, *ECMS_KPS_FINE, 20.0, 30.0}):
            if k < kp:
                continue
            rows = ecms_runs(k, (1e-3,), rules20)
            if rows[0]["soc_window_ok"] and rows[0]["final_soc_ok"]:
                kp_dwell = k
                break
        kp_dwell = kp if kp_dwell is None else kp_dwell
        ecms_by_dwell = {0.0: ecms_runs(kp_dwell, DWELL_BETAS, base_rules)}
        for d in DWELL_TIMES:
            ecms_by_dwell[d] = ecms_runs(kp_dwell, DWELL_BETAS, dataclasses.replace(rules20, minimum_dwell_s=d))
        return m, ecms_cal, kp_dwell, ecms_by_dwell

    ecms_dwell_job = pool.submit(ecms_after_sdp)
    log("minimum dwell time: SDP ...")
    sdp_by_dwell = {0.0: sdp_runs([(alpha, b) for b in DWELL_BETAS], label="dwell betas")}
    for d in DWELL_TIMES:
        rules = dataclasses.replace(base_rules, minimum_dwell=True, minimum_dwell_s=d)
        sdp_by_dwell[d] = sdp_runs([(alpha, b) for b in DWELL_BETAS], rules)
    m, ecms_cal, kp_dwell, ecms_by_dwell = result(ecms_dwell_job)
    release()
    ecms_free = table[(kp, 0.0)]
    dwell_fuel = {"sdp": {d: [r["fuel_l_per_100km_corrected"] for r in rows] for d, rows in sdp_by_dwell.items()},
                  "ecms": {d: [r["fuel_l_per_100km_corrected"] for r in rows] for d, rows in ecms_by_dwell.items()}}

    log("tables 3.1, 3.2, 4.1, 4.2 ...")

    tables = {}
    t31 = [_row("pure thermal", res["thermal"], thermal), _row("PMP", res["pmp"], thermal),
           _row("SDP unconstrained", sdp_free, thermal), _row("SDP", sdp_cal, thermal),
           _row("ECMS unconstrained", ecms_free, thermal), _row("ECMS", ecms_cal, thermal)]
    tables["3_1"] = ("Table 3.1: fuel on random100 (limit of 2 events/min)", t31, MAIN_COLUMNS)
    kind_rows, kind_cols = [], [("strategy", "strategy")]
    for kind in KINDS:
        kind_cols += [(f"{kind}: cycles", f"{kind}_n"), (f"{kind}: gain % (total/total)", f"{kind}_gain"),
                      (f"{kind}: gain % (mean of cycles)", f"{kind}_gain_mean")]
    for name, r in (("PMP", res["pmp"]), ("SDP unconstrained", sdp_free), ("SDP", sdp_cal),
                    ("ECMS unconstrained", ecms_free), ("ECMS", ecms_cal)):
        row = dict(strategy=name)
        for kind in KINDS:
            k, b = r["by_kind"].get(kind), thermal["by_kind"].get(kind)
            if k and b:
                corr, mean = "fuel_l_per_100km_corrected", "fuel_l_per_100km_corrected_cycle_mean"
                row.update({f"{kind}_n": k["n_cycles"], f"{kind}_gain": gain_pct(k[corr], b[corr]),
                            f"{kind}_gain_mean": gain_pct(k[mean], b[mean])})
        kind_rows.append(row)
    tables["3_1_kinds"] = ("Table 3.1 by cycle kind: gain vs pure thermal (SOC-corrected)", kind_rows, kind_cols)
    t32 = []
    for name, r in (("pure thermal", res["thermal"]), ("PMP", res["pmp"]), ("SDP", sdp_cal), ("ECMS", ecms_cal)):
        pct = lambda x: None if x is None else 100 * x  # noqa: E731
        t32.append(dict(strategy=name, eta_direct_pct=pct(r.get("eta_direct")), eta_indirect_pct=pct(r.get("eta_indirect")),
                        z_direct_pct=pct(r.get("z_direct")), eta_powertrain_pct=pct(r.get("eta_powertrain"))))
    tables["3_2"] = ("Table 3.2: pathway efficiencies (%)", t32,
                     [("strategy", "strategy"), ("eta_direct %", "eta_direct_pct"), ("eta_indirect %", "eta_indirect_pct"),
                      ("Z_direct %", "z_direct_pct"), ("eta_powertrain %", "eta_powertrain_pct")])
    dwell_cols = [("strategy", "strategy"), ("beta or psi", "beta"), ("engine events/min", "engine_events_per_min"),
                  ("dwell times < 20 s", "short_dwell_times"), ("share of dwell times < 20 s %", "short_dwell_share_pct")]
    t41 = [dict(strategy="SDP", beta=b, engine_events_per_min=r["engine_events_per_min"],
                short_dwell_times=r["short_dwell_times"], short_dwell_share_pct=100 * r["short_dwell_share"])
           for b, r in zip(BETAS, beta_rows) if b in (0.0, 5e-4, 1e-3)]
    t42 = [dict(strategy="ECMS", beta=q, engine_events_per_min=table[(kp, q)]["engine_events_per_min"],
                short_dwell_times=table[(kp, q)]["short_dwell_times"],
                short_dwell_share_pct=100 * table[(kp, q)]["short_dwell_share"]) for q in (0.0, 5e-4, 1e-3)]
    tables["4_1"] = ("Table 4.1: dwell times, SDP", t41, dwell_cols)
    tables["4_2"] = ("Table 4.2: dwell times, ECMS", t42, dwell_cols)

    beta_dwell = DWELL_BETAS[int(np.argmin(dwell_fuel["sdp"][20.0]))]
    psi_dwell = DWELL_BETAS[int(np.argmin(dwell_fuel["ecms"][20.0]))]
    log(f"with 20 s dwell: SDP beta = {beta_dwell:g}; ECMS k_p = {kp_dwell:g}, psi = {psi_dwell:g}")

    # --- Tables 4.3-4.6: the rules added one by one ---------------------------------------------
    steps = [("4_3", "minimum dwell time of 20 s", dict(minimum_dwell=True)),
             ("4_4", "+ noise rules", dict(minimum_dwell=True, noise=True)),
             ("4_5", "+ high-speed rule", dict(minimum_dwell=True, noise=True, high_speed=True)),
             ("4_6", "+ deceleration rule", dict(minimum_dwell=True, noise=True, high_speed=True, deceleration=True))]
    # eight independent runs (SDP and ECMS under each set of rules) and the figures' trajectories,
    # two at a time
    log("tables 4.3-4.6 (" + "; ".join(title for _, title, _ in steps) + ") and the figures' trajectories ...")
    rule_jobs = {}
    for key, title, switches in steps:
        rules = dataclasses.replace(base_rules, minimum_dwell_s=20.0, **switches)
        rule_jobs[key] = (pool.submit(lambda r=rules: sdp_runs([(alpha, beta_dwell)], r)[0]),
                          pool.submit(lambda r=rules: ecms_runs(kp_dwell, (psi_dwell,), r)[0]))
    one = [cycles[int(np.argmax([c.duration for c in cycles]))]]
    batch = batch_cycles(one)
    sdp_map = maps[(alpha, beta)]
    one_jobs = {}
    for name, ctrl, per in (("PMP", build_strategy("pmp", params, one)[0], True), ("SDP", SDP(map=sdp_map), False),
                            ("ECMS", ECMS(s0=jnp.asarray(s0), kp=jnp.asarray(kp),
                                          psi=jnp.asarray(float(np.median(m["psi"])))), False),
                            ("thermal", Thermal(), False)):
        one_jobs[name] = pool.submit(lambda c=ctrl, p=per: (simulate_per_cycle if p else simulate)(
            params, c, batch, trajectory=True).trajectory)
    all_batch = batch_cycles(cycles)
    rules_d = dataclasses.replace(base_rules, minimum_dwell=True, minimum_dwell_s=20.0)
    rules_n = dataclasses.replace(rules_d, noise=True)
    noise_jobs = []
    for label, base in (("SDP", SDP(map=maps[(alpha, beta_dwell)] if (alpha, beta_dwell) in maps else sdp_map)),
                        ("ECMS", ECMS(s0=jnp.asarray(s0), kp=jnp.asarray(kp_dwell), psi=jnp.asarray(psi_dwell)))):
        for rules in (rules_d, rules_n):
            noise_jobs.append((label, rules, pool.submit(
                lambda c=with_driveability(base, rules): simulate(params, c, all_batch, trajectory=True).trajectory)))
    rule_results = {}
    for key, title, switches in steps:
        r_sdp, r_ecms = (result(job) for job in rule_jobs[key])
        rule_results[key] = (r_sdp, r_ecms)
        rows = [_row("pure thermal", res["thermal"], thermal), _row("PMP", res["pmp"], thermal),
                _row("SDP", r_sdp, thermal), _row("ECMS", r_ecms, thermal)]
        tables[key] = (f"Table {key.replace('_', '.')}: {title} (SDP beta {beta_dwell:g}; ECMS k_p {kp_dwell:g}, "
                       f"psi {psi_dwell:g})", rows, MAIN_COLUMNS + [("dwell times < 20 s %", "short_dwell_share_pct")])

    # --- write the tables -----------------------------------------------------------------------
    for key, (title, rows, cols) in tables.items():
        write_json(os.path.join(out_dir, f"table_{key}.json"), dict(title=title, rows=rows))
        write_atomic(os.path.join(out_dir, f"table_{key}.md"), _markdown(title, rows, cols))
    calibration = dict(sdp_alpha=alpha, sdp_beta=beta, ecms_s0=s0, ecms_kp=kp, ecms_psi_matched=m["psi"].tolist(),
                       ecms_psi_jumps=int(m["jump"].sum()), ecms_psi_matched_within_one=int(m["matched"].sum()),
                       dwell_sdp_beta=beta_dwell, dwell_ecms_kp=kp_dwell, dwell_ecms_psi=psi_dwell,
                       sdp_alpha_sweep=[{k: r[k] for k in ("alpha", "beta", "fuel_l_per_100km_corrected",
                                                           "engine_events_per_min", "final_soc_mean", "final_soc_min",
                                                           "soc_min", "soc_max")} for r in alpha_rows],
                       sdp_beta_sweep=[{k: r[k] for k in ("alpha", "beta", "fuel_l_per_100km_corrected",
                                                          "engine_events_per_min", "final_soc_mean", "final_soc_min")}
                                       for r in beta_rows],
                       ecms_matched_by_kp=matched_kp, dwell_fuel={s: {str(d): v for d, v in f.items()}
                                                                  for s, f in dwell_fuel.items()})
    write_json(os.path.join(out_dir, "calibration.json"), calibration)

    # --- figures --------------------------------------------------------------------------------
    log("figures ...")

    def three(rows, xkey, xlabel, title, name, logx=False):
        sweep_panels(rows, xkey, xlabel, title, os.path.join(fig_dir, name), logx=logx)

    three(alpha_rows, "alpha", "alpha, kg", f"SDP, beta = {SDP_ALPHA_BETA:g} (Fig. 3.3)", "fig_3_3.png")
    three(beta_rows, "beta", "beta, kg per event", f"SDP, alpha = {alpha:g} (Fig. 3.8)", "fig_3_8.png", logx=True)
    fig, ax = plt.subplots(figsize=(5, 3.6))
    ax.plot([r["engine_events_per_min"] for r in beta_rows], [r["fuel_l_per_100km_corrected"] for r in beta_rows], "o-")
    ax.set(xlabel="engine events per minute", ylabel="fuel, l/100 km (SOC-corrected)", title="SDP (Fig. 3.9)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, os.path.join(fig_dir, "fig_3_9.png"))
    plt.close(fig)
    kp_rows = [dict(table[(k, ECMS_PSI_CAL)], kp=k) for k in ECMS_KPS]
    three(kp_rows, "kp", "k_p", f"ECMS, psi = {ECMS_PSI_CAL:g} (Fig. 3.13)", "fig_3_13.png")
    fig, ax = plt.subplots(1, 2, figsize=(8.5, 3.4))
    ax[0].plot([r["kp"] for r in matched_kp], [r["fuel"] for r in matched_kp], "o-")
    ax[0].set(xlabel="k_p", ylabel="fuel, l/100 km (SOC-corrected)")
    ax[1].plot([r["kp"] for r in matched_kp], [100 * r["final_soc"] for r in matched_kp], "o-")
    ax[1].set(xlabel="k_p", ylabel="mean final SOC, %")
    fig.suptitle("ECMS, psi matched per cycle to 2 events/min (Fig. 3.14)")
    fig.tight_layout()
    save_figure(fig, os.path.join(fig_dir, "fig_3_14.png"))
    plt.close(fig)
    psi_rows = [dict(table[(1.0, q)], psi=q) for q in psis]
    three(psi_rows, "psi", "psi, kg per event", "ECMS, k_p = 1 (Fig. 3.16)", "fig_3_16.png", logx=True)

    # engine operating points and torque traces on one cycle (Figs. 3.18, 3.20, 4.15)
    trajs = {name: result(job) for name, job in one_jobs.items()}
    rpm = 60 / (2 * np.pi)
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6), sharey=True)
    for a, name in zip(ax, ("PMP", "SDP", "ECMS")):
        t = trajs[name]
        on = np.asarray(t.engine_on[0]) & (np.asarray(t.engine_torque[0]) > 0)
        a.scatter(np.asarray(t.engine_speed[0])[on] * rpm, np.asarray(t.engine_torque[0])[on], s=4)
        a.set(title=name, xlabel="engine speed, rpm")
        a.grid(alpha=0.3)
    ax[0].set_ylabel("engine torque, N m")
    fig.suptitle(f"Engine operating points on {one[0].name} (Fig. 3.18)")
    fig.tight_layout()
    save_figure(fig, os.path.join(fig_dir, "fig_3_18.png"))
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(10, 3.6))
    k0, k1 = 200, 500
    ax.plot(np.asarray(trajs["SDP"].engine_torque[0])[k0:k1], label="SDP engine torque")
    ax.plot(np.asarray(trajs["ECMS"].engine_torque[0])[k0:k1], label="ECMS engine torque")
    ax.plot(np.asarray(trajs["thermal"].engine_torque[0])[k0:k1], "k:", label="engine torque, thermal powertrain")
    ax.set(xlabel=f"time from {k0} s, s", ylabel="N m", title="Engine torque, SDP and ECMS (Fig. 3.20)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, os.path.join(fig_dir, "fig_3_20.png"))
    plt.close(fig)
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for a, name in zip(ax, ("SDP", "ECMS")):
        for who, colour in ((name, "C0"), ("thermal", "C3")):
            t = trajs[who]
            on = np.asarray(t.engine_on[0]) & (np.asarray(t.engine_torque[0]) > 0)
            a.scatter(np.asarray(t.engine_speed[0])[on] * rpm, np.asarray(t.engine_torque[0])[on], s=4, c=colour,
                      label="hybrid" if who == name else "thermal powertrain")
        a.set(title=name, xlabel="engine speed, rpm")
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    ax[0].set_ylabel("engine torque, N m")
    fig.suptitle("Engine points, hybrid and thermal (Fig. 4.15)")
    fig.tight_layout()
    save_figure(fig, os.path.join(fig_dir, "fig_4_15.png"))
    plt.close(fig)

    # dwell-time distributions (Figs. 4.3, 4.4)
    edges = np.asarray(DWELL_BIN_EDGES_S, float)
    for fig_name, rows_by_beta, label, number in (
            ("fig_4_3.png", {b: r for b, r in zip(BETAS, beta_rows)}, "SDP", "4.3"),
            ("fig_4_4.png", {q: table[(kp, q)] for q in psis}, "ECMS", "4.4")):
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for b in (0.0, 1e-3):
            h = np.asarray(rows_by_beta[b]["dwell_histogram"], float)
            ax.step(edges[:-1], h / max(h.sum(), 1), where="post", label=f"beta = {b:g}")
        ax.set(xlabel="dwell time, s (last bin: longer)", ylabel="share of dwell times",
               title=f"{label}: dwell-time distribution (Fig. {number})")
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        save_figure(fig, os.path.join(fig_dir, fig_name))
        plt.close(fig)

    # fuel against beta with the dwell time (Figs. 4.9-4.11, 4.14)
    x = np.arange(len(DWELL_BETAS))
    for fig_name, who, label, number in (("fig_4_9.png", "sdp", "SDP", "4.9"), ("fig_4_10.png", "ecms", "ECMS", "4.10")):
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for j, d in enumerate((0.0, *DWELL_TIMES)):
            ax.bar(x + (j - 1) * 0.27, dwell_fuel[who][d], width=0.27,
                   label="no minimum dwell" if d == 0 else f"minimum dwell {d:g} s")
        ax.set_xticks(x, [f"{b:g}" for b in DWELL_BETAS])
        ax.set(xlabel="beta (psi), kg per event", ylabel="fuel, l/100 km (SOC-corrected)",
               title=f"{label}: minimum dwell time (Fig. {number})")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3, axis="y")
        fig.tight_layout()
        save_figure(fig, os.path.join(fig_dir, fig_name))
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for who, label, marker in (("sdp", "SDP", "o"), ("ecms", "ECMS", "s")):
        for d in DWELL_TIMES:
            diff = 100 * (np.asarray(dwell_fuel[who][d]) / np.asarray(dwell_fuel[who][0.0]) - 1)
            ax.plot(x, diff, marker + "-", label=f"{label}, {d:g} s")
    ax.set_xticks(x, [f"{b:g}" for b in DWELL_BETAS])
    ax.set(xlabel="beta (psi), kg per event", ylabel="fuel increase, %", title="Cost of a minimum dwell (Fig. 4.11)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, os.path.join(fig_dir, "fig_4_11.png"))
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for who, label in (("sdp", "SDP"), ("ecms", "ECMS")):
        ax.plot(x, dwell_fuel[who][0.0], "o--", label=f"{label}, no minimum dwell")
        ax.plot(x, dwell_fuel[who][20.0], "o-", label=f"{label}, minimum dwell 20 s")
    ax.set_xticks(x, [f"{b:g}" for b in DWELL_BETAS])
    ax.set(xlabel="beta (psi), kg per event", ylabel="fuel, l/100 km (SOC-corrected)",
           title="Recalibration with a 20 s minimum dwell (Fig. 4.14)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, os.path.join(fig_dir, "fig_4_14.png"))
    plt.close(fig)

    # engine points against vehicle speed with and without the noise rules (Figs. 4.17-4.20), all cycles
    number = 17
    for label, rules, job in noise_jobs:
        t = result(job)
        mask = np.asarray(jnp.arange(all_batch.speed.shape[1] - 1)[None, :] < all_batch.n_steps[:, None])
        on = np.asarray(t.engine_on) & mask & (np.asarray(t.engine_torque) > 0)
        v = np.asarray(all_batch.speed)[:, :-1] * 3.6
        fig, ax = plt.subplots(figsize=(6, 3.6))
        ax.scatter(v[on], np.asarray(t.engine_torque)[on], s=1, alpha=0.3)
        ax.axvline(20, color="k", lw=0.8)
        ax.axvline(50, color="k", lw=0.8, ls="--")
        ax.set(xlabel="vehicle speed, km/h", ylabel="engine torque, N m",
               title=f"{label}, {'noise rules' if rules.noise else 'no noise rules'} (Fig. 4.{number})")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        save_figure(fig, os.path.join(fig_dir, f"fig_4_{number}.png"))
        plt.close(fig)
        number += 1
    pool.shutdown()
    release()
    log(f"done: tables and figures in {out_dir}")
    return dict(tables={k: v[1] for k, v in tables.items()}, calibration=calibration,
                wall_s=time.perf_counter() - t_start)
