"""The JAX model against an independent plain-NumPy transcription (tests/numpy_model.py)."""

import pathlib
import sys

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import hevjax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from numpy_model import NumpyModel, heuristic_cycle, thermal_cycle  # noqa: E402


@pytest.fixture(scope="module")
def cycles():
    return hevjax.load_cycles("nedc,artemis_urban,random100_003")


@pytest.mark.parametrize("soc_assist", [None, 0.52], ids=["shipped", "assist from 0.52"])
def test_heuristic_equals_numpy_loop(params, cycles, soc_assist):
    h = hevjax.Heuristic.from_config()
    if soc_assist is not None:  # the assist mode on most of every cycle
        h = eqx.tree_at(lambda h: (h.soc_high, h.soc_assist), h, (jnp.asarray(0.51), jnp.asarray(soc_assist)))
    s = hevjax.simulate(params, h, hevjax.batch_cycles(cycles)).summary
    model = NumpyModel(params)
    for i, c in enumerate(cycles):
        fuel, soc = heuristic_cycle(model, h, c.speed)
        assert float(s.fuel[i]) == pytest.approx(fuel, rel=1e-9)
        assert float(s.soc_final[i]) == pytest.approx(soc, rel=1e-9)


def test_thermal_equals_numpy_loop(params, cycles):
    s = hevjax.simulate(params, hevjax.Thermal(), hevjax.batch_cycles(cycles)).summary
    model = NumpyModel(params)
    np.testing.assert_allclose(np.asarray(s.fuel), [thermal_cycle(model, c.speed) for c in cycles], rtol=1e-9)
