"""`hevjax reproduce` end to end, in the study set: the study (about 14 minutes on 2 cores at the
tests' optimisation level) and with the regret tables (about an hour)."""

import json
import os

import pytest

TABLES = ("3_1", "3_1_kinds", "3_2", "4_1", "4_2", "4_3", "4_4", "4_5", "4_6")
FIGURES = ("3_3", "3_8", "3_9", "3_13", "3_14", "3_16", "3_18", "3_20", "4_3", "4_4", "4_9", "4_10", "4_11",
           "4_14", "4_15", "4_17", "4_18", "4_19", "4_20")


@pytest.mark.study
def test_reproduce_writes_every_table_and_figure(tmp_path):
    from hevjax._cli import main

    assert main(["reproduce", "--out", str(tmp_path), "--quiet"]) == 0
    for t in TABLES:
        rows = json.loads((tmp_path / f"table_{t}.json").read_text())["rows"]
        assert rows and all("strategy" in r for r in rows)
        assert (tmp_path / f"table_{t}.md").read_text().startswith("# Table")
    assert not (tmp_path / "table_regret.json").exists()  # beyond the study: on request (--regret)
    for f in FIGURES:
        assert os.path.getsize(tmp_path / "figures" / f"fig_{f}.png") > 1000
    t31 = {r["strategy"]: r for r in json.loads((tmp_path / "table_3_1.json").read_text())["rows"]}
    assert {"pure thermal", "PMP", "SDP", "ECMS", "SDP unconstrained", "ECMS unconstrained"} <= set(t31)
    for r in t31.values():
        assert {"fuel_l_per_100km", "fuel_l_per_100km_cycle_mean", "engine_events_per_min", "final_soc_pct",
                "gain_vs_thermal_pct", "gain_vs_thermal_pct_cycle_mean"} <= set(r)


@pytest.mark.study
def test_reproduce_with_regret_writes_the_regret_table(tmp_path):
    """About an hour on 2 cores: the DP under the rules on random100, twice."""
    from hevjax._cli import main

    assert main(["reproduce", "--out", str(tmp_path), "--quiet", "--regret"]) == 0
    regret = json.loads((tmp_path / "table_regret.json").read_text())["rows"]
    assert {(r["rules"], r["strategy"]) for r in regret} == {
        (rules, s) for rules in ("20 s dwell", "all four rules")
        for s in ("DP under the rules", "SDP", "ECMS", "ecms-predictive")}
    for r in regret:
        assert r["gap_pct"] is not None and r["gap_pct"] >= -0.5  # the optimum under the same rules, to its grid
    assert (tmp_path / "table_regret.md").read_text().startswith("# Regret")
    assert json.loads((tmp_path / "table_predictive_sweep.json").read_text())["rows"]
