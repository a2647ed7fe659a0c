"""Process settings applied when hevjax is imported (each with an opt-out; docs/performance.md).

* **XLA:CPU small-loop hoisting.** XLA's CPU runtime runs a ``while`` loop's body as one
  dispatched kernel per fused operation unless the loop is *small*: then the whole loop is
  emitted as one function. hevjax's one-cycle scans (about 40 fused operations per step) are
  small loops above XLA's default size gate. :func:`configure_xla_cpu` raises the gate to
  :data:`SMALL_LOOP_BYTES` (bytes accessed per loop, XLA's own estimate) through ``XLA_FLAGS``
  before JAX starts its CPU backend: one UDDS with the heuristic runs about 3x faster, while
  the large loops (the DP's and SDP's backups, a 100-cycle batch) stay as they were, on the
  thread pool. Results are bit for bit those of the default (tests/test_runtime.py). It takes
  effect only if no JAX computation ran before ``import hevjax``, and never overrides a value
  already in ``XLA_FLAGS``. ``HEVJAX_XLA_TUNING=0`` leaves ``XLA_FLAGS`` alone.
* **Frozen import-time objects.** :func:`freeze_imported_objects` moves the objects that exist
  once hevjax is imported (mostly jax's and hevjax's modules: about a million) out of the
  garbage collector's reach (``gc.freeze``). They live until the interpreter exits anyway; a
  full collection then visits only what was made after the import, which takes 0.3 s off the
  exit of every process that imported jax. ``HEVJAX_GC_FREEZE=0`` skips it;
  ``gc.unfreeze()`` undoes it.
"""

from __future__ import annotations

import gc
import os
import re

SMALL_LOOP_BYTES = 100_000
_OPTION = "xla_cpu_small_while_loop_byte_threshold"
_EXTRA = "--xla_backend_extra_options"


def _off(variable: str) -> bool:
    return os.environ.get(variable, "1").strip().lower() in ("0", "false", "no", "off")


def backend_started() -> bool:
    """Whether JAX has created a backend in this process (after that, XLA_FLAGS is read)."""
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # noqa: BLE001 -- a private attribute: if it moved, assume not started
        return False


def xla_flags_with_small_loops(flags: str, threshold: int = SMALL_LOOP_BYTES) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) with XLA:CPU's small-loop gate set to ``threshold``
    bytes, added to an existing ``--xla_backend_extra_options`` list or as a new flag; a value
    of the option already present is kept."""
    if _OPTION in flags:
        return flags
    entry = f"{_OPTION}={int(threshold)}"
    match = re.search(rf"{_EXTRA}=(\S*)", flags)
    if match is None:
        return f"{flags} {_EXTRA}={entry}".strip()
    options = match.group(1)
    joined = f"{options},{entry}" if options else entry
    return flags[:match.start(1)] + joined + flags[match.end(1):]


def configure_xla_cpu() -> bool:
    """Set XLA:CPU's small-loop gate in ``XLA_FLAGS`` (see the module docstring). Returns whether
    the environment was changed."""
    if _off("HEVJAX_XLA_TUNING") or backend_started():
        return False
    old = os.environ.get("XLA_FLAGS", "")
    new = xla_flags_with_small_loops(old)
    if new == old:
        return False
    os.environ["XLA_FLAGS"] = new
    return True


def freeze_imported_objects() -> bool:
    """``gc.freeze()`` once hevjax is imported (see the module docstring); returns whether it ran."""
    if _off("HEVJAX_GC_FREEZE"):
        return False
    gc.freeze()
    return True
