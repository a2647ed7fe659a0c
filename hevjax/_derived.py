"""Derived artefacts computed once and cached like the SDP map: the fitted driver model,
ECMS's equivalence factor s0 and PMP's co-states per cycle.

Each entry is a verified artefact (:mod:`hevjax._artefact`) in :func:`hevjax.cache_dir`, named by
a fingerprint of everything it is computed from (the vehicle's arrays, the cycles' samples, the
method's settings and a format version). A damaged entry is a miss with a
:class:`~hevjax.CacheWarning`, a stale one a quiet miss; either way it is recomputed and
replaced atomically. An unwritable cache costs the next run the computation, never this
run's result.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._artefact import (
    BOOL,
    FLOAT,
    Field,
    dict_skeleton,
    load_tree,
    read_cached,
    save_tree,
    write_cached,
)
from ._cache import artefact_path
from ._results import PMPSolution

ECMS_FACTOR_FORMAT = "hevjax.EcmsFactor/2"  # bump when PMP's method or defaults change its result
_ECMS_FACTOR_SCHEMA = {"s0": Field(FLOAT, (), finite=True), "reachable_cycles": Field(FLOAT, ())}
DRIVER_MODEL_METHOD = "fit_driver_model/defaults/1"  # bump when the fit's method or defaults change
PMP_COSTATE_FORMAT = "hevjax.PmpCostates/2"  # bump when pmp_solve's method changes its result
_PMP_FIELDS = tuple(f.name for f in dataclasses.fields(PMPSolution))
_PMP_FLAGS = ("reachable", "converged")


def cycles_fingerprint(cycles) -> str:
    """Fingerprint of cycles' speed and slope samples and their count (see :func:`hevjax._sdp.fingerprint`)."""
    from .strategies._sdp import fingerprint

    return fingerprint([(np.asarray(c.speed), np.asarray(c.slope)) for c in cycles]) + str(len(cycles))


def cached_driver_model(cycles=None):
    """:func:`hevjax.fit_driver_model` on ``cycles`` (default: the reference cycles) with the
    default grids, cached. Returns ``(model, path, was_cached)``."""
    from .cycles._cycles import reference_cycles
    from .cycles._markov import DRIVER_MODEL_FORMAT, fit_driver_model, load_driver_model, save_driver_model

    cycles = reference_cycles() if cycles is None else cycles
    path = artefact_path("driver-model", DRIVER_MODEL_FORMAT, DRIVER_MODEL_METHOD, cycles_fingerprint(cycles))
    model = read_cached(path, load_driver_model, "fitting again")
    if model is not None:
        return model, path, True
    model = fit_driver_model(cycles)
    write_cached(path, "driver model", lambda p: save_driver_model(model, p))
    return model, path, False


def cached_ecms_factor(params, cycles=None, progress=None, *, lookup_only: bool = False):
    """ECMS's s0 (:func:`hevjax.default_ecms_factor`: the mean PMP-equivalent factor over ``cycles``,
    default the reference cycles), cached, keyed by the vehicle and the cycles.
    Returns ``(s0, path, was_cached)``; with ``lookup_only``, ``None`` instead of solving."""
    from .cycles._cycles import reference_cycles
    from .strategies._pmp import pmp_solve
    from .strategies._sdp import fingerprint

    cycles = reference_cycles() if cycles is None else cycles
    path = artefact_path("ecms-s0", ECMS_FACTOR_FORMAT, fingerprint(params), cycles_fingerprint(cycles))
    a = read_cached(path, lambda p: load_tree(p, "ECMS factor", ECMS_FACTOR_FORMAT, _ECMS_FACTOR_SCHEMA,
                                              dict_skeleton)[0], "solving PMP again")
    if a is not None:
        return float(a["s0"]), path, True
    if lookup_only:
        return None
    r = pmp_solve(params, cycles, progress=progress)
    ok = r.reachable
    if not ok.any():
        raise ValueError(f"ECMS factor: the target SOC is reachable by PMP on none of the {len(cycles)} reference "
                         "cycles; allowed: cycles on which PMP reaches the target (or give s0 in the strategy config)")
    s0 = float(np.mean(r.equivalence_factor[ok]))
    write_cached(path, "ECMS factor", lambda p: save_tree(p, ECMS_FACTOR_FORMAT, {"s0": np.float64(s0),
                                                                           "reachable_cycles": np.float64(ok.sum())}))
    return s0, path, False


