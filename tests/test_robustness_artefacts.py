"""Every .npz artefact is verified on load (hevjax._artefact): damaged, tampered, incomplete
or inconsistent files raise a ValueError naming the file and the problem; invalid cache
entries are rebuilt with a warning; concurrent writers of one path both succeed. Tiny grids."""

import os
import re
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest

import hevjax
from hevjax import _artefact as art
from hevjax import _sdp_mlp as mlp
from hevjax._config import SdpSpec
from hevjax._markov import DRIVER_MODEL_FORMAT
from hevjax._sdp import MAP_FORMAT

TINY = SdpSpec(alpha=10.0, beta=5e-4, soc_points=3, speed_step=8.0, acceleration_step=1.0, acceleration_limit=2.0,
               torques=3)
TRAINING = mlp.PolicyTraining(hidden=(4,), steps=20, batch=64, visit_cycles=0)


@pytest.fixture(scope="module")
def model():
    return hevjax.reference_driver_model()


@pytest.fixture(scope="module")
def tiny(params, model, tmp_path_factory):
    """A tiny map solved through the cache: ``(map, the cache file's name)``."""
    folder = tmp_path_factory.mktemp("tiny-cache")
    old = os.environ.get("HEVJAX_CACHE_DIR")
    os.environ["HEVJAX_CACHE_DIR"] = str(folder)
    try:
        m, path, cached = hevjax.cached_sdp_map(params, TINY, model)
    finally:
        if old is None:
            os.environ.pop("HEVJAX_CACHE_DIR")
        else:
            os.environ["HEVJAX_CACHE_DIR"] = old
    assert not cached
    return m, os.path.basename(path)


@pytest.fixture(scope="module")
def policy(params, tiny):
    with warnings.catch_warnings():  # a 20-step fit may agree on no engine-on state: nan torque errors
        warnings.simplefilter("ignore", RuntimeWarning)
        p, _ = mlp.fit_sdp_policy(tiny[0], params, hidden=(4, 3), steps=20, batch=64)
    return p


def _raises(path, problem):
    """``pytest.raises`` for a ValueError naming ``path`` (as the message quotes it) and ``problem`` (a regex)."""
    return pytest.raises(ValueError, match=re.escape(repr(str(path))) + " " + problem)


def _raw(path):
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _rewrite(path, format, **changes):
    """Re-save ``path`` with ``changes`` (``None``: drop the array) and a fresh, valid checksum."""
    arrays = {k: v for k, v in _raw(path).items() if not k.startswith("__")}
    arrays.update(changes)
    art.save_npz(path, format, {k: v for k, v in arrays.items() if v is not None})


def _tamper(path, name, value):
    """Change one array but keep the stored format and checksum (an edit after saving)."""
    arrays = _raw(path)
    arrays[name] = value
    np.savez(path, **arrays)


def _damage(path, how):
    data = open(path, "rb").read()
    if how == "truncated":
        data = data[: len(data) // 2]
    elif how == "empty":
        data = b""
    elif how == "crc":  # one byte in the middle of the archive: inside a member's data
        mid = len(data) // 2
        data = data[:mid] + bytes([data[mid] ^ 0xFF]) + data[mid + 1:]
    elif how == "garbage":
        data = b"not an npz archive at all"
    open(path, "wb").write(data)


# --- the SDP map ------------------------------------------------------------------------------


@pytest.fixture
def map_file(tiny, tmp_path):
    path = tmp_path / "tiny-map.npz"
    hevjax.save_sdp_map(tiny[0], path)
    return path


def test_map_round_trip_is_verified_and_identical(params, model, tiny, map_file):
    back = hevjax.load_sdp_map(map_file, params, model)
    for name in ("engine_on", "engine_torque", "cost_to_go", "fallback"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(tiny[0], name)))
    raw = _raw(map_file)
    assert str(raw["__format__"]) == MAP_FORMAT == "hevjax.SDPMap/3"
    assert str(raw["__checksum__"]) == art.checksum(raw)


