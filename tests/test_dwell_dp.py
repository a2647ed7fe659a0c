"""The DP under the minimum dwell time (issue 19): brute force on a tiny problem, its replay
through the rule, and the unconstrained DP as its limit."""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hevjax

N_TORQUES = 2  # candidates: off, on at 0 N m, on at full torque, on at the demand's torque


def _rules(min_dwell_s, steep=3.0):
    base = hevjax.load_strategy_config().driveability
    return dataclasses.replace(base, minimum_dwell=True, minimum_dwell_s=min_dwell_s, steep_deceleration=steep,
                               noise=False, high_speed=False, deceleration=False)


@pytest.fixture(scope="module")
def pull_away():
    v = np.array([0.0, 2.0, 4.0, 7.0, 10.0, 10.0, 9.5])  # m/s: the motor alone fails at 3 m/s^2
    return hevjax.Cycle("pull_away", v, np.zeros_like(v))


@pytest.mark.parametrize("all_four", [False, pytest.param(True, marks=pytest.mark.slow)],
                         ids=["dwell", "all four rules"])  # all four: slow (40 s), the dwell alone pins the method
def test_dwell_dp_equals_brute_force_over_every_control_sequence(params, pull_away, all_four):
    """Every candidate sequence (4^6) replayed through MinimumDwell (3 s), and through all four
    rules: the rules make each one legal (they override or give way where they must), so the
    cheapest admissible replay is the constrained optimum; the DP finds it (final SOC free). So
    the DP bounds any strategy choosing among these candidates under the same rules."""
    rules = _rules(3.0)
    if all_four:  # the noise rules bind here (engine off below 20 km/h, capped up to 50 km/h)
        rules = dataclasses.replace(rules, noise=True, high_speed=True, deceleration=True)
    sol = hevjax.dp_solve_cycles_dwell(params, [pull_away], rules, n_soc=101, n_torques=N_TORQUES, soc_tolerance=0.2)
    assert bool(sol.feasible[0])
    n = hevjax.candidate_count(N_TORQUES)
    seqs = np.array(list(itertools.product(range(n), repeat=pull_away.n_steps)), np.int32)
    choice = jnp.asarray(seqs)
    ctrl = hevjax.with_driveability(hevjax.Replay(choice=choice, n_torques=N_TORQUES), rules)
    ctrl = jax.tree_util.tree_map(lambda x: x if x is choice else jnp.broadcast_to(x, (len(seqs),) + jnp.shape(x)),
                                  ctrl)
    s = hevjax.simulate_cycles(params, ctrl, [pull_away] * len(seqs), per_cycle=True)
    admissible = np.asarray(s.infeasible_steps) == 0  # every applied control without a Status bit
    best = float(np.min(np.asarray(s.fuel)[admissible]))
    assert float(sol.fuel[0]) == pytest.approx(best, rel=1e-6)
    # and the rule binds here: without it the optimum is cheaper
    free = hevjax.simulate_cycles(params, hevjax.Replay(choice=jnp.asarray(seqs), n_torques=N_TORQUES),
                                  [pull_away] * len(seqs), per_cycle=True)
    assert float(np.min(np.asarray(free.fuel)[np.asarray(free.infeasible_steps) == 0])) < best - 1e-7


@pytest.fixture(scope="module")
def nedc_part():
    c = hevjax.load_cycle("nedc")
    return hevjax.Cycle("nedc_300", c.speed[:301], c.slope[:301])


@pytest.mark.parametrize("all_four", [pytest.param(False, marks=pytest.mark.slow),
                                      pytest.param(True, marks=pytest.mark.slow)],
                         ids=["dwell", "all four rules"])  # slow (50 s each): the DP under the rules is pinned
