"""SDP: the policy-iteration solver against exact solutions, the SDP problem, the map
artefact and the on-line controller (small grids; the default grid is in experiments/)."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hevjax


def _random_mdp(seed, n_states, n_controls, stop=0.05):
    rng = np.random.default_rng(seed)
    cost = rng.uniform(0.0, 1.0, (n_states, n_controls))
    blocked = rng.uniform(size=(n_states, n_controls)) < 0.2
    blocked[:, 0] = False                                  # every state keeps a control
    cost[blocked] = np.inf
    p = rng.uniform(0.0, 1.0, (n_states, n_controls, n_states)) ** 3
    keep = rng.uniform(stop, 0.5, (n_states, n_controls, 1))  # the rest of the mass ends the trip
    p = p / p.sum(-1, keepdims=True) * (1 - keep)
    return cost, p


def _exact(cost, p, policy):
    n = cost.shape[0]
    c = cost[np.arange(n), policy]
    return np.linalg.solve(np.eye(n) - p[np.arange(n), policy], c)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), n_states=st.integers(2, 5), n_controls=st.integers(1, 3))
def test_policy_iteration_is_exact_and_optimal_on_random_mdps(seed, n_states, n_controls):
    _check_exact_and_optimal(seed, n_states, n_controls)


@pytest.mark.slow
@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), n_states=st.integers(2, 5), n_controls=st.integers(1, 3))
def test_policy_iteration_is_exact_and_optimal_on_many_random_mdps(seed, n_states, n_controls):
    _check_exact_and_optimal(seed, n_states, n_controls)


def _check_exact_and_optimal(seed, n_states, n_controls):
    cost, p = _random_mdp(seed, n_states, n_controls)
    sol = hevjax.policy_iteration(hevjax.TabularMDP(cost=jnp.asarray(cost), transition=jnp.asarray(p)),
                                  tolerance=1e-12, evaluation_tolerance=1e-10)
    assert bool(sol.result == hevjax.PIResult.converged)
    policy = np.asarray(sol.policy)
    j = np.asarray(sol.cost_to_go)
    np.testing.assert_allclose(j, _exact(cost, p, policy), rtol=0, atol=1e-6)
    # optimal: no admissible deterministic policy is better in any state
    best = np.full(n_states, np.inf)
    for pol in itertools.product(range(n_controls), repeat=n_states):
        pol = np.asarray(pol)
        if np.isinf(cost[np.arange(n_states), pol]).any():
            continue
        best = np.minimum(best, _exact(cost, p, pol))
    np.testing.assert_allclose(j, best, rtol=0, atol=1e-6)


def test_policy_iteration_reports_max_iterations():
    cost, p = _random_mdp(3, 5, 3)
    mdp = hevjax.TabularMDP(cost=jnp.asarray(cost), transition=jnp.asarray(p))
    worst = np.argmax(np.where(np.isinf(cost), -1, cost), axis=1)
    sol = hevjax.policy_iteration(mdp, max_iterations=1, initial_policy=worst)
    if int(sol.iterations) == 1 and int(np.asarray(sol.changed_history)[0]) > 0:
        assert bool(sol.result == hevjax.PIResult.max_iterations)
    assert hevjax.PIResult[sol.result] in ("converged", "max_iterations reached")


def test_vmap_over_problems_equals_a_loop():
    pairs = [_random_mdp(s, 4, 2) for s in range(3)]
    cost = jnp.asarray(np.stack([c for c, _ in pairs]))
    p = jnp.asarray(np.stack([q for _, q in pairs]))
    batched = jax.vmap(lambda c, q: hevjax.policy_iteration(hevjax.TabularMDP(cost=c, transition=q)))(cost, p)
    for i in range(3):
        one = hevjax.policy_iteration(hevjax.TabularMDP(cost=cost[i], transition=p[i]))
        np.testing.assert_array_equal(np.asarray(batched.policy[i]), np.asarray(one.policy))
        np.testing.assert_allclose(np.asarray(batched.cost_to_go[i]), np.asarray(one.cost_to_go), atol=1e-9)


@pytest.mark.slow
def test_both_evaluations_find_the_same_optimum_on_random_mdps():
    """The default evaluation ("krylov") and the one before issue 17 ("jax-gmres") converge to
    the same policy and cost-to-go; only "krylov" counts its products."""
    for seed in range(3):
        cost, p = _random_mdp(100 + seed, 6, 3)
        mdp = hevjax.TabularMDP(cost=jnp.asarray(cost), transition=jnp.asarray(p))
        new = hevjax.policy_iteration(mdp, tolerance=1e-12, evaluation_tolerance=1e-10)
        old = hevjax.policy_iteration(mdp, tolerance=1e-12, evaluation_tolerance=1e-10, evaluation="jax-gmres")
        for sol in (new, old):
            assert bool(sol.result == hevjax.PIResult.converged) and float(sol.residual) <= 1e-10
        np.testing.assert_array_equal(np.asarray(new.policy), np.asarray(old.policy))
        np.testing.assert_allclose(np.asarray(new.cost_to_go), _exact(cost, p, np.asarray(new.policy)), atol=1e-8)
        assert int(new.products) > 0 and int(old.products) == -1
    with pytest.raises(ValueError, match="evaluation 'cg'; allowed: 'krylov', 'jax-gmres'"):
        hevjax.policy_iteration(mdp, evaluation="cg")


@pytest.mark.parametrize("restart", [4, 40])  # 40 > the 30 states: the Krylov space breaks down (exactly solved)
def test_krylov_evaluation_stops_on_the_max_norm_residual(restart):
    from hevjax._policy_iteration import evaluate_policy_krylov

    cost, p = _random_mdp(11, 30, 2, stop=0.01)
    mdp = hevjax.TabularMDP(cost=jnp.asarray(cost), transition=jnp.asarray(p))
    pi = jnp.zeros(30, jnp.int32)  # control 0 is always admissible
    exact = _exact(cost, p, np.zeros(30, int))
    j, res, products = evaluate_policy_krylov(mdp, pi, tolerance=1e-11, restart=restart, max_restarts=100)
    j = np.asarray(j)
    assert float(res) <= 1e-11
    np.testing.assert_allclose(float(res), np.max(np.abs(j - np.asarray(mdp.apply_policy(jnp.asarray(j), pi)))),
                               rtol=1e-6, atol=1e-15)
    np.testing.assert_allclose(j, exact, atol=1e-9)
    assert 2 < int(products) <= 2 + 100 * (restart + 1)
    # a relative tolerance: stops at a fraction of the residual of the start (c_pi)
    c = np.asarray(mdp.apply_policy(mdp.zero_cost_to_go(), pi))
    r0 = np.max(np.abs(np.asarray(mdp.apply_policy(jnp.asarray(c), pi)) - c))
    _, res, few = evaluate_policy_krylov(mdp, pi, tolerance=0.0, relative_tolerance=1e-3, restart=restart)
    assert float(res) <= 1e-3 * r0 and int(few) < int(products)


# --- the SDP problem on a small grid --------------------------------------------------------


@pytest.fixture(scope="module")
def small(params):
    grid = hevjax.sdp_grid(params, n_soc=9, speed_step=4.0, acceleration_step=0.5, acceleration_limit=3.0)
    model = hevjax.reference_driver_model()
    return grid, model


@pytest.fixture(scope="module")
def small_maps(params, small):
    grid, model = small
    maps, info = hevjax.sdp_solve(params, model, grid, alpha=[10.0, 10.0], beta=[0.0, 1e-3], n_torques=6)
    return maps, info


def test_driver_transitions_are_distributions(params, small):
    from hevjax._sdp import grid_transitions

    grid, model = small
    moving, launch, key_off = grid_transitions(model, grid)
    np.testing.assert_allclose(np.asarray(moving).sum(-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(float(np.asarray(launch).sum()), 1.0, atol=1e-12)
    a = np.asarray(grid.acceleration)
    assert np.all(np.asarray(launch)[a < 0] == 0)
    assert 0 < float(key_off) < 0.1


def test_model_gear_is_neutral_at_standstill_and_valid(params):
    v = jnp.asarray([0.0, 0.0, 5.0, 20.0, 40.0])
    a = jnp.asarray([0.0, 1.0, 1.0, -0.5, 0.0])
    g = np.asarray(jax.vmap(lambda s, x: hevjax.model_gear(params, s, x))(v, a))
    assert g[0] == 0 and g[1] == 1 and np.all(g[2:] >= 1) and np.all(g <= 6)
    assert g[4] >= g[3] >= g[2]


def test_sdp_solves_and_converges_on_a_small_grid(small_maps):
    maps, info = small_maps
    for m in maps:
        assert bool(m.result == hevjax.PIResult.converged)
        assert np.all(np.isfinite(np.asarray(m.cost_to_go))) and np.all(np.asarray(m.cost_to_go) >= 0)
        on = np.asarray(m.engine_on)
        assert np.all(np.asarray(m.engine_torque)[~on] == 0)
    assert info["states"] == int(np.prod(maps[0].grid.shape)) == 9 * 12 * 13 * 2 and info["controls"] == 6 + 2


def test_sdp_cost_to_go_satisfies_bellman(params, small):
    grid, model = small
    mdp = hevjax.build_sdp(params, model, grid, n_torques=6, alpha=10.0, beta=5e-4)
    sol = hevjax.policy_iteration(mdp, tolerance=1e-10, evaluation_tolerance=1e-9)
    q = mdp.q_values(sol.cost_to_go)
    np.testing.assert_allclose(np.asarray(q.min(-1)), np.asarray(sol.cost_to_go), atol=1e-8)


def test_constant_coarse_preconditioner_is_exact_on_functions_of_speed_and_acceleration(params, small):
    """The default coarse space: a residual that depends on (v, a) only is solved exactly for
    any policy, since every policy maps such functions by the driver chain alone."""
    import dataclasses

    grid, model = small
    mdp = jax.jit(hevjax.build_sdp, static_argnames="n_torques")(params, model, grid, n_torques=6)
    assert mdp.coarse == "constant"
    rng = np.random.default_rng(3)
    ok = np.asarray(mdp.tables.admissible)[:, :, :, None, :].repeat(2, axis=3)
    policies = [np.asarray(jax.jit(lambda m: m.initial_policy())(mdp)),
                np.argmax(ok + rng.uniform(0, 0.5, ok.shape), axis=-1).astype(np.int32)]  # random admissible
    nx, nv, na, _ = grid.shape
    r = jnp.broadcast_to(jnp.asarray(rng.standard_normal((1, nv, na, 1))), grid.shape)

    @jax.jit
    def solve_and_apply(m, pi, r):
        x = m.preconditioner(pi)(r)
        return x, x - (m.apply_policy(x, pi) - m.apply_policy(m.zero_cost_to_go(), pi))  # (I - P_pi) x

    for pi in map(jnp.asarray, policies):
        x, lhs = solve_and_apply(mdp, pi, r)
        np.testing.assert_allclose(np.asarray(lhs), np.asarray(r), atol=1e-9 * float(jnp.max(jnp.abs(x))))
    with pytest.raises(ValueError, match="coarse 'quadratic'; allowed: 'constant', 'linear'"):
        dataclasses.replace(mdp, coarse="quadratic").preconditioner(pi)


def test_sdp_evaluations_agree_on_a_small_grid(params, small, small_maps):
    """The map of the default solver against that of the solver before issue 17."""
    grid, model = small
    maps, info = small_maps
    assert info["evaluation"] == "krylov" and all(n > 0 for n in info["products"])
    assert isinstance(info, hevjax.SDPSolveInfo) and info.to_json()["products"] == info.products
    old, old_info = hevjax.sdp_solve(params, model, grid, alpha=10.0, beta=1e-3, n_torques=6, evaluation="jax-gmres")
    assert bool(old.result == hevjax.PIResult.converged) and old_info["products"] == [-1]
    new = maps[1]
    same = (np.asarray(new.engine_on) == np.asarray(old.engine_on)) & np.isclose(
        np.asarray(new.engine_torque), np.asarray(old.engine_torque), rtol=0, atol=1e-9)
    assert same.mean() >= 0.99, same.mean()
    np.testing.assert_allclose(np.asarray(new.cost_to_go), np.asarray(old.cost_to_go), rtol=0, atol=1e-3)
    with pytest.raises(ValueError, match="evaluation 'exact'; allowed: 'krylov', 'jax-gmres'"):
        hevjax.sdp_solve(params, model, grid, evaluation="exact")


def test_map_cache_key_names_the_solver(params, monkeypatch):
    """A map solved by another method is another cache entry (the default changed in issue 17)."""
    from hevjax import _sdp

    spec = hevjax.load_strategy_config().sdp
    model = hevjax.reference_driver_model()
    key = _sdp._map_cache_key(params, spec, model)
    assert _sdp._map_cache_key(params, spec, model) == key
    assert _sdp.SDP_EVALUATION in _sdp.SDP_SOLVER
    monkeypatch.setattr(_sdp, "SDP_SOLVER", "policy-iteration/jax-gmres/40x6")
    assert _sdp._map_cache_key(params, spec, model) != key


def test_raising_beta_lowers_engine_events(params, small, small_maps):
    maps, _ = small_maps
    cycles = hevjax.load_cycles("nedc,udds")
    events = [int(np.asarray(hevjax.simulate_cycles(params, hevjax.SDP(map=m), cycles).engine_events).sum())
              for m in maps]
    assert events[1] < events[0], events


def test_sdp_keeps_soc_in_window(params, small_maps):
    cycles = hevjax.load_cycles("wltc_class3b,artemis_urban,artemis_motorway150")
    s = hevjax.simulate_cycles(params, hevjax.SDP(map=small_maps[0][1]), cycles)
    assert np.all(np.asarray(s.soc_min) >= 0.30 - 1e-12) and np.all(np.asarray(s.soc_max) <= 0.70 + 1e-12)
    assert np.all(np.isfinite(np.asarray(s.fuel)))


def test_map_save_load_is_bit_identical_and_checks_the_vehicle(params, small, small_maps, tmp_path):
    m = small_maps[0][1]
    path = tmp_path / "map.eqx"
    hevjax.save_sdp_map(m, path)
    back = hevjax.load_sdp_map(path, params, small[1])
    cycles = hevjax.load_cycles("nedc")
    a = hevjax.to_numpy(hevjax.simulate_cycles(params, hevjax.SDP(map=m), cycles))
    b = hevjax.to_numpy(hevjax.simulate_cycles(params, hevjax.SDP(map=back), cycles))
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)
    import equinox as eqx

    heavier = eqx.tree_at(lambda p: p.chassis.mass, params, params.chassis.mass + 100.0)
    with pytest.raises(ValueError, match=r"SDP map solved for vehicle fingerprint [0-9a-f]{16}; this vehicle's is "
                                         r"[0-9a-f]{16}: re-solve the map"):
        hevjax.load_sdp_map(path, heavier)
    other_model = hevjax.fit_driver_model(hevjax.load_cycles("nedc,udds,wltc_class3b"))
    with pytest.raises(ValueError, match="SDP map solved for driver model fingerprint"):
        hevjax.load_sdp_map(path, params, other_model)
    bad = tmp_path / "bad.eqx"
    bad.write_bytes(b"not a map")
    with pytest.raises(ValueError, match="bad.eqx' cannot be read"):
        hevjax.load_sdp_map(bad)


def test_sdp_solve_rejects_bad_weights(params, small):
    grid, model = small
    with pytest.raises(ValueError, match=r"beta \[-1.0\]; allowed: finite numbers >= 0"):
        hevjax.sdp_solve(params, model, grid, beta=-1.0)
    with pytest.raises(ValueError, match="n_soc 2; allowed: an integer >= 3"):
        hevjax.sdp_grid(params, n_soc=2)


@pytest.mark.slow
def test_controller_interpolation_never_mixes_an_off_torque(params, small_maps):
    """Between an engine-on and an engine-off neighbour the torque is the on-neighbours' mean."""
    m = small_maps[0][1]
    on = np.asarray(m.engine_on)
    torque = np.asarray(m.engine_torque)
    idx = np.argwhere(on[:-1, :, :, 0] & ~on[1:, :, :, 0] & (torque[:-1, :, :, 0] > 0))
    assert idx.size, "no on/off boundary along the SOC axis"
    g = m.grid
    checked = 0
    for i, j, k in idx:
        soc = 0.7 * float(g.soc[i]) + 0.3 * float(g.soc[i + 1])
        demand = hevjax.Demand(speed=g.speed[j], acceleration=g.acceleration[k], slope=jnp.asarray(0.0),
                               gear=hevjax.model_gear(params, g.speed[j], g.acceleration[k]))
        state = hevjax.PowertrainState(soc=jnp.asarray(soc), engine_on=jnp.asarray(False))
        wanted = hevjax.Control(engine_on=jnp.asarray(True), engine_torque=jnp.asarray(torque[i, j, k, 0]))
        if int(hevjax.step(params, state, wanted, demand).status) != 0:
            continue                                   # the fallback would step in
        control, _ = hevjax.SDP(map=m).step(params, state, None, demand)
        assert bool(control.engine_on)
        assert float(control.engine_torque) == pytest.approx(float(torque[i, j, k, 0]), rel=1e-9)
        checked += 1
    assert checked > 0