@pytest.mark.parametrize("how, error", [("truncated", "BadZipFile: File is not a zip file"),
                                        ("empty", "ValueError: an empty file"),
                                        ("crc", "BadZipFile: Bad CRC-32 for file '.*'"),
                                        ("garbage", r"ValueError: not an .npz \(zip\) archive")])
def test_map_damaged_file_names_the_file(map_file, how, error):
    _damage(map_file, how)
    with _raises(map_file, rf"cannot be read \({error}.*\): missing, empty, truncated or damaged"):
        hevjax.load_sdp_map(map_file)


def test_an_npy_file_is_not_an_artefact(tmp_path):
    path = tmp_path / "array.npy"
    np.save(path, np.zeros(3))
    with _raises(path, r"cannot be read \(ValueError: not an .npz \(zip\) archive\)"):
        hevjax.load_sdp_map(path)


def test_map_missing_file(tmp_path):
    path = tmp_path / "nowhere.npz"
    with _raises(path, r"cannot be read \(FileNotFoundError"):
        hevjax.load_sdp_map(path)


def test_map_tampered_value_with_the_same_fingerprint(params, model, map_file):
    torque = _raw(map_file)["engine_torque"]
    _tamper(map_file, "engine_torque", torque * 2.5)
    with _raises(map_file, "fails its checksum: the contents changed since it was saved"):
        hevjax.load_sdp_map(map_file, params, model)


def test_map_without_a_checksum(map_file):
    arrays = _raw(map_file)
    del arrays["__checksum__"]
    np.savez(map_file, **arrays)
    with _raises(map_file, "has no checksum"):
        hevjax.load_sdp_map(map_file)


def test_map_of_another_format_version_asks_for_a_re_solve(map_file):
    _rewrite(map_file, "hevjax.SDPMap/2")
    with _raises(map_file, r"has format version 'hevjax.SDPMap/2', expected 'hevjax.SDPMap/3' \(written by "
                           r"another version of hevjax\): re-solve the map"):
        hevjax.load_sdp_map(map_file)


def test_map_without_a_format_version(map_file):
    arrays = {k: v for k, v in _raw(map_file).items() if not k.startswith("__")}
    np.savez(map_file, **arrays)
    with _raises(map_file, r"is not a hevjax SDP-map file: no format version \(expected 'hevjax.SDPMap/3'\)"):
        hevjax.load_sdp_map(map_file)


def test_a_driver_model_is_not_a_map(model, tmp_path):
    path = tmp_path / "driver.npz"
    hevjax.save_driver_model(model, path)
    with _raises(path, "has format version 'hevjax.DriverModel/2', expected 'hevjax.SDPMap/3': not a hevjax "
                   "SDP-map file$"):
        hevjax.load_sdp_map(path)


def test_map_missing_array(map_file):
    _rewrite(map_file, MAP_FORMAT, cost_to_go=None)
    with _raises(map_file, "has no array 'cost_to_go'"):
        hevjax.load_sdp_map(map_file)


@pytest.mark.parametrize("name, cut, problem", [
    ("engine_torque", np.s_[..., 0], r"of shape \(3, 7, 5\), expected 4 dimensions \(nx, nv, na, 2\)"),
    ("engine_torque", np.s_[:, :-1], r"of shape \(3, 6, 5, 2\), expected \(nx, nv, na, 2\) with nv = 7"),
    ("engine_on", np.s_[..., :1], r"of shape \(3, 7, 5, 1\), expected \(nx, nv, na, 2\)$"),
    ("fallback", np.s_[1:], r"of shape \(2, 7, 5\), expected \(nx, nv, na\) with nx = 3"),
    ("soc", np.s_[None], r"of shape \(1, 3\), expected 1 dimension \(nx,\)"),
])
def test_map_wrong_shape(map_file, name, cut, problem):
    _rewrite(map_file, MAP_FORMAT, **{name: _raw(map_file)[name][cut]})
    with _raises(map_file, f"has array '{name}' {problem}"):
        hevjax.load_sdp_map(map_file)


