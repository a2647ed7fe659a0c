"""Faults and bad inputs: physical limits enforced, infeasibility loud, inputs checked before work.

The audit of issue 15, row by row, and where each is tested:

1. impossible runs (a 20 % climb at 130 km/h): SOC within the window for every strategy, the
   demand unmet counted, DP/PMP infeasible with exit code 3 and no fuel figure -- here;
2. corrupt artefacts and the cache: here (CLI) and tests/test_robustness_artefacts.py;
3. time-step mismatch: here (CLI) and tests/test_robustness_inputs.py (library);
4. sizes before allocation: here; YAML alias bombs: tests/test_robustness_inputs.py;
5. output targets checked before work: here;
6. tampered artefacts: tests/test_robustness_artefacts.py;
7. zero-distance cycles, strict JSON: here;
8. CLI gaps (empty --cycles, --soc-points 0, --kp nan, --s0 -5, --strict): here; implausible
   values (slope, mass, power, capacity): tests/test_robustness_inputs.py;
9. messages (binary CSV, 1e-3 in YAML, trailing blank lines, --resample, close names):
   tests/test_robustness_inputs.py; SIGINT: here.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

import hevjax
from hevjax._cli import EXIT_INFEASIBLE, main
from hevjax._cycles import Cycle
from conftest import cache_folder_sharing_programs
from hevjax._powertrain import Status

N_STEPS = 60
N_TORQUES = 11


def _strict_loads(text):
    def refuse(token):
        raise ValueError(f"non-strict JSON token {token}")

    return json.loads(text, parse_constant=refuse)


def _climb_csv(path, seconds=120, kmh=130.0, grade_pct=20.0):
    t = np.arange(seconds + 1)
    v = np.minimum(t * kmh / 25.0, kmh)
    path.write_text("time_s,speed_kmh,grade_pct\n" + "".join(f"{a},{b:.3f},{grade_pct}\n" for a, b in zip(t, v)))
    return path


# ---------------------------------------------------------------------------------------------
# 1. the SOC window is physical, for every strategy, on any input


@pytest.fixture(scope="module")
def small_sdp(params):
    grid = hevjax.sdp_grid(params, n_soc=5, speed_step=6.0, acceleration_step=1.0, acceleration_limit=3.0)
    m, _ = hevjax.sdp_solve(params, grid=grid, n_torques=5, max_iterations=6)
    return m


@pytest.fixture(scope="module")
def small_lookahead(params):
    return hevjax.lookahead_table(params, horizon_s=5.0, soc_points=3, n_torques=5, factor=(1.0, 3.0, 5.0),
                                  speed_step=6.0, acceleration_step=1.0, acceleration_limit=3.0)


def _random_cycle(accelerations, grades):
    v = np.zeros(N_STEPS + 1)
    for k, a in enumerate(accelerations):
        v[k + 1] = min(max(v[k] + a, 0.0), 150 / 3.6)
    slope = np.repeat(np.arctan(np.asarray(grades)), -(-(N_STEPS + 1) // len(grades)))[: N_STEPS + 1]
    return Cycle(name="random", speed=v, slope=slope)


def _controllers(params, cycle, sdp_map, lookahead):
    """(name, controller, per_cycle) of every strategy on ``cycle``."""
    pmp = hevjax.pmp_solve(params, [cycle], n_torques=N_TORQUES, iterations=6, bucket_steps=N_STEPS)
    dp = hevjax.dp_solve_cycles(params, [cycle], n_soc=81, n_torques=N_TORQUES, bucket_steps=N_STEPS,
                                refine_infeasible=False)
    return [("thermal", hevjax.Thermal(), False),
            ("heuristic", hevjax.Heuristic.from_config(), False),
            ("ecms", hevjax.ECMS(s0=jnp.asarray(2.5), kp=jnp.asarray(2.0), psi=jnp.asarray(0.0),
                                 n_torques=N_TORQUES), False),
            ("ecms-predictive", hevjax.MinimumDwell(
                inner=hevjax.PredictiveECMS(s0=jnp.asarray(2.5), kp=jnp.asarray(2.0), psi=jnp.asarray(1e-4),
                                            lookahead_weight=jnp.asarray(1.0), table=lookahead, n_torques=N_TORQUES),
                min_dwell=jnp.asarray(5.0), soc_margin=jnp.asarray(0.02), steep_deceleration=jnp.asarray(1.5)), False),
            ("sdp", hevjax.SDP(map=sdp_map), False),
            ("pmp", hevjax.PMP(costate=jnp.asarray(pmp.costate), n_torques=N_TORQUES), True),
            ("dp", hevjax.Replay(choice=jnp.asarray(dp.choice[0])[None], n_torques=N_TORQUES), True)]


def _check_run(params, name, sol):
    tr, mask = sol.trajectory, np.asarray(sol.mask)
    soc = np.asarray(tr.soc)[mask]
    lo, hi = float(params.battery.soc_min), float(params.battery.soc_max)
    assert soc.min() >= lo - 1e-12 and soc.max() <= hi + 1e-12, (name, soc.min(), soc.max())
    for leaf in jax.tree_util.tree_leaves((tr, sol.summary)):
        a = np.asarray(leaf)
        if a.dtype.kind == "f":
            assert np.all(np.isfinite(a)), name
    unmet = ((np.asarray(tr.status) & Status.DEMAND_UNMET) != 0) & mask
    assert int(sol.summary.unmet_steps[0]) == int(unmet.sum()), name
    assert np.all((np.asarray(tr.unmet_torque)[mask] > 0) == unmet[mask]), name
    s = sol.summary
    assert lo - 1e-12 <= float(s.soc_min[0]) and float(s.soc_max[0]) <= hi + 1e-12


@pytest.mark.slow  # every strategy on hypothesis' traces, about 2 min; each strategy's window is pinned in the fast set
@settings(max_examples=5, deadline=None)
@given(accelerations=st.lists(st.floats(-3.0, 3.0), min_size=N_STEPS, max_size=N_STEPS),
       grades=st.lists(st.floats(-0.20, 0.20), min_size=4, max_size=4))
def test_every_strategy_keeps_soc_in_the_window(params, small_sdp, small_lookahead, accelerations, grades):
    cycle = _random_cycle(accelerations, grades)
    batch = hevjax.batch_cycles([cycle])
    for name, ctrl, per_cycle in _controllers(params, cycle, small_sdp, small_lookahead):
        run = hevjax.simulate_per_cycle if per_cycle else hevjax.simulate
        _check_run(params, name, run(params, ctrl, batch, trajectory=True))


@pytest.mark.slow
def test_climb_online_strategies_stay_in_window_and_count_unmet(params, small_sdp, tmp_path):
    cycle = hevjax.load_cycle_csv(_climb_csv(tmp_path / "climb.csv", seconds=200))
    batch = hevjax.batch_cycles([cycle])
    for ctrl in (hevjax.Heuristic.from_config(), hevjax.ECMS(s0=jnp.asarray(2.5), kp=jnp.asarray(2.0),
                                                             psi=jnp.asarray(0.0)), hevjax.SDP(map=small_sdp)):
        sol = hevjax.simulate(params, ctrl, batch, trajectory=True)
        _check_run(params, type(ctrl).__name__, sol)
        assert int(sol.summary.unmet_steps[0]) > 100  # the climb cannot be driven
        assert float(sol.summary.soc_final[0]) >= 0.30
    r = hevjax.run_strategy(params, hevjax.Heuristic.from_config(), [cycle], name="heuristic")
    row = r["per_cycle"]["climb"]
    assert not r.feasible and not row["feasible"] and "demand unmet" in row["infeasible_reasons"][0]
    assert row["fuel_l_per_100km_corrected"] > 0  # no negative corrected fuel


def test_least_unmet_fallback_prefers_full_torque(params):
    # a demand beyond engine and motor: no candidate is admissible, the fallback delivers the most
    d = hevjax.Demand(speed=jnp.asarray(30.0), acceleration=jnp.asarray(2.5), slope=jnp.asarray(0.2),
                      gear=jnp.asarray(3, jnp.int32))
    state = hevjax.PowertrainState(soc=jnp.asarray(0.3), engine_on=jnp.asarray(True))
    ctrl = hevjax.ECMS(s0=jnp.asarray(2.5), kp=jnp.asarray(0.0), psi=jnp.asarray(0.0), n_torques=N_TORQUES)
    control, _ = ctrl.step(params, state, None, d)
    full = hevjax.engine_candidates(params, d, N_TORQUES).engine_torque[N_TORQUES]
    assert bool(control.engine_on) and float(control.engine_torque) == pytest.approx(float(full))


@pytest.mark.parametrize("strategy", [pytest.param("dp", marks=pytest.mark.slow), "pmp"])
def test_cli_climb_optimum_is_infeasible(strategy, tmp_path, capsys):
    csv = _climb_csv(tmp_path / "climb.csv")
    out = tmp_path / "out.json"
    code = main(["simulate", "--strategy", strategy, "--cycles", str(csv), "--json", str(out), "--quiet"])
    captured = capsys.readouterr()
    assert code == EXIT_INFEASIBLE
    assert f"{strategy} is infeasible on 1 of 1 cycle(s)" in captured.err and "--allow-infeasible" in captured.err
    data = _strict_loads(out.read_text())
    row = data["per_cycle"]["climb"]
    assert data["feasible"] is False and data["infeasible_cycles"] == ["climb"]
    assert row["fuel_l_per_100km"] is None and row["fuel_l_per_100km_corrected"] is None
    assert "infeasible optimum" in row["undefined"]["fuel_l_per_100km"]
    assert data["fuel_l_per_100km_corrected"] is None and data["undefined"]["fuel_l_per_100km_corrected"]
    assert 0.30 - 1e-12 <= row["soc_min"] and row["soc_max"] <= 0.70 + 1e-12
    line = next(x for x in captured.out.splitlines() if x.startswith("climb"))
    assert "INFEASIBLE" in line and line.split()[1] == "-"  # no fuel figure that looks valid
    assert main(["simulate", "--strategy", strategy, "--cycles", str(csv), "--quiet", "--allow-infeasible"]) == 0


# ---------------------------------------------------------------------------------------------
# 2. corrupt cache and map files through the CLI


def _small_sdp_config(tmp_path):
    cfg = yaml.safe_load(open(hevjax._config.default_strategies_path()))
    cfg["sdp"].update(soc_points=5, speed_step_m_s=6.0, acceleration_step_m_s2=1.0, acceleration_limit_m_s2=3.0,
                      torques=5)
    path = tmp_path / "strategies.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.slow
def test_cli_corrupt_cached_map_is_resolved_and_map_option_names_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path / "cache"))
    cfg = _small_sdp_config(tmp_path)
    args = ["simulate", "--strategy", "sdp", "--cycles", "nedc", "--strategy-config", str(cfg), "--quiet"]
    assert main(args) == 0
    (entry,) = (tmp_path / "cache").glob("sdp-*.eqx")
    entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 2])  # truncated
    capsys.readouterr()
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "warning" in err and entry.name in err
    hevjax.load_sdp_map(entry)  # replaced by a valid map
    entry.write_bytes(entry.read_bytes()[:100])
    assert main(args + ["--map", str(entry)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hevjax: error:") and str(entry) in err


# ---------------------------------------------------------------------------------------------
# 3. time steps, 4. sizes, 5. outputs before work


def _vehicle_yaml(tmp_path, **changes):
    cfg = yaml.safe_load(open(hevjax._config.default_config_path()))
    for dotted, value in changes.items():
        section, key = dotted.split(".")
        cfg[section][key] = value
    path = tmp_path / "vehicle.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_cli_time_step_mismatch_names_both_steps(tmp_path, capsys):
    cfg = _vehicle_yaml(tmp_path, **{"simulation.time_step_s": 2.0})
    assert main(["simulate", "--config", str(cfg), "--cycles", "nedc", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "sampled every 1 s" in err and "time step is 2 s" in err and "--resample" in err
    assert main(["simulate", "--config", str(cfg), "--cycles", "nedc", "--quiet", "--resample",
                 "--json", str(tmp_path / "r.json")]) == 0
    one = json.loads((tmp_path / "r.json").read_text())
    assert one["distance_km"] == pytest.approx(hevjax.load_cycle("nedc").distance / 1e3, rel=2e-3)


@pytest.mark.parametrize("grid, what", [
    (dict(n_soc=10_000), "needs about"),
    (dict(speed_step=0.001), "TB"),
])
def test_sdp_grid_too_big_fails_before_allocating(params, grid, what):
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=what) as info:
        hevjax.sdp_solve(params, grid=hevjax.sdp_grid(params, **grid))
    assert time.perf_counter() - t0 < 5.0
    assert "GiB" in str(info.value) and "HEVJAX_MEMORY_LIMIT_GB" in str(info.value)


def test_sdp_torques_too_many_and_the_limit_is_overridable(params, monkeypatch):
    grid = hevjax.sdp_grid(params)
    with pytest.raises(ValueError, match=r"100002 controls needs about .* above the limit of 8 GiB"):
        hevjax.sdp_solve(params, grid=grid, n_torques=100_000)
    monkeypatch.setenv("HEVJAX_MEMORY_LIMIT_GB", "0.001")
    with pytest.raises(ValueError, match="above the limit of 0.001 GiB"):
        hevjax.sdp_solve(params, grid=grid)
    monkeypatch.setenv("HEVJAX_MEMORY_LIMIT_GB", "lots")
    with pytest.raises(ValueError, match="HEVJAX_MEMORY_LIMIT_GB = 'lots'"):
        hevjax.sdp_solve(params, grid=grid)


def test_cli_sdp_solve_too_big(tmp_path, capsys):
    assert main(["sdp", "solve", "--soc-points", "100000", "--out", str(tmp_path / "m.npz"), "--quiet"]) == 2
    assert "needs about" in capsys.readouterr().err
    assert not (tmp_path / "m.npz").exists()


def test_dp_too_big_fails_before_allocating(params):
    cycle = hevjax.load_cycle("nedc")
    with pytest.raises(ValueError, match="the DP of 1 cycle"):
        hevjax.dp_solve_cycles(params, [cycle], n_soc=2_000_001)


@pytest.fixture
def no_work(monkeypatch):
    """Any simulation or solve fails the test: the command must stop before them."""
    def forbidden(*a, **k):
        raise AssertionError("work started before the inputs were checked")

    for mod, name in (("hevjax._study", "build_strategy"), ("hevjax._study", "run_strategy"),
                      ("hevjax._study", "calibrate_ecms"), ("hevjax._sdp", "sdp_solve"),
                      ("hevjax.study", "reproduce")):
        monkeypatch.setattr(f"{mod}.{name}", forbidden)


@pytest.mark.parametrize("args", [
    ["simulate", "--json", "{dir}"],
    ["compare", "--strategies", "thermal", "--cycles", "nedc", "--json", "{dir}"],
    ["calibrate", "ecms", "--cycles", "nedc", "--s0", "2.5", "--json", "{dir}"],
    ["sdp", "solve", "--out", "{dir}"],
    ["reproduce", "--out", "{file}"],
    ["simulate", "--json", "{file}/sub/r.json"],
])
def test_cli_output_targets_checked_before_work(args, tmp_path, no_work, capsys):
    (tmp_path / "f.txt").write_text("x")
    argv = [a.format(dir=tmp_path, file=tmp_path / "f.txt") for a in args] + ["--quiet"]
    t0 = time.perf_counter()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("hevjax: error:") and ("folder" in err or "file" in err)
    assert time.perf_counter() - t0 < 10.0


def test_cli_unusable_cache_folder_checked_before_work(tmp_path, monkeypatch, no_work, capsys):
    (tmp_path / "cache").write_text("not a folder")
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path / "cache"))
    assert main(["simulate", "--strategy", "sdp", "--quiet"]) == 2
    assert "the cache folder (HEVJAX_CACHE_DIR)" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# 7. zero distance, strict JSON


def test_zero_distance_cycle_gives_strict_json_with_reasons(tmp_path, capsys):
    csv = tmp_path / "parked.csv"
    csv.write_text("time_s,speed_kmh\n" + "".join(f"{t},0\n" for t in range(61)))
    out = tmp_path / "z.json"
    assert main(["simulate", "--strategy", "heuristic", "--cycles", str(csv), "--json", str(out), "--quiet"]) == 0
    text = out.read_text()
    assert "NaN" not in text and "Infinity" not in text
    data = _strict_loads(text)
    row = data["per_cycle"]["parked"]
    assert row["fuel_l_per_100km"] is None and "zero distance" in row["undefined"]["fuel_l_per_100km"]
    assert data["fuel_l_per_100km"] is None and "zero distance" in data["undefined"]["fuel_l_per_100km"]
    assert row["gain_vs_thermal_pct"] is None and row["fuel_g"] >= 0
    capsys.readouterr()
    main(["simulate", "--strategy", "heuristic", "--cycles", str(csv), "--json", "-", "--quiet"])
    _strict_loads(capsys.readouterr().out)


def test_write_json_never_writes_non_finite(tmp_path):
    hevjax._io.write_json(tmp_path / "a.json", dict(a=float("nan"), b=[float("inf"), 1.0], c=np.float64("-inf")))
    assert _strict_loads((tmp_path / "a.json").read_text()) == dict(a=None, b=[None, 1.0], c=None)


# ---------------------------------------------------------------------------------------------
# 8. CLI gaps, 9. messages


@pytest.mark.parametrize("args, message", [
    (["simulate", "--cycles", ""], r"--cycles ''; allowed"),
    (["sdp", "solve", "--soc-points", "0", "--out", "m.npz"], r"--soc-points 0; allowed: an integer >= 3"),
    (["calibrate", "ecms", "--kp", "nan", "--cycles", "nedc"], r"--kp 'nan'; allowed: .*finite"),
    (["calibrate", "ecms", "--s0", "-5", "--cycles", "nedc"], r"--s0 -5.0; allowed: a finite number > 0"),
    (["calibrate", "ecms", "--s0", "inf", "--cycles", "nedc"], r"--s0 inf; allowed"),
    (["calibrate", "sdp", "--alpha", "-1", "--cycles", "nedc"], r"--alpha '-1'"),
    (["simulate", "--strategy", "sdp", "--map", "/no/such/map.npz"], r"--map '/no/such/map.npz': no such file"),
])
def test_cli_gaps(args, message, tmp_path, monkeypatch, capsys, no_work):
    import re

    monkeypatch.chdir(tmp_path)
    assert main(args + ["--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hevjax: error:") and re.search(message, err), err


def test_cli_strict_makes_implausible_values_errors(tmp_path, capsys):
    csv = tmp_path / "steep.csv"
    csv.write_text("time_s,speed_kmh,slope_rad\n" + "".join(f"{t},{min(t, 10)},3\n" for t in range(20)))
    assert main(["simulate", "--cycles", str(csv), "--quiet", "--strict"]) == 2
    assert "implausible" in capsys.readouterr().err
    cfg = _vehicle_yaml(tmp_path, **{"chassis.mass_kg": 1.93})
    assert main(["simulate", "--config", str(cfg), "--cycles", "nedc", "--quiet", "--strict"]) == 2
    assert "chassis.mass_kg = 1.93 kg" in capsys.readouterr().err
    code = main(["simulate", "--config", str(cfg), "--cycles", "nedc", "--quiet", "--allow-infeasible"])
    err = capsys.readouterr().err
    assert code == 0 and err.startswith("hevjax: warning:") and "chassis.mass_kg" in err


def test_initial_soc_outside_the_window_is_refused(params):
    batch = hevjax.batch_cycles([hevjax.load_cycle("nedc")])
    with pytest.raises(ValueError, match=r"initial SOC \[0.1\]; allowed: within the SOC window \[0.3, 0.7\]"):
        hevjax.simulate(params, hevjax.Thermal(), batch, initial_soc=0.1)


def test_sigint_exits_130_with_one_line(tmp_path):
    env = dict(os.environ, HEVJAX_CACHE_DIR=cache_folder_sharing_programs(tmp_path / "cache"))
    proc = subprocess.Popen([sys.executable, "-m", "hevjax", "compare", "--strategies", "thermal,heuristic",
                             "--cycles", "random100"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=env)
    lines = []
    for line in proc.stderr:  # interrupt once the work has started
        lines.append(line)
        if "simulating" in line:
            break
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    err = "".join(lines) + proc.stderr.read()
    proc.wait(timeout=60)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "hevjax: interrupted" and "Traceback" not in err


def test_an_interrupt_lost_on_the_way_still_ends_the_command(monkeypatch, capsys):
    """A KeyboardInterrupt dropped where Python drops exceptions (a finalizer, a callback) must not
    let the command run on: the next progress line and the command's end raise it again."""
    import hevjax._cli as cli

    ran_on = []

    def command(args):
        try:
            os.kill(os.getpid(), signal.SIGINT)  # the handler of main raises here ...
            time.sleep(1.0)
        except KeyboardInterrupt:
            pass  # ... and something swallows it
        cli._log(args)("the next phase")
        ran_on.append(True)
        return 0

    monkeypatch.setattr(cli, "_cycles_list", command)
    before = signal.getsignal(signal.SIGINT)
    assert cli.main(["cycles", "list"]) == 130
    assert not ran_on and capsys.readouterr().err.strip().splitlines()[-1] == "hevjax: interrupted"
    assert signal.getsignal(signal.SIGINT) is before  # main leaves the handler as it found it


def test_unwritable_cache_warns_and_keeps_the_result(params, tmp_path, monkeypatch):
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path))
    spec = hevjax.load_strategy_config(_small_sdp_config(tmp_path)).sdp

    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr("hevjax._sdp.save_sdp_map", refuse)
    with pytest.warns(hevjax.CacheWarning, match="cannot be written .*the map is used but not cached"):
        m, path, cached = hevjax.cached_sdp_map(params, spec)
    assert not cached and not os.path.exists(path) and m.engine_on.shape[0] == 5
