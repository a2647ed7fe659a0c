"""Cycle library, loading errors, the driver's Markov model, the generator and random100."""

import json
import re

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hevjax
from hevjax._cli import main
from hevjax._generate import RANDOM100_MIX

BAND = 5.0 / 3.6


@pytest.fixture(scope="module")
def model():
    return hevjax.reference_driver_model()


@pytest.fixture(scope="module")
def random100():
    return hevjax.load_random100()


# ------------------------------------------------------------------ library and loading

def test_shipped_library(all_cycles):
    assert len(all_cycles) == 17
    for c in all_cycles:
        s = hevjax.cycle_statistics(c)
        assert s["duration_s"] == c.n_steps and s["distance_km"] > 1
        assert 0 <= s["stop_share"] < 0.5 and s["max_speed_kmh"] > 40


@pytest.mark.parametrize("text, message", [
    ("time_s,speed_kmh\n0,0\n1,nan\n2,0\n", r"row 2 column speed_kmh: 'nan'; allowed: a finite number"),
    ("time_s,speed_kmh\n0,0\n1,inf\n2,0\n", r"row 2 column speed_kmh: 'inf'; allowed: a finite number"),
    ("time_s,speed_kmh\n0,0\n1,5\n3,0\n", r"row 3: time_s 3 after 1; allowed: increasing in uniform steps of 1 s"),
    ("time_s,speed_kmh\n0,0\n1,5\n1,0\n", r"row 3: time_s 1 after 1; allowed: increasing in uniform steps"),
    ("time_s,speed_kmh\n0,0\n2,5\n1,0\n", r"row 2: time_s 2 after 0; allowed: increasing in uniform steps"),
    ("time_s,speed_kmh\n0,0\n1,-2\n2,0\n", r"row 2 column speed_kmh: -2; allowed: >= 0"),
    ("time_s,speed_kmh\n0,0\n", r"1 samples; allowed: at least 2"),
    ("time_s,speed_kmh\n", r"0 samples; allowed: at least 2"),
    ("time_s,speed_kmh\n0,0\n1,40\n", r"row 2: acceleration 11.1 m/s\^2; allowed: within \+-10 m/s\^2"),
    ("time,speed\n0,0\n1,1\n", r"columns \['time', 'speed'\]; allowed: time_s"),
    ("time_s,speed_kmh,speed_ms\n0,0,0\n1,1,1\n", r"columns .*; allowed: time_s, one of speed_kmh\|speed_ms"),
    ("time_s,speed_kmh,rpm\n0,0,0\n1,1,1\n", r"columns \['time_s', 'speed_kmh', 'rpm'\]"),
    ("time_s,speed_kmh\n0,0\n1,abc\n", r"row 2 column speed_kmh: 'abc' is not a number"),
    ("time_s,speed_kmh\n0,0\n1\n", r"row 2: 1 fields; allowed: 2"),
])
def test_bad_cycle_files(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        hevjax.load_cycle_csv(path)
    assert str(path) in _error(path)


def _error(path):
    try:
        hevjax.load_cycle_csv(path)
    except ValueError as err:
        return str(err)
    return ""


def test_resample_only_when_asked(tmp_path):
    path = tmp_path / "gappy.csv"
    path.write_text("time_s,speed_kmh\n0,0\n1,3.6\n3,10.8\n4,0\n")
    with pytest.raises(ValueError, match=r"row 3: time_s 3 after 1.*pass resample=True \(CLI: --resample\)"):
        hevjax.load_cycle_csv(path)
    cycle = hevjax.load_cycle_csv(path, resample=True)
    np.testing.assert_allclose(cycle.speed, [0, 1, 2, 3, 0])
    path.write_text("time_s,speed_kmh\n0,0\n2,3.6\n1,0\n")
    with pytest.raises(ValueError, match=r"row 3: time_s 1 after 2; allowed: strictly increasing"):
        hevjax.load_cycle_csv(path, resample=True)


def test_unknown_cycle_name():
    with pytest.raises(ValueError, match=r"'wltc' is neither a shipped cycle.*random100"):
        hevjax.load_cycles("wltc")


def test_padded_batch_mask(all_cycles):
    batch = hevjax.batch_cycles(all_cycles[:3])
    mask = np.asarray(batch.mask)
    assert mask.shape == (3, batch.speed.shape[1] - 1)
    assert [int(m.sum()) for m in mask] == [c.n_steps for c in all_cycles[:3]]


# ------------------------------------------------------------------ driver model

def test_driver_model_fit(model):
    p = np.asarray(model.transition_matrix())
    assert p.shape == (31, 65, 65)
    np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-12)
    assert np.all(p >= 0)
    count, radius = np.asarray(model.count), np.asarray(model.fallback_radius)
    assert np.all(radius[count >= 30] == 0) and np.all(radius[count < 30] >= 1)
    assert np.all(np.asarray(model.std) >= 0.02)
    assert 0 < float(model.key_off_probability) < float(model.take_off_probability) < 0.2
    # persistence: the most likely next acceleration is near the current one (thesis Fig. 1.11)
    i = int(np.argmin(np.abs(np.asarray(model.speed) - 40 / 3.6)))
    a = np.asarray(model.acceleration)
    for j in np.flatnonzero(np.abs(a) <= 1.0):
        assert abs(a[np.argmax(p[i, j])] - a[j]) <= 0.5


