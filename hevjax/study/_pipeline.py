"""``hevjax reproduce``: the study end to end on random100 (thesis chapters 3 and 4).

Every calibration is recomputed with the study's rules (:mod:`hevjax.study._calibration`,
never copied from the thesis): SDP's alpha (smallest meeting the SOC constraints) and beta
(smallest meeting 2 events per minute); ECMS's k_p (smallest meeting the SOC constraints with
psi = 0.0005) and psi per cycle (matched to SDP's event count); with a 20 s minimum dwell
time, beta and psi re-chosen for the lowest fuel and k_p re-checked against the SOC
constraints. Writes ``table_*.json`` (a ``rows`` list) and ``table_*.md`` for Tables 3.1, 3.2
and 4.1-4.6, the figures as PNGs, and ``calibration.json``.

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

from .._io import write_json
from ..solvers._policy_iteration import result_code
from . import _figures as figures
from . import _tables as tables
from ._calibration import (
    RULE_STEPS,
    ALPHA_SWEEP_KEYS,
    BETA_SWEEP_KEYS,
    BETAS,
    DWELL_BETAS,
    DWELL_TIMES,
    ECMS_KPS,
    ECMS_KPS_DWELL_EXTRA,
    ECMS_KPS_FINE,
    ECMS_PSI_CAL,
    EVENT_LIMIT,
    SDP_ALPHA_BETA,
    SDP_ALPHAS,
    StudyCalibration,
    events_target,
    lowest_fuel,
    meets_soc_constraints,
    smallest_meeting_soc,
    smallest_within_events,
    sweep_record,
)

SOC_OFFSETS = (-0.05, 0.05)  # initial-SOC offsets of the SOC-corrected fuel's extra runs
BUCKET_STEPS = 1200


class Study:
    """The study's inputs, its worker pool and the SDP maps solved so far (one run of
    :func:`reproduce`, or of a report calling its phases). ``cycles``: default random100;
    ``grid``: the SDP grid, default that of the shipped strategy config; ``progress``: a
    callable taking a line, or ``None``; ``counter``: ``counter(task, done, total)`` for the
    counts inside a phase (maps solved, DP cycles), default a line each through ``progress``.
    :meth:`close` ends the worker pool."""

    def __init__(self, progress=print, *, cycles=None, grid=None, counter=None):
        from ..model._config import load_strategy_config
        from ..cycles._cycles import load_random100
        from ..cycles._generate import reference_driver_model
        from ..model._params import load_vehicle
        from ..strategies._sdp import sdp_grid

        self.t_start = time.perf_counter()
        self.progress = progress
        self.counter = counter
        self.params = load_vehicle()
        self.cycles = load_random100() if cycles is None else list(cycles)
        self.model = reference_driver_model()
        self.spec = spec = load_strategy_config()
        self.grid = grid if grid is not None else sdp_grid(
            self.params, n_soc=spec.sdp.soc_points, speed_step=spec.sdp.speed_step,
            acceleration_step=spec.sdp.acceleration_step, acceleration_limit=spec.sdp.acceleration_limit)
        self.maps = {}
        # independent phases run in two threads, so that one compiles while the other computes (2 cores);
        # each phase's results are those of running it alone
        self.pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="hevjax-reproduce")
        self.base_rules = dataclasses.replace(spec.driveability, minimum_dwell=False, noise=False, high_speed=False,
                                              deceleration=False)
        self.rules20 = dataclasses.replace(self.base_rules, minimum_dwell=True, minimum_dwell_s=20.0)

    def log(self, msg):
        if self.progress is not None:
            self.progress(f"[{time.perf_counter() - self.t_start:6.0f} s] {msg}")

    def count(self, task: str, done: int, total: int) -> None:
        """``done`` of ``total`` of ``task`` (a count inside a phase)."""
        if self.counter is not None:
            self.counter(task, done, total)
        else:
            self.log(f"  {task} {done}/{total}")

    def close(self):
        self.pool.shutdown()

    def submit(self, fn, *args):
        return self.pool.submit(fn, *args)

    def result(self, job):
        try:
            return job.result()
        except BaseException:
            self.pool.shutdown(wait=False, cancel_futures=True)  # the other jobs are not waited for
            raise

    @staticmethod
    def release():
        # compiled programs pile up over the phases (hundreds of executables, each memory-mapped):
        # release them between phases, where no job runs (the maps of a batch share their program)
        from .._programs import clear_memory

        jax.clear_caches()
        clear_memory()

    def sweep(self, controllers, infos, name):
        from ._runs import sweep

        return sweep(self.params, self.cycles, controllers, infos, name=name, soc_offsets=SOC_OFFSETS,
                     bucket_steps=BUCKET_STEPS)

    def solve(self, pairs, label):
        """SDP maps of ``(alpha, beta)`` pairs, each solved once per study."""
        from ..strategies._sdp import sdp_solve

        todo = [p for p in pairs if p not in self.maps]
        if todo:
            t = time.perf_counter()
            ms, _ = sdp_solve(self.params, self.model, self.grid, alpha=[a for a, _ in todo],
                              beta=[b for _, b in todo], n_torques=self.spec.sdp.torques,
                              progress=lambda i, n: self.count(f"{label}: map", i, n))
            self.maps.update(dict(zip(todo, ms)))
            self.log(f"  {label}: {len(todo)} maps in {time.perf_counter() - t:.0f} s, results "
                     f"{sorted({result_code(m.result) for m in ms})} (0 = converged)")
        return [self.maps[p] for p in pairs]

    def sdp_runs(self, pairs, rules=None, label="sdp"):
        from ..strategies._driveability import with_driveability
        from ..strategies._sdp import SDP

        ms = self.solve(pairs, label)
        ctrls = [SDP(map=m) if rules is None else with_driveability(SDP(map=m), rules) for m in ms]
        infos = [dict(alpha=a, beta=b, map_result=result_code(m.result), map_iterations=int(m.iterations))
                 for (a, b), m in zip(pairs, ms)]
        return self.sweep(ctrls, infos, "sdp")

    def ecms_runs(self, s0, kp, psis, rules):
        from ..strategies._driveability import with_driveability
        from ..strategies._ecms import ECMS

        ctrls = [with_driveability(ECMS(s0=jnp.asarray(s0), kp=jnp.asarray(kp), psi=jnp.asarray(q)), rules)
                 for q in psis]
        return self.sweep(ctrls, [dict(kp=kp, psi=q) for q in psis], "ecms")


@dataclasses.dataclass(frozen=True)
class EcmsGrid:
    """ECMS's calibration grid (3.2.2): ``s0``; ``table`` (k_p, psi) -> sweep row over
    ECMS_KPS x ``psis``; ``kp`` the calibrated k_p (smallest meeting the SOC constraints at
    psi = ECMS_PSI_CAL, then ECMS_KPS_FINE); ``fine``: the ECMS_KPS_FINE rows if they were
    needed; ``matched_kp``: Fig. 3.14's rows."""

    s0: float
    psis: list  # the psi grid (BETAS and ECMS_PSI_CAL)
    table: dict  # (kp, psi) -> sweep row
    kp: float  # the calibrated k_p
    matched_kp: list  # Fig. 3.14's rows
    fine: tuple = ()  # ECMS_KPS_FINE's rows at ECMS_PSI_CAL, when ECMS_KPS had no k_p meeting the constraints


