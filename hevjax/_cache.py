"""hevjax's cache folder: solved artefacts (SDP maps, MLP policies, ECMS factors, driver models)
and JAX's persistent compilation cache.

The folder is ``$HEVJAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/hevjax``, else ``~/.cache/hevjax``.
Compiled programs go to its ``xla/`` subfolder. The ``hevjax`` command and the scripts in
``experiments/`` switch the compilation cache on by default; ``HEVJAX_COMPILATION_CACHE=0`` (or
``hevjax --no-compilation-cache``) switches it off; ``hevjax cache clear`` empties it. Library
users opt in with one call, :func:`enable_compilation_cache`.

Derived artefacts are small artefact files (:mod:`hevjax._artefact`) keyed by a fingerprint of everything they depend on
(:func:`artefact_path`); a missing, stale or damaged entry is recomputed, never trusted.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import warnings

COMPILED_SUBDIR = "xla"
TRACES_SUBDIR = "hevjax-traces"  # traced programs (hevjax._programs), inside the compiled folder
ENV_SWITCH = "HEVJAX_COMPILATION_CACHE"
_OFF = ("0", "off", "false", "no")


def cache_dir() -> str:
    """The cache folder: ``$HEVJAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/hevjax``, else
    ``~/.cache/hevjax``."""
    d = os.environ.get("HEVJAX_CACHE_DIR")
    if not d:
        d = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "hevjax")
    return d


def compilation_cache_dir() -> str:
    """Where :func:`enable_compilation_cache` keeps compiled programs by default."""
    return os.path.join(cache_dir(), COMPILED_SUBDIR)


def compilation_cache_wanted() -> bool:
    """False when ``$HEVJAX_COMPILATION_CACHE`` is one of ``0 off false no`` (any case)."""
    return os.environ.get(ENV_SWITCH, "1").strip().lower() not in _OFF


def enable_compilation_cache(path: "str | os.PathLike | None" = None) -> str | None:
    """Switch JAX's persistent compilation cache on, in ``path`` (default
    :func:`compilation_cache_dir`), for every program compiled from now on in this process.

    Every program is cached, however short its compilation (the CLI's many small programs add
    up). Returns the folder, or ``None`` with a :class:`~hevjax.CacheWarning` when it cannot be
    created or written (the run goes on, compiling as usual). Call it before the first
    compilation: programs compiled earlier are not written to the cache."""
    import jax

    from ._artefact import CacheWarning

    folder = os.fspath(compilation_cache_dir() if path is None else path)
    try:
        os.makedirs(os.path.join(folder, TRACES_SUBDIR), exist_ok=True)
        probe = os.path.join(folder, f".probe-{os.getpid()}")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as err:
        warnings.warn(f"compilation cache {folder!r} is not writable ({err.strerror or err}); compiling without it",
                      CacheWarning, stacklevel=2)
        return None
    from ._programs import set_trace_folder

    jax.config.update("jax_compilation_cache_dir", folder)
    set_trace_folder(os.path.join(folder, TRACES_SUBDIR))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    try:  # a cache initialised before this call (by an earlier compilation) would ignore the new folder
        from jax._src import compilation_cache as _cc

        _cc.reset_cache()
    except (ImportError, AttributeError):
        pass
    return folder


def default_compilation_cache() -> str | None:
    """What the ``hevjax`` command and the ``experiments/`` scripts do first:
    :func:`enable_compilation_cache` unless :func:`compilation_cache_wanted` says off.
    Returns the folder, or ``None`` when off or not writable."""
    return enable_compilation_cache() if compilation_cache_wanted() else None


def disable_compilation_cache() -> None:
    """Switch JAX's persistent compilation cache off for this process."""
    import jax

    from ._programs import set_trace_folder

    jax.config.update("jax_compilation_cache_dir", None)
    set_trace_folder(None)
    try:
        from jax._src import compilation_cache as _cc

        _cc.reset_cache()
    except (ImportError, AttributeError):
        pass


def _size(path: str) -> tuple[int, int]:
    files = size = 0
    for root, _, names in os.walk(path):
        for n in names:
            try:
                size += os.path.getsize(os.path.join(root, n))
                files += 1
            except OSError:
                pass
    return files, size


def cache_info() -> dict:
    """Files and bytes in the cache folder: ``{"folder", "compiled": {files, bytes},
    "artefacts": {files, bytes}}``."""
    root = cache_dir()
    compiled = _size(compilation_cache_dir())
    everything = _size(root)
    return dict(folder=root, compiled=dict(files=compiled[0], bytes=compiled[1]),
                artefacts=dict(files=everything[0] - compiled[0], bytes=everything[1] - compiled[1]))


CLEAR_WHAT = ("all", "compiled", "artefacts")


def clear_cache(what: str = "all") -> dict:
    """Delete the compiled programs (``"compiled"``), the derived artefacts (``"artefacts"``: SDP
    maps, policies, factors, models) or both (``"all"``). Returns what was removed, as
    :func:`cache_info` counts it."""
    if what not in CLEAR_WHAT:
        raise ValueError(f"cache clear {what!r}; allowed: {', '.join(CLEAR_WHAT)}")
    before = cache_info()
    root, compiled = cache_dir(), compilation_cache_dir()
    if what in ("all", "compiled") and os.path.isdir(compiled):
        shutil.rmtree(compiled)
    if what in ("all", "artefacts") and os.path.isdir(root):
        for name in os.listdir(root):
            p = os.path.join(root, name)
            if p != compiled and os.path.isfile(p):
                os.remove(p)
    removed = {k: before[k] for k in ("compiled", "artefacts") if what in ("all", k)}
    return dict(folder=root, removed=removed)


def fingerprint_key(*parts) -> str:
    """A 16-hex-digit key of the ``repr`` of ``parts`` (strings, numbers, tuples, fingerprints)."""
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:16]


def artefact_path(kind: str, *parts) -> str:
    """``<cache_dir>/<kind>-<key>.eqx`` for the fingerprint ``parts`` (see :func:`fingerprint_key`)."""
    return os.path.join(cache_dir(), f"{kind}-{fingerprint_key(*parts)}.eqx")
