"""Traced programs kept across processes, beside JAX's persistent compilation cache.

JAX's compilation cache spares a new process XLA's compilation, not the tracing that comes
before it, and hevjax's vmapped scans over the powertrain step take seconds to trace.
:func:`cached_program` is ``eqx.filter_jit`` that also keeps each traced program
(``jax.export``, the lowered StableHLO and its signature) in the compilation-cache folder, so
that a later process with the same program only loads it: the XLA executable then comes from
the compilation cache. Results are those of the traced program (the same StableHLO module).

A program is kept only where its key says all it depends on: hevjax's own source (a hash of
every module of the package), the versions of jax, jaxlib and equinox, the x64 setting and
backend, the function, the tree structure and static values of its arguments and the shape
and dtype of every array. Anything else takes the plain ``eqx.filter_jit`` path: arguments
holding classes from outside hevjax (their source is not in the key), callables, tracers
(a call under an outer transformation), arrays on several devices, or outputs that are not
arrays, ``None``, tuples, lists, dicts and hevjax modules. The entries are pickles, trusted
like the compiled executables beside them: keep the cache folder private.

Each kept program is also compiled once per process ahead of time (threads that call it at
once, such as the parts of a packed batch, wait for that one compilation), and its XLA
executable is kept beside it (``jax.experimental.serialize_executable``), keyed in addition by
this machine: ``XLA_FLAGS``, the device kind, the platform version and the CPU's feature flags.
A later process then loads the executable without lowering the program again. A missing,
damaged or foreign executable is compiled again (from JAX's compilation cache when it is there).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import hashlib
import importlib
import os
import pickle
import threading
import zlib

import equinox as eqx
import jax
import numpy as np

from ._io import write_atomic_bytes

TRACE_FORMAT = "hevjax-trace/1"
EXECUTABLE_FORMAT = "hevjax-executable/2"
_state = {"folder": None}
_memory: "collections.OrderedDict" = collections.OrderedDict()  # key -> (compiled call, output skeleton)
MEMORY_PROGRAMS = 16  # compiled programs kept in this process (each holds memory mappings), least recent dropped
_locks: dict = {}  # key -> the lock held while the program is loaded or traced and compiled
_SIMPLE = (int, float, bool, str, type(None), np.dtype)


class _Uncacheable(Exception):
    pass


_counts = collections.Counter()  # what _prepare did in this process: "loaded", "compiled", "traced"
_counts_lock = threading.Lock()


def program_counts() -> dict:
    """How many kept programs this process has prepared so far: ``loaded`` (the executable read back
    from the cache folder, or from JAX's compilation cache), ``compiled`` (compiled by XLA here) and
    ``traced`` (traced here: no kept program). Differences of two calls tell what a phase did."""
    with _counts_lock:
        return {k: _counts[k] for k in ("loaded", "compiled", "traced")}


def _count(what: str) -> None:
    with _counts_lock:
        _counts[what] += 1


def set_trace_folder(folder: "str | None") -> None:
    """Where :func:`cached_program` keeps programs (``None``: nowhere, plain ``filter_jit``).
    Set by :func:`hevjax.enable_compilation_cache`."""
    _state["folder"] = None if folder is None else os.fspath(folder)


def trace_folder() -> "str | None":
    return _state["folder"]


def clear_memory() -> None:
    """Forget the programs compiled in this process (as ``jax.clear_caches`` does for jit's)."""
    _memory.clear()


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """SHA-256 over the name and bytes of every ``.py`` file of the installed package."""
    root = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for dirpath, dirnames, names in os.walk(root):
        dirnames.sort()
        for n in sorted(names):
            if n.endswith(".py"):
                p = os.path.join(dirpath, n)
                h.update(os.path.relpath(p, root).encode() + b"\0")
                with open(p, "rb") as fh:
                    h.update(fh.read())
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def _versions() -> str:
    import jaxlib

    return f"jax {jax.__version__} jaxlib {jaxlib.__version__} equinox {eqx.__version__}"


def _weak(x) -> bool:
    return bool(getattr(x, "weak_type", False))  # a NumPy array is never weakly typed


def _ours(cls) -> bool:
    return cls.__module__.split(".")[0] == "hevjax"


def _describe(x, arrays: list) -> object:
    """A hashable description of an argument tree (arrays by shape and dtype, appended to
    ``arrays``); ``_Uncacheable`` for anything the key could not pin down."""
    if isinstance(x, jax.core.Tracer):
        raise _Uncacheable
    if isinstance(x, (jax.Array, np.ndarray, np.generic)):
        if isinstance(x, jax.Array) and len(x.sharding.device_set) > 1:
            raise _Uncacheable
        arrays.append(x)
        return ("a", tuple(x.shape), str(x.dtype), _weak(x))
    if isinstance(x, _SIMPLE):
        return ("s", type(x).__name__, repr(x))
    if isinstance(x, (tuple, list)):
        return (type(x).__name__, tuple(_describe(y, arrays) for y in x))
    if isinstance(x, dict):
        if not all(isinstance(k, str) for k in x):
            raise _Uncacheable
        return ("d", tuple((k, _describe(x[k], arrays)) for k in sorted(x)))
    if isinstance(x, eqx.Module) and _ours(type(x)):
        return ("m", f"{type(x).__module__}:{type(x).__qualname__}",
                tuple((f.name, _describe(getattr(x, f.name), arrays)) for f in dataclasses.fields(x)))
    raise _Uncacheable


def _encode(x, leaves: list):
    """The output tree as plain data (arrays appended to ``leaves``), for :func:`_decode`."""
    if x is None:
        return None
    if isinstance(x, (jax.Array, jax.core.Tracer, np.ndarray)):
        leaves.append(x)
        return "*"
    if isinstance(x, tuple):
        return ("t", [_encode(y, leaves) for y in x])
    if isinstance(x, list):
        return ("l", [_encode(y, leaves) for y in x])
    if isinstance(x, dict) and all(isinstance(k, str) for k in x):
        return ("d", [(k, _encode(v, leaves)) for k, v in x.items()])
    if isinstance(x, eqx.Module) and _ours(type(x)):
        fields = []
        for f in dataclasses.fields(x):
            v = getattr(x, f.name)
            if f.metadata.get("static", False):
                if not isinstance(v, _SIMPLE):
                    raise _Uncacheable
                fields.append((f.name, ("s", v)))
            else:
                fields.append((f.name, _encode(v, leaves)))
        return ("m", f"{type(x).__module__}:{type(x).__qualname__}", fields)
    raise _Uncacheable


def _decode(skeleton, leaves):
    it = iter(leaves)

    def build(s):
        if s is None:
            return None
        if s == "*":
            return next(it)
        tag = s[0]
        if tag == "s":
            return s[1]
        if tag == "t":
            return tuple(build(y) for y in s[1])
        if tag == "l":
            return [build(y) for y in s[1]]
        if tag == "d":
            return {k: build(v) for k, v in s[1]}
        module, name = s[1].split(":")
        cls = importlib.import_module(module)
        for part in name.split("."):
            cls = getattr(cls, part)
        obj = object.__new__(cls)
        for field, v in s[2]:
            object.__setattr__(obj, field, build(v))
        return obj

    return build(skeleton)


def _load(path):
    try:
        with open(path, "rb") as fh:
            fmt, exported, skeleton = pickle.load(fh)
        if fmt != TRACE_FORMAT:
            return None
        return exported, skeleton
    except Exception:  # noqa: BLE001 -- a damaged or foreign entry is a miss, traced again
        return None


def cached_program(fn):
    """``eqx.filter_jit(fn)`` whose traced programs persist in the trace folder (see the module
    docstring). Array arguments are traced, everything else is static, as with ``filter_jit``."""
    jitted = eqx.filter_jit(fn)
    name = f"{fn.__module__}.{fn.__qualname__}"

    @functools.wraps(fn)
    def call(*args, **kwargs):
        folder = _state["folder"]
        if folder is None:
            return jitted(*args, **kwargs)
        arrays: list = []
        try:
            signature = _describe((args, kwargs), arrays)
        except _Uncacheable:
            return jitted(*args, **kwargs)
        key = hashlib.sha256(repr((TRACE_FORMAT, source_hash(), _versions(), jax.config.jax_enable_x64,
                                   jax.default_backend(), name, signature)).encode()).hexdigest()[:32]
        entry = _memory.get(key)
        if entry is None:
            with _locks.setdefault(key, threading.Lock()):  # one load per process, other threads wait
                entry = _memory.get(key)
                if entry is None:
                    try:
                        entry = _memory[key] = _prepare(fn, args, kwargs, arrays, folder, key)
                    except _Uncacheable:
                        return jitted(*args, **kwargs)
                    while len(_memory) > MEMORY_PROGRAMS:
                        _memory.popitem(last=False)
        else:
            try:
                _memory.move_to_end(key)
            except KeyError:  # dropped by another thread meanwhile: this call still has its entry
                pass
        run, skeleton = entry
        return _decode(skeleton, run(*arrays))

    call.plain = jitted
    return call


def _prepare(fn, args, kwargs, arrays, folder, key):
    """``(compiled call, output skeleton)`` for ``key``: the executable loaded, else the program
    loaded or traced, then compiled (and both kept in ``folder``)."""
    path = os.path.join(folder, f"{key}.pkl")
    loaded = _load(path) if os.path.exists(path) else None
    if loaded is None:
        loaded = _trace(fn, args, kwargs, arrays)
        _count("traced")
        try:
            write_atomic_bytes(path, pickle.dumps((TRACE_FORMAT, *loaded)))
        except OSError:
            pass  # not kept: the next process traces again
    exported, skeleton = loaded
    exe_path = os.path.join(folder, f"{key}-{_machine_key()}.exe")
    compiled = _load_executable(exe_path) if os.path.exists(exe_path) else None
    if compiled is None:
        compiled, from_jax_cache = _compile(exported, arrays)
        _count("loaded" if from_jax_cache else "compiled")
        if not from_jax_cache:
            _keep_executable(exe_path, compiled)
    else:
        _count("loaded")
    return compiled, skeleton


_compiling = threading.local()  # per thread: did the compilation under way come from JAX's cache


def _note_cache_hit(event: str, *args, **kwargs) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _compiling.cache_hit = True


jax.monitoring.register_event_listener(_note_cache_hit)


def _compile(exported, arrays):
    """``(compiled, from_jax_cache)``. An executable that JAX loaded from its persistent cache is not
    kept: serialised again, it can lose kernels (XLA:CPU, jax 0.10: loading it fails with "Function
    ... not found"), so only freshly compiled executables are written (the next process then loads
    JAX's cached one, as before)."""
    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=_weak(x)) for a, x in zip(exported.in_avals, arrays)]
    _compiling.cache_hit = False
    compiled = jax.jit(exported.call).lower(*specs).compile()
    return compiled, _compiling.cache_hit


