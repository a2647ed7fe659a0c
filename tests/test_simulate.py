"""Forward simulation, the pure-thermal baseline, padding, and the command line."""

import json

import jax
import numpy as np
import pytest

import hevjax
from hevjax._cli import main

STUDY_WLTC_THERMAL = 7.406  # l/100 km, thesis 1.2.3


@pytest.fixture(scope="module")
def wltc():
    return hevjax.load_cycle("wltc_class3b")


def _l100(params, summary, i=0):
    return float(hevjax.fuel_l_per_100km(params, summary.fuel[i], summary.distance[i]))


def test_thermal_wltc_within_5_percent_of_study(params, wltc):
    sol = hevjax.simulate(params, hevjax.Thermal(), hevjax.batch_cycles([wltc]))
    fuel = _l100(params, sol.summary)
    assert abs(fuel / STUDY_WLTC_THERMAL - 1) <= 0.05, fuel
    assert int(sol.summary.unmet_steps[0]) == 0
    assert float(sol.summary.distance[0]) == pytest.approx(wltc.distance, rel=1e-12)
    assert float(sol.summary.duration[0]) == 1800.0
    assert float(sol.summary.soc_final[0]) == 0.5


def test_padded_equals_unpadded_and_batch_equals_loop(params, all_cycles):
    picks = [c for c in all_cycles if c.name in ("nedc", "us06", "artemis_urban", "hwfet")]
    batch = hevjax.simulate(params, hevjax.Thermal(), hevjax.batch_cycles(picks)).summary
    for i, cycle in enumerate(picks):
        alone = hevjax.simulate(params, hevjax.Thermal(), hevjax.batch_cycles([cycle])).summary
        leaves = jax.tree_util.tree_leaves_with_path(alone)
        for (path, x), y in zip(leaves, jax.tree_util.tree_leaves(batch)):
            np.testing.assert_allclose(np.asarray(y)[i], np.asarray(x)[0], rtol=1e-12, atol=1e-300,
                                       err_msg=f"{cycle.name}{jax.tree_util.keystr(path)}")


def test_trajectory_matches_summary(params, wltc):
    sol = hevjax.simulate(params, hevjax.Thermal(), hevjax.batch_cycles([wltc], length=1901), trajectory=True)
    traj, mask = sol.trajectory, np.asarray(sol.mask)
    assert traj.fuel.shape == (1, 1900) and mask.sum() == 1800
    assert float(np.sum(np.asarray(traj.fuel)[mask])) == pytest.approx(float(sol.summary.fuel[0]), rel=1e-12)
    on = np.asarray(traj.engine_torque)[mask] > 0
    assert np.all(np.asarray(traj.engine_speed)[mask][on] >= 750 * np.pi / 30 - 1e-9)


TRACES = []


class CountingThermal(hevjax.Thermal):
    def step(self, params, state, controller_state, demand):
        TRACES.append(1)  # runs at trace time only
        return super().step(params, state, controller_state, demand)


def test_simulate_compiles_once_for_same_shapes(params, wltc):
    import equinox as eqx

    cycle = hevjax.load_cycle("nedc")
    hevjax.simulate(params, CountingThermal(), hevjax.batch_cycles([wltc, cycle]))
    n = len(TRACES)
    heavier = eqx.tree_at(lambda p: p.chassis.mass, params, params.chassis.mass * 1.1)
    hevjax.simulate(heavier, CountingThermal(), hevjax.batch_cycles([cycle, wltc]))
    assert len(TRACES) == n  # new values, same shapes: no retrace


def test_cli_simulate_json(tmp_path, capsys):
    out = tmp_path / "out.json"
    assert main(["simulate", "--strategy", "thermal", "--cycles", "wltc_class3b,nedc", "--json", str(out),
                 "--quiet"]) == 0
    data = json.loads(out.read_text())
    for key in ("fuel_l_per_100km", "distance_km", "duration_s", "per_cycle"):
        assert key in data
    assert set(data["per_cycle"]) == {"wltc_class3b", "nedc"}
    for r in data["per_cycle"].values():
        assert {"fuel_l_per_100km", "distance_km", "duration_s"} <= set(r)
    total = sum(r["fuel_g"] / 1e3 for r in data["per_cycle"].values())
    dist = sum(r["distance_km"] for r in data["per_cycle"].values())
    assert data["fuel_l_per_100km"] == pytest.approx(total / 0.745 / dist * 100, rel=1e-9)
    assert abs(data["per_cycle"]["wltc_class3b"]["fuel_l_per_100km"] / STUDY_WLTC_THERMAL - 1) <= 0.05
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]
    assert "wltc_class3b" in capsys.readouterr().out


def test_cli_csv_path_and_stdout_json(tmp_path, capsys):
    csv = tmp_path / "mine.csv"
    # standstill first: step 0 is in neutral, so a thermal launch there would be unmet (exit code 3)
    csv.write_text("time_s,speed_kmh\n" + "".join(f"{t},{max(min(t - 1, 31 - t), 0) * 3.0}\n"
                                                   for t in range(40)))
    assert main(["simulate", "--cycles", str(csv), "--json", "-", "--quiet"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert list(data["per_cycle"]) == ["mine"]


@pytest.mark.parametrize("args, message", [
    (["simulate", "--cycles", "nope"], r"cycle 'nope' is neither a shipped cycle"),
    (["simulate", "--cycles", "wltc_class3b,"], r"an empty name"),
    (["simulate", "--config", "/no/such.yaml"], r"no/such.yaml"),
])
def test_cli_errors(args, message, capsys):
    assert main(args + ["--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hevjax: error:")
    import re

    assert re.search(message, err), err


def test_grade_column(tmp_path):
    path = tmp_path / "hill.csv"
    path.write_text("time_s,speed_ms,grade_pct\n0,0,5\n1,1,5\n2,2,5\n")
    cycle = hevjax.load_cycle_csv(path)
    np.testing.assert_allclose(cycle.slope, np.arctan(0.05))
    np.testing.assert_allclose(cycle.speed, [0, 1, 2])
