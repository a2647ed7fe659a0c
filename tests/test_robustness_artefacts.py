"""Every artefact is verified on load (hevjax._artefact): damaged, tampered, incomplete or
inconsistent files raise a ValueError naming the file and the problem; invalid cache entries
are rebuilt with a warning; concurrent writers of one path both succeed. Tiny grids."""

import io
import json
import os
import re
import struct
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
from hevjax._sdp import MAP_FORMAT, MAP_SCHEMA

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


def _parts(path):
    """``(header, leaves)`` of an artefact file, unchecked."""
    data = open(path, "rb").read()
    assert data.startswith(art.MAGIC)
    start = len(art.MAGIC) + 8
    (n,) = struct.unpack_from("<Q", data, len(art.MAGIC))
    header = json.loads(data[start: start + n])
    f = io.BytesIO(data[start + n:])
    return header, {d["name"]: np.load(f) for d in header["leaves"]}


def _raw(path):
    return _parts(path)[1]


def _write_raw(path, header, leaves):
    """Write ``header`` as it is (no fresh checksum) and the leaves after it."""
    buf = io.BytesIO()
    for a in leaves.values():
        np.save(buf, a)
    text = json.dumps(header).encode()
    open(path, "wb").write(art.MAGIC + struct.pack("<Q", len(text)) + text + buf.getvalue())


def _rewrite(path, format, metadata=None, **changes):
    """Re-save ``path`` with leaf ``changes`` (``None``: drop the leaf), ``metadata`` changes
    (``None``: drop the key) and a fresh, valid checksum."""
    header, leaves = _parts(path)
    leaves.update(changes)
    meta = dict(header["metadata"], **(metadata or {}))
    art.write_leaves(path, format, {k: v for k, v in meta.items() if v is not None},
                     {k: v for k, v in leaves.items() if v is not None})


def _tamper(path, name, value):
    """Change one leaf but keep the stored header and checksum (an edit after saving)."""
    header, leaves = _parts(path)
    leaves[name] = value
    _write_raw(path, header, leaves)


def _damage(path, how):
    data = open(path, "rb").read()
    if how == "truncated":
        data = data[: len(data) // 2]
    elif how == "empty":
        data = b""
    elif how == "crc":  # one byte near the end: inside the leaves' data
        at = len(data) - 20
        data = data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:]
    elif how == "garbage":
        data = b"not an artefact at all"
    open(path, "wb").write(data)


# --- the SDP map ------------------------------------------------------------------------------


@pytest.fixture
def map_file(tiny, tmp_path):
    path = tmp_path / "tiny-map.eqx"
    hevjax.save_sdp_map(tiny[0], path)
    return path


def test_map_round_trip_is_verified_and_identical(params, model, tiny, map_file):
    back = hevjax.load_sdp_map(map_file, params, model)
    for name in ("engine_on", "engine_torque", "cost_to_go", "fallback"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(tiny[0], name)))
    header, leaves = _parts(map_file)
    assert header["format"] == MAP_FORMAT == "hevjax.SDPMap/4"
    assert header["metadata"] == dict(n_torques=3, vehicle_fingerprint=tiny[0].vehicle_fingerprint,
                                      model_fingerprint=tiny[0].model_fingerprint)
    assert list(leaves) == list(MAP_SCHEMA)
    assert [d["name"] for d in header["leaves"]][:3] == ["grid.soc", "grid.speed", "grid.acceleration"]


@pytest.mark.parametrize("how, error", [
    ("truncated", r"cannot be read \(truncated: \d+ bytes of leaves, the header says \d+\)"),
    ("empty", r"cannot be read \(an empty file\)"),
    ("crc", r"fails its checksum: the contents changed since it was saved \(edited or damaged\)"),
    ("garbage", r"cannot be read \(not a hevjax artefact \(expected a hevjax SDP-map file\)\)")])
def test_map_damaged_file_names_the_file(map_file, how, error):
    _damage(map_file, how)
    with _raises(map_file, error):
        hevjax.load_sdp_map(map_file)


def test_an_npy_file_is_not_an_artefact(tmp_path):
    path = tmp_path / "array.npy"
    np.save(path, np.zeros(3))
    with _raises(path, r"cannot be read \(not a hevjax artefact \(expected a hevjax SDP-map file\)\)"):
        hevjax.load_sdp_map(path)


def test_an_npz_map_of_an_earlier_hevjax_asks_for_a_re_solve(tmp_path):
    path = tmp_path / "old.npz"
    np.savez(path, soc=np.zeros(3))
    with _raises(path, r"is an .npz archive, not a hevjax SDP-map file of this version \(expected "
                       r"'hevjax.SDPMap/4'; earlier versions of hevjax wrote .npz: re-solve the map"):
        hevjax.load_sdp_map(path)


