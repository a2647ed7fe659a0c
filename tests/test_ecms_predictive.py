"""ECMS with a look-ahead engine state (issue 19): the table is the chain's occupation sum of
ECMS's costs, a zero weight is ECMS, and the rules still hold around it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hevjax
from hevjax.strategies._ecms_predictive import _node_costs
from hevjax.strategies._sdp import driver_chain, grid_transitions, sdp_grid

SMALL = dict(soc_points=3, n_torques=5, factor=(1.0, 2.5, 4.0), speed_step=6.0, acceleration_step=1.0)


@pytest.fixture(scope="module")
def small_table(params):
    return hevjax.lookahead_table(params, horizon_s=4.0, **SMALL)


def _cycle(name="nedc", steps=400):
    c = hevjax.load_cycle(name)
    return hevjax.Cycle(name=f"{name}-{steps}", speed=np.asarray(c.speed)[:steps + 1],
                        slope=np.asarray(c.slope)[:steps + 1])


def test_table_is_the_chain_occupation_sum_of_ecms_costs(params, small_table):
    model = hevjax.reference_driver_model()
    grid = sdp_grid(params, n_soc=3, speed_step=6.0, acceleration_step=1.0)
    moving, launch, key_off = grid_transitions(model, grid)
    p = np.asarray(driver_chain(params, grid, moving, launch, key_off)[0])
    c = np.asarray(_node_costs(params, grid, jnp.asarray(SMALL["factor"]), 5))   # (2, nx, nv, na, ns)
    flat = np.moveaxis(c, (2, 3), (0, 1)).reshape(p.shape[0], -1)
    want = sum(np.linalg.matrix_power(p, t) @ flat for t in (1, 2, 3))           # D = 4 steps: 3 ahead
    want = np.moveaxis(want.reshape(c.shape[2], c.shape[3], 2, 3, 3), (0, 1), (2, 3))
    assert small_table.horizon_steps == 4
    np.testing.assert_allclose(np.asarray(small_table.expected), want, rtol=1e-12, atol=1e-15)


def test_node_cost_is_ecms_minimum_per_engine_state(params):
    grid = sdp_grid(params, n_soc=3, speed_step=6.0, acceleration_step=1.0)
    c = np.asarray(_node_costs(params, grid, jnp.asarray([2.5]), 5))
    iv, ia, ix = 2, int(np.argmin(np.abs(np.asarray(grid.acceleration) - 1.0))), 1
    d = hevjax.grid_demand(params, grid.speed[iv], grid.acceleration[ia])
    ecms = hevjax.ECMS(s0=jnp.asarray(2.5), kp=jnp.asarray(0.0), psi=jnp.asarray(0.0), n_torques=5)
    controls = hevjax.engine_candidates(params, d, 5)
    state = hevjax.PowertrainState(soc=grid.soc[ix], engine_on=jnp.zeros((), bool))
    r = hevjax.evaluate_candidates(params, state, controls, d)
    h = np.asarray(ecms.equivalent_fuel(params, grid.soc[ix], False, r, controls))
    ok = np.asarray(r.status) == 0
    on = np.asarray(controls.engine_on)
    assert c[1, ix, iv, ia, 0] == pytest.approx(h[ok & on].min(), rel=1e-12)
    assert c[0, ix, iv, ia, 0] == pytest.approx(h[ok & ~on].min() if (ok & ~on).any() else h[ok & on].min(), rel=1e-12)


def _rules(params, inner, dwell=20.0):
    return hevjax.MinimumDwell(inner=inner, min_dwell=jnp.asarray(dwell), soc_margin=jnp.asarray(0.02),
                               steep_deceleration=jnp.asarray(1.5))


@pytest.mark.slow  # 50 s; the table and the weight sweep pin the predictive ECMS in the fast set
def test_zero_lookahead_weight_is_ecms(params, small_table):
    batch = hevjax.batch_cycles([_cycle()])
    f = jnp.asarray
    ecms = hevjax.ECMS(s0=f(2.6), kp=f(8.0), psi=f(1e-4))
    pred = hevjax.PredictiveECMS(s0=f(2.6), kp=f(8.0), psi=f(1e-4), lookahead_weight=f(0.0), table=small_table)
    for wrap in (lambda c: c, lambda c: _rules(params, c)):
        a = hevjax.simulate(params, wrap(ecms), batch, trajectory=True)
        b = hevjax.simulate(params, wrap(pred), batch, trajectory=True)
        np.testing.assert_array_equal(np.asarray(a.trajectory.engine_on), np.asarray(b.trajectory.engine_on))
        np.testing.assert_allclose(np.asarray(b.trajectory.engine_torque), np.asarray(a.trajectory.engine_torque),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(b.summary.fuel), np.asarray(a.summary.fuel), rtol=1e-12)


def test_lookahead_under_the_dwell_keeps_the_rule_and_the_window(params, small_table):
    batch = hevjax.batch_cycles([_cycle("udds", 600)])
    f = jnp.asarray
    ctrl = _rules(params, hevjax.PredictiveECMS(s0=f(2.6), kp=f(8.0), psi=f(1e-4), lookahead_weight=f(1.0),
                                                table=small_table))
    sol = hevjax.simulate(params, ctrl, batch, trajectory=True)
    on = np.asarray(sol.trajectory.engine_on[0])
    changes = np.flatnonzero(on[1:] != on[:-1]) + 1
    short = int(np.sum(np.diff(changes) < 20))
    rules = {k: int(v[0]) for k, v in sol.summary.rules.items()}
    assert short == sum(v for k, v in rules.items() if k.startswith("short_by_"))   # every short dwell attributed
    soc = np.asarray(sol.trajectory.soc[0])
    assert soc.min() >= 0.30 and soc.max() <= 0.70 and np.isfinite(float(sol.summary.fuel[0]))


def test_sweep_over_the_weight_equals_one_run_each(params, small_table):
    batch = hevjax.batch_cycles([_cycle("nedc", 300)])
    f = jnp.asarray

    def make(lam):
        return _rules(params, hevjax.PredictiveECMS(s0=f(2.6), kp=f(8.0), psi=f(1e-4), lookahead_weight=f(lam),
                                                    table=small_table))

    lams = (0.0, 0.5, 2.0)
    swept = hevjax.simulate_sweep(params, hevjax.stack_controllers([make(x) for x in lams]), batch)
    for i, lam in enumerate(lams):
        one = hevjax.simulate(params, make(lam), batch).summary
        np.testing.assert_allclose(np.asarray(swept.summary.fuel[i]), np.asarray(one.fuel), rtol=1e-12)
        np.testing.assert_array_equal(np.asarray(swept.summary.engine_events[i]), np.asarray(one.engine_events))


def test_cached_table_is_the_computed_one(params, monkeypatch, tmp_path):
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path))
    a, path, cached = hevjax.cached_lookahead_table(params, horizon_s=4.0, **SMALL)
    b, path_b, cached_b = hevjax.cached_lookahead_table(params, horizon_s=4.0, **SMALL)
    assert not cached and cached_b and path == path_b
    np.testing.assert_array_equal(np.asarray(a.expected), np.asarray(b.expected))
    assert b.horizon_steps == a.horizon_steps == 4
    with pytest.raises(ValueError, match=r"lookahead_table options \['bogus'\]"):
        hevjax.cached_lookahead_table(params, bogus=1)


def test_bad_settings_name_the_field(params):
    with pytest.raises(ValueError, match=r"horizon_s = -1.0; allowed: a positive number"):
        hevjax.lookahead_table(params, horizon_s=-1.0)
    with pytest.raises(ValueError, match=r"factor grid .* strictly increasing"):
        hevjax.lookahead_table(params, factor=(2.0, 1.0))
    raw = __import__("yaml").safe_load(hevjax._config.default_strategies_path().read_text())
    raw["ecms_predictive"]["lookahead_weight"] = -0.5
    with pytest.raises(ValueError, match=r"ecms_predictive.lookahead_weight"):
        hevjax.load_strategy_config(raw)
