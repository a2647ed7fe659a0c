"""The cache folder: JAX's persistent compilation cache (switch, folder, clearing) and the
derived artefacts cached like the SDP map (ECMS's s0, the driver model)."""

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hevjax
from hevjax import _cache
from hevjax._cli import main
from conftest import restore_session_compilation_cache


@pytest.fixture
def restore_session_cache(tmp_path_factory):
    yield
    restore_session_compilation_cache()


def test_compilation_cache_writes_programs_and_clear_removes_them(tmp_path, monkeypatch, restore_session_cache):
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path))
    folder = hevjax.enable_compilation_cache()
    assert folder == os.path.join(str(tmp_path), "xla")
    jax.jit(lambda x: jnp.sin(x) * 3.0 + 0.125)(jnp.arange(7.0)).block_until_ready()
    info = hevjax.cache_info()
    assert info["compiled"]["files"] >= 1 and info["compiled"]["bytes"] > 0
    (tmp_path / "sdp-0123456789abcdef.npz").write_bytes(b"x")
    removed = hevjax.clear_cache("compiled")["removed"]
    assert set(removed) == {"compiled"} and removed["compiled"]["files"] >= 1
    assert hevjax.cache_info()["compiled"]["files"] == 0
    assert (tmp_path / "sdp-0123456789abcdef.npz").exists()  # artefacts kept
    hevjax.clear_cache("artefacts")
    assert not (tmp_path / "sdp-0123456789abcdef.npz").exists()


def test_clear_cache_names_what_is_allowed():
    with pytest.raises(ValueError, match="cache clear 'maps'; allowed: all, compiled, artefacts"):
        hevjax.clear_cache("maps")


def test_unwritable_compilation_cache_warns_and_compiles_without_it(tmp_path, restore_session_cache):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    with pytest.warns(hevjax.CacheWarning, match="is not writable .*compiling without it"):
        assert hevjax.enable_compilation_cache(blocked / "xla") is None


@pytest.mark.parametrize("value, wanted", [(None, True), ("1", True), ("0", False), ("off", False), ("No", False)])
def test_environment_switch(monkeypatch, value, wanted):
    if value is None:
        monkeypatch.delenv("HEVJAX_COMPILATION_CACHE", raising=False)
    else:
        monkeypatch.setenv("HEVJAX_COMPILATION_CACHE", value)
    assert hevjax.compilation_cache_wanted() is wanted


@pytest.mark.parametrize("argv, env, called", [
    (["cycles", "list"], "1", True),
    (["--no-compilation-cache", "cycles", "list"], "1", False),
    (["cycles", "list"], "0", False),
    (["cache", "info"], "1", False),
])
def test_cli_turns_the_compilation_cache_on_by_default(monkeypatch, capsys, argv, env, called):
    calls = []
    monkeypatch.setenv("HEVJAX_COMPILATION_CACHE", env)
    monkeypatch.setattr(_cache, "enable_compilation_cache", lambda path=None: calls.append(path))
    assert main(argv) == 0
    assert bool(calls) is called


def test_cli_cache_info_and_clear(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path))
    (tmp_path / "xla").mkdir()
    (tmp_path / "xla" / "program").write_bytes(b"0" * 2048)
    (tmp_path / "ecms-s0-0123456789abcdef.npz").write_bytes(b"1" * 100)
    assert main(["cache", "info", "--json", "-"]) == 0
    import json

    info = json.loads(capsys.readouterr().out)
    assert info["folder"] == str(tmp_path)
    assert info["compiled"] == {"files": 1, "bytes": 2048} and info["artefacts"] == {"files": 1, "bytes": 100}
    assert main(["cache", "clear", "--what", "compiled"]) == 0
    assert "compiled   1 files" in capsys.readouterr().out
    assert not (tmp_path / "xla").exists() and (tmp_path / "ecms-s0-0123456789abcdef.npz").exists()
    assert main(["cache", "clear"]) == 0
    assert not (tmp_path / "ecms-s0-0123456789abcdef.npz").exists()


