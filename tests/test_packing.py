"""Cycles packed end to end in lanes (hevjax._packing): the layout, and summaries equal to length buckets'."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hevjax
from hevjax._packing import LANE_QUANTUM


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 2500), min_size=1, max_size=60), st.sampled_from([None, 2500, 4000]))
def test_lane_layout_places_every_cycle_once_within_its_lane(n_steps, lane_steps):
    lanes = hevjax.lane_layout(n_steps, lane_steps)
    placed = sorted(i for lane in lanes for i in lane)
    assert placed == list(range(len(n_steps)))
    length = lane_steps or -(-max(n_steps) // LANE_QUANTUM) * LANE_QUANTUM
    loads = [sum(n_steps[i] for i in lane) for lane in lanes]
    assert max(loads) <= length
    # first fit leaves at most one lane half empty or emptier
    assert len(lanes) <= 2 * sum(n_steps) / length + 1


def test_pack_cycles_parts_share_one_shape_and_cover_the_cycles():
    cycles = hevjax.load_cycles("random100")[:30]
    parts = hevjax.pack_cycles(cycles, parts=2)
    assert len(parts) == 2
    shapes = {jax.tree_util.tree_map(lambda a: a.shape, b) == jax.tree_util.tree_map(lambda a: a.shape, parts[0][1])
              for _, b in parts}
    assert shapes == {True}
    assert sorted(np.concatenate([idx for idx, _ in parts]).tolist()) == list(range(30))
    steps = sum(int(np.prod(b.cycle.shape)) for _, b in parts)
    real = sum(c.n_steps for c in cycles)
    assert steps < 1.25 * real  # length buckets of 600 steps: about 1.29x on random100
    for idx, b in parts:  # each of a part's cycles is laid out step by step, once
        cyc, stp = np.asarray(b.cycle), np.asarray(b.step)
        for j, i in enumerate(idx):
            assert np.array_equal(np.sort(stp[cyc == j]), np.arange(cycles[i].n_steps))


@pytest.mark.parametrize("mutate, message", [
    (dict(lane_steps=10), r"lane_steps = 10; allowed: >= the longest cycle"),
    (dict(parts=0), r"parts = 0; allowed: an integer >= 1"),
])
def test_pack_cycles_errors(mutate, message):
    with pytest.raises(ValueError, match=message):
        hevjax.pack_cycles(hevjax.load_cycles("nedc,udds"), **mutate)


def test_lane_layout_rejects_empty_cycles():
    with pytest.raises(ValueError, match=r"a cycle of 0 steps; allowed: at least 1 step"):
        hevjax.lane_layout([5, 0])
    with pytest.raises(ValueError, match=r"no cycles"):
        hevjax.lane_layout([])


@pytest.fixture(scope="module")
def few():
    # several per lane: the resets between cycles are exercised (two short real-world trips, two standard cycles)
    return hevjax.load_cycles("tsdc_trip42648_realworld,japan_10_15,nedc,artemis_urban")


def _close(a, b, what):
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype, f"{what}{jax.tree_util.keystr(path)}"
        np.testing.assert_allclose(y.astype(float), x.astype(float), rtol=1e-12, atol=1e-12,
                                   err_msg=f"{what}{jax.tree_util.keystr(path)}")


def _f(x):
    return jnp.asarray(x, float)


def _dwell(inner):
    return hevjax.MinimumDwell(inner=inner, min_dwell=_f(8.0), soc_margin=_f(0.02), steep_deceleration=_f(1.5))


@pytest.mark.parametrize("name", ["thermal", pytest.param("ecms+dwell", marks=pytest.mark.slow),
                                  pytest.param("heuristic+dwell", marks=pytest.mark.slow)])  # thermal pins the packing
def test_packed_equals_buckets(params, few, name):
    ecms = hevjax.ECMS(s0=_f(2.6), kp=_f(3.0), psi=_f(1e-4), n_torques=20)
    ctrl = {"thermal": hevjax.Thermal(), "ecms+dwell": _dwell(ecms),
            "heuristic+dwell": _dwell(hevjax.Heuristic.from_config())}[name]
    buckets = hevjax.simulate_cycles(params, ctrl, few, pack=False)
    packed = hevjax.simulate_cycles(params, ctrl, few, pack=True, threads=1)
    _close(buckets, packed, name)
    assert int(np.sum(packed.engine_events)) > 0 or name == "thermal"
    if "+" in name:
        assert sum(int(np.sum(v)) for v in packed.rules.values()) > 0


def test_packed_per_cycle_equals_buckets(params, few):
    pmp = hevjax.PMP(costate=jnp.linspace(-0.9, -1.1, len(few)), n_torques=20)
    _close(hevjax.simulate_cycles(params, pmp, few, per_cycle=True, pack=False),
           hevjax.simulate_cycles(params, pmp, few, per_cycle=True, pack=True), "pmp per cycle")


@pytest.mark.slow
def test_packed_sweep_and_initial_socs_equal_buckets(params, few):
    ecms = [hevjax.ECMS(s0=_f(s), kp=_f(3.0), psi=_f(0.0), n_torques=20) for s in (2.4, 2.8)]
    sweep = hevjax.stack_controllers(ecms)
    _close(hevjax.simulate_cycles(params, sweep, few, runner=hevjax.simulate_sweep, pack=False),
           hevjax.simulate_cycles(params, sweep, few, runner=hevjax.simulate_sweep, pack=True), "sweep")
    socs = jnp.asarray([0.45, 0.55])
    _close(hevjax.simulate_cycles(params, ecms[0], few, runner=hevjax.simulate_initial_soc, initial_socs=socs,
                                  pack=False),
           hevjax.simulate_cycles(params, ecms[0], few, runner=hevjax.simulate_initial_soc, initial_socs=socs,
                                  pack=True), "initial SOCs")


def test_packed_batch_refuses_trajectories_and_foreign_runners(params, few):
    (_, batch), = hevjax.pack_cycles(few[:2])
    with pytest.raises(ValueError, match=r"trajectory = True with a PackedBatch"):
        hevjax.simulate(params, hevjax.Thermal(), batch, trajectory=True)

    def runner(params, controller, batch):
        return hevjax.simulate(params, controller, batch)

    with pytest.raises(ValueError, match=r"pack = True with runner 'runner'"):
        hevjax.simulate_cycles(params, hevjax.Thermal(), few, runner=runner, pack=True)