def test_the_skeleton_follows_the_file_and_the_header_must_describe_the_leaves(map_file):
    header, leaves = _parts(map_file)
    leaves["grid.soc"] = leaves["grid.soc"].astype(np.float32)  # another float dtype: still a valid map
    art.write_leaves(map_file, MAP_FORMAT, header["metadata"], leaves)
    assert hevjax.load_sdp_map(map_file).grid.soc.dtype == np.float32
    header, _ = _parts(map_file)
    data = open(map_file, "rb").read()
    payload = data[len(data) - header["leaf_bytes"]:]
    art._write(map_file, MAP_FORMAT, header["metadata"], header["leaves"][1:], payload)  # one leaf undescribed
    with _raises(map_file, r"cannot be read \(ValueError: \d+ bytes after the last leaf\): damaged"):
        hevjax.load_sdp_map(map_file)


def test_map_missing_file(tmp_path):
    path = tmp_path / "nowhere.eqx"
    with _raises(path, r"cannot be read \(FileNotFoundError"):
        hevjax.load_sdp_map(path)


def test_map_tampered_value_with_the_same_fingerprint(params, model, map_file):
    torque = _raw(map_file)["engine_torque"]
    _tamper(map_file, "engine_torque", torque * 2.5)
    with _raises(map_file, "fails its checksum: the contents changed since it was saved"):
        hevjax.load_sdp_map(map_file, params, model)


def test_map_without_a_checksum(map_file):
    header, leaves = _parts(map_file)
    del header["checksum"]
    _write_raw(map_file, header, leaves)
    with _raises(map_file, "has no checksum"):
        hevjax.load_sdp_map(map_file)


def test_map_of_another_format_version_asks_for_a_re_solve(map_file):
    _rewrite(map_file, "hevjax.SDPMap/3")
    with _raises(map_file, r"has format version 'hevjax.SDPMap/3', expected 'hevjax.SDPMap/4' \(written by "
                           r"another version of hevjax\): re-solve the map"):
        hevjax.load_sdp_map(map_file)


def test_map_without_a_format_version(map_file):
    header, leaves = _parts(map_file)
    del header["format"]
    _write_raw(map_file, header, leaves)
    with _raises(map_file, r"is not a hevjax SDP-map file: no format version \(expected 'hevjax.SDPMap/4'\)"):
        hevjax.load_sdp_map(map_file)


def test_a_driver_model_is_not_a_map(model, tmp_path):
    path = tmp_path / "driver.eqx"
    hevjax.save_driver_model(model, path)
    with _raises(path, "has format version 'hevjax.DriverModel/3', expected 'hevjax.SDPMap/4': not a hevjax "
                   "SDP-map file$"):
        hevjax.load_sdp_map(path)


def test_map_missing_array(map_file):
    _rewrite(map_file, MAP_FORMAT, cost_to_go=None)
    with _raises(map_file, "has no array 'cost_to_go'"):
        hevjax.load_sdp_map(map_file)


def test_map_unexpected_leaf(map_file):
    _rewrite(map_file, MAP_FORMAT, extra=np.zeros(2))
    with _raises(map_file, r"has leaf 'extra', expected only \['grid.soc', "):
        hevjax.load_sdp_map(map_file)


@pytest.mark.parametrize("key, value, problem", [
    ("n_torques", None, "has no metadata 'n_torques'"),
    ("n_torques", 2.5, r"has metadata 'n_torques' 2.5, expected an integer in \[1, inf\]"),
    ("vehicle_fingerprint", 7, "has metadata 'vehicle_fingerprint' 7, expected a string"),
])
def test_map_invalid_metadata(map_file, key, value, problem):
    _rewrite(map_file, MAP_FORMAT, metadata={key: value})
    with _raises(map_file, problem):
        hevjax.load_sdp_map(map_file)