def test_ecms_factor_is_cached_by_vehicle_and_cycles(params, tmp_path, monkeypatch):
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path))
    cycles = [hevjax.load_cycle("nedc")]
    s0, path, cached = hevjax.cached_ecms_factor(params, cycles)
    assert not cached and os.path.isfile(path)
    assert s0 == pytest.approx(hevjax.default_ecms_factor(params, cycles), rel=0, abs=0)
    again, path2, cached = hevjax.cached_ecms_factor(params, cycles)
    assert cached and path2 == path and again == s0
    heavier = eqx.tree_at(lambda p: p.chassis.mass, params, params.chassis.mass + 100.0)
    assert hevjax.cached_ecms_factor(heavier, cycles, lookup_only=True) is None  # another vehicle: another entry
    assert hevjax.cached_ecms_factor(params, [hevjax.load_cycle("nycc")], lookup_only=True) is None


def test_damaged_ecms_factor_entry_warns_and_is_solved_again(params, tmp_path, monkeypatch):
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path))
    cycles = [hevjax.load_cycle("nedc")]
    s0, path, _ = hevjax.cached_ecms_factor(params, cycles)
    with open(path, "r+b") as fh:
        fh.truncate(40)
    with pytest.warns(hevjax.CacheWarning, match="ECMS factor cache entry .* is invalid .*solving PMP again"):
        again, _, cached = hevjax.cached_ecms_factor(params, cycles)
    assert not cached and again == s0
    assert hevjax.cached_ecms_factor(params, cycles)[2]


def test_driver_model_is_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path))
    cycles = [hevjax.load_cycle(n) for n in ("nedc", "udds", "hwfet")]
    model, path, cached = hevjax.cached_driver_model(cycles)
    assert not cached and os.path.isfile(path)
    again, _, cached = hevjax.cached_driver_model(cycles)
    assert cached
    fitted = hevjax.fit_driver_model(cycles)
    for a, b, c in zip(jax.tree_util.tree_leaves(model), jax.tree_util.tree_leaves(again),
                       jax.tree_util.tree_leaves(fitted)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    assert hevjax.cached_driver_model(cycles[:2])[1] != path


def test_pmp_costates_are_cached_by_vehicle_cycles_and_options(params, tmp_path, monkeypatch):
    monkeypatch.setenv("HEVJAX_CACHE_DIR", str(tmp_path))
    cycles = [hevjax.load_cycle("nedc")]
    options = dict(iterations=6, n_torques=9)
    r, path, cached = hevjax.cached_pmp_solve(params, cycles, **options)
    assert not cached and os.path.isfile(path)
    fresh = hevjax.pmp_solve(params, cycles, **options)
    again, path2, cached = hevjax.cached_pmp_solve(params, cycles, **options)
    assert cached and path2 == path
    for key, value in fresh.items():
        np.testing.assert_array_equal(again[key], value)
        assert again[key].dtype == np.asarray(value).dtype
    assert hevjax.cached_pmp_solve(params, cycles, iterations=5, n_torques=9)[1] != path  # options in the key
    with open(path, "r+b") as fh:
        fh.truncate(40)
    with pytest.warns(hevjax.CacheWarning, match="PMP co-states cache entry .* is invalid .*solving PMP again"):
        assert not hevjax.cached_pmp_solve(params, cycles, **options)[2]
    with pytest.raises(ValueError, match=r"pmp_solve options \['iteration'\]; allowed: \["):
        hevjax.cached_pmp_solve(params, cycles, iteration=3)


def test_cache_off_compiles_and_writes_nothing(tmp_path):
    """The cache off, in a fresh process (the test session's cache is on): the command compiles,
    writes no program, and prints the figures of a run with the cache."""
    import json
    import subprocess
    import sys

    env = dict(os.environ, HEVJAX_CACHE_DIR=str(tmp_path / "cache"), HEVJAX_COMPILATION_CACHE="0",
               HEVJAX_PROGRESS="lines")
    argv = ["simulate", "--strategy", "thermal", "--cycles", "nycc"]
    done = subprocess.run([sys.executable, "-m", "hevjax", *argv, "--json", "off.json"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert not (tmp_path / "cache" / "xla").exists()
    assert main([*argv, "--json", str(tmp_path / "on.json"), "--quiet"]) == 0
    off, on = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("off", "on"))
    for key in ("fuel_l_per_100km", "fuel_g", "final_soc_mean", "engine_events_per_min", "per_cycle"):
        assert off[key] == on[key], key