def _baselines(st: Study) -> dict:
    from ._runs import build_strategy, run_strategy

    st.log("pure thermal and PMP ...")
    out = {}
    for name in ("thermal", "pmp"):
        ctrl, per_cycle, info = build_strategy(name, st.params, st.cycles)
        out[name] = run_strategy(st.params, ctrl, st.cycles, name=name, per_cycle=per_cycle, info=info)
    return out


def ecms_grid(st: Study, s0: float | None = None) -> EcmsGrid:
    """ECMS's calibration (3.2.2) as far as it needs nothing from SDP: s0 (default: PMP's on the
    reference cycles, cached), the k_p x psi grid, k_p, and Fig. 3.14's matched rows."""
    from .._derived import cached_ecms_factor
    from ._runs import calibrate_ecms

    st.log("ECMS: k_p x psi grid ...")
    params, cycles = st.params, st.cycles
    s0 = cached_ecms_factor(params)[0] if s0 is None else s0
    psis = sorted(set(BETAS) | {ECMS_PSI_CAL})
    table = {(r["kp"], r["psi_kg_per_event"]): r for r in calibrate_ecms(params, cycles, ECMS_KPS, psis, s0=s0)}
    kp, fine = smallest_meeting_soc([table[(k, ECMS_PSI_CAL)] for k in ECMS_KPS], "kp", None), ()
    if kp is None:
        fine = tuple(calibrate_ecms(params, cycles, ECMS_KPS_FINE, (ECMS_PSI_CAL,), s0=s0))
        kp = smallest_meeting_soc(fine, "kp", max(ECMS_KPS_FINE))
    st.log(f"ECMS: s0 = {s0:.4f}, k_p = {kp:g}; psi matched to 2 events/min for each k_p (Fig. 3.14) ...")
    if kp not in ECMS_KPS:
        for r in calibrate_ecms(params, cycles, (kp,), psis, s0=s0):
            table[(kp, r["psi_kg_per_event"])] = r
    return EcmsGrid(s0=s0, psis=psis, table=table, kp=kp, matched_kp=matched_kp(st, s0), fine=fine)


