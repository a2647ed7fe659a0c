"""Traced programs kept across processes (hevjax._programs): the same results as the plain
jitted program, read back instead of traced, keys that change with what the program
depends on, and the plain path for whatever the key cannot pin down."""

import collections
import os
import threading

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hevjax
from hevjax import _programs
from hevjax._simulate import _simulate_initial_soc


@pytest.fixture
def folder(tmp_path, monkeypatch):
    """A private folder of kept programs, with JAX's compilation cache off (the test session's is back
    after the test): every executable is compiled here, as in a first process."""
    from jax._src import compilation_cache

    jax.config.update("jax_compilation_cache_dir", None)
    compilation_cache.reset_cache()
    monkeypatch.setattr(_programs, "_state", {"folder": str(tmp_path)})
    monkeypatch.setattr(_programs, "_memory", collections.OrderedDict())
    return tmp_path


def _forget():
    """What a new process knows: nothing in memory, nothing compiled."""
    _programs._memory.clear()
    jax.clear_caches()


def _same(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


class Toy(eqx.Module):  # defined outside hevjax: never kept
    w: jax.Array


@pytest.fixture(scope="module")
def short_batch():
    c = hevjax.load_cycle("nycc")
    return hevjax.batch_cycles([c, hevjax.resample_cycle(c, 1.0)], length=c.n_steps + 1)


def test_kept_program_equals_the_plain_one_and_is_read_back(params, short_batch, folder, monkeypatch):
    program = _programs.cached_program(_simulate_initial_soc.__wrapped__)
    heuristic = hevjax.Heuristic.from_config()
    socs = np.array([0.5, 0.45])
    plain = _simulate_initial_soc.plain(params, heuristic, short_batch, socs)
    kept = program(params, heuristic, short_batch, socs)
    _same(plain, kept)
    assert isinstance(kept, hevjax.Solution) and isinstance(kept.summary, hevjax.Summary)
    assert len(list(folder.glob("*.pkl"))) == 1
    _forget()
    monkeypatch.setattr(_programs, "_trace", lambda *a: pytest.fail("traced again instead of read back"))
    _same(plain, program(params, heuristic, short_batch, socs))


@pytest.mark.slow
def test_keys_follow_shapes_static_values_and_classes(params, short_batch, folder):
    program = _programs.cached_program(_simulate_initial_soc.__wrapped__)
    ecms = hevjax.ECMS(s0=jnp.asarray(2.9), kp=jnp.asarray(1.0), psi=jnp.asarray(5e-4), n_torques=5)
    program(params, ecms, short_batch, np.array([0.5]))
    program(params, ecms, short_batch, np.array([0.5, 0.55]))  # another shape
    program(params, hevjax.ECMS(s0=ecms.s0, kp=ecms.kp, psi=ecms.psi, n_torques=6), short_batch,
            np.array([0.5]))  # a static field
    program(params, hevjax.Thermal(), short_batch, np.array([0.5]))  # another controller
    assert len(list(folder.glob("*.pkl"))) == 4
    program(params, eqx.tree_at(lambda e: e.kp, ecms, jnp.asarray(3.0)), short_batch, np.array([0.7]))  # values
    assert len(list(folder.glob("*.pkl"))) == 4


def test_foreign_classes_tracers_and_no_folder_take_the_plain_path(folder, monkeypatch):
    calls = []
    fn = _programs.cached_program(lambda m, x: m.w * x)
    monkeypatch.setattr(_programs, "_trace", lambda *a: calls.append(1) or pytest.fail("kept"))
    assert float(fn(Toy(jnp.asarray(2.0)), jnp.asarray(3.0))) == 6.0  # a class from outside hevjax
    g = _programs.cached_program(lambda d, x: d["w"] * x)
    assert float(jax.jit(lambda x: g({"w": jnp.asarray(2.0)}, x))(jnp.asarray(4.0))) == 8.0  # under jit: tracers
    _programs.set_trace_folder(None)
    assert float(g({"w": jnp.asarray(2.0)}, jnp.asarray(5.0))) == 10.0
    assert not calls and not list(folder.glob("*.pkl"))


def test_damaged_entry_is_traced_again(folder):
    g = _programs.cached_program(lambda d, x: {"y": d["w"] * x, "n": None})
    out = g({"w": jnp.asarray(2.0)}, jnp.arange(3.0))
    (entry,) = folder.glob("*.pkl")
    entry.write_bytes(b"garbage")
    _forget()
    again = g({"w": jnp.asarray(2.0)}, jnp.arange(3.0))
    _same(out, again)
    assert again["n"] is None and entry.stat().st_size > 100


def test_enable_compilation_cache_sets_the_trace_folder(tmp_path, monkeypatch, tmp_path_factory):
    from conftest import restore_session_compilation_cache

    monkeypatch.setattr(_programs, "_state", {"folder": None})
    try:
        folder = hevjax.enable_compilation_cache(tmp_path / "xla")
        assert _programs.trace_folder() == os.path.join(folder, "hevjax-traces")
        hevjax.disable_compilation_cache()
        assert _programs.trace_folder() is None
    finally:
        restore_session_compilation_cache()


def test_source_hash_covers_the_package():
    h = _programs.source_hash()
    assert len(h) == 64 and h == _programs.source_hash()


def test_executable_is_kept_and_loaded_instead_of_compiled(params, short_batch, folder, monkeypatch):
    program = _programs.cached_program(_simulate_initial_soc.__wrapped__)
    heuristic = hevjax.Heuristic.from_config()
    socs = np.array([0.5, 0.45])
    first = program(params, heuristic, short_batch, socs)
    (exe,) = folder.glob("*.exe")
    assert exe.name.startswith(next(folder.glob("*.pkl")).stem)
    _forget()
    monkeypatch.setattr(_programs, "_compile", lambda *a: pytest.fail("compiled again instead of loaded"))
    _same(first, program(params, heuristic, short_batch, socs))


def test_executable_from_jax_cache_is_not_kept(params, short_batch, tmp_path, monkeypatch):
    """An executable JAX loaded from its persistent cache is not serialised again (XLA:CPU can lose
    kernels that way: "Function ... not found" when it is loaded); JAX's cached one serves instead."""
    from conftest import restore_session_compilation_cache

    monkeypatch.setattr(_programs, "_memory", collections.OrderedDict())
    folder = hevjax.enable_compilation_cache(tmp_path / "xla")
    try:
        _check_jax_cache_hit_not_kept(params, short_batch, tmp_path / "xla" / "hevjax-traces", folder)
    finally:
        restore_session_compilation_cache()


def _check_jax_cache_hit_not_kept(params, short_batch, traces, folder):
    program = _programs.cached_program(_simulate_initial_soc.__wrapped__)
    heuristic = hevjax.Heuristic.from_config()
    socs = np.array([0.5, 0.45])
    first = program(params, heuristic, short_batch, socs)
    (exe,) = traces.glob("*.exe")  # compiled here: kept
    exe.unlink()
    _forget()
    hits = []
    jax.monitoring.register_event_listener(lambda e, *a, **k: hits.append(e) if "cache_hits" in e else None)
    _same(first, program(params, heuristic, short_batch, socs))
    assert hits and not list(traces.glob("*.exe")), (folder, hits)
    _forget()
    _same(first, program(params, heuristic, short_batch, socs))


def test_damaged_executable_is_compiled_again(folder):
    g = _programs.cached_program(lambda d, x: {"y": d["w"] * x})
    out = g({"w": jnp.asarray(2.0)}, jnp.arange(3.0))
    (exe,) = folder.glob("*.exe")
    exe.write_bytes(b"garbage")
    _forget()
    _same(out, g({"w": jnp.asarray(2.0)}, jnp.arange(3.0)))
    assert exe.stat().st_size > 100


def test_executable_key_follows_xla_flags(monkeypatch):
    _programs._machine_key.cache_clear()
    try:
        a = _programs._machine_key()
        monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_fast_math=false")
        _programs._machine_key.cache_clear()
        assert _programs._machine_key() != a
    finally:
        monkeypatch.undo()
        _programs._machine_key.cache_clear()


def test_threads_calling_at_once_prepare_the_program_once(folder, monkeypatch):
    prepared = []
    real = _programs._prepare
    monkeypatch.setattr(_programs, "_prepare", lambda *a: prepared.append(1) or real(*a))
    g = _programs.cached_program(lambda d, x: {"y": d["w"] * x + 1.0})
    results = [None, None]
    barrier = threading.Barrier(2)

    def call(i):
        barrier.wait()
        results[i] = g({"w": jnp.asarray(3.0)}, jnp.arange(4.0))

    threads = [threading.Thread(target=call, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(prepared) == 1
    _same(results[0], results[1])


def test_memory_keeps_the_most_recent_programs(folder, monkeypatch):
    monkeypatch.setattr(_programs, "MEMORY_PROGRAMS", 2)
    g = _programs.cached_program(lambda x: x * 2.0)
    for n in (1, 2, 3):
        g(jnp.arange(float(n)))
    assert len(_programs._memory) == 2
    _programs.clear_memory()
    assert not _programs._memory