def test_driver_model_save_load(tmp_path, model):
    path = tmp_path / "driver.eqx"
    hevjax.save_driver_model(model, path)
    back = hevjax.load_driver_model(path)
    for x, y in zip(jax.tree_util.tree_leaves(model), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    with pytest.raises(ValueError, match="is an .npz archive, not a hevjax driver-model file"):
        hevjax.load_driver_model(bad)
    with pytest.raises(ValueError, match="cannot be read"):
        hevjax.load_driver_model(tmp_path / "missing.eqx")


@pytest.mark.parametrize("kwargs, message", [
    (dict(speed_grid=[0.0, 0.0, 1.0]), r"speed_grid: .*allowed: a strictly increasing"),
    (dict(acceleration_grid=[0.0, 1.0]), r"acceleration_grid spans \[0.0, 1.0\]; allowed: a grid around 0"),
])
def test_driver_model_bad_grid(all_cycles, kwargs, message):
    with pytest.raises(ValueError, match=message):
        hevjax.fit_driver_model(all_cycles, **kwargs)


# ------------------------------------------------------------------ generator

def _check_rules(speed, length):
    v = speed[:length]
    assert v[0] == 0 and v[-1] == 0 and v.min() >= 0
    k = np.flatnonzero((v[1:-1] > 0) & (v[1:-1] < BAND)) + 1
    # 0-5 km/h rule: the acceleration keeps its sign across every sample in the band
    assert np.all((v[k + 1] - v[k]) * (v[k] - v[k - 1]) > 0)
    assert np.all(speed[length:] == 0)


@settings(max_examples=25)
@given(seed=st.integers(0, 2**31 - 1))
def test_generated_traces_respect_rules(model, seed):
    speeds, lengths = map(np.asarray, hevjax.sample_traces(model, jax.random.PRNGKey(seed), 32))
    assert np.any(lengths > 0)
    for s, n in zip(speeds, lengths):
        if n >= 2:
            _check_rules(s, n)


def test_generated_cycles_plausible_and_kinds(model):
    cycles, kinds = hevjax.generate_cycles(model, 12, seed=7)
    assert len(cycles) == 12 and sorted(set(kinds)) <= ["mixed", "suburban", "urban"]
    for c, k in zip(cycles, kinds):
        _check_rules(c.speed, c.speed.size)
        assert hevjax.plausible(c) and hevjax.classify(c) == k


def test_same_seed_same_cycles(model):
    a, ka = hevjax.generate_cycles(model, 6, seed=11)
    b, kb = hevjax.generate_cycles(model, 6, seed=11)
    c, _ = hevjax.generate_cycles(model, 6, seed=12)
    assert ka == kb
    assert all(np.array_equal(x.speed, y.speed) for x, y in zip(a, b))
    assert not all(x.speed.shape == y.speed.shape and np.array_equal(x.speed, y.speed) for x, y in zip(a, c))


def test_bad_mix(model):
    with pytest.raises(ValueError, match=r"mix \{'rural': 3\}; allowed: non-negative counts for kinds urban"):
        hevjax.generate_cycles(model, mix={"rural": 3})


# ------------------------------------------------------------------ random100

def test_random100_matches_reference_distributions(random100):
    ks = hevjax.compare_to_reference(random100, hevjax.reference_cycles())
    assert ks["ks_acceleration"] <= 0.05, ks
    assert ks["ks_speed"] <= 0.10, ks


def test_random100_set(random100):
    assert len(random100) == 100
    kinds = hevjax.random100_kinds()
    assert {k: list(kinds.values()).count(k) for k in RANDOM100_MIX} == RANDOM100_MIX
    for c in random100:
        _check_rules(c.speed, c.speed.size)
        assert hevjax.plausible(c) and hevjax.classify(c) == kinds[c.name]
    assert len(hevjax.load_cycles("random100,wltc_class3b")) == 101


def test_random100_mix_follows_the_reference_kinds():
    kinds = [hevjax.classify(c) for c in hevjax.reference_cycles()]
    share = {k: 100 * kinds.count(k) / len(kinds) for k in RANDOM100_MIX}
    assert sum(RANDOM100_MIX.values()) == 100
    assert all(abs(RANDOM100_MIX[k] - share[k]) < 1 for k in RANDOM100_MIX)


def test_random100_no_longer_than_the_longest_reference_cycle(random100):
    reference = hevjax.reference_cycles()
    longest_s = max(c.duration for c in reference)
    longest_m = max(c.distance for c in reference)
    criteria = hevjax.random100_criteria()
    assert criteria.max_duration_s == longest_s and criteria.max_distance_km == longest_m / 1e3
    for c in random100:
        assert c.duration <= longest_s and c.distance <= longest_m
        assert hevjax.plausible(c, criteria)
    too_long = hevjax.Cycle(name="long", speed=np.concatenate([[0.0], np.full(int(longest_s) + 1, 10.0), [0.0]]),
                            slope=np.zeros(int(longest_s) + 3))
    assert not hevjax.plausible(too_long, criteria)


def test_random100_regenerates_bit_for_bit(random100):
    cycles, kinds = hevjax.generate_random100()
    assert [c.name for c in cycles] == [c.name for c in random100]
    assert kinds == list(hevjax.random100_kinds().values())
    for new, shipped in zip(cycles, random100):
        assert new.speed.dtype == shipped.speed.dtype and np.array_equal(new.speed, shipped.speed)
        path = hevjax._cycles._random100_dir() / f"{shipped.name}.csv"
        assert hevjax.cycle_csv_text(new) == path.read_text()


# ------------------------------------------------------------------ command line

def test_cli_cycles_list_and_show(tmp_path, capsys):
    assert main(["cycles", "list", "--json", str(tmp_path / "l.json")]) == 0
    data = json.loads((tmp_path / "l.json").read_text())
    assert data["provenance"]["hevjax_version"] == hevjax.__version__
    data = data["cycles"]
    assert set(data) == set(hevjax.shipped_cycles())
    assert {"duration_s", "distance_km", "mean_speed_kmh", "max_speed_kmh", "stop_share"} <= set(data["nedc"])
    png = tmp_path / "nedc.png"
    assert main(["cycles", "show", "nedc", "--plot", str(png), "--quiet"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "distance_km" in capsys.readouterr().out


def test_cli_cycles_generate(tmp_path):
    for out in ("a", "b"):
        assert main(["cycles", "generate", "--n", "4", "--seed", "5", "--out", str(tmp_path / out), "--quiet"]) == 0
    files = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert files == ["index.csv"] + [f"random_{i:03d}.csv" for i in range(4)]
    for name in files:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    back = hevjax.load_cycle_csv(tmp_path / "a" / "random_000.csv")
    assert back.speed[0] == 0 and back.speed[-1] == 0


def test_cli_generate_errors(tmp_path, capsys):
    assert main(["cycles", "generate", "--n", "0", "--out", str(tmp_path)]) == 2
    assert re.search(r"--n 0; allowed: >= 1", capsys.readouterr().err)