def matched_kp(st: Study, s0) -> list:
    """Fig. 3.14: for each k_p, psi matched per cycle to 2 events per minute."""
    from ..strategies._ecms import ECMS, match_psi
    from ._runs import run_strategy

    rows, n = [], len(st.cycles)
    for k in ECMS_KPS:
        mk = match_psi(st.params, st.cycles, events_target(st.cycles), s0=s0, kp=k, grid_points=8, iterations=10)
        ck = ECMS(s0=jnp.full(n, s0), kp=jnp.full(n, k), psi=jnp.asarray(mk.psi))
        rk = run_strategy(st.params, ck, st.cycles, name="ecms", per_cycle=True)
        rows.append(dict(kp=k, fuel=rk["fuel_l_per_100km_corrected"], final_soc=rk["final_soc_mean"],
                         matched=int(mk.matched.sum()), reachable=int(mk.reachable.sum())))
    return rows


def sdp_calibration(st: Study):
    """SDP's calibration (3.2.1): the alpha sweep, then the beta sweep at the chosen alpha.
    Returns ``(alpha_rows, alpha, beta_rows, beta)`` (rows: :func:`hevjax.sweep` summaries with
    ``alpha``, ``beta``, ``map_result``, ``map_iterations``)."""
    st.log("SDP: alpha sweep ...")
    alpha_rows = st.sdp_runs([(a, SDP_ALPHA_BETA) for a in SDP_ALPHAS], label="alpha sweep")
    alpha = smallest_meeting_soc(alpha_rows, "alpha", max(SDP_ALPHAS))
    st.log(f"SDP: alpha = {alpha:g}; beta sweep ...")
    beta_rows = st.sdp_runs([(alpha, b) for b in BETAS], label="beta sweep")
    beta = smallest_within_events(beta_rows, "beta", EVENT_LIMIT, max(BETAS))
    st.log(f"SDP: beta = {beta:g}")
    return alpha_rows, alpha, beta_rows, beta


