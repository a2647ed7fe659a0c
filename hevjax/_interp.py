"""Interpolation on sorted grids, for use under ``jit``/``vmap``.

Both functions clamp queries to the grid (constant extrapolation): callers
that must not extrapolate check the range themselves and raise a flag, so a
clamp is never silent where it matters (see ``hevjax._powertrain``).
"""

import jax.numpy as jnp
from jaxtyping import Array, Float


_COMPARE_ALL_MAX = 64


def _bracket(x, xp):
    """Index ``i`` and weight ``w`` with ``x ~ (1-w)*xp[i] + w*xp[i+1]``, clamped."""
    n = xp.shape[0]
    method = "compare_all" if n <= _COMPARE_ALL_MAX else "scan"  # faster for short axes on CPU
    i = jnp.clip(jnp.searchsorted(xp, x, side="right", method=method) - 1, 0, n - 2)
    x0 = xp[i]
    x1 = xp[i + 1]
    w = jnp.clip((x - x0) / (x1 - x0), 0.0, 1.0)
    return i, w


def interp1d(x: Float[Array, "..."], xp: Float[Array, " n"], fp: Float[Array, " n"]) -> Float[Array, "..."]:
    """Piecewise-linear ``fp(x)`` on the sorted axis ``xp``, clamped at the ends."""
    i, w = _bracket(x, xp)
    return fp[i] * (1.0 - w) + fp[i + 1] * w


def interp2d(
    x: Float[Array, "..."],
    y: Float[Array, "..."],
    xp: Float[Array, " nx"],
    yp: Float[Array, " ny"],
    fp: Float[Array, "nx ny"],
) -> Float[Array, "..."]:
    """Bilinear ``fp(x, y)`` on the sorted axes ``xp`` (rows) and ``yp`` (columns), clamped."""
    i, wx = _bracket(x, xp)
    j, wy = _bracket(y, yp)
    f00 = fp[i, j]
    f01 = fp[i, j + 1]
    f10 = fp[i + 1, j]
    f11 = fp[i + 1, j + 1]
    return (f00 * (1 - wy) + f01 * wy) * (1 - wx) + (f10 * (1 - wy) + f11 * wy) * wx
