"""The study's metrics on hand-built traces, the heuristic strategy, sweeps and `hevjax compare`."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import hevjax
from hevjax._cli import main
from hevjax._metrics import DWELL_BIN_EDGES_S, dwell_times, pathway_efficiencies, soc_corrected_fuel


class Scripted(hevjax.AbstractController):
    """Test controller: engine state and torque from a fixed schedule (state: the step counter)."""

    engine_on: jax.Array
    engine_torque: jax.Array

    def init(self, params):
        return jnp.zeros((), jnp.int32)

    def step(self, params, state, k, demand):
        return hevjax.Control(engine_on=self.engine_on[k], engine_torque=self.engine_torque[k]), k + 1


def _cruise(n_steps, speed=15.0):
    v = np.full(n_steps + 1, speed)
    return hevjax.Cycle("cruise", v, np.zeros_like(v))


def _schedule(on):
    on = np.asarray(on, bool)
    return Scripted(engine_on=jnp.asarray(on), engine_torque=jnp.where(jnp.asarray(on), 60.0, 0.0))


def test_events_and_dwell_times(params):
    # off 5, on 12, off 30, on 3, off 25 (s): events at 5, 17, 47, 50 -> dwell 12, 30, 3
    on = np.r_[np.zeros(5), np.ones(12), np.zeros(30), np.ones(3), np.zeros(25)]
    sol = hevjax.simulate(params, _schedule(on), hevjax.batch_cycles([_cruise(on.size)]), trajectory=True)
    s = sol.summary
    assert int(s.engine_events[0]) == 4
    assert int(s.dwells[0]) == 3 and int(s.short_dwells[0]) == 2
    expected = np.histogram([12, 30, 3], bins=DWELL_BIN_EDGES_S)[0]
    np.testing.assert_array_equal(np.asarray(s.dwell_histogram[0]), expected)
    np.testing.assert_array_equal(dwell_times(sol.trajectory.engine_on[0], sol.mask[0]), [12, 30, 3])
    assert float(s.engine_on_time[0]) == 15.0
    assert float(s.events_per_minute[0]) == pytest.approx(4 / (on.size / 60))


@given(runs=st.lists(st.integers(1, 40), min_size=1, max_size=12))
def test_dwell_times_property(runs):
    on = np.concatenate([np.full(n, i % 2 == 1) for i, n in enumerate([3] + runs)])
    # events at every run boundary; dwell times are the interior runs
    np.testing.assert_array_equal(dwell_times(on), runs[:-1])


@given(f0=st.floats(0.1, 5.0), slope=st.floats(-50.0, 50.0),
       deltas=st.lists(st.floats(-0.2, 0.2), min_size=2, max_size=5, unique=True))
def test_soc_correction_exact_on_linear_relation(f0, slope, deltas):
    d = np.asarray(deltas)
    if np.ptp(d) < 1e-3:
        return
    fuel = f0 + slope * d
    assert soc_corrected_fuel(fuel[:, None], d[:, None])[0] == pytest.approx(f0, rel=1e-9, abs=1e-12)


def test_soc_correction_without_soc_change_is_the_mean():
    assert soc_corrected_fuel(np.array([[2.0], [2.0]]), np.zeros((2, 1)))[0] == 2.0


@pytest.fixture(scope="module")
def some_cycles():
    return hevjax.load_cycles("wltc_class3b,artemis_urban,us06")


def test_pathway_sum_rules_thermal(params, some_cycles):
    sol = hevjax.simulate(params, hevjax.Thermal(), hevjax.batch_cycles(some_cycles), trajectory=True)
    s, t, mask = sol.summary, sol.trajectory, np.asarray(sol.mask)
    p = {k: np.asarray(v) for k, v in s.pathway.items()}
    e_fuel = np.asarray(s.fuel) * float(params.fuel_lhv)
    np.testing.assert_allclose(p["direct_in"] + p["recharge_in"], e_fuel, rtol=1e-12)
    eff = pathway_efficiencies(p)
    np.testing.assert_allclose(eff["z_direct"], 1.0)
    np.testing.assert_allclose(eff["eta_powertrain"], eff["eta_direct"])
    # direct-pathway output = engine energy at the wheels = positive traction energy met by the engine
    wheel = np.where(mask & (np.asarray(t.wheel_torque) > 0) & ((np.asarray(t.status) & 1) == 0),
                     np.asarray(t.wheel_torque * t.wheel_speed), 0.0).sum(1) * float(params.time_step)
    out = p["direct_in"] - p["direct_lost"]
    unmet = np.asarray(s.unmet_steps) > 0
    np.testing.assert_allclose(out[~unmet], wheel[~unmet], rtol=1e-9)
    assert np.all((eff["eta_direct"] > 0.15) & (eff["eta_direct"] < 0.4))


def test_pathway_sum_rules_hybrid(params, some_cycles):
    s = hevjax.simulate(params, hevjax.Heuristic.from_config(), hevjax.batch_cycles(some_cycles)).summary
    p = {k: np.asarray(v) for k, v in s.pathway.items()}
    np.testing.assert_allclose(p["direct_in"] + p["recharge_in"], np.asarray(s.fuel) * float(params.fuel_lhv),
                               rtol=1e-12)
    eff = pathway_efficiencies(p)
    for k in ("eta_direct", "eta_recharge", "eta_discharge", "eta_indirect", "eta_powertrain"):
        assert np.all((eff[k] > 0) & (eff[k] < 1)), k
    # Z_direct = 1 where no engine energy goes to the battery (the engine alone meets every demand)
    assert np.all((eff["z_direct"] > 0) & (eff["z_direct"] <= 1))
    np.testing.assert_allclose(eff["eta_indirect"], eff["eta_recharge"] * eff["eta_discharge"])
    z = eff["z_direct"]
    np.testing.assert_allclose(eff["eta_powertrain"], eff["eta_direct"] * z + eff["eta_indirect"] * (1 - z))
    assert np.all(eff["eta_indirect"] < eff["eta_direct"])
    for k in p:
        assert np.all(p[k] >= 0), k


@pytest.mark.slow
def test_heuristic_padded_equals_unpadded(params, some_cycles):
    h = hevjax.Heuristic.from_config()
    together = hevjax.simulate(params, h, hevjax.batch_cycles(some_cycles)).summary
    for i, cycle in enumerate(some_cycles):
        alone = hevjax.simulate(params, h, hevjax.batch_cycles([cycle])).summary
        for x, y in zip(jax.tree_util.tree_leaves(alone), jax.tree_util.tree_leaves(together)):
            np.testing.assert_allclose(np.asarray(y)[i], np.asarray(x)[0], rtol=1e-9, atol=1e-300)


def test_length_buckets_equal_one_batch(params, some_cycles):
    h = hevjax.Heuristic.from_config()
    one = hevjax.simulate(params, h, hevjax.batch_cycles(some_cycles)).summary
    buckets = hevjax.simulate_cycles(params, h, some_cycles, bucket_steps=300)
    for x, y in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(buckets)):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-9, atol=1e-300)


TRACES = []


class CountingHeuristic(hevjax.Heuristic):
    def step(self, params, state, controller_state, demand):
        TRACES.append(1)
        return super().step(params, state, controller_state, demand)


def _heuristics(values):
    base = hevjax.Heuristic.from_config()
    return [CountingHeuristic(soc_low=jnp.asarray(v), soc_high=base.soc_high, engine_min_power=base.engine_min_power,
                              acceleration_max=base.acceleration_max, charge_power_max=base.charge_power_max,
                              discharge_power_max=base.discharge_power_max, candidates=base.candidates)
            for v in values]


@pytest.mark.slow
def test_sweep_of_16_traces_once_and_equals_single_runs(params):
    cycles = hevjax.batch_cycles(hevjax.load_cycles("nedc,udds"))
    values = np.linspace(0.35, 0.5, 16)
    TRACES.clear()
    sweep = hevjax.simulate_sweep(params, hevjax.stack_controllers(_heuristics(values)), cycles).summary
    assert len(TRACES) == 1
    assert sweep.fuel.shape == (16, 2)
    hevjax.simulate_sweep(params, hevjax.stack_controllers(_heuristics(values + 0.01)), cycles)
    assert len(TRACES) == 1  # new values, same shapes: no retrace
    single = hevjax.simulate(params, _heuristics([values[5]])[0], cycles).summary
    np.testing.assert_allclose(np.asarray(sweep.fuel[5]), np.asarray(single.fuel), rtol=1e-12)


@pytest.mark.slow
def test_heuristic_keeps_soc_window_on_random100(params):
    cycles = hevjax.batch_cycles(hevjax.load_random100())
    s = hevjax.simulate(params, hevjax.Heuristic.from_config(), cycles).summary
    assert float(s.soc_min.min()) >= 0.30 and float(s.soc_max.max()) <= 0.70
    assert int(s.infeasible_steps.sum()) == 0 and int(s.unmet_steps.sum()) == 0
    fuel = float(hevjax.fuel_l_per_100km(params, s.fuel.sum(), s.distance.sum()))
    thermal = hevjax.simulate(params, hevjax.Thermal(), cycles).summary
    assert fuel < 0.9 * float(hevjax.fuel_l_per_100km(params, thermal.fuel.sum(), thermal.distance.sum()))


def test_assist_mode_keeps_regeneration_off_the_top_of_the_window(params):
    """Fig. 2.3 as printed (soc_assist 1.0) charges US06 to the top of the window by regeneration
    alone (the engine meets the demand, the motor never discharges); the assist mode keeps it
    below, and it is the printed rule until the SOC reaches soc_assist."""
    shipped = hevjax.Heuristic.from_config()
    printed = eqx.tree_at(lambda h: h.soc_assist, shipped, jnp.asarray(1.0))
    c = hevjax.batch_cycles([hevjax.load_cycle("us06")])
    a = hevjax.simulate(params, shipped, c, trajectory=True)
    b = hevjax.simulate(params, printed, c, trajectory=True)
    soc_a, soc_b = np.asarray(a.trajectory.soc[0]), np.asarray(b.trajectory.soc[0])
    assert soc_b.max() > 0.699 and soc_a.max() < 0.69
    first = int(np.argmax(soc_b >= float(shipped.soc_assist)))  # the step that first reaches soc_assist
    np.testing.assert_array_equal(soc_a[:first + 1], soc_b[:first + 1])
    assert int(a.summary.infeasible_steps[0]) == 0


@pytest.mark.parametrize("mutate, message", [
    (lambda h: h.update(soc_low=0.7), r"heuristic.soc_low = 0.7: must be < heuristic.soc_high = 0.55"),
    (lambda h: h.update(candidates=0), r"heuristic.candidates = 0: out of range; must be > 0"),
    (lambda h: h.update(soc_assist=0.5), r"heuristic.soc_assist = 0.5: must be > heuristic.soc_high = 0.55 \(1.0: no"),
    (lambda h: h.update(assist_power_kw=-1.0), r"heuristic.assist_power_kw = -1.0: out of range; must be >= 0"),
    (lambda h: h.pop("soc_high"), r"heuristic.soc_high: missing key"),
    (lambda h: h.update(gain=1), r"heuristic.gain: unknown key"),
])
def test_bad_strategy_config(mutate, message):  # mutations of the heuristic section
    import yaml

    raw = yaml.safe_load(hevjax._config.default_strategies_path().read_text())
    mutate(raw["heuristic"])
    with pytest.raises(ValueError, match=message):
        hevjax.load_strategy_config(raw)


@pytest.mark.parametrize("mutate, message", [
    (lambda e: e.update(equivalence_factor="fast"), r"ecms.equivalence_factor = 'fast': must be 'auto' or a finite"),
    (lambda e: e.update(equivalence_factor=-1.0), r"ecms.equivalence_factor = -1.0: out of range; must be > 0"),
    (lambda e: e.update(kp=float("nan")), r"ecms.kp = nan: must be a finite number"),
    (lambda e: e.update(psi_kg_per_event=-1e-3), r"ecms.psi_kg_per_event = -0.001: out of range; must be >= 0"),
])
def test_bad_ecms_config(mutate, message):
    import yaml

    raw = yaml.safe_load(hevjax._config.default_strategies_path().read_text())
    mutate(raw["ecms"])
    with pytest.raises(ValueError, match=message):
        hevjax.load_strategy_config(raw)


def test_ecms_config_auto_and_number():
    import yaml

    raw = yaml.safe_load(hevjax._config.default_strategies_path().read_text())
    assert hevjax.load_strategy_config(raw).ecms.s0 is None
    raw["ecms"]["equivalence_factor"] = 2.5
    assert hevjax.load_strategy_config(raw).ecms.s0 == 2.5


def test_shipped_strategy_config_identical_to_configs_dir():
    import pathlib

    repo = pathlib.Path(__file__).resolve().parents[1]
    assert hevjax._config.default_strategies_path().read_bytes() == (repo / "configs" / "strategies.yaml").read_bytes()


def test_cli_compare_json(tmp_path, capsys):
    out = tmp_path / "cmp.json"
    # a 3.5 m/s^2 kick at 72 km/h: the engine alone falls 1.9 m/s short in one step, beyond the
    # trace-miss tolerance (1 m/s): flagged, exit code 3; the hybrid meets it
    speed = np.concatenate([np.linspace(0.0, 20.0, 41), [23.5], np.full(60, 23.5), np.linspace(23.5, 0.0, 25)])
    kick = tmp_path / "kick.csv"
    kick.write_text("time_s,speed_kmh\n" + "".join(f"{t},{float(v) * 3.6!r}\n" for t, v in enumerate(speed)))
    assert main(["compare", "--strategies", "thermal,heuristic", "--cycles", f"nedc,{kick}", "--json", str(out),
                 "--quiet"]) == 3
    data = json.loads(out.read_text())
    assert data["strategies"]["thermal"]["infeasible_cycles"] == ["kick"]
    assert "beyond the trace-miss tolerance" in data["strategies"]["thermal"]["per_cycle"]["kick"]["infeasible_reasons"][0]
    assert data["strategies"]["heuristic"]["feasible"] is True
    keys = {"fuel_l_per_100km", "fuel_l_per_100km_corrected", "engine_events_per_min", "final_soc_mean",
            "final_soc_min", "soc_min", "soc_max", "gain_vs_thermal_pct", "per_cycle"}
    assert set(data["strategies"]) == {"thermal", "heuristic"}
    for r in data["strategies"].values():
        assert keys <= set(r) and set(r["per_cycle"]) == {"nedc", "kick"}
    assert data["strategies"]["thermal"]["gain_vs_thermal_pct"] == 0.0
    assert data["strategies"]["heuristic"]["gain_vs_thermal_pct"] > 5
    printed = capsys.readouterr().out
    assert "corrected" in printed and "heuristic" in printed


@pytest.mark.slow
def test_cli_compare_both_averages_and_kinds(tmp_path, capsys):
    out = tmp_path / "cmp.json"
    cycles = ["nycc", "udds", "wltc_class3b"]  # urban, suburban, mixed by hevjax.classify
    assert main(["compare", "--strategies", "thermal,heuristic", "--cycles", ",".join(cycles), "--json", str(out),
                 "--quiet", "--allow-infeasible"]) == 0
    data = json.loads(out.read_text())
    for r in data["strategies"].values():
        rows = [r["per_cycle"][c] for c in cycles]
        dist = np.array([x["distance_km"] for x in rows])
        for key in ("fuel_l_per_100km", "fuel_l_per_100km_corrected"):
            per = np.array([x[key] for x in rows])
            assert r[key] == pytest.approx(float((per * dist).sum() / dist.sum()), rel=1e-12)  # total / total
            assert r[key + "_cycle_mean"] == pytest.approx(float(per.mean()), rel=1e-12)
        # total / total is fuel over distance
        fuel_l = sum(x["fuel_g"] for x in rows) / 1e3 / 0.745
        assert r["fuel_l_per_100km"] == pytest.approx(100 * fuel_l / dist.sum(), rel=1e-9)
        assert {x["kind"] for x in rows} == {"urban", "suburban", "mixed"}
        assert set(r["by_kind"]) == {"urban", "suburban", "mixed"}
        for kind, k in r["by_kind"].items():
            (row,) = [x for x in rows if x["kind"] == kind]
            assert k["n_cycles"] == 1 and k["fuel_l_per_100km_cycle_mean"] == pytest.approx(row["fuel_l_per_100km"])
            assert k["gain_vs_thermal_pct"] == pytest.approx(row["gain_vs_thermal_pct"])
    h, t = data["strategies"]["heuristic"], data["strategies"]["thermal"]
    mean = "fuel_l_per_100km_corrected_cycle_mean"
    assert h["gain_vs_thermal_pct_cycle_mean"] == pytest.approx(100 * (1 - h[mean] / t[mean]))
    printed = capsys.readouterr().out
    assert "mean" in printed and "by cycle kind" in printed and "urban (1)" in printed


def test_cli_simulate_heuristic_json(tmp_path):
    out = tmp_path / "h.json"
    assert main(["simulate", "--strategy", "heuristic", "--cycles", "nedc", "--json", str(out), "--quiet"]) == 0
    r = json.loads(out.read_text())
    for key in ("fuel_l_per_100km", "fuel_l_per_100km_corrected", "engine_events_per_min", "final_soc_mean",
                "final_soc_min", "soc_min", "soc_max", "gain_vs_thermal_pct", "per_cycle", "distance_km",
                "duration_s"):
        assert key in r, key


@pytest.mark.slow
def test_cli_compare_default(capsys):
    # every strategy drives random100, the pure-thermal baseline too (its launches within the
    # trace-miss tolerance: docs/validation.md): exit 0, no strategy flagged
    assert main(["compare", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert "heuristic" in captured.out and "sdp" in captured.out and "thermal " in captured.out
    assert " !" not in captured.out and "infeasible" not in captured.err


def test_strategy_summary_is_typed_and_its_json_is_the_flat_record(params, some_cycles):
    cycles = some_cycles[:2]
    results = {name: hevjax.run_strategy(params, ctrl, cycles, name=name, info=info)
               for name, ctrl, info in (("thermal", hevjax.Thermal(), None),
                                        ("heuristic", hevjax.Heuristic.from_config(), dict(kp=1.5)))}
    r = results["heuristic"]
    assert isinstance(r, hevjax.StrategySummary) and r.settings == dict(kp=1.5) and r.wall_s > 0
    j = r.to_json()
    keys = list(j)
    # the settings spliced before per_cycle; wall_s after it; the sweep's flags absent until set
    assert keys.index("soc_correction_initial_socs") < keys.index("kp") < keys.index("per_cycle") < keys.index("wall_s")
    assert "soc_window_ok" not in j and "gain_vs_thermal_pct" not in j and "settings" not in j
    assert r["kp"] == 1.5 and r["fuel_l_per_100km_corrected"] == r.fuel_l_per_100km_corrected
    assert dict(r)["per_cycle"] is r.per_cycle and list(r.keys()) == keys
    hevjax.add_gains(results)
    g = results["heuristic"]
    assert g is not r and "gain_vs_thermal_pct" not in r  # a new summary; the old one unchanged
    assert list(g.to_json())[-2:] == ["gain_vs_thermal_pct", "gain_vs_thermal_pct_cycle_mean"]
    assert g["gain_vs_thermal_pct"] == pytest.approx(
        100 * (1 - g.fuel_l_per_100km_corrected / results["thermal"].fuel_l_per_100km_corrected))
    assert all("gain_vs_thermal_pct" in row for row in g.per_cycle.values())
    a = g.annotate(soc_window_ok=True, converged=[True, True])
    assert a.soc_window_ok and a.notes == dict(converged=[True, True]) and list(a.to_json())[-3] == "converged"
    with pytest.raises(KeyError, match=r"StrategySummary has no figure 'beta'; figures: \['strategy', "):
        g["beta"]
    with pytest.raises(ValueError, match=r"StrategySummary settings keys \['fuel_g'\]; allowed: names that are not"):
        hevjax.run_strategy(params, hevjax.Thermal(), cycles, info=dict(fuel_g=1.0))
