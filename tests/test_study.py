"""The study's pipeline pieces (hevjax.study): grids defined once, the selection rules, the
calibration record, tables and figures from results (no simulation here)."""

import ast
import json
import pathlib
import re

import numpy as np
import pytest

from hevjax import study
from hevjax.study import _calibration as calibration

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _row(**kw):
    base = dict(soc_window_ok=True, final_soc_ok=True, engine_events_per_min=1.0, fuel_l_per_100km_corrected=5.0)
    return dict(base, **kw)


def test_smallest_meeting_soc_picks_the_least_value_meeting_both_constraints():
    rows = [_row(alpha=5.0), _row(alpha=1.0, soc_window_ok=False), _row(alpha=2.0), _row(alpha=0.5, final_soc_ok=False)]
    assert study.smallest_meeting_soc(rows, "alpha", 99.0) == 2.0
    assert study.smallest_meeting_soc([_row(alpha=1.0, soc_window_ok=False)], "alpha", 99.0) == 99.0
    assert study.meets_soc_constraints(_row()) and not study.meets_soc_constraints(_row(final_soc_ok=False))


def test_smallest_within_events_and_lowest_fuel():
    rows = [_row(beta=0.0, engine_events_per_min=5.0), _row(beta=1e-4, engine_events_per_min=2.0),
            _row(beta=5e-4, engine_events_per_min=1.0)]
    assert study.smallest_within_events(rows, "beta", 2.0) == 1e-4
    assert study.smallest_within_events(rows, "beta", 0.5, fallback=-1) == -1
    assert study.lowest_fuel((0.0, 1e-4, 5e-4), [5.1, 5.0, 5.0]) == 1e-4  # the first on a tie


def test_events_target_rounds_two_events_per_minute():
    class C:
        def __init__(self, d):
            self.duration = d

    assert study.events_target([C(600.0), C(45.0), C(75.0)]).tolist() == [20.0, 2.0, 2.0]


def test_study_calibration_json_keys_in_field_order():
    cal = study.StudyCalibration(
        sdp_alpha=10.0, sdp_beta=5e-4, ecms_s0=3.0, ecms_kp=6.0, ecms_psi_matched=(1e-4, 2e-4), ecms_psi_jumps=1,
        ecms_psi_matched_within_one=2, dwell_sdp_beta=1e-3, dwell_ecms_kp=7.0, dwell_ecms_psi=5e-4,
        sdp_alpha_sweep=({"alpha": 1.0},), sdp_beta_sweep=({"beta": 0.0},), ecms_matched_by_kp=({"kp": 1.0},),
        dwell_fuel={"sdp": {0.0: [5.0], 20.0: [5.1]}})
    doc = cal.to_json()
    assert list(doc)[:4] == ["sdp_alpha", "sdp_beta", "ecms_s0", "ecms_kp"]
    assert doc["ecms_psi_matched"] == [1e-4, 2e-4] and doc["dwell_fuel"] == {"sdp": {"0.0": [5.0], "20.0": [5.1]}}
    json.dumps(doc, allow_nan=False)
    with pytest.raises(Exception):
        cal.sdp_alpha = 1.0  # frozen


def _result(fuel):
    return dict(fuel_l_per_100km_corrected=fuel, fuel_l_per_100km_corrected_cycle_mean=fuel + 0.1,
                fuel_l_per_100km=fuel + 0.2, engine_events_per_min=1.5, final_soc_mean=0.5, final_soc_min=0.45,
                soc_min=0.4, soc_max=0.6, short_dwell_share=0.25, short_dwell_times=3, by_kind={})


def test_tables_rows_and_markdown(tmp_path):
    thermal = _result(8.0)
    t = study.tables.main_table("3_1", "Table 3.1", [("pure thermal", thermal), ("SDP", _result(6.0))], thermal)
    assert [r["strategy"] for r in t.rows] == ["pure thermal", "SDP"]
    assert t.rows[1]["gain_vs_thermal_pct"] == pytest.approx(25.0)
    md = t.to_markdown()
    assert md.startswith("# Table 3.1\n") and "| SDP | 6.000 |" in md
    d = study.tables.dwell_table("4_1", "Table 4.1", "SDP", {0.0: _result(6.0)}, (0.0,))
    assert d.rows == [dict(strategy="SDP", beta=0.0, engine_events_per_min=1.5, short_dwell_times=3,
                           short_dwell_share_pct=25.0)]
    study.write_tables(tmp_path, {"3_1": t, "4_1": d})
    assert json.loads((tmp_path / "table_3_1.json").read_text())["rows"][1]["strategy"] == "SDP"
    assert (tmp_path / "table_4_1.md").read_text() == d.to_markdown()