@functools.lru_cache(maxsize=1)
def _machine_key() -> str:
    """What an executable compiled here depends on beyond the program: XLA_FLAGS, the device,
    the platform version and the CPU's feature flags."""
    device = jax.devices()[0]
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((line for line in fh if line.startswith(("flags", "Features"))), "")
    except OSError:
        import platform

        cpu = platform.processor() + platform.machine()
    parts = (EXECUTABLE_FORMAT, os.environ.get("XLA_FLAGS", ""), device.platform, device.device_kind,
             getattr(device.client, "platform_version", ""), len(jax.devices()), cpu)
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:16]


def _keep_executable(path, compiled) -> None:
    try:
        from jax.experimental import serialize_executable

        payload = serialize_executable.serialize(compiled)
        # zlib at level 1: about a fifth of the size, a few ms to read back
        write_atomic_bytes(path, zlib.compress(pickle.dumps((EXECUTABLE_FORMAT, *payload)), 1))
    except Exception:  # noqa: BLE001 -- not kept (an unserialisable executable, a full disk): compiled again
        pass


def _load_executable(path):
    try:
        from jax.experimental import serialize_executable

        with open(path, "rb") as fh:
            fmt, data, in_tree, out_tree = pickle.loads(zlib.decompress(fh.read()))
        if fmt != EXECUTABLE_FORMAT:
            return None
        return serialize_executable.deserialize_and_load(data, in_tree, out_tree)
    except Exception:  # noqa: BLE001 -- a damaged or foreign executable is compiled again
        return None


