"""Interpolation on sorted grids, for use under ``jit``/``vmap``.

Both functions clamp queries to the grid (constant extrapolation): callers
that must not extrapolate check the range themselves and raise a flag, so a
clamp is never silent where it matters (see ``hevjax._powertrain``).
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


_COMPARE_ALL_MAX = 64
_UNIFORM_RTOL = 1e-6  # spacing tolerance of an evenly spaced axis (relative to the mean spacing)


def _searched_index(x, xp):
    """``clip(searchsorted(xp, x, side="right") - 1, 0, n - 2)``: a binary search (a loop of log2 n trips)."""
    i = jnp.searchsorted(xp, x, side="right", method="scan").astype(jnp.int32) - 1
    return jnp.clip(i, 0, xp.shape[0] - 2)


def _evenly_spaced_index(x, xp):
    """:func:`_searched_index` on an evenly spaced axis, without a loop: the index from the mean
    spacing, corrected by one node either way (rounding; exact while the nodes lie within half a
    spacing of the even ones)."""
    n = xp.shape[0]
    guess = jnp.floor((x - xp[0]) * ((n - 1) / (xp[-1] - xp[0])))
    i = jnp.clip(jnp.nan_to_num(guess, nan=0.0), 0, n - 2).astype(jnp.int32)
    i = i - (x < xp[i]).astype(jnp.int32) + (x >= xp[i + 1]).astype(jnp.int32)
    return jnp.clip(i, 0, n - 2)


def evenly_spaced(xp: Float[Array, " n"]):
    """True (a traced bool) where the sorted axis ``xp``'s spacings are equal to within
    :data:`_UNIFORM_RTOL` of their mean."""
    h = (xp[-1] - xp[0]) / (xp.shape[0] - 1)
    return jnp.all(jnp.abs(jnp.diff(xp) - h) <= _UNIFORM_RTOL * jnp.abs(h))


def _bracket(x, xp):
    """Index ``i`` and weight ``w`` with ``x ~ (1-w)*xp[i] + w*xp[i+1]``, clamped.

    Short axes (up to :data:`_COMPARE_ALL_MAX` nodes) compare ``x`` with every node; longer
    ones take the index from the spacing when the axis is evenly spaced (checked at run time,
    the same index as the search) and search it otherwise.
    """
    n = xp.shape[0]
    if n <= _COMPARE_ALL_MAX:  # faster for short axes on CPU
        i = jnp.clip(jnp.searchsorted(xp, x, side="right", method="compare_all") - 1, 0, n - 2)
    else:
        i = jax.lax.cond(evenly_spaced(xp), _evenly_spaced_index, _searched_index, x, xp)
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
