"""PMP and DP on hevjax's vehicle: agreement, targets, reachability, and the CLI."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hevjax
from hevjax._cli import main


@pytest.fixture(scope="module")
def wltc():
    return [hevjax.load_cycle("wltc_class3b")]


@pytest.fixture(scope="module")
def pmp_wltc(params, wltc):
    return hevjax.pmp_solve(params, wltc)


@pytest.fixture(scope="module")
def dp_wltc(params, wltc):
    return hevjax.dp_solve_cycles(params, wltc)


def test_pmp_reaches_target(params, wltc, pmp_wltc):
    assert pmp_wltc.reachable[0] and pmp_wltc.converged[0]
    s = hevjax.simulate_cycles(params, hevjax.PMP(costate=jnp.asarray(pmp_wltc.costate)), wltc, per_cycle=True)
    assert abs(float(s.soc_final[0]) - 0.5) <= 0.002
    assert pmp_wltc.costate[0] < 0 and 1.5 < pmp_wltc.equivalence_factor[0] < 5


def test_dp_reaches_target_and_replays(params, wltc, dp_wltc):
    assert dp_wltc.feasible[0] and abs(dp_wltc.soc_final[0] - 0.5) <= 0.005 + 1e-9
    replay = hevjax.Replay(choice=jnp.asarray(dp_wltc.choice[0])[None])
    s = hevjax.simulate_cycles(params, replay, wltc, per_cycle=True)
    assert float(s.fuel[0]) == pytest.approx(dp_wltc.fuel[0], rel=1e-12)
    assert int(s.infeasible_steps[0]) == 0


def test_pmp_and_dp_agree_within_1_percent_on_wltc(params, wltc, pmp_wltc, dp_wltc):
    s = hevjax.simulate_cycles(params, hevjax.PMP(costate=jnp.asarray(pmp_wltc.costate)), wltc, per_cycle=True)
    assert abs(float(s.fuel[0]) / dp_wltc.fuel[0] - 1) <= 0.01


def test_dp_window_of_one_cell_with_the_level_set(params, wltc, dp_wltc):
    # default: level set, final SOC within one cell (0.001) of 0.50; strict cannot do it
    assert dp_wltc.feasible[0] and abs(dp_wltc.soc_final[0] - 0.5) <= 0.001 + 1e-9
    strict = hevjax.dp_solve_cycles(params, wltc, boundary="strict", soc_tolerance=0.001, refine_infeasible=False)
    assert not strict["feasible"][0] and np.isinf(strict["fuel"][0])
    wide = hevjax.dp_solve_cycles(params, wltc, boundary="strict")  # its default window, 0.005: feasible
    assert wide["feasible"][0]
    with pytest.raises(ValueError, match="soc_tolerance -0.1; allowed: a number >= 0"):
        hevjax.dp_solve_cycles(params, wltc, soc_tolerance=-0.1)
    with pytest.raises(ValueError, match="boundary 'exact'; allowed"):
        hevjax.dp_solve_cycles(params, wltc, boundary="exact")


def test_dp_not_worse_than_thermal_and_beats_heuristic(params, wltc, dp_wltc):
    thermal = hevjax.simulate_cycles(params, hevjax.Thermal(), wltc)
    assert dp_wltc.fuel[0] < 0.85 * float(thermal.fuel[0])


def test_unreachable_target_is_reported(params):
    # a long descent: regeneration alone overfills the battery, no co-state brings it back to 0.50
    n = 400
    v = np.concatenate([np.linspace(0, 20, 21), np.full(n, 20.0), np.linspace(20, 0, 21)])
    cycle = hevjax.Cycle("descent", v, np.full(v.size, -0.06))
    r = hevjax.pmp_solve(params, [cycle], iterations=8)
    assert not r.reachable[0] and not r.converged[0]
    d = hevjax.dp_solve_cycles(params, [cycle], n_soc=101)
    assert not d["feasible"][0] and np.isinf(d["fuel"][0])


@pytest.mark.slow
def test_dp_with_event_cost_has_fewer_events(params):
    cycle = [hevjax.load_cycle("nedc")]
    plain = hevjax.dp_solve_cycles(params, cycle)
    costly = hevjax.dp_solve_cycles(params, cycle, event_cost=0.002)

    def events(d):
        replay = hevjax.Replay(choice=jnp.asarray(d["choice"][0])[None])
        return int(hevjax.simulate_cycles(params, replay, cycle, per_cycle=True).engine_events[0])

    assert costly["feasible"][0] and events(costly) < events(plain)


@pytest.mark.slow
def test_cli_compare_optimal(tmp_path):
    out = tmp_path / "o.json"
    assert main(["compare", "--strategies", "pmp,dp", "--cycles", "wltc_class3b", "--json", str(out), "--quiet"]) == 0
    data = json.loads(out.read_text())["strategies"]
    assert set(data) == {"pmp", "dp"}
    assert abs(data["pmp"]["final_soc_mean"] - 0.5) <= 0.002
    assert abs(data["pmp"]["fuel_l_per_100km"] / data["dp"]["fuel_l_per_100km"] - 1) <= 0.01
    assert data["pmp"]["equivalence_factor"][0] > 0 and data["dp"]["dp_feasible"] == [True] and data["dp"]["feasible"]


def test_ecms_controller_event_cost_reduces_events(params):
    cycles = hevjax.batch_cycles(hevjax.load_cycles("nedc,udds"))
    free = hevjax.ECMS(s0=jnp.asarray(3.0), kp=jnp.asarray(5.0), psi=jnp.asarray(0.0))
    costly = hevjax.ECMS(s0=jnp.asarray(3.0), kp=jnp.asarray(5.0), psi=jnp.asarray(1e-3))
    a = hevjax.simulate(params, free, cycles).summary
    b = hevjax.simulate(params, costly, cycles).summary
    assert np.all(np.asarray(b.engine_events) < np.asarray(a.engine_events))
    for s in (a, b):
        assert float(s.soc_min.min()) >= 0.3 and float(s.soc_max.max()) <= 0.7


@pytest.mark.slow
def test_unconstrained_ecms_close_to_pmp_on_random100(params):
    cycles = hevjax.load_random100()
    s0 = hevjax.default_ecms_factor(params)
    ecms = hevjax.simulate_cycles(params, hevjax.ECMS(s0=jnp.asarray(s0), kp=jnp.asarray(3.0), psi=jnp.asarray(0.0)),
                                  cycles)
    r = hevjax.pmp_solve(params, cycles)
    pmp = hevjax.simulate_cycles(params, hevjax.PMP(costate=jnp.asarray(r.costate)), cycles, per_cycle=True)
    assert float(ecms.soc_min.min()) >= 0.3 and float(ecms.soc_max.max()) <= 0.7
    assert abs(float(ecms.fuel.sum()) / float(pmp.fuel.sum()) - 1) <= 0.03


ECMS_TRACES = []


class CountingECMS(hevjax.ECMS):
    def step(self, params, state, controller_state, demand):
        ECMS_TRACES.append(1)
        return super().step(params, state, controller_state, demand)


def test_ecms_sweep_of_42_traces_once(params):
    cycles = hevjax.batch_cycles(hevjax.load_cycles("nedc,udds"))
    grid = [CountingECMS(s0=jnp.asarray(3.0), kp=jnp.asarray(k), psi=jnp.asarray(q))
            for k in (0.3, 1.0, 2.0, 3.0, 4.0, 5.0) for q in (0.0, 5e-5, 1e-4, 2.5e-4, 5e-4, 7.5e-4, 1e-3)]
    ECMS_TRACES.clear()
    s = hevjax.simulate_sweep(params, hevjax.stack_controllers(grid), cycles).summary
    assert len(ECMS_TRACES) == 1 and s.fuel.shape == (42, 2)


def test_cli_calibrate_ecms(tmp_path, capsys):
    out = tmp_path / "cal.json"
    # (the event count is not monotone in psi everywhere, docs/ecms.md: at k_p 1 on NEDC psi 1e-4 gives 72
    # events against 66 at psi 0; 5e-4 gives 1)
    assert main(["calibrate", "ecms", "--kp", "1,3", "--psi", "0,5e-4", "--cycles", "nedc", "--s0", "3.0",
                 "--json", str(out), "--quiet"]) == 0
    settings = json.loads(out.read_text())["settings"]
    assert [(r["kp"], r["psi_kg_per_event"]) for r in settings] == [(1.0, 0.0), (1.0, 5e-4), (3.0, 0.0), (3.0, 5e-4)]
    for r in settings:
        assert {"fuel_l_per_100km", "fuel_l_per_100km_corrected", "engine_events_per_min", "final_soc_mean",
                "final_soc_min", "soc_min", "soc_max", "soc_window_ok", "final_soc_ok", "per_cycle"} <= set(r)
    assert settings[1]["engine_events_per_min"] < settings[0]["engine_events_per_min"]
    assert main(["calibrate", "ecms", "--kp", "a,b", "--cycles", "nedc", "--quiet"]) == 2
    assert "--kp 'a,b'; allowed: a comma list of numbers" in capsys.readouterr().err


def test_psi_matching_reaches_targets(params):
    cycles = hevjax.load_cycles("nedc,udds,artemis_urban")
    free = hevjax.simulate_cycles(params, hevjax.ECMS(s0=jnp.asarray(3.0), kp=jnp.asarray(3.0), psi=jnp.asarray(0.0)),
                                  cycles)
    target = np.maximum(np.asarray(free.engine_events) // 3, 2)
    r = hevjax.match_psi(params, cycles, target, s0=3.0, kp=3.0)
    assert np.all(r.reachable)
    assert np.all(np.abs(r["events"] - target) <= 1), (r["events"], target)
    assert np.all(r.matched) and np.all(r.psi > 0)


@pytest.fixture(scope="module")
def wltc_batch():
    return hevjax.batch_cycles(hevjax.load_cycles("wltc_class3b"))


def _pair(params, batch, kps, psis):
    ctrls = [hevjax.ECMS(s0=jnp.asarray(2.97), kp=jnp.asarray(float(k)), psi=jnp.asarray(float(q)))
             for k, q in zip(kps, psis)]
    return hevjax.simulate_sweep(params, hevjax.stack_controllers(ctrls), batch).summary


@settings(max_examples=12, deadline=None)
@given(a=st.floats(0.0, 8.0), b=st.floats(0.0, 8.0))
def test_raising_kp_never_widens_soc_excursion(params, wltc_batch, a, b):
    lo, hi = sorted((a, b))
    s = _pair(params, wltc_batch, (lo, hi), (0.0, 0.0))
    excursion = np.maximum(np.asarray(s.soc_max[:, 0]) - 0.5, 0.5 - np.asarray(s.soc_min[:, 0]))
    assert excursion[1] <= excursion[0] + 1e-12


@settings(max_examples=12, deadline=None)
@given(a=st.floats(-7.0, -2.0), b=st.floats(-7.0, -2.0), zero=st.booleans())
def test_raising_psi_never_raises_events(params, wltc_batch, a, b, zero):
    lo, hi = sorted((10.0**a, 10.0**b))
    s = _pair(params, wltc_batch, (3.0, 3.0), (0.0 if zero else lo, hi))
    events = np.asarray(s.engine_events[:, 0])
    assert events[1] <= events[0]


def _synthetic_counts(jump_at=None):
    """Events falling by 2 per halving step of log psi, optionally with a jump of 10 at ``jump_at``."""
    def events(psi):
        psi = np.asarray(psi, float)
        base = np.where(psi > 0, 2.0 * np.floor(np.clip(-np.log(np.maximum(psi, 1e-300)) - 4.0, 0.0, 20.0)), 40.0)
        if jump_at is not None:
            base = np.where(psi > jump_at, np.minimum(base, 10.0), np.maximum(base, 20.0) * (psi > 0) + 40.0 * (psi <= 0))
        return base
    return events


def test_psi_search_on_a_step_function_matches_every_target():
    from hevjax._optimal import _search_psi

    target = np.array([3.0, 7.0, 12.0, 20.0, 23.0])
    r = _search_psi(_synthetic_counts(), target, (1e-7, 1e-2), 12, 16, 1e-4)
    assert np.all(r.in_range) and np.all(r.reachable) and not np.any(r.jump)
    assert np.all(np.abs(r["events"] - target) <= 1), r["events"]


def test_psi_search_flags_a_jump_across_the_target_as_unreachable():
    from hevjax._optimal import _search_psi

    target = np.array([15.0, 8.0])        # 15 lies inside the jump 20 -> 10; 8 below it is reachable
    r = _search_psi(_synthetic_counts(jump_at=3e-5), target, (1e-7, 1e-2), 12, 16, 1e-4)
    assert r.in_range.tolist() == [True, True]
    assert r.jump.tolist() == [True, False] and r.reachable.tolist() == [False, True]
    assert abs(r.jump_psi[0] / 3e-5 - 1) < 1e-4 and r.jump_events[0].tolist() == [20.0, 10.0]
    assert np.abs(r["events"][1] - 8) <= 1


def test_psi_matching_rejects_bad_arguments(params):
    cycles = hevjax.load_cycles("nedc")
    with pytest.raises(ValueError, match=r"target_events has shape \(2,\); allowed: one value per cycle \(1,\)"):
        hevjax.match_psi(params, cycles, [1, 2], s0=3.0, kp=3.0)
    with pytest.raises(ValueError, match=r"psi_range \(0.0, 0.001\); allowed: 0 < low < high"):
        hevjax.match_psi(params, cycles, [4], s0=3.0, kp=3.0, psi_range=(0.0, 1e-3))


def test_results_are_typed_with_one_json_form(pmp_wltc, dp_wltc):
    from hevjax._optimal import _search_psi

    m = _search_psi(_synthetic_counts(jump_at=3e-5), np.array([15.0, 8.0]), (1e-7, 1e-2), 12, 16, 1e-4)
    for r, cls in ((pmp_wltc, hevjax.PMPSolution), (dp_wltc, hevjax.DPSolution), (m, hevjax.PsiMatch)):
        assert type(r) is cls and isinstance(r, hevjax.Result)
        j = r.to_json()
        assert list(j) == list(r.keys()) and json.loads(json.dumps(j, allow_nan=False)) == j  # strict JSON
        for key in r.keys():  # dict-style reads, as the old dicts'
            assert r[key] is getattr(r, key) and key in r
    assert m.to_json()["jump_psi"][1] is None  # NaN -> None
    with pytest.raises(KeyError, match=r"PsiMatch has no field 'beta'; fields: \['psi', "):
        m["beta"]
    with pytest.raises(AttributeError):
        m.psi = None  # frozen