def test_figures_plot_from_rows_alone(tmp_path):
    pytest.importorskip("matplotlib")
    rows = [dict(_result(5.0 + 0.1 * i), beta=b) for i, b in enumerate(study.DWELL_BETAS)]
    study.sweep_panels(rows, "beta", "beta", "sweep", tmp_path / "a.png", logx=True)
    fuel = {d: [5.0 + 0.01 * j for j in range(len(study.DWELL_BETAS))] for d in (0.0, *study.DWELL_TIMES)}
    study.figures.dwell_fuel_bars(fuel, "SDP", "4.9", tmp_path / "b.png")
    study.figures.dwell_cost({"sdp": fuel, "ecms": fuel}, tmp_path / "c.png")
    hist = dict(_result(5.0), dwell_histogram=list(np.arange(8)))
    study.figures.dwell_distribution({0.0: hist, 1e-3: hist}, "SDP", "4.3", tmp_path / "d.png")
    for name in "abcd":
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _tuple_literals(path) -> list:
    """Every tuple of numbers written in ``path``, evaluated."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Tuple) and len(node.elts) > 2:
            try:
                value = ast.literal_eval(node)
            except ValueError:
                continue
            if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
                out.append(tuple(float(v) for v in value))
    return out


@pytest.mark.parametrize("name", ["SDP_ALPHAS", "BETAS", "ECMS_KPS", "ECMS_KPS_FINE", "DWELL_BETAS"])
def test_each_grid_is_written_once_in_the_tree(name):
    """The study's grids are defined in hevjax/study/_calibration.py and nowhere else."""
    grid = tuple(float(v) for v in getattr(calibration, name))
    hits = [p.relative_to(ROOT).as_posix() for folder in ("hevjax", "experiments")
            for p in sorted((ROOT / folder).rglob("*.py")) for t in _tuple_literals(p) if t == grid]
    assert hits == ["hevjax/study/_calibration.py"], (name, hits)


def test_selection_rules_are_not_recoded():
    """No module outside the study's calibration picks "the smallest meeting the SOC constraints" itself."""
    pattern = re.compile(r'soc_window_ok"\]\s+and\s+\w+(\[[^\]]+\])*\["final_soc_ok"\]\]?\s*\]')
    offenders = [p.relative_to(ROOT).as_posix() for folder in ("hevjax", "experiments")
                 for p in (ROOT / folder).rglob("*.py")
                 if pattern.search(p.read_text()) and "min(ok)" in p.read_text()]
    assert offenders == []


def test_sweep_table_shows_settings_as_given_and_the_sweep_figures():
    rows = [dict(_row(alpha=5e-4), fuel_l_per_100km=5.1, final_soc_mean=0.5, final_soc_min=0.45, soc_min=0.4,
                 soc_max=0.6)]
    t = study.sweep_table("alpha", "alpha sweep", rows, (("alpha", "alpha"),))
    md = t.to_markdown().splitlines()
    assert md[0] == "# alpha sweep" and md[2].startswith("| alpha | l/100km | corrected | events/min |")
    assert md[4].startswith("| 0.0005 | 5.100 | 5.000 | 1.000 |") and md[4].endswith("| True | True |")


def test_regret_rows_take_the_gap_to_the_optimum_and_count_cycles_below_it():
    from hevjax.study import _regret as regret

    def result(fuel, per_cycle):
        return {"fuel_l_per_100km_corrected": fuel, "fuel_l_per_100km_corrected_cycle_mean": fuel + 0.1,
                "fuel_l_per_100km": fuel + 0.2, "engine_events_per_min": 1.5, "short_dwell_share": 0.25,
                "final_soc_min": 0.41, "soc_min": 0.35, "feasible": True,
                "per_cycle": {f"c{i}": {"fuel_l_per_100km_corrected": v} for i, v in enumerate(per_cycle)}}

    optimum = result(5.0, [4.0, 6.0, None])
    t = regret.regret_table({"20 s dwell": {"DP under the rules": optimum, "ECMS": result(5.5, [4.5, 5.9, 7.0])}},
                            "regret")
    dp_row, ecms = t.rows
    assert dp_row["gap_pct"] == 0.0 and dp_row["cycles_below_optimum"] == 0
    assert ecms["gap_pct"] == pytest.approx(10.0) and ecms["gap_pct_cycle_mean"] == pytest.approx(100 * (5.6 / 5.1 - 1))
    assert ecms["cycles_below_optimum"] == 1  # 5.9 < 6.0; the cycle without an optimum is not counted
    assert ecms["cycles_without_optimum"] == dp_row["cycles_without_optimum"] == 1
    assert ecms["short_dwell_share_pct"] == 25.0 and ecms["rules"] == "20 s dwell"
    assert dp_row["optimum_grids"] is None  # a result without SOC grids (the DP's says which it used)
    assert regret.cycles_below(optimum, {"ECMS": result(5.5, [4.5, 5.9, 7.0])}) == ["c1"]
    assert regret._grid_counts({"soc_points": [801, 201, 201]}) == "201: 2, 801: 1"
    assert t.to_markdown().splitlines()[2].startswith("| rules | strategy | fuel l/100km (SOC-corrected, total/total) |")