def cached_pmp_solve(params, cycles: list, progress=None, **options):
    """:func:`hevjax.pmp_solve` on ``cycles`` with ``options`` (its keywords), cached, keyed by the
    vehicle, the cycles' samples and every option. Returns ``(result, path, was_cached)``: the
    result is :func:`hevjax.pmp_solve`'s dict of per-cycle arrays, equal to a fresh solve's (the
    same arrays, read back)."""
    import inspect

    from .strategies._pmp import pmp_solve
    from .strategies._sdp import fingerprint

    defaults = {k: v.default for k, v in inspect.signature(pmp_solve).parameters.items()
                if v.kind is inspect.Parameter.KEYWORD_ONLY and k not in ("progress", "threads")}
    threads = options.pop("threads", None)  # no effect on the result
    unknown = sorted(set(options) - set(defaults))
    if unknown:
        raise ValueError(f"pmp_solve options {unknown}; allowed: {sorted(defaults)}")
    settings = tuple(sorted({**defaults, **options}.items()))
    n = len(cycles)
    path = artefact_path("pmp-costates", PMP_COSTATE_FORMAT, fingerprint(params), cycles_fingerprint(cycles),
                         repr(settings))
    schema = {k: Field(BOOL if k in _PMP_FLAGS else FLOAT, (n,), finite=k not in _PMP_FLAGS) for k in _PMP_FIELDS}
    a = read_cached(path, lambda p: load_tree(p, "PMP co-states", PMP_COSTATE_FORMAT, schema, dict_skeleton)[0],
                    "solving PMP again")
    if a is not None:
        return PMPSolution(**{k: np.asarray(a[k]) for k in _PMP_FIELDS}), path, True
    r = pmp_solve(params, cycles, progress=progress, threads=threads, **options)
    write_cached(path, "PMP co-states", lambda p: save_tree(p, PMP_COSTATE_FORMAT, {
        k: np.asarray(getattr(r, k), bool if k in _PMP_FLAGS else np.float64) for k in _PMP_FIELDS}))
    return r, path, False


LOOKAHEAD_FORMAT = "hevjax.LookaheadTable/2"  # bump when lookahead_table's method changes its result
_LOOKAHEAD_AXES = ("soc", "speed", "acceleration", "factor")


def cached_lookahead_table(params, *, horizon_s: float = 20.0, model=None, **options):
    """:func:`hevjax.lookahead_table` (driver model default: the reference one), cached, keyed by
    the vehicle, the driver model, ``horizon_s`` and the options. Returns ``(table, path, was_cached)``."""
    import inspect

    import jax.numpy as jnp

    from .cycles._generate import reference_driver_model
    from .strategies._ecms_predictive import LookaheadTable, lookahead_table
    from .strategies._sdp import fingerprint

    model = reference_driver_model() if model is None else model
    defaults = {k: v.default for k, v in inspect.signature(lookahead_table).parameters.items()
                if v.kind is inspect.Parameter.KEYWORD_ONLY and k != "horizon_s"}
    unknown = sorted(set(options) - set(defaults))
    if unknown:
        raise ValueError(f"lookahead_table options {unknown}; allowed: {sorted(defaults)}")
    settings = {**defaults, **options, "horizon_s": float(horizon_s)}
    path = artefact_path("lookahead", LOOKAHEAD_FORMAT, fingerprint(params), fingerprint(model),
                         repr(tuple(sorted((k, tuple(np.asarray(v).ravel().tolist()) if np.ndim(v) else v)
                                           for k, v in settings.items()))))
    schema = {**{k: Field(FLOAT, ("n_" + k,), finite=True) for k in _LOOKAHEAD_AXES},
              "expected": Field(FLOAT, (2, "n_soc", "n_speed", "n_acceleration", "n_factor"), finite=True),
              "horizon_steps": Field(FLOAT, ())}
    a = read_cached(path, lambda p: load_tree(p, "look-ahead table", LOOKAHEAD_FORMAT, schema, dict_skeleton)[0],
                    "computing it again")
    if a is not None:
        return LookaheadTable(**{k: jnp.asarray(a[k]) for k in (*_LOOKAHEAD_AXES, "expected")},
                              horizon_steps=int(a["horizon_steps"])), path, True
    t = lookahead_table(params, model, horizon_s=horizon_s, **options)
    write_cached(path, "look-ahead table", lambda p: save_tree(p, LOOKAHEAD_FORMAT, {
        **{k: np.asarray(getattr(t, k), np.float64) for k in (*_LOOKAHEAD_AXES, "expected")},
        "horizon_steps": np.float64(t.horizon_steps)}))
    return t, path, False
