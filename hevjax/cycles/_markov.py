"""Markov-chain model of the driver (thesis 1.3 and 2.3.5; MODEL.md section 5).

The driving cycle is a Markov chain on (speed, acceleration) (thesis 1.29):
``v_{k+1} = v_k + a_k dt``, ``a_{k+1} ~ P(a_{k+1} | v_k, a_k)``.

Fit (:func:`fit_driver_model`), on a (v, a) grid of nodes; every sample of the
reference cycles goes to its nearest node:

* moving states (``v_k > 0`` or a take-off ``a_k > 0``): the next accelerations
  observed at each node are fitted with a normal distribution (mean, standard
  deviation, floored at ``min_std``). Constant-speed segments of the regulatory
  cycles make exact holds (``a_{k+1} = 0`` at speed) an atom that a normal cannot
  carry, so each node also keeps the observed share of exact holds
  (``hold_probability``): the next acceleration is 0 with that probability and
  normal otherwise (set ``hold_atom=False`` for the thesis's pure normal fit).
* sparse nodes (fewer than ``min_count`` samples): the samples of the nodes
  within Chebyshev distance r = 1, 2, ... on the grid are pooled until there are
  ``min_count`` of them; ``fallback_radius`` records the r used (0: own data).
* standstill (``v_k = 0`` and ``a_k = 0``): per-second binomial key-off
  probability (cycle ends: one per reference cycle over all standstill seconds)
  and take-off probability (take-offs over standstill seconds), and a
  log-normal first acceleration fitted on the take-off accelerations.

The model is one ``eqx.Module`` of arrays, saved and loaded with its grids
(:func:`save_driver_model`, :func:`load_driver_model`); the SDP solver consumes
:meth:`DriverModel.transition_matrix`.
"""

from __future__ import annotations

import math
import os

import equinox as eqx
import jax.numpy as jnp
import jax.scipy.special as jsp
import numpy as np
from jaxtyping import Array, Float, Int

from .._artefact import FLOAT, INT, Field, increasing, load_tree, module_skeleton, save_tree, within

KMH = 1 / 3.6


class DriverModel(eqx.Module):
    """Transition model of the driver. Grids: ``speed`` (m/s), ``acceleration`` (m/s^2)."""

    speed: Float[Array, " nv"]
    acceleration: Float[Array, " na"]
    mean: Float[Array, "nv na"]  # m/s^2, of a_{k+1} given the node (non-hold part)
    std: Float[Array, "nv na"]  # m/s^2
    hold_probability: Float[Array, "nv na"]  # P(a_{k+1} = 0 exactly)
    count: Int[Array, "nv na"]  # samples at the node
    fallback_radius: Int[Array, "nv na"]  # 0: own samples; r: pooled within radius r
    key_off_probability: Float[Array, ""]  # per second at standstill
    take_off_probability: Float[Array, ""]  # per second at standstill
    launch_log_mean: Float[Array, ""]  # of ln(a) at take-off, a in m/s^2
    launch_log_std: Float[Array, ""]
    time_step: Float[Array, ""]  # s

    def node(self, speed, acceleration):
        """Indices of the nearest grid node (clamped to the grid)."""
        return _nearest(self.speed, speed), _nearest(self.acceleration, acceleration)

    def transition_matrix(self) -> Float[Array, "nv na na"]:
        """P[i, j, l]: probability that a_{k+1} falls in the cell of ``acceleration[l]``
        given the node (speed[i], acceleration[j]). Cells are bounded by midpoints;
        the end cells take the tails; the hold atom goes to the cell holding 0."""
        a = self.acceleration
        edges = 0.5 * (a[1:] + a[:-1])
        z = (edges[None, None, :] - self.mean[..., None]) / self.std[..., None]
        cdf = 0.5 * (1 + jsp.erf(z / math.sqrt(2)))
        zeros = jnp.zeros(cdf.shape[:-1] + (1,), cdf.dtype)
        ones = jnp.ones_like(zeros)
        cell = jnp.diff(jnp.concatenate([zeros, cdf, ones], axis=-1), axis=-1)
        hold = jnp.zeros_like(a).at[_nearest(a, 0.0)].set(1.0)
        p = self.hold_probability[..., None]
        return (1 - p) * cell + p * hold


