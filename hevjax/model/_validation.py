"""Model-validation figures: the engine map's fit error against the EPA test points."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _config, _data, _maps
from ._interp import interp2d

_interp2d = jax.jit(interp2d)


def _bilinear(table: _maps.EngineTable, speed, torque):
    return np.asarray(_interp2d(jnp.asarray(speed), jnp.asarray(torque), jnp.asarray(table.speed),
                               jnp.asarray(table.torque), jnp.asarray(table.fuel_rate)))


def engine_fit_report(source=None) -> dict:
    """Fuel-rate error of the engine map against its scaled test points.

    ``in_sample``: the map evaluated at every test point. ``leave_one_speed_out``:
    each measured speed removed in turn, the map rebuilt without it and evaluated
    at that speed's points (interior speeds only), the figure that tells how the
    map interpolates between measured speeds. Errors are relative, |model/test - 1|.
    """
    spec = _config.load_config(source)
    e = spec.engine
    raw = _data.read_engine_testpoints(e.map_path)
    kw = dict(torque_scale=e.torque_scale, fuel_scale=e.fuel_scale, idle_speed=e.idle_speed,
              max_speed=e.max_speed, max_torque=e.max_torque)
    table = _maps.build_engine_table(raw, **kw)
    model = _bilinear(table, table.test_speed, table.test_torque)
    rel = np.abs(model / table.test_fuel_rate - 1.0)
    speeds = np.unique(raw["speed_rpm"])
    loso = []
    for s in speeds[1:-1]:
        keep = raw["speed_rpm"] != s
        sub = {k: np.asarray(v)[keep] for k, v in raw.items()}
        t = _maps.build_engine_table(sub, **kw)
        out = ~keep
        pred = _bilinear(t, table.test_speed[out], table.test_torque[out])
        loso.append(np.abs(pred / table.test_fuel_rate[out] - 1.0))
    loso = np.concatenate(loso)
    return dict(n_points=int(rel.size), in_sample_median=float(np.median(rel)),
                in_sample_p95=float(np.percentile(rel, 95)), in_sample_max=float(rel.max()),
                leave_one_speed_out_median=float(np.median(loso)),
                leave_one_speed_out_p95=float(np.percentile(loso, 95)),
                leave_one_speed_out_max=float(loso.max()))