def _ecms_after_sdp(st: Study, grid: EcmsGrid, sdp_cal: dict):
    """psi matched to SDP's events per cycle (3.2.2), then the minimum dwell time (4.1.3-4.1.4):
    k_p re-checked against the SOC constraints, and the dwell sweeps."""
    from ..strategies._ecms import ECMS, match_psi
    from ._runs import run_strategy

    s0, kp, cycles = grid.s0, grid.kp, st.cycles
    st.log(f"ECMS: k_p = {kp:g}; psi matched to SDP's events per cycle ...")
    target = np.array([sdp_cal["per_cycle"][c.name]["engine_events"] for c in cycles], float)
    m = match_psi(st.params, cycles, target, s0=s0, kp=kp)
    ecms_ctrl = ECMS(s0=jnp.full(len(cycles), s0), kp=jnp.full(len(cycles), kp), psi=jnp.asarray(m.psi))
    ecms_cal = run_strategy(st.params, ecms_ctrl, cycles, name="ecms", per_cycle=True)
    st.log("minimum dwell time: ECMS (k_p re-checked against the SOC constraints) ...")
    kp_dwell = kp
    for k in sorted({kp, *ECMS_KPS_FINE, *ECMS_KPS_DWELL_EXTRA}):
        if k >= kp and meets_soc_constraints(st.ecms_runs(s0, k, (1e-3,), st.rules20)[0]):
            kp_dwell = k
            break
    by_dwell = {0.0: st.ecms_runs(s0, kp_dwell, DWELL_BETAS, st.base_rules)}
    for d in DWELL_TIMES:
        by_dwell[d] = st.ecms_runs(s0, kp_dwell, DWELL_BETAS, dataclasses.replace(st.rules20, minimum_dwell_s=d))
    return m, ecms_cal, kp_dwell, by_dwell


def _sdp_dwell(st: Study, alpha) -> dict:
    """SDP's dwell sweeps: DWELL_BETAS without and with each minimum dwell time."""
    st.log("minimum dwell time: SDP ...")
    by_dwell = {0.0: st.sdp_runs([(alpha, b) for b in DWELL_BETAS], label="dwell betas")}
    for d in DWELL_TIMES:
        rules = dataclasses.replace(st.base_rules, minimum_dwell=True, minimum_dwell_s=d)
        by_dwell[d] = st.sdp_runs([(alpha, b) for b in DWELL_BETAS], rules)
    return by_dwell


def _rule_jobs(st: Study, cal: StudyCalibration) -> dict:
    """Tables 4.3-4.6: SDP and ECMS under the rules added one by one (two jobs per table)."""
    jobs = {}
    for key, _, switches in RULE_STEPS:
        rules = dataclasses.replace(st.base_rules, minimum_dwell_s=20.0, **switches)
        jobs[key] = (st.submit(lambda r=rules: st.sdp_runs([(cal.sdp_alpha, cal.dwell_sdp_beta)], r)[0]),
                     st.submit(lambda r=rules: st.ecms_runs(cal.ecms_s0, cal.dwell_ecms_kp, (cal.dwell_ecms_psi,),
                                                            r)[0]))
    return jobs


def _regret_jobs(st: Study, cal: StudyCalibration) -> dict:
    """The regret table's runs: the DP under each rule set (one job each, the longest of the study:
    submitted first) and ``ecms-predictive``'s calibration and runs (one job)."""
    from . import _regret as regret

    jobs = {label: st.submit(regret.constrained_optimum, st, rules, label) for label, rules in regret.regret_rules(st)}
    jobs["ecms-predictive"] = st.submit(regret.predictive_phase, st, cal.ecms_s0, cal.dwell_ecms_kp)
    return jobs