def _nearest(grid, x):
    i = jnp.clip(jnp.searchsorted(grid, x), 1, grid.shape[0] - 1)
    return jnp.where(jnp.abs(x - grid[i - 1]) <= jnp.abs(grid[i] - x), i - 1, i)


def default_speed_grid():
    """0, 5, ..., 150 km/h in m/s."""
    return np.arange(0.0, 150.0 + 1e-9, 5.0) * KMH


def default_acceleration_grid():
    """-4 ... 4 m/s^2 in steps of 0.125 (finer steps keep the chain's persistence)."""
    return np.arange(-4.0, 4.0 + 1e-9, 0.125)


def _nearest_np(grid, x):
    i = np.clip(np.searchsorted(grid, x), 1, grid.size - 1)
    return np.where(np.abs(x - grid[i - 1]) <= np.abs(grid[i] - x), i - 1, i)


def fit_driver_model(cycles, speed_grid=None, acceleration_grid=None, *, min_count: int = 30,
                     min_std: float = 0.02, hold_atom: bool = True) -> DriverModel:
    """Fit the driver model on reference ``cycles`` (a list of :class:`hevjax.Cycle`, 1 s steps)."""
    vg = np.asarray(default_speed_grid() if speed_grid is None else speed_grid, float)
    ag = np.asarray(default_acceleration_grid() if acceleration_grid is None else acceleration_grid, float)
    for name, g in (("speed_grid", vg), ("acceleration_grid", ag)):
        if g.ndim != 1 or g.size < 2 or not np.all(np.diff(g) > 0) or not np.all(np.isfinite(g)):
            raise ValueError(f"{name}: {g!r}; allowed: a strictly increasing 1-D grid of at least 2 finite values")
    if ag[0] >= 0 or ag[-1] <= 0:
        raise ValueError(f"acceleration_grid spans [{ag[0]}, {ag[-1]}]; allowed: a grid around 0")
    if not cycles:
        raise ValueError("fit_driver_model: no reference cycles")
    dts = {c.time_step for c in cycles}
    if len(dts) != 1:
        raise ValueError(f"fit_driver_model: time steps {sorted(dts)}; allowed: one common time step")
    dt = dts.pop()
    vs, a0s, a1s = [], [], []
    standstill = take_offs = 0
    launches = []
    for c in cycles:
        v = c.speed
        a = np.diff(v) / dt
        moving = (v[:-2] > 0) | (a[:-1] > 0)
        vs.append(v[:-2][moving])
        a0s.append(a[:-1][moving])
        a1s.append(a[1:][moving])
        stopped = (v[:-1] == 0) & (a == 0)
        launch = (v[:-1] == 0) & (a > 0)
        standstill += int(stopped.sum()) + int(launch.sum())
        take_offs += int(launch.sum())
        launches.append(a[launch])
    v, a0, a1 = np.concatenate(vs), np.concatenate(a0s), np.concatenate(a1s)
    launches = np.concatenate(launches)
    if take_offs < 2:
        raise ValueError("fit_driver_model: fewer than 2 take-offs in the reference cycles")
    iv, ia = _nearest_np(vg, v), _nearest_np(ag, a0)
    nv, na = vg.size, ag.size
    flat = iv * na + ia
    order = np.argsort(flat, kind="stable")
    groups = np.split(a1[order], np.cumsum(np.bincount(flat, minlength=nv * na))[:-1])
    count = np.array([g.size for g in groups]).reshape(nv, na)
    mean = np.zeros((nv, na))
    std = np.zeros((nv, na))
    hold = np.zeros((nv, na))
    radius = np.zeros((nv, na), int)
    for i in range(nv):
        for j in range(na):
            r = 0
            while True:
                sl = [groups[p * na + q] for p in range(max(0, i - r), min(nv, i + r + 1))
                      for q in range(max(0, j - r), min(na, j + r + 1))]
                pooled = np.concatenate(sl)
                if pooled.size >= min_count or r > max(nv, na):
                    break
                r += 1
            radius[i, j] = r
            zero = pooled == 0 if hold_atom else np.zeros(pooled.shape, bool)
            rest = pooled[~zero]
            hold[i, j] = zero.mean() if pooled.size else 0.0
            if rest.size == 0:
                rest = np.zeros(1)
            mean[i, j] = rest.mean()
            std[i, j] = max(rest.std(), min_std)
    logs = np.log(launches)
    return DriverModel(speed=jnp.asarray(vg), acceleration=jnp.asarray(ag), mean=jnp.asarray(mean),
                       std=jnp.asarray(std), hold_probability=jnp.asarray(hold), count=jnp.asarray(count),
                       fallback_radius=jnp.asarray(radius),
                       key_off_probability=jnp.asarray(len(cycles) / (standstill + len(cycles))),
                       take_off_probability=jnp.asarray(take_offs / (standstill + len(cycles))),
                       launch_log_mean=jnp.asarray(logs.mean()), launch_log_std=jnp.asarray(max(logs.std(), 1e-3)),
                       time_step=jnp.asarray(float(dt)))



