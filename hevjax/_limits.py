"""Memory estimates checked before the big allocations (SDP tables, DP cost-to-go).

The limit is ``$HEVJAX_MEMORY_LIMIT_GB`` (GiB; default :data:`DEFAULT_MEMORY_LIMIT_GB`), or the
``memory_limit_gb`` argument of the solver. The estimates are upper-bound sketches of the
largest arrays a solve holds at once, not measurements: they exist to stop a grid that would
need terabytes before it is allocated, with a message that says how much and how to change it.
"""

from __future__ import annotations

import math
import os

DEFAULT_MEMORY_LIMIT_GB = 8.0
STEP_RESULT_BYTES = 8 * 20  # one StepResult of one candidate: about 20 float64 fields


def memory_limit_gb(override: float | None = None) -> float:
    """The limit in GiB: ``override``, else ``$HEVJAX_MEMORY_LIMIT_GB``, else the default."""
    if override is not None:
        value, source = override, "memory_limit_gb"
    else:
        text = os.environ.get("HEVJAX_MEMORY_LIMIT_GB")
        if not text:
            return DEFAULT_MEMORY_LIMIT_GB
        source = "HEVJAX_MEMORY_LIMIT_GB"
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"{source} = {text!r}; allowed: a number of GiB > 0") from None
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{source} = {value!r}; allowed: a number of GiB > 0")
    return float(value)


def check_memory(estimate_bytes: float, what: str, hint: str, override: float | None = None) -> None:
    """``ValueError`` when ``estimate_bytes`` exceeds the limit, naming the estimate, the limit and ``hint``."""
    limit = memory_limit_gb(override)
    if estimate_bytes > limit * 2**30:
        raise ValueError(f"{what} needs about {_size(estimate_bytes)} of memory, above the limit of {limit:g} GiB; "
                         f"{hint}, or raise the limit (HEVJAX_MEMORY_LIMIT_GB)")


def _size(n: float) -> str:
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n / 1e3:.3g} kB"


def sdp_memory_bytes(n_soc: int, n_speed: int, n_acceleration: int, n_controls: int) -> float:
    """Largest arrays of an SDP build and solve: the stage tables (fuel, next SOC, admissible) with
    their intermediates and Q-values, about 64 B per state and control over both engine states,
    and the exogenous chain with its inverse and a work copy."""
    states = float(n_soc) * n_speed * n_acceleration
    exogenous = float(n_speed * n_acceleration) ** 2
    return states * n_controls * 64 + 3 * 8 * exogenous


def dp_memory_bytes(n_cycles: int, n_steps: int, n_states: int, n_controls: int) -> float:
    """Largest arrays of a batched DP: per cycle the stored cost-to-go and argmin (``(N + 1, states)``)
    and one backup's candidates (``states x controls`` StepResults)."""
    return float(n_cycles) * ((n_steps + 1) * n_states * 12 + n_states * n_controls * STEP_RESULT_BYTES)