@pytest.mark.parametrize("name, dtype, expected", [
    ("engine_on", np.float64, "bool"), ("fallback", np.int8, "bool"), ("engine_torque", np.int64, "float"),
    ("result", np.float64, "integer"), ("iterations", np.bool_, "integer"),
])
def test_map_wrong_dtype(map_file, name, dtype, expected):
    _rewrite(map_file, MAP_FORMAT, **{name: _raw(map_file)[name].astype(dtype)})
    with _raises(map_file, f"has array '{name}' of dtype {np.dtype(dtype)}, expected {expected}"):
        hevjax.load_sdp_map(map_file)


def test_map_nan_torque(map_file):
    torque = _raw(map_file)["engine_torque"].copy()
    torque[1, 2, 3, 1] = np.nan
    _rewrite(map_file, MAP_FORMAT, engine_torque=torque)
    with _raises(map_file, "has 1 non-finite value in array 'engine_torque'"):
        hevjax.load_sdp_map(map_file)


@pytest.mark.parametrize("name, value, problem", [
    ("engine_torque", lambda a: a - 1.0, r"with \d+ values outside \[0.0, inf\]"),
    ("soc", lambda a: a[::-1].copy(), r"\[.*\], expected a strictly increasing grid of at least 2 values"),
    ("result", lambda a: np.asarray(7, a.dtype), r"7, expected one of \[0, 1, 2, 3\]"),
    ("beta", lambda a: np.asarray(-1.0), r"with 1 value outside \[0.0, inf\]"),
])
def test_map_values_out_of_range(map_file, name, value, problem):
    _rewrite(map_file, MAP_FORMAT, **{name: value(_raw(map_file)[name])})
    with _raises(map_file, f"has array '{name}' {problem}"):
        hevjax.load_sdp_map(map_file)


def test_map_cost_to_go_is_finite_unless_the_solver_says_not(map_file):
    raw = _raw(map_file)
    j = raw["cost_to_go"].copy()
    j[0, 0, 0, 0] = np.inf
    _rewrite(map_file, MAP_FORMAT, cost_to_go=j)
    with _raises(map_file, r"has 1 non-finite value in array 'cost_to_go' \(result 'converged'\)"):
        hevjax.load_sdp_map(map_file)
    _rewrite(map_file, MAP_FORMAT, result=np.asarray(hevjax.PIResult.NOT_FINITE, raw["result"].dtype))
    assert int(hevjax.load_sdp_map(map_file).result) == hevjax.PIResult.NOT_FINITE


# --- the SDP policy ---------------------------------------------------------------------------


@pytest.fixture
def policy_file(policy, tmp_path):
    path = tmp_path / "tiny-policy.npz"
    mlp.save_sdp_policy(policy, path, {"note": "tiny"})
    return path


def test_policy_round_trip(params, model, tiny, policy, policy_file):
    back = mlp.load_sdp_policy(policy_file, params, model, tiny[0])
    np.testing.assert_array_equal(np.asarray(back.net.layers[1].weight), np.asarray(policy.net.layers[1].weight))
    assert mlp.read_policy_info(policy_file) == {"note": "tiny"}
    assert str(_raw(policy_file)["__format__"]) == mlp.POLICY_FORMAT == "hevjax.SDPPolicy/2"


@pytest.mark.parametrize("how", ["truncated", "empty", "crc"])
def test_policy_damaged_file(policy_file, how):
    _damage(policy_file, how)
    with _raises(policy_file, r"cannot be read \("):
        mlp.load_sdp_policy(policy_file)
    with _raises(policy_file, r"cannot be read \("):
        mlp.read_policy_info(policy_file)


def test_policy_tampered_weight(policy_file):
    w = _raw(policy_file)["layer0_weight"]
    _tamper(policy_file, "layer0_weight", w + 0.5)
    with _raises(policy_file, "fails its checksum: the contents changed since it was saved"):
        mlp.load_sdp_policy(policy_file)


def test_policy_old_format(policy_file):
    _rewrite(policy_file, "hevjax.SDPPolicy/1")
    with _raises(policy_file, r"has format version 'hevjax.SDPPolicy/1', expected 'hevjax.SDPPolicy/2' .*refit"):
        mlp.load_sdp_policy(policy_file)


