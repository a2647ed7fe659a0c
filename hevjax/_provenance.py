"""What made a result: the package's version and the fingerprints of its inputs, for every JSON
the ``hevjax`` command writes (``provenance``)."""

from __future__ import annotations

import dataclasses
import hashlib
import json


def spec_fingerprint(spec) -> str:
    """SHA-256 (16 hex digits) of a validated config dataclass (e.g. a
    :class:`~hevjax.model._config.StrategiesSpec`), over its canonical JSON: the same settings,
    from whatever file or dict, give the same fingerprint: ``source`` (where they were read from)
    is left out."""
    settings = {k: v for k, v in dataclasses.asdict(spec).items() if k != "source"}
    text = json.dumps(settings, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def provenance(*, params=None, strategies=None, driver_model=None) -> dict:
    """``{"hevjax_version", "jax_version"}`` and, for what is given, ``vehicle_fingerprint``
    (:func:`hevjax.fingerprint` of ``params``), ``strategy_config_fingerprint`` (of a
    ``StrategiesSpec``) and ``driver_model_fingerprint``."""
    import jax

    from . import __version__
    from .strategies._sdp import fingerprint

    out = {"hevjax_version": __version__, "jax_version": jax.__version__}
    if params is not None:
        out["vehicle_fingerprint"] = fingerprint(params)
    if strategies is not None:
        out["strategy_config_fingerprint"] = spec_fingerprint(strategies)
    if driver_model is not None:
        out["driver_model_fingerprint"] = fingerprint(driver_model)
    return out
