"""Random driving cycles from the driver's Markov chain (thesis 1.3).

Generation (:func:`sample_traces`, ``jax.random``, ``vmap`` over cycles,
``lax.scan`` over time), one second per step:

* standstill: each second the key is turned off with ``key_off_probability``
  (the cycle ends on that sample), or the car takes off with
  ``take_off_probability`` with a log-normal first acceleration, or it waits;
* moving: ``v_{k+1} = v_k + a_k dt`` (a stop where that would be negative),
  and ``a_{k+1}`` is drawn from the node of ``(v_k, a_k)``: 0 with the node's
  hold probability, else normal; it is clipped to the acceleration grid and the
  speed is kept at or below the top of the speed grid;
* the 0-5 km/h rule: while ``0 < v_{k+1} < 5 km/h`` the acceleration keeps its
  sign (a draw of the other sign is reflected, and its size is at least
  ``MIN_BAND_ACCELERATION``), so the car goes on until it stops or passes 5 km/h;
* speeds are written to 0.001 km/h.

Plausibility (:func:`plausible`): a generated trace is kept only if it ends
(key-off) within ``max_steps``, lasts ``min_duration_s``..``max_steps`` s, covers
at least ``min_distance_km``, stands still for between ``min_stop_share`` and
``max_stop_share`` of its time, never stands still for longer than
``max_stop_s`` at a time, has a mean moving speed of at least
``min_moving_speed_kmh``, and is no longer, in duration (``max_duration_s``) or in
distance (``max_distance_km``), than allowed. :func:`generate_random100` sets the
last two to the longest reference cycle's duration and distance (the thesis's
"further automatic selection", section 1.3), so that no generated cycle is longer
than any cycle of the database its driver model was fitted on.

Kinds (:func:`classify`), all from the same chain: ``urban`` when the top speed
is at most 60 km/h, ``suburban`` up to 100 km/h, ``mixed`` above (a mixed cycle
has urban stops and fast stretches). :func:`generate_cycles` fills a quota per
kind from successive rounds of candidates, in order, so a seed gives the same
cycles bit for bit.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

import os

from ._cycles import Cycle, cycle_csv_text, cycle_statistics, reference_cycles
from .._io import write_atomic
from ._markov import DriverModel, fit_driver_model

KINDS = ("urban", "suburban", "mixed")
BAND_KMH = 5.0
MIN_BAND_ACCELERATION = 0.01  # m/s^2: |a| in the 0-5 km/h band, so the speed visibly keeps moving
URBAN_MAX_KMH = 60.0
SUBURBAN_MAX_KMH = 100.0
RANDOM100_SEED = 0
# the reference database's own kinds (2 urban, 6 suburban, 9 mixed of 17 cycles), scaled to 100 by
# largest remainder; checked by tests/test_cycles.py
RANDOM100_MIX = {"urban": 12, "suburban": 35, "mixed": 53}


@dataclasses.dataclass(frozen=True)
class Plausibility:
    """Criteria a generated cycle must meet (see the module docstring)."""

    min_duration_s: float = 300.0
    min_distance_km: float = 1.0
    min_stop_share: float = 0.02
    max_stop_share: float = 0.40
    max_stop_s: float = 180.0
    min_moving_speed_kmh: float = 10.0
    max_duration_s: float = math.inf
    max_distance_km: float = math.inf

    @classmethod
    def within_reference(cls, reference: "list[Cycle]", **kwargs) -> "Plausibility":
        """The default criteria, capped at the longest ``reference`` cycle's duration and distance."""
        return cls(max_duration_s=max(c.duration for c in reference),
                   max_distance_km=max(c.distance for c in reference) / 1e3, **kwargs)