def _regret_tables(st: Study, cal: StudyCalibration, rule_results: dict, jobs: dict) -> dict:
    """``table_regret`` (the rule sets' SDP and ECMS are Tables 4.3 and 4.6's runs) and
    ``table_predictive_sweep``."""
    from . import _regret as regret

    sweep_rows, best, predictive = st.result(jobs["ecms-predictive"])
    rivals, refined = {}, {}
    for label, rules in regret.regret_rules(st):
        r_sdp, r_ecms = rule_results[dict(regret.REGRET_RULES)[label]]
        rivals[label] = {"SDP": r_sdp, "ECMS": r_ecms, "ecms-predictive": predictive[label]}
        refined[label] = st.submit(regret.refined_optimum, st, rules, label, st.result(jobs[label]), rivals[label])
    results = {label: {"DP under the rules": st.result(refined[label]), **rivals[label]} for label in rivals}
    psi, weight = best["psi"], best["lookahead_weight"]
    finer = " and ".join(str(n) for n in regret.REGRET_REFINED_SOC_POINTS)
    title = (f"Regret under the driveability rules: the constrained DP ({regret.REGRET_SOC_POINTS} SOC nodes; "
             f"{finer} in turn on the cycles where a strategy is below it) "
             f"against SDP (beta {cal.dwell_sdp_beta:g}), ECMS (k_p {cal.dwell_ecms_kp:g}, psi "
             f"{cal.dwell_ecms_psi:g}) and ecms-predictive (k_p {cal.dwell_ecms_kp:g}, psi {psi:g}, "
             f"look-ahead weight {weight:g})")
    return {"regret": regret.regret_table(results, title),
            "predictive_sweep": tables.sweep_table(
                "predictive_sweep", f"ecms-predictive under the 20 s dwell (k_p {cal.dwell_ecms_kp:g}): psi x "
                "look-ahead weight", sweep_rows, regret.PREDICTIVE_SWEEP_SETTINGS)}


def _trajectory_jobs(st: Study, cal: StudyCalibration):
    """The figures' simulations: four strategies on the longest cycle (Figs. 3.18, 3.20, 4.15), and
    SDP and ECMS on every cycle under the dwell rule with and without the noise rules (4.17-4.20)."""
    from ..strategies._control import Thermal
    from ..cycles._cycles import batch_cycles
    from ..strategies._driveability import with_driveability
    from ..strategies._ecms import ECMS
    from ..strategies._sdp import SDP
    from .._simulate import simulate, simulate_per_cycle
    from ._runs import build_strategy

    params, cycles = st.params, st.cycles
    one = [cycles[int(np.argmax([c.duration for c in cycles]))]]
    batch = batch_cycles(one)
    sdp_map = st.maps[(cal.sdp_alpha, cal.sdp_beta)]
    one_jobs = {}
    for name, ctrl, per in (("PMP", build_strategy("pmp", params, one)[0], True), ("SDP", SDP(map=sdp_map), False),
                            ("ECMS", ECMS(s0=jnp.asarray(cal.ecms_s0), kp=jnp.asarray(cal.ecms_kp),
                                          psi=jnp.asarray(float(np.median(cal.ecms_psi_matched)))), False),
                            ("thermal", Thermal(), False)):
        one_jobs[name] = st.submit(lambda c=ctrl, p=per: (simulate_per_cycle if p else simulate)(
            params, c, batch, trajectory=True).trajectory)
    all_batch = batch_cycles(cycles)
    rules_d = st.rules20
    rules_n = dataclasses.replace(rules_d, noise=True)
    dwell_map = st.maps.get((cal.sdp_alpha, cal.dwell_sdp_beta), sdp_map)
    noise_jobs = []
    for label, base in (("SDP", SDP(map=dwell_map)), ("ECMS", ECMS(s0=jnp.asarray(cal.ecms_s0),
                                                                    kp=jnp.asarray(cal.dwell_ecms_kp),
                                                                    psi=jnp.asarray(cal.dwell_ecms_psi)))):
        for rules in (rules_d, rules_n):
            noise_jobs.append((label, rules, st.submit(
                lambda c=with_driveability(base, rules): simulate(params, c, all_batch, trajectory=True).trajectory)))
    return one[0].name, one_jobs, all_batch, noise_jobs