DRIVER_MODEL_FORMAT = "hevjax.DriverModel/3"  # /2: a content checksum; /3: a pytree artefact


def save_driver_model(model: DriverModel, path: "str | os.PathLike") -> None:
    """Save (atomically, with a checksum: :func:`hevjax._artefact.save_tree`): every array of the
    model with its grids."""
    save_tree(path, DRIVER_MODEL_FORMAT, model)


def _spans_zero(a) -> str | None:
    return None if a[0] < 0 < a[-1] else f"spanning [{a[0]}, {a[-1]}], expected a grid around 0"


_PROBABILITY = within(0.0, 1.0)
DRIVER_MODEL_SCHEMA = {  # what load_driver_model checks, in this order (the leaves of DriverModel)
    "speed": Field(FLOAT, ("nv",), finite=True, check=increasing),
    "acceleration": Field(FLOAT, ("na",), finite=True, check=lambda a: increasing(a) or _spans_zero(a)),
    "mean": Field(FLOAT, ("nv", "na"), finite=True),
    "std": Field(FLOAT, ("nv", "na"), finite=True, check=within(0.0, open_lo=True)),
    "hold_probability": Field(FLOAT, ("nv", "na"), check=_PROBABILITY),
    "count": Field(INT, ("nv", "na"), check=within(0)),
    "fallback_radius": Field(INT, ("nv", "na"), check=within(0)),
    "key_off_probability": Field(FLOAT, (), check=_PROBABILITY),
    "take_off_probability": Field(FLOAT, (), check=_PROBABILITY),
    "launch_log_mean": Field(FLOAT, (), finite=True),
    "launch_log_std": Field(FLOAT, (), finite=True, check=within(0.0, open_lo=True)),
    "time_step": Field(FLOAT, (), finite=True, check=within(0.0, open_lo=True)),
}


def load_driver_model(path: "str | os.PathLike") -> DriverModel:
    """Load a model written by :func:`save_driver_model`.

    Verified first (``ValueError`` naming the file and the problem, see
    :mod:`hevjax._artefact`): the file reads, its format is :data:`DRIVER_MODEL_FORMAT`, its
    checksum matches, and every array of :data:`DRIVER_MODEL_SCHEMA` is present with its dtype
    and a shape ``(len(speed), len(acceleration))``: the grids strictly increasing (the
    accelerations around 0), means finite, standard deviations, the launch spread and the time
    step finite and ``> 0``, counts and radii ``>= 0``, probabilities in ``[0, 1]``."""
    model, _, _ = load_tree(path, "driver model", DRIVER_MODEL_FORMAT, DRIVER_MODEL_SCHEMA,
                            lambda meta, leaves: module_skeleton(DriverModel, leaves, meta),
                            remedy="fit the model again (hevjax cycles model)")
    return model


def describe(model: DriverModel) -> dict:
    """Summary figures of a fitted model (host side), for docs and the CLI."""
    radius = np.asarray(model.fallback_radius)
    return dict(speed_nodes=int(model.speed.size), acceleration_nodes=int(model.acceleration.size),
                samples=int(np.asarray(model.count).sum()), nodes_with_own_fit=int((radius == 0).sum()),
                max_fallback_radius=int(radius.max()),
                key_off_probability=float(model.key_off_probability),
                take_off_probability=float(model.take_off_probability),
                launch_log_mean=float(model.launch_log_mean), launch_log_std=float(model.launch_log_std))