# against brute force in the fast set
def test_replay_through_the_rule_is_the_dp_path_and_every_short_dwell_has_an_override(params, nedc_part, all_four):
    rules = _rules(20.0)
    if all_four:
        rules = dataclasses.replace(rules, noise=True, high_speed=True, deceleration=True)
    sol = hevjax.dp_solve_cycles_dwell(params, [nedc_part], rules, n_soc=21, n_torques=5)
    assert bool(sol.feasible[0])
    s = hevjax.simulate_cycles(params, hevjax.replay_under_rules(sol, rules, 5), [nedc_part], per_cycle=True)
    assert float(s.fuel[0]) == pytest.approx(float(sol.fuel[0]), rel=1e-9)  # the rule changed nothing
    counts = {k: int(v[0]) for k, v in s.rules.items()}
    assert counts["short_by_no_admissible"] == 0
    assert (counts["short_by_outer_rule"] == 0) or all_four
    if all_four:
        assert counts["noise_off_steps"] > 0 and counts["deceleration_off_steps"] > 0  # the rules bind here
    assert int(s.short_dwells[0]) == sum(v for k, v in counts.items() if k.startswith("short_by_"))
    # the constrained optimum costs at least the unconstrained one on the same grid
    free = hevjax.dp_solve_cycles(params, [nedc_part], n_soc=21, n_torques=5)
    assert float(sol.fuel[0]) >= float(free.fuel[0]) - 1e-9


def test_without_a_dwell_the_dwell_dp_is_the_unconstrained_dp(params, nedc_part):
    """A 1 s dwell holds nothing and a steep deceleration of 1e3 m/s^2 never fires: the same optimum."""
    rules = _rules(1.0, steep=1e3)
    assert hevjax.hold_steps(1.0, 1.0) == 1
    a = hevjax.dp_solve_cycles_dwell(params, [nedc_part], rules, n_soc=21, n_torques=5)
    b = hevjax.dp_solve_cycles(params, [nedc_part], n_soc=21, n_torques=5)
    assert float(a.fuel[0]) == pytest.approx(float(b.fuel[0]), rel=1e-12)
    # the same controls but at ties: replayed, both choice sequences burn the same fuel and leave the
    # same SOC at every step (where they differ, the engine is on or off at no fuel, in overrun)
    batch = hevjax.batch_cycles([nedc_part])
    steps = []
    for sol in (a, b):
        choice = jnp.asarray(sol.choice)[:1]
        ctrl = hevjax.Replay(choice=choice, n_torques=5)
        ctrl = jax.tree_util.tree_map(lambda x, c=choice: x if x is c else jnp.broadcast_to(x, (1,) + jnp.shape(x)), ctrl)
        steps.append(hevjax.simulate_per_cycle(params, ctrl, batch, trajectory=True).trajectory)
    np.testing.assert_allclose(steps[0].fuel, steps[1].fuel, rtol=0, atol=1e-15)
    np.testing.assert_allclose(steps[0].soc, steps[1].soc, rtol=0, atol=1e-15)
    assert np.all(np.asarray(steps[0].status) == 0) and np.all(np.asarray(steps[1].status) == 0)


@pytest.mark.slow
def test_dp_dwell_is_a_strategy_of_the_cli(params, tmp_path, capsys):
    """``hevjax simulate --strategy dp-dwell``: the constrained optimum replayed through the rule."""
    import json

    from hevjax._cli import main

    c = hevjax.load_cycle("nedc")
    path = tmp_path / "part.csv"
    np.savetxt(path, np.column_stack([np.arange(201.0), c.speed[:201]]), delimiter=",", header="time_s,speed_ms",
               comments="")
    out = tmp_path / "r.json"
    assert main(["simulate", "--strategy", "dp-dwell", "--cycles", str(path), "--json", str(out), "--quiet"]) == 0
    r = json.loads(out.read_text())
    assert r["minimum_dwell_s"] == 20.0 and all(r["dp_feasible"])
    assert r["rule_counts"]["short_by_no_admissible"] == 0