def _chapter_3_tables(res, sdp_free, sdp_cal, ecms_free, ecms_cal, beta_rows, ecms_table, kp) -> dict:
    thermal = res["thermal"]
    named = [("pure thermal", thermal), ("PMP", res["pmp"]), ("SDP unconstrained", sdp_free), ("SDP", sdp_cal),
             ("ECMS unconstrained", ecms_free), ("ECMS", ecms_cal)]
    out = {"3_1": tables.main_table("3_1", "Table 3.1: fuel on random100 (limit of 2 events/min)", named, thermal),
           "3_1_kinds": tables.kinds_table(named[1:], thermal),
           "3_2": tables.pathway_table([("pure thermal", thermal), ("PMP", res["pmp"]), ("SDP", sdp_cal),
                                        ("ECMS", ecms_cal)])}
    shown = (0.0, 5e-4, 1e-3)
    out["4_1"] = tables.dwell_table("4_1", "Table 4.1: dwell times, SDP", "SDP", dict(zip(BETAS, beta_rows)), shown)
    out["4_2"] = tables.dwell_table("4_2", "Table 4.2: dwell times, ECMS", "ECMS",
                                    {q: ecms_table[(kp, q)] for q in shown}, shown)
    return out


def _rule_tables(res, cal: StudyCalibration, rule_results: dict) -> dict:
    out, thermal = {}, res["thermal"]
    for key, title, _ in RULE_STEPS:
        r_sdp, r_ecms = rule_results[key]
        named = [("pure thermal", thermal), ("PMP", res["pmp"]), ("SDP", r_sdp), ("ECMS", r_ecms)]
        full = (f"Table {key.replace('_', '.')}: {title} (SDP beta {cal.dwell_sdp_beta:g}; ECMS k_p "
                f"{cal.dwell_ecms_kp:g}, psi {cal.dwell_ecms_psi:g})")
        out[key] = tables.main_table(key, full, named, thermal, tables.RULE_COLUMNS)
    return out


SDP_FIGURES = ("fig_3_3.png", "fig_3_8.png", "fig_3_9.png")
ECMS_FIGURES = ("fig_3_13.png", "fig_3_14.png", "fig_3_16.png")


def sdp_sweep_figures(fig_dir, alpha_rows, beta_rows, alpha, names=SDP_FIGURES) -> None:
    """Figs. 3.3, 3.8 and 3.9 from :func:`sdp_calibration`'s rows, as ``names`` under ``fig_dir``."""
    path = lambda name: os.path.join(fig_dir, name)  # noqa: E731
    figures.sweep_panels(alpha_rows, "alpha", "alpha, kg", f"SDP, beta = {SDP_ALPHA_BETA:g} (Fig. 3.3)",
                         path(names[0]))
    figures.sweep_panels(beta_rows, "beta", "beta, kg per event", f"SDP, alpha = {alpha:g} (Fig. 3.8)",
                         path(names[1]), logx=True)
    figures.events_against_fuel(beta_rows, "SDP (Fig. 3.9)", path(names[2]))


def ecms_sweep_figures(fig_dir, grid: EcmsGrid, names=ECMS_FIGURES) -> None:
    """Figs. 3.13, 3.14 and 3.16 from :func:`ecms_grid`, as ``names`` under ``fig_dir``."""
    path = lambda name: os.path.join(fig_dir, name)  # noqa: E731
    kp_rows = [dict(grid.table[(k, ECMS_PSI_CAL)], kp=k) for k in ECMS_KPS]
    figures.sweep_panels(kp_rows, "kp", "k_p", f"ECMS, psi = {ECMS_PSI_CAL:g} (Fig. 3.13)", path(names[0]))
    figures.matched_kp(grid.matched_kp, path(names[1]))
    psi_rows = [dict(grid.table[(1.0, q)], psi=q) for q in grid.psis]
    figures.sweep_panels(psi_rows, "psi", "psi, kg per event", "ECMS, k_p = 1 (Fig. 3.16)", path(names[2]),
                         logx=True)