def _trace(model: DriverModel, key, max_steps: int):
    dt = model.time_step
    v_top = model.speed[-1]
    a_lo, a_hi = model.acceleration[0], model.acceleration[-1]
    band = BAND_KMH / 3.6

    def body(carry, x):
        step_key, k = x
        v, a, ended, length = carry
        k_u, k_z, k_h = jax.random.split(step_key, 3)
        stopped = (v == 0) & (a == 0)
        u = jax.random.uniform(k_u)
        key_off = stopped & (u < model.key_off_probability)
        take_off = stopped & ~key_off & (u < model.key_off_probability + model.take_off_probability)
        launch = jnp.exp(model.launch_log_mean + model.launch_log_std * jax.random.normal(k_z))
        # moving: next speed from the current acceleration, next acceleration from the chain
        v_next = jnp.maximum(v + a * dt, 0.0)
        i, j = model.node(v, a)
        hold = jax.random.uniform(k_h) < model.hold_probability[i, j]
        draw = jnp.where(hold, 0.0, model.mean[i, j] + model.std[i, j] * jax.random.normal(k_z))
        in_band = (v_next > 0) & (v_next < band)
        kept = jnp.where(a > 0, 1.0, -1.0) * jnp.maximum(jnp.abs(draw), MIN_BAND_ACCELERATION)
        draw = jnp.where(in_band, kept, draw)
        draw = jnp.clip(draw, a_lo, a_hi)
        draw = jnp.minimum(draw, (v_top - v_next) / dt)
        a_next = jnp.where(v_next > 0, draw, 0.0)
        v_new = jnp.where(stopped, 0.0, v_next)
        a_new = jnp.where(stopped, jnp.where(take_off, jnp.clip(launch, 1e-3, a_hi), 0.0), a_next)
        ends_now = ~ended & key_off
        length = jnp.where(ends_now, (k + 1).astype(jnp.int32), length)
        ended = ended | key_off
        out = jnp.where(ended, 0.0, v_new)
        return (jnp.where(ended, 0.0, v_new), jnp.where(ended, 0.0, a_new), ended, length), out

    v0 = jnp.zeros((), model.speed.dtype)
    keys = jax.random.split(key, max_steps - 1)
    carry0 = (v0, v0, jnp.zeros((), bool), jnp.zeros((), jnp.int32))
    (_, _, ended, length), speeds = jax.lax.scan(body, carry0, (keys, jnp.arange(max_steps - 1, dtype=jnp.int32)))
    # sample 0 is standstill; the key-off at step k ends the cycle at sample k (length k + 1)
    speeds = jnp.concatenate([v0[None], speeds])
    return speeds, jnp.where(ended, length, 0)


@jax.jit(static_argnames=("n", "max_steps"))
def _sample(model, key, n, max_steps):
    return jax.vmap(lambda k: _trace(model, k, max_steps))(jax.random.split(key, n))


def sample_traces(model: DriverModel, key, n: int, max_steps: int = 3600):
    """``n`` raw traces from the chain: speeds (n, max_steps) in m/s and lengths (0: did not end).

    Speeds after a cycle's end are 0. ``n`` and ``max_steps`` are static.
    """
    return _sample(model, key, n, max_steps)


def _quantize(speed_ms):
    """Speeds to 0.001 km/h exactly as a CSV round trip gives them (text -> float)."""
    kmh = np.array([float(f"{x:.3f}") for x in np.asarray(speed_ms) * 3.6])
    return kmh / 3.6, kmh  # the same division as hevjax.load_cycle_csv


def plausible(cycle: Cycle, criteria: Plausibility = Plausibility()) -> bool:
    v = cycle.speed
    if cycle.duration < criteria.min_duration_s or cycle.distance < criteria.min_distance_km * 1e3:
        return False
    if cycle.duration > criteria.max_duration_s or cycle.distance > criteria.max_distance_km * 1e3:
        return False
    stop = v == 0
    share = stop.mean()
    if not criteria.min_stop_share <= share <= criteria.max_stop_share:
        return False
    edges = np.diff(np.concatenate([[0], stop.astype(int), [0]]))
    runs = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    if runs.max() * cycle.time_step > criteria.max_stop_s:
        return False
    moving = v[~stop]
    return bool(moving.size and moving.mean() * 3.6 >= criteria.min_moving_speed_kmh)


def classify(cycle: Cycle) -> str:
    top = cycle.speed.max() * 3.6
    return "urban" if top <= URBAN_MAX_KMH else ("suburban" if top <= SUBURBAN_MAX_KMH else "mixed")