def test_resolving_some_cycles_on_a_finer_grid_is_solving_them_there(params, pull_away):
    """``resolve_cycles_dwell``: the chosen cycles as ``dp_solve_cycles_dwell`` solves them on the
    finer grid with the same final window, the others untouched; and its input errors."""
    rules = _rules(3.0)
    other = hevjax.Cycle("pull_away_slow", 0.5 * pull_away.speed, pull_away.slope)
    cycles, tol = [pull_away, other], 0.2
    coarse = hevjax.dp_solve_cycles_dwell(params, cycles, rules, n_soc=11, n_torques=N_TORQUES, soc_tolerance=tol)
    fine = hevjax.dp_solve_cycles_dwell(params, [other], rules, n_soc=41, n_torques=N_TORQUES, soc_tolerance=tol)
    r = hevjax.resolve_cycles_dwell(params, cycles, coarse, [1], rules, n_soc=41, soc_tolerance=tol,
                                    n_torques=N_TORQUES)
    assert r.soc_points.tolist() == [11, 41]
    assert float(r.fuel[1]) == float(fine.fuel[0]) and np.array_equal(r.choice[1], fine.choice[0])
    assert float(r.fuel[0]) == float(coarse.fuel[0]) and np.array_equal(r.choice[0], coarse.choice[0])
    assert coarse.soc_points.tolist() == [11, 11]  # the input is left as it was
    with pytest.raises(ValueError, match=r"which \[2\]; allowed: indices in \[0, 2\)"):
        hevjax.resolve_cycles_dwell(params, cycles, coarse, [2], rules, n_soc=41, soc_tolerance=tol)
    with pytest.raises(ValueError, match="solution has 2 cycle"):
        hevjax.resolve_cycles_dwell(params, cycles[:1], coarse, [0], rules, n_soc=41, soc_tolerance=tol)
    with pytest.raises(ValueError, match="n_soc 1; allowed"):
        hevjax.resolve_cycles_dwell(params, cycles, coarse, [0], rules, n_soc=1, soc_tolerance=tol)


@pytest.mark.slow  # 20-35 s: out of the default run, which must stay well inside CI's 30 minutes
def test_the_regret_optimum_is_refined_where_a_strategy_is_below_it(params, pull_away, monkeypatch):
    """``refined_optimum``: the cycles where a rival is below the optimum are solved again on the
    finer grids in turn (the same final window), the others are kept; with no rival below,
    nothing is solved again."""
    import types

    from hevjax.study import _regret as regret

    monkeypatch.setattr(regret, "REGRET_SOC_POINTS", 11)
    monkeypatch.setattr(regret, "REGRET_REFINED_SOC_POINTS", (21, 41))
    st = types.SimpleNamespace(params=params, cycles=[pull_away, hevjax.Cycle("slow", 0.5 * pull_away.speed,
                                                                               pull_away.slope)], log=lambda m: None,
                               count=lambda *a: None)
    rules = _rules(3.0)
    solved = regret.constrained_optimum(st, rules, "3 s dwell")
    summary, r = solved
    assert r.soc_points.tolist() == [11, 11]
    rows = summary["per_cycle"]
    rival = {"per_cycle": {"pull_away": dict(rows["pull_away"], fuel_l_per_100km_corrected=0.0),  # below here
                           "slow": dict(rows["slow"])}}
    refined = regret.refined_optimum(st, rules, "3 s dwell", solved, {"rival": rival})
    assert refined["soc_points"] == [41, 11]  # still below on 21 nodes: then 41
    assert refined["per_cycle"]["slow"] == rows["slow"]
    fine = hevjax.dp_solve_cycles_dwell(params, [pull_away], rules, n_soc=41,
                                        soc_tolerance=regret.regret_soc_tolerance(params))
    assert refined["per_cycle"]["pull_away"]["fuel_g"] == pytest.approx(1e3 * float(fine.fuel[0]), rel=1e-9)
    assert regret.refined_optimum(st, rules, "3 s dwell", solved, {"same": summary}) is summary