@pytest.mark.parametrize("changes, problem", [
    (dict(layer1_bias=None), "has no array 'layer1_bias'"),
    (dict(torque_scale=None), "has no array 'torque_scale'"),
    (dict(layer1_weight=np.zeros((3, 5), np.float32)), r"has array 'layer1_weight' of shape \(3, 5\), expected "
                                                         r"\(w2, w1\) with w1 = 4"),
    (dict(layer2_weight=np.zeros((3, 3), np.float32)), r"has array 'layer2_weight' of shape \(3, 3\), expected "
                                                         r"\(2, w2\)$"),
    (dict(layer0_bias=np.full(4, np.nan, np.float32)), "has 4 non-finite values in array 'layer0_bias'"),
    (dict(activation=np.asarray("softmax")), r"has array 'activation' 'softmax', expected one of \['tanh'"),
    (dict(n_layers=np.asarray(4)), "has no array 'layer3_weight'"),
    (dict(info_json=np.asarray("{oops")), "has array 'info_json' that is not a JSON object"),
    (dict(hi=np.zeros(3, np.float32)), r"has input bounds lo \[.*\] not below hi \[0.0, 0.0, 0.0\]"),
])
def test_policy_invalid_arrays(policy_file, changes, problem):
    _rewrite(policy_file, mlp.POLICY_FORMAT, **changes)
    with _raises(policy_file, problem):
        mlp.load_sdp_policy(policy_file)


# --- the driver model -------------------------------------------------------------------------


@pytest.fixture
def driver_file(model, tmp_path):
    path = tmp_path / "tiny-driver.npz"
    hevjax.save_driver_model(model, path)
    return path


def test_driver_model_round_trip(model, driver_file):
    back = hevjax.load_driver_model(driver_file)
    np.testing.assert_array_equal(np.asarray(back.mean), np.asarray(model.mean))
    assert str(_raw(driver_file)["__format__"]) == DRIVER_MODEL_FORMAT == "hevjax.DriverModel/2"


@pytest.mark.parametrize("how", ["truncated", "empty", "crc"])
def test_driver_model_damaged_file(driver_file, how):
    _damage(driver_file, how)
    with _raises(driver_file, r"cannot be read \("):
        hevjax.load_driver_model(driver_file)


def test_driver_model_tampered(driver_file):
    _tamper(driver_file, "hold_probability", _raw(driver_file)["hold_probability"] * 0.5)
    with _raises(driver_file, "fails its checksum: the contents changed since it was saved"):
        hevjax.load_driver_model(driver_file)


def test_driver_model_old_format(driver_file):
    _rewrite(driver_file, "hevjax.DriverModel/1")
    with _raises(driver_file, r"has format version 'hevjax.DriverModel/1', expected 'hevjax.DriverModel/2' "
                              r"\(written by another version of hevjax\): fit the model again \(hevjax cycles model\)"):
        hevjax.load_driver_model(driver_file)


@pytest.mark.parametrize("change, problem", [
    (lambda r: dict(std=None), "has no array 'std'"),
    (lambda r: dict(mean=r["mean"][:, :-1]), r"has array 'mean' of shape \(\d+, \d+\), expected \(nv, na\) with na"),
    (lambda r: dict(hold_probability=r["hold_probability"] + 1.0), r"has array 'hold_probability' with \d+ values "
                                                                    r"outside \[0.0, 1.0\]"),
    (lambda r: dict(take_off_probability=np.asarray(np.nan)),
     r"has array 'take_off_probability' with 1 value outside \[0.0, 1.0\]"),
    (lambda r: dict(std=r["std"] * 0.0), r"has array 'std' with \d+ values outside \(0.0, inf\]"),
    (lambda r: dict(acceleration=r["acceleration"] + 10.0),
     r"has array 'acceleration' spanning .*, expected a grid around 0"),
    (lambda r: dict(count=r["count"].astype(float)), "has array 'count' of dtype float64, expected integer"),
    (lambda r: dict(launch_log_mean=np.asarray(np.inf)), "has 1 non-finite value in array 'launch_log_mean'"),
])
def test_driver_model_invalid_arrays(driver_file, change, problem):
    _rewrite(driver_file, DRIVER_MODEL_FORMAT, **change(_raw(driver_file)))
    with _raises(driver_file, problem):
        hevjax.load_driver_model(driver_file)