def _trace(fn, args, kwargs, arrays):
    """``(Exported, output skeleton)`` of ``fn`` at ``args``; arrays in :func:`_describe` order."""
    from jax import export

    box = {}

    def flat(*leaves):
        it = iter(leaves)
        rebuilt = _rebuild((args, kwargs), it)
        out_leaves: list = []
        box["skeleton"] = _encode(fn(*rebuilt[0], **rebuilt[1]), out_leaves)
        return out_leaves

    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=_weak(a)) for a in arrays]
    with _one_source_line():
        exported = export.export(jax.jit(flat))(*specs)
    return dataclasses.replace(exported, _get_vjp=None), box["skeleton"]


def _one_source_line():
    """Lower with one source line per operation in its location, not JAX's whole Python traceback
    (``jax_include_full_tracebacks_in_locations``): the same program with less metadata, about a
    fifth smaller to keep and faster to load in a new process (docs/performance.md)."""
    try:
        from jax._src import config as _config

        return _config.include_full_tracebacks_in_locations(False)
    except (ImportError, AttributeError):  # another JAX: its default
        return contextlib.nullcontext()


def _rebuild(x, it):
    """``x`` with its arrays replaced, in :func:`_describe` order, by the next items of ``it``."""
    if isinstance(x, (jax.Array, np.ndarray, np.generic)):
        return next(it)
    if isinstance(x, tuple):
        return tuple(_rebuild(y, it) for y in x)
    if isinstance(x, list):
        return [_rebuild(y, it) for y in x]
    if isinstance(x, dict):
        return {k: _rebuild(x[k], it) for k in sorted(x)}
    if isinstance(x, eqx.Module):
        obj = object.__new__(type(x))
        for f in dataclasses.fields(x):
            object.__setattr__(obj, f.name, _rebuild(getattr(x, f.name), it))
        return obj
    return x