def _sweep_figures(fig_dir, cal: StudyCalibration, alpha_rows, beta_rows, grid: EcmsGrid) -> None:
    path = lambda name: os.path.join(fig_dir, name)  # noqa: E731
    sdp_sweep_figures(fig_dir, alpha_rows, beta_rows, cal.sdp_alpha)
    ecms_sweep_figures(fig_dir, grid)
    figures.dwell_distribution(dict(zip(BETAS, beta_rows)), "SDP", "4.3", path("fig_4_3.png"))
    figures.dwell_distribution({q: grid.table[(cal.ecms_kp, q)] for q in grid.psis}, "ECMS", "4.4",
                               path("fig_4_4.png"))
    figures.dwell_fuel_bars(cal.dwell_fuel["sdp"], "SDP", "4.9", path("fig_4_9.png"))
    figures.dwell_fuel_bars(cal.dwell_fuel["ecms"], "ECMS", "4.10", path("fig_4_10.png"))
    figures.dwell_cost(cal.dwell_fuel, path("fig_4_11.png"))
    figures.dwell_recalibration(cal.dwell_fuel, path("fig_4_14.png"))


def _trajectory_figures(st: Study, fig_dir, cycle_name, one_jobs, all_batch, noise_jobs) -> None:
    trajs = {name: st.result(job) for name, job in one_jobs.items()}
    figures.operating_points(trajs, ("PMP", "SDP", "ECMS"), cycle_name, os.path.join(fig_dir, "fig_3_18.png"))
    figures.torque_traces(trajs, os.path.join(fig_dir, "fig_3_20.png"))
    figures.hybrid_against_thermal(trajs, os.path.join(fig_dir, "fig_4_15.png"))
    for number, (label, rules, job) in enumerate(noise_jobs, start=17):
        title = f"{label}, {'noise rules' if rules.noise else 'no noise rules'} (Fig. 4.{number})"
        figures.engine_points_by_speed(st.result(job), all_batch, title,
                                       os.path.join(fig_dir, f"fig_4_{number}.png"))


def _calibrate(st: Study):
    """Chapter 3's calibrations and chapter 4's dwell sweeps, two jobs at a time; returns the
    :class:`StudyCalibration` and what the tables and figures read."""
    baseline_job = st.submit(_baselines, st)
    ecms_job = st.submit(ecms_grid, st)
    alpha_rows, alpha, beta_rows, beta = sdp_calibration(st)  # here, beside the two jobs above
    sdp_free, sdp_cal = beta_rows[BETAS.index(0.0)], beta_rows[BETAS.index(beta)]
    res, grid = st.result(baseline_job), st.result(ecms_job)
    st.release()
    ecms_dwell_job = st.submit(_ecms_after_sdp, st, grid, sdp_cal)
    sdp_by_dwell = _sdp_dwell(st, alpha)
    m, ecms_cal, kp_dwell, ecms_by_dwell = st.result(ecms_dwell_job)
    st.release()
    dwell_fuel = {"sdp": {d: [r["fuel_l_per_100km_corrected"] for r in rows] for d, rows in sdp_by_dwell.items()},
                  "ecms": {d: [r["fuel_l_per_100km_corrected"] for r in rows] for d, rows in ecms_by_dwell.items()}}
    cal = StudyCalibration(
        sdp_alpha=alpha, sdp_beta=beta, ecms_s0=grid.s0, ecms_kp=grid.kp, ecms_psi_matched=tuple(m.psi.tolist()),
        ecms_psi_jumps=int(m.jump.sum()), ecms_psi_matched_within_one=int(m.matched.sum()),
        dwell_sdp_beta=lowest_fuel(DWELL_BETAS, dwell_fuel["sdp"][20.0]), dwell_ecms_kp=kp_dwell,
        dwell_ecms_psi=lowest_fuel(DWELL_BETAS, dwell_fuel["ecms"][20.0]),
        sdp_alpha_sweep=sweep_record(alpha_rows, ALPHA_SWEEP_KEYS), sdp_beta_sweep=sweep_record(beta_rows, BETA_SWEEP_KEYS),
        ecms_matched_by_kp=tuple(grid.matched_kp), dwell_fuel=dwell_fuel)
    found = dict(res=res, grid=grid, alpha_rows=alpha_rows, beta_rows=beta_rows, sdp_free=sdp_free, sdp_cal=sdp_cal,
                 ecms_cal=ecms_cal, ecms_free=grid.table[(grid.kp, 0.0)])
    return cal, found