@pytest.mark.parametrize("name, cut, problem", [
    ("engine_torque", np.s_[..., 0], r"of shape \(3, 7, 5\), expected 4 dimensions \(nx, nv, na, 2\)"),
    ("engine_torque", np.s_[:, :-1], r"of shape \(3, 6, 5, 2\), expected \(nx, nv, na, 2\) with nv = 7"),
    ("engine_on", np.s_[..., :1], r"of shape \(3, 7, 5, 1\), expected \(nx, nv, na, 2\)$"),
    ("fallback", np.s_[1:], r"of shape \(2, 7, 5\), expected \(nx, nv, na\) with nx = 3"),
    ("grid.soc", np.s_[None], r"of shape \(1, 3\), expected 1 dimension \(nx,\)"),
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
    ("grid.soc", lambda a: a[::-1].copy(), r"\[.*\], expected a strictly increasing grid of at least 2 values"),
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
    _rewrite(map_file, MAP_FORMAT, result=np.asarray(hevjax.pi_result_code(hevjax.PIResult.not_finite), raw["result"].dtype))
    assert bool(hevjax.load_sdp_map(map_file).result == hevjax.PIResult.not_finite)


# --- the SDP policy ---------------------------------------------------------------------------


@pytest.fixture
def policy_file(policy, tmp_path):
    path = tmp_path / "tiny-policy.eqx"
    mlp.save_sdp_policy(policy, path, {"note": "tiny"})
    return path


def test_policy_round_trip(params, model, tiny, policy, policy_file):
    back = mlp.load_sdp_policy(policy_file, params, model, tiny[0])
    np.testing.assert_array_equal(np.asarray(back.net.layers[1].weight), np.asarray(policy.net.layers[1].weight))
    assert mlp.read_policy_info(policy_file) == {"note": "tiny"}
    assert _parts(policy_file)[0]["format"] == mlp.POLICY_FORMAT == "hevjax.SDPPolicy/3"


_DAMAGED = [("truncated", r"cannot be read \(truncated"), ("empty", r"cannot be read \(an empty file"),
            ("crc", "fails its checksum")]


@pytest.mark.parametrize("how, problem", _DAMAGED)
def test_policy_damaged_file(policy_file, how, problem):
    _damage(policy_file, how)
    with _raises(policy_file, problem):
        mlp.load_sdp_policy(policy_file)
    with _raises(policy_file, problem):
        mlp.read_policy_info(policy_file)


def test_policy_tampered_weight(policy_file):
    w = _raw(policy_file)["net.layers[0].weight"]
    _tamper(policy_file, "net.layers[0].weight", w + 0.5)
    with _raises(policy_file, "fails its checksum: the contents changed since it was saved"):
        mlp.load_sdp_policy(policy_file)


def test_policy_old_format(policy_file):
    _rewrite(policy_file, "hevjax.SDPPolicy/2")
    with _raises(policy_file, r"has format version 'hevjax.SDPPolicy/2', expected 'hevjax.SDPPolicy/3' .*refit"):
        mlp.load_sdp_policy(policy_file)


@pytest.mark.parametrize("metadata, changes, problem", [
    (None, {"net.layers[1].bias": None}, r"has no array 'net.layers\[1\].bias'"),
    (None, {"net.torque_scale": None}, "has no array 'net.torque_scale'"),
    (None, {"net.layers[1].weight": np.zeros((3, 5), np.float32)},
     r"has array 'net.layers\[1\].weight' of shape \(3, 5\), expected \(w2, w1\) with w1 = 4"),
    (None, {"net.layers[2].weight": np.zeros((3, 3), np.float32)},
     r"has array 'net.layers\[2\].weight' of shape \(3, 3\), expected \(2, w2\)$"),
    (None, {"net.layers[0].bias": np.full(4, np.nan, np.float32)},
     r"has 4 non-finite values in array 'net.layers\[0\].bias'"),
    (dict(activation="softmax"), {}, r"has metadata 'activation' 'softmax', expected one of \['tanh'"),
    (dict(n_layers=4), {}, r"has no array 'net.layers\[3\].weight'"),
    (dict(info="{oops"), {}, "has metadata 'info' '{oops', expected a JSON object"),
    (None, {"net.hi": np.zeros(3, np.float32)}, r"has input bounds lo \[.*\] not below hi \[0.0, 0.0, 0.0\]"),
])
def test_policy_invalid_arrays(policy_file, metadata, changes, problem):
    _rewrite(policy_file, mlp.POLICY_FORMAT, metadata, **changes)
    with _raises(policy_file, problem):
        mlp.load_sdp_policy(policy_file)


# --- the driver model -------------------------------------------------------------------------


@pytest.fixture
def driver_file(model, tmp_path):
    path = tmp_path / "tiny-driver.eqx"
    hevjax.save_driver_model(model, path)
    return path


def test_driver_model_round_trip(model, driver_file):
    back = hevjax.load_driver_model(driver_file)
    np.testing.assert_array_equal(np.asarray(back.mean), np.asarray(model.mean))
    assert _parts(driver_file)[0]["format"] == DRIVER_MODEL_FORMAT == "hevjax.DriverModel/3"


@pytest.mark.parametrize("how, problem", _DAMAGED)
def test_driver_model_damaged_file(driver_file, how, problem):
    _damage(driver_file, how)
    with _raises(driver_file, problem):
        hevjax.load_driver_model(driver_file)


def test_driver_model_tampered(driver_file):
    _tamper(driver_file, "hold_probability", _raw(driver_file)["hold_probability"] * 0.5)
    with _raises(driver_file, "fails its checksum: the contents changed since it was saved"):
        hevjax.load_driver_model(driver_file)


def test_driver_model_old_format(driver_file):
    _rewrite(driver_file, "hevjax.DriverModel/2")
    with _raises(driver_file, r"has format version 'hevjax.DriverModel/2', expected 'hevjax.DriverModel/3' "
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
    reason = "cannot be read"
    if how == "tampered":
        reason = "fails its checksum"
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
    _rewrite(path, MAP_FORMAT, metadata=dict(vehicle_fingerprint="0" * 16))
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
    with pytest.warns(art.CacheWarning, match=re.escape(f"SDP policy cache entry {path!r} is invalid (fails its checksum")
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
    models = [n for n in names if re.fullmatch(r"driver-model-[0-9a-f]{16}\.eqx", n)]
    assert len(models) == 1 and names == sorted([os.path.basename(path), models[0]])
