"""Issue 17: the candidates' drive stage precomputed per step (:class:`hevjax._powertrain.CandidateTable`).

The table gives the candidates' steps bit for bit; the simulator's precomputed path
(``precompute=True``, blocks of step tables before the loop over time, the chosen candidate's
result reused) gives what the step-by-step path gives (``precompute=False``: the candidates
evaluated in the step, the chosen control's step evaluated again), to 1e-12, for ECMS, the
heuristic and PMP, with and without driveability rules, and over initial SOCs.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hevjax
from hevjax._control import Decision, demand_impossible
from hevjax._powertrain import CandidateTable, candidate_table


def _demand(params, name="japan_10_15"):
    c = hevjax.load_cycle(name)
    return hevjax.cycle_demand(params, jnp.asarray(c.speed), jnp.asarray(c.slope))


def _at(tree, k):
    return jax.tree_util.tree_map(lambda a: a[k], tree)


def test_table_gives_the_candidates_steps_bit_for_bit(params):
    demand = _demand(params)
    for k in (0, 40, 150, 333, 500):  # standstill, launch, cruise, braking, ...
        d = _at(demand, k)
        for n in (4, 41):
            table = CandidateTable.build(params, d, n)
            controls = hevjax.engine_candidates(params, d, n)
            for leaf, ref in zip(jax.tree_util.tree_leaves(table.controls), jax.tree_util.tree_leaves(controls)):
                np.testing.assert_array_equal(leaf, ref)
            assert bool(table.impossible) == bool(demand_impossible(params, d, n))
            for soc in (0.3, 0.4502, 0.7):
                state = hevjax.PowertrainState(soc=jnp.asarray(soc), engine_on=jnp.asarray(True))
                ref = hevjax.evaluate_candidates(params, state, controls, d)
                got = table.results(params, jnp.asarray(soc))
                one = table.result(params, jnp.asarray(soc), n)
                for name in vars(ref):
                    a, b = np.asarray(getattr(got, name)), np.asarray(getattr(ref, name))
                    assert a.dtype == b.dtype and a.shape == b.shape, name
                    np.testing.assert_array_equal(a, b, err_msg=f"step {k} n {n} soc {soc} {name}")
                    np.testing.assert_array_equal(np.asarray(getattr(one, name)), b[n], err_msg=name)


def test_table_is_lean(params):
    """Per-step fields stored once, Status bits as uint8, flags as bool."""
    t = CandidateTable.build(params, _at(_demand(params), 100), 41)
    assert t.point.wheel_torque.shape == () and t.point.motor_speed.shape == ()
    assert t.point.fuel.shape == (43,) and t.point.status.dtype == jnp.uint8
    assert t.point.regenerating.dtype == jnp.bool_


def test_candidate_table_reuses_the_precomputed_one_of_its_size(params):
    d = _at(_demand(params), 100)
    t = CandidateTable.build(params, d, 41)
    with_table = hevjax.Demand(speed=d.speed, acceleration=d.acceleration, slope=d.slope, gear=d.gear, candidates=t)
    assert candidate_table(params, with_table, 41) is t
    other = candidate_table(params, with_table, 20)  # another size: built, not taken
    assert other is not t and other.controls.engine_torque.shape == (22,)


def test_ecms_returns_its_step_with_the_control(params):
    d = _at(_demand(params), 120)
    ecms = hevjax.ECMS(s0=jnp.asarray(2.6), kp=jnp.asarray(3.0), psi=jnp.asarray(1e-4))
    for on in (False, True):
        state = hevjax.PowertrainState(soc=jnp.asarray(0.48), engine_on=jnp.asarray(on))
        control, _ = ecms.step(params, state, None, d)
        assert isinstance(control, Decision)
        ref = hevjax.step(params, state, control, d)  # one control, not a batch: rounding may differ
        for name in vars(ref):
            np.testing.assert_allclose(np.asarray(getattr(control.result, name)), np.asarray(getattr(ref, name)),
                                       rtol=1e-12, atol=1e-12, err_msg=name)


def _controllers(params):
    ecms = hevjax.ECMS(s0=jnp.asarray(2.6), kp=jnp.asarray(3.0), psi=jnp.asarray(0.0), n_torques=41)
    heuristic = hevjax.Heuristic.from_config()
    f = lambda x: jnp.asarray(x, float)  # noqa: E731
    dwell = lambda c: hevjax.MinimumDwell(inner=c, min_dwell=f(8.0), soc_margin=f(0.02),  # noqa: E731
                                          steep_deceleration=f(1.5))
    noise = lambda c: hevjax.NoiseRules(inner=c, off_below=f(20 / 3.6), cap_until=f(50 / 3.6),  # noqa: E731
                                        reference_acceleration=f(1.0), soc_margin=f(0.02))
    return {
        "ecms": ecms,
        "ecms+dwell+noise": noise(dwell(ecms)),
        "heuristic": heuristic,
        "heuristic+dwell+deceleration": hevjax.DecelerationRule(inner=dwell(heuristic), after=f(3.0)),
    }


def _assert_close(new, old, what, mask=None):
    leaves = jax.tree_util.tree_leaves_with_path(old)
    for (path, a), b in zip(leaves, jax.tree_util.tree_leaves(new)):
        a, b = np.asarray(a), np.asarray(b)
        if mask is not None:
            a, b = a[mask], b[mask]
        np.testing.assert_allclose(b.astype(float), a.astype(float), rtol=1e-12, atol=1e-12,
                                   err_msg=f"{what}{jax.tree_util.keystr(path)}")


@pytest.fixture(scope="module")
def short_cycles():
    # shorter than a block and longer than several, neither a multiple of the block length
    return hevjax.batch_cycles([hevjax.load_cycle("tsdc_trip42648_realworld"), hevjax.load_cycle("japan_10_15")])


@pytest.mark.parametrize("name", ["ecms", pytest.param("ecms+dwell+noise", marks=pytest.mark.slow),
                                  pytest.param("heuristic", marks=pytest.mark.slow),
                                  pytest.param("heuristic+dwell+deceleration", marks=pytest.mark.slow)])
def test_precomputed_path_equals_step_by_step(params, short_cycles, name):
    ctrl = _controllers(params)[name]
    new = hevjax.simulate(params, ctrl, short_cycles, trajectory=True)
    old = hevjax.simulate(params, ctrl, short_cycles, trajectory=True, precompute=False)
    mask = np.asarray(old.mask)
    _assert_close(new.summary, old.summary, f"{name} summary")
    _assert_close(new.trajectory, old.trajectory, f"{name} trajectory", mask)
    if "+" in name:  # the rules did something
        assert sum(int(np.sum(v)) for v in old.summary.rules.values()) > 0


@pytest.mark.slow
def test_pmp_per_cycle_and_initial_socs_equal_step_by_step(params, short_cycles):
    pmp = hevjax.PMP(costate=jnp.asarray([-0.9, -1.1]), n_torques=41)
    new = hevjax.simulate_per_cycle(params, pmp, short_cycles, trajectory=True)
    old = hevjax.simulate_per_cycle(params, pmp, short_cycles, trajectory=True, precompute=False)
    _assert_close(new.summary, old.summary, "pmp summary")
    _assert_close(new.trajectory, old.trajectory, "pmp trajectory", np.asarray(old.mask))
    ecms = _controllers(params)["ecms"]
    socs = jnp.asarray([0.45, 0.55])
    new = hevjax.simulate_initial_soc(params, ecms, short_cycles, socs)
    old = hevjax.simulate_initial_soc(params, ecms, short_cycles, socs, precompute=False)
    _assert_close(new.summary, old.summary, "ecms initial SOCs")


def _shapes(jaxpr, out):
    """Every variable shape of ``jaxpr`` and its sub-jaxprs (scan bodies, ...)."""
    for eqn in jaxpr.eqns:
        for v in (*eqn.invars, *eqn.outvars):
            if hasattr(v, "aval") and hasattr(v.aval, "shape"):
                out.add(tuple(v.aval.shape))
        for p in eqn.params.values():
            for sub in (p if isinstance(p, (list, tuple)) else [p]):
                if hasattr(sub, "jaxpr"):
                    _shapes(sub.jaxpr if hasattr(sub.jaxpr, "eqns") else sub.jaxpr.jaxpr, out)
                elif hasattr(sub, "eqns"):
                    _shapes(sub, out)
    return out


def test_step_tables_are_not_batched_over_initial_socs(params, short_cycles):
    """The tables depend on the cycle alone: under the vmap over initial SOCs they are built once,
    with shape (cycles, block steps, candidates), never (runs, cycles, block steps, candidates)."""
    from hevjax import _simulate

    ecms = _controllers(params)["ecms"]
    runs = jnp.asarray([0.45, 0.5, 0.55])
    jaxpr = jax.make_jaxpr(lambda s: jax.vmap(lambda x: _simulate._run(params, ecms, short_cycles, False, x))(s))(runs)
    shapes = _shapes(jaxpr.jaxpr, set())
    n = short_cycles.speed.shape[1] - 1
    demand = hevjax.cycle_demand(params, short_cycles.speed[0], short_cycles.slope[0])
    steps = _simulate._block_steps(n, _simulate._table_bytes(params, ecms, demand), 2)
    steps = -(-n // -(-n // steps))
    assert (2, steps, 43) in shapes  # the tables of a block, for the two cycles
    assert not any(len(sh) >= 3 and sh[0] == 3 and sh[-2:] == (steps, 43) for sh in shapes)