# --- configuration and command line ----------------------------------------------------------


def _strategy_yaml(tmp_path, **sdp):
    import yaml

    raw = yaml.safe_load(hevjax._config.default_strategies_path().read_text())
    raw["sdp"].update(dict(soc_points=9, speed_step_m_s=4.0, acceleration_step_m_s2=0.5,
                           acceleration_limit_m_s2=3.0, torques=6), **sdp)
    path = tmp_path / "strategies.yaml"
    path.write_text(yaml.safe_dump(raw))
    return raw, path


@pytest.mark.parametrize("key, value, message", [
    ("alpha_kg", -1.0, r"sdp.alpha_kg = -1.0: out of range; must be >= 0"),
    ("beta_kg_per_event", "a lot", r"sdp.beta_kg_per_event = 'a lot'"),
    ("soc_points", 2, r"sdp.soc_points = 2; allowed: an integer >= 3"),
    ("speed_step_m_s", 0.0, r"sdp.speed_step_m_s = 0.0: out of range; must be > 0"),
])
def test_bad_sdp_config(tmp_path, key, value, message):
    raw, _ = _strategy_yaml(tmp_path)
    raw["sdp"][key] = value
    with pytest.raises(ValueError, match=message):
        hevjax.load_strategy_config(raw)


@pytest.mark.slow  # 20-35 s: out of the default run, which must stay well inside CI's 30 minutes
def test_cli_sdp_solve_and_simulate_with_cache(tmp_path, monkeypatch, capsys):
    import json

    from hevjax._cli import main

    _, cfg = _strategy_yaml(tmp_path)
    out = tmp_path / "map.npz"
    summary = tmp_path / "map.json"
    assert main(["sdp", "solve", "--alpha", "10", "--beta", "5e-4", "--strategy-config", str(cfg),
                 "--out", str(out), "--json", str(summary)]) == 0
    err = capsys.readouterr().err
    # off a terminal the phase line only: the iterations are a bar's (issue 20), in the JSON too
    assert "hevjax sdp solve: grid 9 x 12 x 13 x 2 states" in err and "policy iteration 1" not in err
    s = json.loads(summary.read_text())
    assert len(s["improvement_history"]) == s["iterations"]
    assert s["result"] == "converged" and s["iterations"] >= 1 and s["grid"] == [9, 12, 13, 2]
    assert hevjax.load_sdp_map(out, hevjax.load_vehicle()).n_torques == 6

    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path / "cache"))
    res = tmp_path / "sim.json"
    args = ["simulate", "--strategy", "sdp", "--cycles", "nedc", "--strategy-config", str(cfg), "--json", str(res),
            "--quiet"]
    assert main(args) == 0
    first = json.loads(res.read_text())
    assert first["map_cached"] is False and first["map_result"] == 0
    assert main(args) == 0
    second = json.loads(res.read_text())
    assert second["map_cached"] is True and second["fuel_g"] == first["fuel_g"]
    assert main(["sdp", "solve", "--beta", "-1", "--strategy-config", str(cfg), "--out", str(out), "--quiet"]) == 2
    assert "beta [-1.0]; allowed: finite numbers >= 0" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_calibrate_sdp(tmp_path, capsys):
    import json

    from hevjax._cli import main

    _, cfg = _strategy_yaml(tmp_path)
    out = tmp_path / "cal.json"
    assert main(["calibrate", "sdp", "--alpha", "10", "--beta", "0,1e-3", "--cycles", "nedc,udds",
                 "--strategy-config", str(cfg), "--json", str(out)]) == 0
    assert "1 x 2 maps" in capsys.readouterr().err  # the phase line (the maps' progress is a bar on a terminal)
    settings = json.loads(out.read_text())["settings"]
    assert [(r["alpha"], r["beta_kg_per_event"]) for r in settings] == [(10.0, 0.0), (10.0, 1e-3)]
    for r in settings:
        assert {"fuel_l_per_100km", "fuel_l_per_100km_corrected", "engine_events_per_min", "final_soc_mean",
                "soc_window_ok", "final_soc_ok", "map_iterations", "map_result", "per_cycle"} <= set(r)
        assert r["map_result"] == 0
    assert settings[1]["engine_events_per_min"] < settings[0]["engine_events_per_min"]
    assert main(["calibrate", "sdp", "--beta", "x", "--cycles", "nedc", "--quiet"]) == 2
    assert "--beta 'x'; allowed: a comma list of numbers" in capsys.readouterr().err
