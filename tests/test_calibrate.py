"""Gradient-based ECMS calibration: the relaxation tends to the exact strategy, its gradient is right,
the optimiser's result is judged by the exact ECMS, and the CLI."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hevjax
from hevjax._calibrate import ecms_from_vector, relaxed_rollout
from hevjax._cli import main

S0 = 2.9731


@pytest.fixture(scope="module")
def short(params):
    """The first 400 s of WLTC class 3b, as a one-cycle batch."""
    c = hevjax.load_cycle("wltc_class3b")
    cycle = hevjax.Cycle("wltc_400", c.speed[:401], c.slope[:401])
    return cycle, hevjax.batch_cycles([cycle])


@pytest.fixture(scope="module")
def rollout(params, short):
    _, b = short
    return jax.jit(lambda z, tau: relaxed_rollout(params, ecms_from_vector(z, S0), b.speed[0], b.slope[0],
                                                  b.n_steps[0], params.soc_initial, tau))


@settings(max_examples=6)
@given(kp=st.floats(0.0, 6.0), psi=st.sampled_from([0.0, 5e-5, 2e-4, 5e-4]), ds0=st.floats(-0.1, 0.1))
def test_relaxation_tends_to_the_exact_ecms(params, short, rollout, kp, psi, ds0):
    _, b = short
    exact = hevjax.simulate(params, hevjax.ECMS(s0=jnp.asarray(S0 + ds0), kp=jnp.asarray(kp), psi=jnp.asarray(psi)),
                            b).summary
    t = rollout(jnp.asarray([ds0 / 0.02, kp, psi / 1e-4]), 1e-14)
    assert float(t.fuel) == pytest.approx(float(exact.fuel[0]), rel=1e-6)
    assert float(t.soc_final) == pytest.approx(float(exact.soc_final[0]), abs=1e-7)
    assert float(t.engine_events) == pytest.approx(int(exact.engine_events[0]), abs=1e-3)
    assert float(t.soc_min) == pytest.approx(float(exact.soc_min[0]), abs=1e-7)


def test_relaxed_gradient_matches_finite_differences(params, rollout):
    def objective(z):
        t = rollout(z, 2e-5)
        return t.fuel - 0.1 * t.soc_final

    z = jnp.asarray([0.5, 2.0, 1.5])
    grad = jax.grad(objective)(z)
    assert np.all(np.isfinite(np.asarray(grad)))
    for i, h in enumerate([0.01, 0.01, 0.01]):  # psi is curved at tau = 2e-5: 0.05 is too coarse a step
        e = jnp.zeros(3).at[i].set(h)
        fd = (objective(z + e) - objective(z - e)) / (2 * h)
        assert float(grad[i]) == pytest.approx(float(fd), rel=0.1, abs=2e-7)


def test_relaxation_keeps_soc_in_window_and_is_smooth_in_psi(params, rollout):
    lo = params.battery.soc_min
    for psi in (0.0, 1.0, 5.0):
        t = rollout(jnp.asarray([0.0, 0.0, psi]), 1e-5)
        assert float(lo) <= float(t.soc_min) and float(t.soc_max) <= float(params.battery.soc_max)
    events = [float(rollout(jnp.asarray([0.0, 2.0, q]), 1e-5).engine_events) for q in np.linspace(0, 5, 6)]
    assert np.all(np.diff(events) < 0.5)  # more event cost, (expected) events do not rise


def test_gradient_calibration_is_judged_by_the_exact_strategy(params, short):
    cycle, _ = short
    r = hevjax.calibrate_ecms_gradient(params, [cycle], s0=S0, s0_reference=S0, kp=1.0, psi=5e-4,
                                       outer_iterations=2, inner_steps=2)
    assert r.gradient_evaluations == 4 + 2 * r.restorations
    assert r.exact_evaluations == 3 * (1 + r.restorations)
    assert len(r.history) == r.gradient_evaluations
    assert r.kp >= 0 and r.psi >= 0
    exact = hevjax.calibrate_ecms(params, [cycle], [r.kp], [r.psi], s0=r.s0)[0]
    assert exact["fuel_l_per_100km_corrected"] == pytest.approx(r.exact["fuel_l_per_100km_corrected"], rel=1e-12)
    assert r.exact["soc_window_ok"] == exact["soc_window_ok"]
    assert all(np.isfinite([h["lagrangian"], h["objective_l_per_100km"], h["max_violation"]]).all()
               for h in r.history)
    j = r.to_json()  # a typed result: strict JSON, the controller left out
    assert isinstance(r, hevjax.Result) and "controller" not in j and j["strategy_evaluations"] == r.strategy_evaluations
    assert json.loads(json.dumps(j, allow_nan=False))["exact"]["strategy"] == "ecms"


@pytest.mark.parametrize("kwargs, match", [
    (dict(outer_iterations=0), "outer_iterations 0"),
    (dict(temperature=(1e-5, 0.0)), "temperature"),
    (dict(kp=-1.0), "start kp -1.0"),
])
def test_gradient_calibration_rejects_bad_arguments(params, short, kwargs, match):
    with pytest.raises(ValueError, match=match):
        hevjax.calibrate_ecms_gradient(params, [short[0]], s0=S0, s0_reference=S0, **kwargs)


def test_cli_calibrate_gradient(tmp_path, capsys):
    out = tmp_path / "g.json"
    rc = main(["calibrate", "ecms", "--method", "gradient", "--cycles", "nedc", "--s0", "2.9731",
               "--outer-iterations", "1", "--inner-steps", "2", "--json", str(out), "--quiet"])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["method"] == "gradient" and data["strategy_evaluations"] == (2 + 3) * (1 + data["restorations"])
    assert {"s0", "kp", "psi_kg_per_event", "exact", "history", "wall_s"} <= set(data)
    assert "window" in capsys.readouterr().out
    rc = main(["calibrate", "ecms", "--method", "gradient", "--kp", "1,2", "--cycles", "nedc", "--quiet"])
    assert rc == 2
    assert "--method gradient takes one starting --kp" in capsys.readouterr().err


@pytest.fixture(scope="module")
def heuristic_rollout(params, short):
    from hevjax._calibrate import HeuristicRelaxation

    _, b = short
    rel = HeuristicRelaxation(base=hevjax.Heuristic.from_config())
    return jax.jit(lambda z, tau: rel.rollout(params, z, b.speed[0], b.slope[0], b.n_steps[0], params.soc_initial,
                                              tau))


@settings(max_examples=5)
@given(low=st.floats(0.40, 0.49), gap=st.floats(0.02, 0.15), p_min=st.floats(2e3, 2e4), a_max=st.floats(1.0, 3.0))
def test_relaxed_heuristic_tends_to_the_exact_strategy(params, short, heuristic_rollout, low, gap, p_min, a_max):
    # thresholds off the initial SOC 0.50: on a threshold exactly the exact rule (<=) and a sigmoid (1/2) differ
    from hevjax._calibrate import HEURISTIC_SCALES, heuristic_from_vector

    _, b = short
    z = jnp.asarray([low, low + gap, p_min, a_max]) / jnp.asarray(HEURISTIC_SCALES)
    exact = hevjax.simulate(params, heuristic_from_vector(z, hevjax.Heuristic.from_config()), b).summary
    t = heuristic_rollout(z, 1e-9)
    assert float(t.fuel) == pytest.approx(float(exact.fuel[0]), rel=1e-6)
    assert float(t.soc_final) == pytest.approx(float(exact.soc_final[0]), abs=1e-7)
    assert float(t.engine_events) == pytest.approx(int(exact.engine_events[0]), abs=1e-3)


@pytest.mark.slow  # 40 s; the relaxation of the heuristic is pinned in the fast set without the assist mode
def test_relaxed_heuristic_tends_to_the_exact_strategy_in_assist_mode(params, short):
    """soc_high 0.47, soc_assist 0.48 from SOC 0.50: the assist mode sets, then resets on this part."""
    from hevjax._calibrate import HEURISTIC_SCALES, HeuristicRelaxation

    _, b = short
    base = eqx.tree_at(lambda h: h.soc_assist, hevjax.Heuristic.from_config(), jnp.asarray(0.48))
    z = jnp.asarray([0.40, 0.47, 1e4, 2.0]) / jnp.asarray(HEURISTIC_SCALES)
    rel = HeuristicRelaxation(base=base)
    exact = hevjax.simulate(params, rel.controller(z), b, trajectory=True)
    soc = np.asarray(exact.trajectory.soc[0])
    assert soc.min() < 0.47  # the reset happens
    printed = hevjax.simulate(params, eqx.tree_at(lambda h: h.soc_assist, rel.controller(z), jnp.asarray(1.0)), b)
    assert float(printed.summary.fuel[0]) > float(exact.summary.fuel[0]) + 1e-4  # the assist mode acted
    t = jax.jit(lambda z: rel.rollout(params, z, b.speed[0], b.slope[0], b.n_steps[0], params.soc_initial, 1e-9))(z)
    assert float(t.fuel) == pytest.approx(float(exact.summary.fuel[0]), rel=1e-6)
    assert float(t.soc_final) == pytest.approx(float(exact.summary.soc_final[0]), abs=1e-7)


def test_relaxed_heuristic_gradient_is_finite_and_matches_differences(params, heuristic_rollout):
    from hevjax._calibrate import HEURISTIC_SCALES

    def objective(z):
        t = heuristic_rollout(z, 1.0)
        return t.fuel - 0.1 * t.soc_final

    z = jnp.asarray([0.45, 0.55, 1e4, 2.0]) / jnp.asarray(HEURISTIC_SCALES)
    grad = jax.grad(objective)(z)
    assert np.all(np.isfinite(np.asarray(grad))) and np.any(np.asarray(grad) != 0)
    for i in range(4):  # small steps: the relaxed objective still has kinks (min, max, clip) at larger ones
        e = jnp.zeros(4).at[i].set(0.01)
        fd = (objective(z + e) - objective(z - e)) / 0.02
        assert float(grad[i]) == pytest.approx(float(fd), rel=0.05, abs=1e-7)


@pytest.mark.slow
def test_heuristic_gradient_calibration_is_judged_by_the_exact_strategy(params, short):
    cycle, _ = short
    r = hevjax.calibrate_heuristic_gradient(params, [cycle], s0_reference=S0, outer_iterations=1, inner_steps=2,
                                            max_restorations=0)
    assert r.gradient_evaluations == 2 and r.runs_per_gradient == 3 and r.exact_evaluations == 3
    assert r.strategy_evaluations == 9
    p = r.parameters
    assert 0.30 <= p["soc_low"] <= p["soc_high"] - 0.01 + 1e-12 and p["soc_high"] <= 0.70
    exact = hevjax.run_strategy(params, r.controller, [cycle])
    assert exact["fuel_l_per_100km_corrected"] == pytest.approx(r.exact["fuel_l_per_100km_corrected"], rel=1e-9)


@pytest.mark.slow
def test_cli_calibrate_heuristic(tmp_path, capsys):
    out = tmp_path / "h.json"
    rc = main(["calibrate", "heuristic", "--cycles", "nedc", "--s0", "2.9731", "--outer-iterations", "1",
               "--inner-steps", "1", "--json", str(out), "--quiet"])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["strategy"] == "heuristic" and set(data["parameters"]) == {
        "soc_low", "soc_high", "engine_min_power", "acceleration_max"}
    assert data["strategy_evaluations"] == 3 * data["gradient_evaluations"] + data["exact_evaluations"]
    assert "P_min kW" in capsys.readouterr().out