# --- the caches -------------------------------------------------------------------------------


@pytest.mark.parametrize("how", ["garbage", "truncated", "tampered"])
def test_invalid_map_cache_entry_warns_and_is_solved_again(params, model, tiny, tmp_path, monkeypatch, how):
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path))
    path = tmp_path / tiny[1]
    hevjax.save_sdp_map(tiny[0], path)
    if how == "tampered":
        _tamper(path, "engine_torque", _raw(path)["engine_torque"] * 2.5)
    else:
        _damage(path, how)
    reason = "fails its checksum" if how == "tampered" else "cannot be read"
    with pytest.warns(art.CacheWarning, match=re.escape(f"SDP map cache entry {str(path)!r} is invalid (") + reason
                      + r".*\); solving again"):
        m, got, cached = hevjax.cached_sdp_map(params, TINY, model)
    assert got == str(path) and not cached
    hevjax.load_sdp_map(path, params, model)  # replaced by a valid entry
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, _, cached = hevjax.cached_sdp_map(params, TINY, model)
    assert cached
    assert sorted(os.listdir(tmp_path)) == [tiny[1]]  # no temporary file left behind


def test_stale_map_cache_entry_is_a_quiet_miss(params, model, tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path))
    path = tmp_path / tiny[1]
    hevjax.save_sdp_map(tiny[0], path)
    _rewrite(path, MAP_FORMAT, vehicle_fingerprint=np.asarray("0" * 16))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, _, cached = hevjax.cached_sdp_map(params, TINY, model)
    assert not cached
    assert hevjax.load_sdp_map(path, params, model).vehicle_fingerprint != "0" * 16


def test_invalid_policy_cache_entry_warns_and_is_fitted_again(params, model, tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path))
    hevjax.save_sdp_map(tiny[0], tmp_path / tiny[1])  # the map is cached: only the policy is fitted
    _, path, cached = mlp.cached_sdp_policy(params, TINY, TRAINING, model)
    assert not cached
    _damage(path, "crc")
    with pytest.warns(art.CacheWarning, match=re.escape(f"SDP policy cache entry {path!r} is invalid (cannot be read")
                      + r".*\); fitting again"):
        _, path2, cached = mlp.cached_sdp_policy(params, TINY, TRAINING, model)
    assert path2 == path and not cached
    _, _, cached = mlp.cached_sdp_policy(params, TINY, TRAINING, model)
    assert cached


_WRITER = textwrap.dedent("""
    import json
    import sys

    import jax
    jax.config.update("jax_enable_x64", True)
    import hevjax
    from hevjax._config import SdpSpec
    spec = SdpSpec(**json.loads(sys.argv[1]))
    params, model = hevjax.load_vehicle(), hevjax.reference_driver_model()
    m, path, cached = hevjax.cached_sdp_map(params, spec, model)
    for _ in range(30):  # keep writing while the other process reads and writes the same path
        hevjax.save_sdp_map(m, path)
        hevjax.load_sdp_map(path, params, model)
    print(path)
""")


@pytest.mark.slow
def test_two_processes_solve_and_save_the_same_cache_entry(params, model, tmp_path):
    import dataclasses
    import json

    env = dict(os.environ, HEVJAX_CACHE_DIR=str(tmp_path / "cache"), JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-c", _WRITER, json.dumps(dataclasses.asdict(TINY))]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err
    paths = {out.strip() for out, _ in outs}
    assert len(paths) == 1
    path = paths.pop()
    hevjax.load_sdp_map(path, params, model)
    # the map, written once, and the driver model the writers fitted (cached since issue 17): no temporary files
    names = sorted(os.listdir(tmp_path / "cache"))
    models = [n for n in names if re.fullmatch(r"driver-model-[0-9a-f]{16}\.npz", n)]
    assert len(models) == 1 and names == sorted([os.path.basename(path), models[0]])