STAGES = "the study's stages"  # the counter of reproduce's stages (a bar in the command)


def reproduce(out_dir, *, progress=print, regret: bool = False, counter=None) -> dict:
    """Run the study; returns the tables (rows), the calibration and the wall time (also written
    under ``out_dir``: ``table_*.json|md``, ``calibration.json``, ``figures/*.png``). ``regret``:
    also ``table_regret`` and ``table_predictive_sweep`` (:mod:`hevjax.study._regret`: the DP under
    the driveability rules on every cycle, the longest phase by far). ``progress``: the phase
    lines; ``counter(task, done, total)``: the counts inside them and of the stages (``STAGES``;
    default: lines through ``progress``), see :class:`Study`."""
    fig_dir = os.path.join(out_dir, "figures")
    os.makedirs(fig_dir, exist_ok=True)
    st = Study(progress, counter=counter)
    stages = 4 + regret  # calibration, tables 3.1-4.2, tables 4.3-4.6, (regret,) figures
    st.count(STAGES, 0, stages)
    cal, f = _calibrate(st)
    st.count(STAGES, 1, stages)
    st.log("tables 3.1, 3.2, 4.1, 4.2 ...")
    out = _chapter_3_tables(f["res"], f["sdp_free"], f["sdp_cal"], f["ecms_free"], f["ecms_cal"], f["beta_rows"],
                            f["grid"].table, cal.ecms_kp)
    st.log(f"with 20 s dwell: SDP beta = {cal.dwell_sdp_beta:g}; ECMS k_p = {cal.dwell_ecms_kp:g}, "
           f"psi = {cal.dwell_ecms_psi:g}")
    # eight independent runs (SDP and ECMS under each set of rules) and the figures' trajectories, two at a time
    st.log("tables 4.3-4.6 (" + "; ".join(title for _, title, _ in RULE_STEPS) + ") and the figures' trajectories ...")
    regret_jobs = _regret_jobs(st, cal) if regret else None
    rule_jobs = _rule_jobs(st, cal)
    trajectory_jobs = _trajectory_jobs(st, cal)
    st.count(STAGES, 2, stages)
    rule_results = {key: tuple(st.result(j) for j in jobs) for key, jobs in rule_jobs.items()}
    out.update(_rule_tables(f["res"], cal, rule_results))
    st.count(STAGES, 3, stages)
    if regret:
        st.log("the regret table (the optimum under the rules, ecms-predictive) ...")
        out.update(_regret_tables(st, cal, rule_results, regret_jobs))
        st.count(STAGES, 4, stages)
    tables.write_tables(out_dir, out)
    write_json(os.path.join(out_dir, "calibration.json"), cal.to_json())
    st.log("figures ...")
    _sweep_figures(fig_dir, cal, f["alpha_rows"], f["beta_rows"], f["grid"])
    _trajectory_figures(st, fig_dir, *trajectory_jobs)
    st.pool.shutdown()
    st.release()
    st.count(STAGES, stages, stages)
    st.log(f"done: tables and figures in {out_dir}")
    return dict(tables={k: t.rows for k, t in out.items()}, calibration=cal.to_json(),
                wall_s=time.perf_counter() - st.t_start)
