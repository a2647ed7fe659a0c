"""The compact SDP policy (hevjax._sdp_mlp): fitting, the on-line controller, the artefact,
the size report and the cache, on a small SDP grid (the default grid is in
experiments/sdp_mlp_report.py)."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hevjax
from hevjax import _sdp_mlp as mlp

SMALL = dict(soc_points=9, speed_step=4.0, acceleration_step=0.5, acceleration_limit=3.0, torques=6)


@pytest.fixture(scope="module")
def small_map(params):
    grid = hevjax.sdp_grid(params, n_soc=SMALL["soc_points"], speed_step=SMALL["speed_step"],
                           acceleration_step=SMALL["acceleration_step"],
                           acceleration_limit=SMALL["acceleration_limit"])
    m, _ = hevjax.sdp_solve(params, hevjax.reference_driver_model(), grid, alpha=10.0, beta=5e-4,
                            n_torques=SMALL["torques"])
    return m


@pytest.fixture(scope="module")
def fitted(params, small_map):
    return mlp.fit_sdp_policy(small_map, params, hidden=(32, 32), steps=1500, batch=1024, seed=0)


def test_fit_reduces_the_loss_and_agrees_with_the_map(params, small_map, fitted):
    policy, info = fitted
    assert info["finite"]
    assert info["loss_grid_final"] < 0.3 * info["loss_grid_initial"], info
    assert info["loss_final"] < info["loss_initial"]
    a = info["agreement"]
    assert a["states"] == int((~np.asarray(small_map.fallback)).sum()) * 2
    assert a["on_agreement"] >= 0.9, a
    assert a["torque_mae_nm"] < 0.1 * float(params.engine.max_torque), a
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(policy.net) if eqx.is_array(leaf))
    # typed results, one JSON form; the visit-weighted figures absent without weights
    assert isinstance(info, hevjax.PolicyFit) and isinstance(a, hevjax.PolicyAgreement)
    assert "on_agreement_weighted" not in a and "on_agreement_weighted" not in info.to_json()["agreement"]
    sizes = mlp.size_report(policy, small_map)
    assert isinstance(sizes, hevjax.PolicySizes) and sizes.to_json()["policy_bytes"] == mlp.policy_nbytes(policy)


def test_fit_is_deterministic_given_the_seed(params, small_map):
    kw = dict(hidden=(8,), steps=50, batch=256)
    a, _ = mlp.fit_sdp_policy(small_map, params, seed=3, **kw)
    b, _ = mlp.fit_sdp_policy(small_map, params, seed=3, **kw)
    c, _ = mlp.fit_sdp_policy(small_map, params, seed=4, **kw)
    for x, y in zip(jax.tree_util.tree_leaves(a.net), jax.tree_util.tree_leaves(b.net)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(a.net.layers[0].weight), np.asarray(c.net.layers[0].weight))


def test_controller_runs_under_jit_and_vmap_with_soc_in_window(params, fitted):
    policy, _ = fitted
    cycles = hevjax.batch_cycles(hevjax.load_cycles("nedc,udds"))
    sol = hevjax.simulate(params, mlp.SDPMLP(policy=policy), cycles)     # jitted, vmapped over cycles
    s = sol.summary
    assert np.all(np.isfinite(np.asarray(s.fuel))) and np.all(np.asarray(s.fuel) > 0)
    assert np.all(np.asarray(s.soc_min) >= 0.30 - 1e-12) and np.all(np.asarray(s.soc_max) <= 0.70 + 1e-12)
    assert np.all(np.asarray(s.engine_events) > 0)
    # a sweep of two policies (array leaves stacked) in one compiled call
    swept = hevjax.simulate_sweep(params, hevjax.stack_controllers([mlp.SDPMLP(policy=policy)] * 2), cycles)
    np.testing.assert_allclose(np.asarray(swept.summary.fuel[1]), np.asarray(s.fuel), rtol=1e-12)


@pytest.mark.slow
def test_step_constrained_follows_the_constraint_and_driveability_wraps_it(params, fitted):
    policy, _ = fitted
    ctrl = mlp.SDPMLP(policy=policy)
    demand = hevjax.Demand(speed=jnp.asarray(12.0), acceleration=jnp.asarray(0.3), slope=jnp.asarray(0.0),
                           gear=jnp.asarray(3, jnp.int32))
    state = hevjax.PowertrainState(soc=jnp.asarray(0.5), engine_on=jnp.asarray(True))
    from hevjax._control import OFF, ON

    for force in (OFF, ON):
        c = hevjax.EngineConstraint(force=jnp.asarray(force, jnp.int32), torque_cap=jnp.asarray(40.0))
        control, _ = eqx.filter_jit(lambda k, *a: k.step_constrained(*a))(ctrl, params, state, None, demand, c)
        assert bool(control.engine_on) == (force == ON)
        assert float(control.engine_torque) <= 40.0 + 1e-9
        assert int(hevjax.step(params, state, control, demand).status) == 0
    rules = dataclasses.replace(hevjax.load_strategy_config().driveability, minimum_dwell=True, noise=True)
    s = hevjax.simulate_cycles(params, hevjax.with_driveability(ctrl, rules), hevjax.load_cycles("nedc"))
    free = hevjax.simulate_cycles(params, ctrl, hevjax.load_cycles("nedc"))
    assert int(s.short_dwells[0]) <= int(free.short_dwells[0])
    assert float(s.soc_min[0]) >= 0.30 - 1e-12 and float(s.soc_max[0]) <= 0.70 + 1e-12


@pytest.mark.parametrize("dtype", ["float32", pytest.param("float16", marks=pytest.mark.slow)])
def test_save_load_round_trip_gives_identical_simulation(params, small_map, fitted, tmp_path, dtype):
    policy, info = fitted
    if dtype == "float16":
        policy, info = mlp.fit_sdp_policy(small_map, params, hidden=(16,), steps=200, batch=512, dtype=dtype)
    path = tmp_path / "policy.eqx"
    mlp.save_sdp_policy(policy, path, info)
    back = mlp.load_sdp_policy(path, params, hevjax.reference_driver_model(), small_map)
    assert back.net.layers[0].weight.dtype == jnp.dtype(dtype)
    assert mlp.read_policy_info(path)["agreement"] == info.to_json()["agreement"]  # the saved info is the fit's JSON
    cycles = hevjax.load_cycles("nedc")
    a = hevjax.to_numpy(hevjax.simulate_cycles(params, mlp.SDPMLP(policy=policy), cycles))
    b = hevjax.to_numpy(hevjax.simulate_cycles(params, mlp.SDPMLP(policy=back), cycles))
    for k in a:
        if k not in ("pathway", "rules"):
            np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


def test_load_checks_the_fingerprints(params, small_map, fitted, tmp_path):
    policy, _ = fitted
    path = tmp_path / "policy.eqx"
    mlp.save_sdp_policy(policy, path)
    heavier = eqx.tree_at(lambda p: p.chassis.mass, params, params.chassis.mass + 100.0)
    with pytest.raises(ValueError, match=r"SDP policy fitted for vehicle fingerprint [0-9a-f]{16}; this vehicle's "
                                         r"is [0-9a-f]{16}: re-solve the map for this vehicle and refit"):
        mlp.load_sdp_policy(path, heavier)
    other_model = hevjax.fit_driver_model(hevjax.load_cycles("nedc,udds,wltc_class3b"))
    with pytest.raises(ValueError, match="SDP policy fitted for driver model fingerprint"):
        mlp.load_sdp_policy(path, params, other_model)
    other_map = eqx.tree_at(lambda m: m.engine_torque, small_map, small_map.engine_torque * 0.5)
    with pytest.raises(ValueError, match=r"SDP policy fitted to map fingerprint [0-9a-f]{16}; this map's is"):
        mlp.load_sdp_policy(path, params, sdp_map=other_map)
    bad = tmp_path / "bad.eqx"
    bad.write_bytes(b"not a policy")
    with pytest.raises(ValueError, match="bad.eqx' cannot be read"):
        mlp.load_sdp_policy(bad)
    with pytest.raises(ValueError, match="map solved for vehicle fingerprint"):
        mlp.fit_sdp_policy(small_map, heavier, steps=1)


def test_size_report_is_consistent(small_map, fitted):
    policy, _ = fitted
    r = mlp.size_report(policy, small_map)
    n_weights = 4 * 32 + 32 + 32 * 32 + 32 + 32 * 2 + 2
    assert r["policy_parameters"] == n_weights + 7               # + lo, hi (3 each) and the torque scale
    assert r["policy_bytes"] == r["policy_parameters"] * 4 == mlp.policy_nbytes(policy)
    states = int(np.prod(small_map.grid.shape))
    assert r["map_states"] == states == r["map_one_byte_bytes"]
    assert r["map_bytes"] == states * (1 + 8) == r["map_engine_on_bytes"] + r["map_engine_torque_bytes"]
    assert r["share_of_map"] == pytest.approx(r["policy_bytes"] / r["map_bytes"])
    assert r["share_of_one_byte_map"] == pytest.approx(r["policy_bytes"] / states)
    half = mlp._cast(policy.net, jnp.float16)
    assert mlp.policy_nbytes(half) == r["policy_parameters"] * 2


@pytest.mark.slow
def test_visit_weights_count_the_steps_and_the_test_seed_is_refused(params, small_map):
    cycles = hevjax.load_cycles("nedc")
    w = mlp.visit_weights(params, small_map, cycles)
    assert w.shape == small_map.grid.shape and np.all(w >= 0)
    assert w.sum() == pytest.approx(cycles[0].n_steps, rel=1e-12)
    p = mlp.sampling_probabilities(small_map, w, uniform_share=0.1)
    assert p.sum() == pytest.approx(1.0) and np.all(p[np.asarray(small_map.fallback)] == 0)
    with pytest.raises(ValueError, match="random100's seed"):
        mlp.training_cycles(10, seed=0)


def test_cached_policy_is_fitted_once(params):
    from hevjax._config import SdpSpec

    spec = SdpSpec(alpha=10.0, beta=5e-4, **SMALL)
    training = mlp.PolicyTraining(hidden=(8,), steps=100, batch=256, visit_cycles=0)
    messages = []
    a, path, cached = mlp.cached_sdp_policy(params, spec, training, progress=messages.append)
    assert not cached and any("fitting the policy" in m for m in messages)
    b, path2, cached2 = mlp.cached_sdp_policy(params, spec, training)
    assert cached2 and path2 == path
    np.testing.assert_array_equal(np.asarray(a.net.layers[0].weight), np.asarray(b.net.layers[0].weight))
    assert mlp.read_policy_info(path)["sizes"]["policy_parameters"] == mlp.policy_parameters(a)
