"""hevjax._interp: the bracket search of long axes (evenly spaced: from the spacing; otherwise a
binary search) gives the index of ``searchsorted``, and the interpolants equal NumPy's."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

from hevjax import _interp


def _queries(xp, rng):
    xp = np.asarray(xp)
    near = np.concatenate([xp, np.nextafter(xp, np.inf), np.nextafter(xp, -np.inf)])
    span = xp[-1] - xp[0]
    return jnp.asarray(np.concatenate([near, rng.uniform(xp[0] - 0.1 * span, xp[-1] + 0.1 * span, 500),
                                       [np.inf, -np.inf]]))


@settings(max_examples=30)
@given(st.sampled_from([65, 161, 400]), st.floats(-500.0, 500.0), st.floats(1e-3, 50.0), st.integers(0, 2**31))
def test_evenly_spaced_index_is_the_searched_index(n, x0, h, seed):
    xp = jnp.asarray(x0 + h * np.arange(n))
    assert bool(_interp.evenly_spaced(xp))
    x = _queries(xp, np.random.default_rng(seed))
    np.testing.assert_array_equal(np.asarray(_interp._evenly_spaced_index(x, xp)),
                                  np.asarray(_interp._searched_index(x, xp)))


def test_long_axes_interpolate_as_numpy_evenly_spaced_or_not():
    rng = np.random.default_rng(3)
    uneven = jnp.asarray(np.sort(rng.uniform(0.0, 1.0, 100)) ** 2)
    even = jnp.linspace(0.0, 320.0, 161)  # the fuel map's torque axis
    assert not bool(_interp.evenly_spaced(uneven)) and bool(_interp.evenly_spaced(even))
    for xp in (uneven, even):
        fp = jnp.sin(7.0 * xp / xp[-1])
        x = _queries(xp, rng)[:-2]
        got = jax.jit(jax.vmap(lambda v: _interp.interp1d(v, xp, fp)))(x)
        np.testing.assert_allclose(np.asarray(got), np.interp(np.asarray(x), np.asarray(xp), np.asarray(fp)),
                                   rtol=0, atol=1e-12)


def test_bilinear_on_the_fuel_map_axes_is_bitwise_the_searched_one():
    speed = jnp.linspace(80.0, 660.0, 19)
    torque = jnp.linspace(0.0, 320.0, 161)
    fp = jnp.asarray(np.random.default_rng(1).uniform(0.0, 1.0, (19, 161)))
    s = jnp.asarray(np.random.default_rng(2).uniform(70.0, 670.0, 300))
    t = _queries(torque, np.random.default_rng(4))[:300]
    got = jax.vmap(lambda a, b: _interp.interp2d(a, b, speed, torque, fp))(s, t)
    i = _interp._searched_index(s, speed)
    j = _interp._searched_index(t, torque)
    wx = jnp.clip((s - speed[i]) / (speed[i + 1] - speed[i]), 0.0, 1.0)
    wy = jnp.clip((t - torque[j]) / (torque[j + 1] - torque[j]), 0.0, 1.0)
    want = (fp[i, j] * (1 - wy) + fp[i, j + 1] * wy) * (1 - wx) + (fp[i + 1, j] * (1 - wy) + fp[i + 1, j + 1] * wy) * wx
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