def generate_cycles(model: DriverModel, n: int | None = None, seed: int = 0, *, mix: dict | None = None,
                    prefix: str = "random", max_steps: int = 3600, batch: int = 256, max_rounds: int = 200,
                    criteria: Plausibility = Plausibility(), progress=None):
    """Plausible random cycles with a quota per kind; returns ``(cycles, kinds)``.

    ``mix`` maps kind -> count (default: ``n`` split like :data:`RANDOM100_MIX`).
    Candidates come in rounds of ``batch`` from ``PRNGKey(seed)`` folded with the
    round number and are taken in order, so the result depends on the seed only.
    """
    mix = dict(_split_mix(n) if mix is None else mix)
    bad = [k for k in mix if k not in KINDS]
    if bad or any(int(c) < 0 for c in mix.values()):
        raise ValueError(f"mix {mix}; allowed: non-negative counts for kinds {', '.join(KINDS)}")
    need = {k: int(c) for k, c in mix.items()}
    total = sum(need.values())
    got: list[tuple[int, Cycle, str]] = []
    counts = {k: 0 for k in need}
    base = jax.random.PRNGKey(seed)
    dt = float(model.time_step)
    for r in range(max_rounds):
        if len(got) == total:
            break
        speeds, lengths = map(np.asarray, sample_traces(model, jax.random.fold_in(base, r), batch, max_steps))
        for i in range(batch):
            if lengths[i] < 2:
                continue
            speed, _ = _quantize(speeds[i, : lengths[i]])
            cycle = Cycle(name="", speed=speed, slope=np.zeros_like(speed), time_step=dt)
            if not plausible(cycle, criteria):
                continue
            kind = classify(cycle)
            if counts.get(kind, 0) < need.get(kind, 0):
                counts[kind] += 1
                got.append((len(got), cycle, kind))
                if len(got) == total:
                    break
        if progress is not None:
            progress(r + 1, len(got), total)
    if len(got) < total:
        raise ValueError(f"generate_cycles: {len(got)} of {total} cycles after {max_rounds} rounds; "
                         f"found {counts} for {need}: loosen the criteria or the mix")
    width = max(3, len(str(total - 1)))
    cycles = [dataclasses.replace(c, name=f"{prefix}_{i:0{width}d}") for i, c, _ in got]
    return cycles, [k for _, _, k in got]


def _split_mix(n):
    if n is None:
        return RANDOM100_MIX
    total = sum(RANDOM100_MIX.values())
    raw = {k: n * c / total for k, c in RANDOM100_MIX.items()}
    out = {k: math.floor(x) for k, x in raw.items()}
    for k in sorted(raw, key=lambda k: raw[k] - out[k], reverse=True)[: n - sum(out.values())]:
        out[k] += 1
    return out


def reference_driver_model() -> DriverModel:
    """The driver model fitted on the reference database with the default grids (fitted once and
    cached: :func:`hevjax._derived.cached_driver_model`)."""
    from .._derived import cached_driver_model

    return cached_driver_model(reference_cycles())[0]


def random100_criteria() -> Plausibility:
    """The plausibility criteria of the default benchmark set: the defaults, capped at the
    longest reference cycle (duration and distance)."""
    return Plausibility.within_reference(reference_cycles())


def generate_random100(model: DriverModel | None = None, progress=None):
    """Regenerate the default benchmark set from its seed; returns ``(cycles, kinds)``.

    Identical, bit for bit, to the shipped set that ``load_cycles("random100")`` reads.
    Criteria: :func:`random100_criteria`.
    """
    model = reference_driver_model() if model is None else model
    return generate_cycles(model, seed=RANDOM100_SEED, mix=RANDOM100_MIX, prefix="random100",
                           criteria=random100_criteria(), progress=progress)


def write_cycle_set(out_dir: "str | os.PathLike", cycles, kinds, *, seed: int) -> None:
    """One CSV per cycle and ``index.csv`` (name, kind, seed, statistics), each written atomically."""
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    rows = ["name,kind,seed,duration_s,distance_km,mean_speed_kmh,max_speed_kmh,stop_share"]
    for cycle, kind in zip(cycles, kinds):
        write_atomic(os.path.join(out_dir, f"{cycle.name}.csv"), cycle_csv_text(cycle))
        st = cycle_statistics(cycle)
        rows.append(f"{cycle.name},{kind},{seed},{st['duration_s']:g},{st['distance_km']:.3f},"
                    f"{st['mean_speed_kmh']:.2f},{st['max_speed_kmh']:.2f},{st['stop_share']:.4f}")
    write_atomic(os.path.join(out_dir, "index.csv"), "\n".join(rows) + "\n")


def ks_distance(x, y) -> float:
    """Two-sample Kolmogorov-Smirnov distance sup |F_x - F_y| (atoms included)."""
    x = np.sort(np.asarray(x, float).ravel())
    y = np.sort(np.asarray(y, float).ravel())
    z = np.concatenate([x, y])
    right = np.searchsorted(x, z, side="right") / x.size - np.searchsorted(y, z, side="right") / y.size
    left = np.searchsorted(x, z, side="left") / x.size - np.searchsorted(y, z, side="left") / y.size
    return float(max(np.abs(right).max(), np.abs(left).max()))


def compare_to_reference(cycles, reference) -> dict:
    """KS distances of the pooled speed and acceleration distributions of ``cycles`` vs ``reference``."""
    def pooled(cs):
        return (np.concatenate([c.speed for c in cs]),
                np.concatenate([np.diff(c.speed) / c.time_step for c in cs]))

    v, a = pooled(cycles)
    vr, ar = pooled(reference)
    return dict(ks_speed=ks_distance(v, vr), ks_acceleration=ks_distance(a, ar))
