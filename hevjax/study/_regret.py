"""The regret table (issue 19): the on-line strategies under the driveability rules against the
optimum under the same rules (:func:`hevjax.dp_solve_cycles_dwell`), and the calibration of
``ecms-predictive`` (:class:`hevjax.PredictiveECMS`) under the 20 s dwell.

One table, ``table_regret``: for the 20 s dwell and for all four rules, the constrained DP, SDP,
ECMS and ``ecms-predictive`` (SDP and ECMS as in Tables 4.3 and 4.6) with both fuel averages,
events per minute, the share of dwells below 20 s and the gap to the constrained optimum.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ._calibration import LOOKAHEAD_WEIGHTS, PREDICTIVE_PSIS, RULE_STEPS, lowest_fuel_meeting_soc
from ._tables import CORRECTED, CORRECTED_MEAN, Table

REGRET_RULES = (("20 s dwell", "4_3"), ("all four rules", "4_6"))  # (label, the RULE_STEPS table of its rules)
REGRET_SOC_POINTS = 201  # the constrained DP's SOC grid (docs/driveability.md: < 0.5 % on long cycles,
#                           not on short urban ones)
REGRET_REFINED_SOC_POINTS = (801, 1601)  # in turn, on the cycles where a strategy is below the optimum
REGRET_COLUMNS = (("rules", "rules"), ("strategy", "strategy"),
                  ("fuel l/100km (SOC-corrected, total/total)", "fuel_l_per_100km"),
                  ("fuel l/100km (SOC-corrected, mean of cycles)", "fuel_l_per_100km_cycle_mean"),
                  ("fuel l/100km (raw, total/total)", "fuel_l_per_100km_raw"),
                  ("engine events/min", "engine_events_per_min"),
                  ("share of dwell times < 20 s %", "short_dwell_share_pct"),
                  ("gap to the constrained optimum % (total/total)", "gap_pct"),
                  ("gap % (mean of cycles)", "gap_pct_cycle_mean"),
                  ("cycles below the optimum", "cycles_below_optimum"),
                  ("cycles without a feasible optimum", "cycles_without_optimum"),
                  ("final SOC min %", "final_soc_min_pct"), ("SOC min %", "soc_min_pct"),
                  ("DP SOC grid: cycles per grid", "optimum_grids"))


def predictive_controllers(st, s0, kp, settings, rules):
    """``ecms-predictive`` wrapped in ``rules`` at each ``(psi, lookahead_weight)`` of ``settings``."""
    from .._derived import cached_lookahead_table
    from ..strategies._driveability import with_driveability
    from ..strategies._ecms_predictive import PredictiveECMS

    table = cached_lookahead_table(st.params, horizon_s=st.spec.ecms_predictive.horizon_s)[0]
    f = jnp.asarray
    return [with_driveability(PredictiveECMS(s0=f(s0), kp=f(kp), psi=f(psi), lookahead_weight=f(w), table=table,
                                             n_torques=st.spec.ecms_predictive.torques), rules)
            for psi, w in settings]


def predictive_runs(st, s0, kp, settings, rules) -> list:
    ctrls = predictive_controllers(st, s0, kp, settings, rules)
    return st.sweep(ctrls, [dict(kp=kp, psi=psi, lookahead_weight=w) for psi, w in settings], "ecms-predictive")


def predictive_calibration(st, s0, kp) -> tuple[list, dict]:
    """``ecms-predictive`` under the 20 s dwell at ECMS's k_p there, over PREDICTIVE_PSIS x
    LOOKAHEAD_WEIGHTS: the rows, and the lowest SOC-corrected fuel meeting the SOC constraints."""
    st.log("ecms-predictive under the 20 s dwell: psi x look-ahead weight ...")
    settings = [(p, w) for p in PREDICTIVE_PSIS for w in LOOKAHEAD_WEIGHTS]
    rows = predictive_runs(st, s0, kp, settings, st.rules20)
    return rows, lowest_fuel_meeting_soc(rows)


def regret_soc_tolerance(params) -> float:
    """The half-width of the constrained DP's final SOC window: one cell of its
    ``REGRET_SOC_POINTS`` grid, kept on the finer grids (the same problem on every grid)."""
    b = params.battery
    return float(b.soc_max - b.soc_min) / (REGRET_SOC_POINTS - 1)


def constrained_optimum(st, rules, label):
    """The DP under ``rules`` on the study's cycles, replayed through them: ``(StrategySummary,
    DPSolution)``."""
    from ..strategies._dwell_dp import dp_solve_cycles_dwell

    st.log(f"the optimum under the rules ({label}; DP on {REGRET_SOC_POINTS} SOC nodes) ...")
    r = dp_solve_cycles_dwell(st.params, st.cycles, rules, n_soc=REGRET_SOC_POINTS,
                              soc_tolerance=regret_soc_tolerance(st.params), progress=_dp_progress(st, label))
    return _replayed(st, rules, label, r), r


def _dp_progress(st, label):
    return lambda done, total: st.count(f"DP under the rules ({label}): cycles", done, total)


def _replayed(st, rules, label, r):
    from ..strategies._dwell_dp import replay_under_rules
    from ._runs import dwell_optimum_info, run_strategy

    info = dwell_optimum_info(r, f"DP under the rules ({label})")
    return run_strategy(st.params, replay_under_rules(r, rules), st.cycles, name="dp-dwell", per_cycle=True,
                        info=info, bucket_steps=1200)


def refined_optimum(st, rules, label, solved, rivals: dict):
    """The optimum of :func:`constrained_optimum` (``solved``) with every cycle on which a result of
    ``rivals`` (``{name: result}``, under the same rules) is below it solved again on the grids of
    ``REGRET_REFINED_SOC_POINTS`` in turn, the same final window, until none is below or the
    finest grid is reached. A strategy below the DP's replay (itself a feasible path under the
    rules) shows that the grid has not converged on that cycle (docs/driveability.md)."""
    from ..strategies._dwell_dp import resolve_cycles_dwell

    summary, r = solved
    names = [c.name for c in st.cycles]
    for n in REGRET_REFINED_SOC_POINTS:
        below = cycles_below(summary, rivals)
        if not below:
            break
        st.log(f"the optimum under the rules ({label}): a strategy below it on {len(below)} cycle(s) "
               f"({', '.join(below)}); those on {n} SOC nodes ...")
        r = resolve_cycles_dwell(st.params, st.cycles, r, [names.index(c) for c in below], rules, n_soc=n,
                                 soc_tolerance=regret_soc_tolerance(st.params), progress=_dp_progress(st, label))
        summary = _replayed(st, rules, label, r)
    return summary


def _below(row: dict, optimum_row: dict) -> bool:
    o, v = optimum_row.get(CORRECTED), row.get(CORRECTED)
    return o is not None and v is not None and v < o - 1e-9


def cycles_below(optimum, rivals: dict) -> list:
    """The cycles (names, in ``optimum``'s order) where some result of ``rivals`` has a lower
    SOC-corrected fuel than the result ``optimum``."""
    return [c for c, o in optimum["per_cycle"].items() if any(_below(r["per_cycle"][c], o) for r in rivals.values())]


def _grid_counts(r) -> str | None:
    points = r.get("soc_points")  # the DP's settings: the grid of each cycle
    if points is None:
        return None
    values, counts = np.unique(np.asarray(points), return_counts=True)
    return ", ".join(f"{v}: {c}" for v, c in zip(values.tolist(), counts.tolist()))


def regret_rules(st):
    """``(label, DriveabilitySpec)`` of each rule set of the table."""
    switches = {key: sw for key, _, sw in RULE_STEPS}
    return [(label, dataclasses.replace(st.base_rules, minimum_dwell_s=20.0, **switches[key]))
            for label, key in REGRET_RULES]


def _gap(value, optimum):
    return None if value is None or optimum is None else 100.0 * (value / optimum - 1.0)


def regret_row(label, name, r, optimum) -> dict:
    """One row: ``r`` (a result) against ``optimum`` (the constrained DP's result)."""
    below = missing = None
    if optimum is not None:
        below = missing = 0
        for cycle, row in r["per_cycle"].items():
            missing += optimum["per_cycle"][cycle].get(CORRECTED) is None
            below += _below(row, optimum["per_cycle"][cycle])
    return dict(rules=label, strategy=name, fuel_l_per_100km=r[CORRECTED],
                fuel_l_per_100km_cycle_mean=r[CORRECTED_MEAN],
                fuel_l_per_100km_raw=r["fuel_l_per_100km"], engine_events_per_min=r["engine_events_per_min"],
                short_dwell_share_pct=100 * r["short_dwell_share"],
                gap_pct=_gap(r[CORRECTED], None if optimum is None else optimum[CORRECTED]),
                gap_pct_cycle_mean=_gap(r[CORRECTED_MEAN], None if optimum is None else optimum[CORRECTED_MEAN]),
                cycles_below_optimum=below, cycles_without_optimum=missing, final_soc_min_pct=100 * r["final_soc_min"],
                soc_min_pct=100 * r["soc_min"], optimum_grids=_grid_counts(r), feasible=r["feasible"])


def regret_table(results: dict, title: str) -> Table:
    """``results``: rules label -> ``{strategy name: result}`` with ``"DP under the rules"`` first."""
    rows = []
    for label, named in results.items():
        optimum = named.get("DP under the rules")
        rows += [regret_row(label, name, r, optimum) for name, r in named.items()]
    return Table("regret", title, rows, REGRET_COLUMNS)


PREDICTIVE_SWEEP_SETTINGS = (("psi", "psi"), ("lookahead weight", "lookahead_weight"))


def predictive_phase(st, s0, kp) -> tuple[list, dict, dict]:
    """The calibration of :func:`predictive_calibration`, then the calibrated strategy under each
    rule set of the table: ``(sweep rows, calibrated row, {rules label: result})``."""
    rows, best = predictive_calibration(st, s0, kp)
    setting = [(best["psi"], best["lookahead_weight"])]
    results = {}
    for label, rules in regret_rules(st):
        results[label] = best if rules == st.rules20 else predictive_runs(st, s0, kp, setting, rules)[0]
    return rows, best, results
