"""Driving cycles: the shipped library, CSV loading with validation, and padded batches.

A cycle is a speed trace sampled every ``time_step`` seconds (1 s in the study),
with an optional road slope per sample. Batches of cycles of different lengths
are padded to a common length by repeating the last sample and carry a step
mask, so that padded and unpadded simulation agree.
"""

from __future__ import annotations

import csv
import dataclasses
import difflib
import io
import math
import os
from importlib import resources

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..model._config import warn_implausible

_SPEED_COLUMNS = {"speed_kmh": 3.6, "speed_ms": 1.0}  # divisor to m/s
_SLOPE_COLUMNS = {"slope_rad": None, "grade_pct": "grade"}
MAX_ACCELERATION = 10.0  # m/s^2, beyond which a trace is taken for a data error
MAX_GRADE = 0.45  # -, 45 % grade: steeper road slopes issue a PlausibilityWarning
MAX_SLOPE = math.atan(MAX_GRADE)  # rad


@dataclasses.dataclass(frozen=True)
class Cycle:
    """One driving cycle (host side). ``speed`` m/s and ``slope`` rad per sample."""

    name: str
    speed: np.ndarray
    slope: np.ndarray
    time_step: float = 1.0

    @property
    def n_steps(self) -> int:
        return self.speed.shape[0] - 1

    @property
    def duration(self) -> float:
        """s"""
        return self.n_steps * self.time_step

    @property
    def distance(self) -> float:
        """m, trapezoidal integral of speed"""
        return float(np.sum(0.5 * (self.speed[1:] + self.speed[:-1])) * self.time_step)


def _cycle_dir():
    return resources.files("hevjax") / "data" / "cycles"


def shipped_cycles() -> list[str]:
    """Names of the cycles shipped with hevjax."""
    return sorted(p.name[:-4] for p in _cycle_dir().iterdir() if p.name.endswith(".csv"))


def _read_rows(path: str) -> list[list[str]]:
    """CSV rows of a UTF-8 text file (a BOM is allowed), trailing blank lines dropped."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as err:
        raise ValueError(f"cycle file {path!r} cannot be read: {err.strerror}") from None
    bom = 3 if data.startswith(b"\xef\xbb\xbf") else 0
    try:
        text = data[bom:].decode("utf-8")
    except UnicodeDecodeError as err:
        at = bom + err.start
        line = data[:at].count(b"\n") + 1
        raise ValueError(f"cycle file {path!r} is not a text CSV file: it cannot be decoded as UTF-8 (byte "
                         f"0x{data[at]:02x} at line {line}, offset {at}); allowed: a UTF-8 text CSV file") from None
    if "\0" in text:
        raise ValueError(f"cycle file {path!r} is not a text CSV file: it holds NUL bytes; "
                         "allowed: a UTF-8 text CSV file")
    try:
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as err:
        raise ValueError(f"cycle file {path!r} is not a readable CSV file: {err}") from None
    while rows and not any(f.strip() for f in rows[-1]):
        rows.pop()
    return rows


def load_cycle_csv(path: "str | os.PathLike", name: str | None = None, time_step: float = 1.0,
                   resample: bool = False) -> Cycle:
    """Load a cycle CSV: ``time_s`` and ``speed_kmh`` or ``speed_ms``, optional ``slope_rad`` or ``grade_pct``.

    Raises ``ValueError`` naming the file, the row and the value for: a file that is
    not UTF-8 text, a missing or unknown column set, fewer than 2 samples, a blank
    line before the end, a non-finite value, negative speed, an acceleration beyond
    +-``MAX_ACCELERATION`` m/s^2, or a time column that is not increasing in uniform
    steps of ``time_step`` s. With ``resample=True`` an increasing but non-uniform
    time column is linearly resampled to ``time_step``. A slope beyond +-45 % grade
    (``MAX_SLOPE`` rad) issues a :class:`PlausibilityWarning`. Trailing blank lines
    are ignored.
    """
    path = os.fspath(path)
    name = name or os.path.splitext(os.path.basename(path))[0]
    header, values, speed_col, slope_col = _parse_cycle_table(path)
    values = _uniform_time(path, header, values, time_step, resample)
    speed = values[:, header.index(speed_col)] / _SPEED_COLUMNS[speed_col]
    neg = np.flatnonzero(speed < 0)
    if neg.size:
        raise ValueError(f"cycle file {path!r} row {neg[0] + 1} column {speed_col}: "
                         f"{values[neg[0], header.index(speed_col)]:g}; allowed: >= 0")
    accel = np.diff(speed) / time_step
    fast = np.flatnonzero(np.abs(accel) > MAX_ACCELERATION)
    if fast.size:
        r = fast[0] + 2
        raise ValueError(f"cycle file {path!r} row {r}: acceleration {accel[fast[0]]:.3g} m/s^2; "
                         f"allowed: within +-{MAX_ACCELERATION:g} m/s^2")
    slope = np.zeros_like(speed) if slope_col is None else _slope(path, slope_col, values[:, header.index(slope_col)])
    return Cycle(name=name, speed=speed, slope=slope, time_step=time_step)


def _parse_cycle_table(path: str):
    """The header, the values (samples x columns, finite floats) and the speed and slope columns
    (``None``: no slope) of a cycle CSV; ``ValueError`` naming the row and column otherwise."""
    rows = _read_rows(path)
    if not rows:
        raise ValueError(f"cycle file {path!r} is empty; allowed: a header and at least 2 samples")
    header = [h.strip() for h in rows[0]]
    speed_cols = [c for c in header if c in _SPEED_COLUMNS]
    slope_cols = [c for c in header if c in _SLOPE_COLUMNS]
    allowed = "time_s, one of speed_kmh|speed_ms, optionally one of slope_rad|grade_pct"
    if ("time_s" not in header or len(speed_cols) != 1 or len(slope_cols) > 1
            or len(header) != 2 + len(slope_cols)):
        raise ValueError(f"cycle file {path!r}: columns {header}; allowed: {allowed}")
    data = rows[1:]
    if len(data) < 2:
        raise ValueError(f"cycle file {path!r}: {len(data)} samples; allowed: at least 2")
    values = np.empty((len(data), len(header)))
    for r, row in enumerate(data):
        if not any(f.strip() for f in row):
            raise ValueError(f"cycle file {path!r} row {r + 1}: blank line; allowed: blank lines only "
                             "at the end of the file")
        if len(row) != len(header):
            raise ValueError(f"cycle file {path!r} row {r + 1}: {len(row)} fields; allowed: {len(header)}")
        for c, text in enumerate(row):
            try:
                x = float(text)
            except ValueError:
                raise ValueError(f"cycle file {path!r} row {r + 1} column {header[c]}: {text!r} "
                                 "is not a number") from None
            if not math.isfinite(x):
                raise ValueError(f"cycle file {path!r} row {r + 1} column {header[c]}: {text!r}; "
                                 "allowed: a finite number")
            values[r, c] = x
    return header, values, speed_cols[0], (slope_cols[0] if slope_cols else None)


def _uniform_time(path: str, header: list, values: np.ndarray, time_step: float, resample: bool) -> np.ndarray:
    """``values`` on uniform steps of ``time_step`` s: checked, or (``resample``) interpolated onto them."""
    time = values[:, header.index("time_s")]
    dt = np.diff(time)
    if resample:
        bad = np.flatnonzero(dt <= 0)
        if bad.size:
            r = bad[0] + 2
            raise ValueError(f"cycle file {path!r} row {r}: time_s {time[r - 1]:g} after {time[r - 2]:g}; "
                             "allowed: strictly increasing")
        grid = time[0] + time_step * np.arange(int(np.floor((time[-1] - time[0]) / time_step + 1e-9)) + 1)
        values = np.stack([np.interp(grid, time, values[:, c]) for c in range(values.shape[1])], axis=1)
        time = grid
        dt = np.diff(time)
    bad = np.flatnonzero(np.abs(dt - time_step) > 1e-6 * time_step)
    if bad.size:
        r = bad[0] + 2
        raise ValueError(f"cycle file {path!r} row {r}: time_s {time[r - 1]:g} after {time[r - 2]:g}; "
                         f"allowed: increasing in uniform steps of {time_step:g} s; to interpolate onto "
                         f"{time_step:g} s steps, pass resample=True (CLI: --resample)")
    return values


def _slope(path: str, col: str, s: np.ndarray) -> np.ndarray:
    """The slope in rad from column ``col`` (``slope_rad`` or ``grade_pct``); a warning beyond MAX_SLOPE."""
    slope = np.arctan(s / 100.0) if col == "grade_pct" else s
    steep = np.flatnonzero(np.abs(slope) > MAX_SLOPE * (1 + 1e-12))
    if steep.size:
        r, x = steep[0], s[steep[0]]
        shown = f"{x:g} % grade" if col == "grade_pct" else f"{x:g} rad ({math.degrees(x):.3g} deg)"
        warn_implausible(f"cycle file {path!r} row {r + 1} column {col}: {shown} "
                         f"({steep.size} sample(s) beyond the range); implausible for a road; plausible: "
                         f"within +-{MAX_SLOPE:.4f} rad (+-{math.degrees(MAX_SLOPE):.1f} deg, "
                         f"+-{100 * MAX_GRADE:g} % grade)")
    return slope


def resample_cycle(cycle: Cycle, time_step: float) -> Cycle:
    """``cycle`` linearly interpolated (speed and slope) onto steps of ``time_step`` s; name kept.

    The duration is kept when it is a multiple of ``time_step``; otherwise it is
    rounded up to the next multiple, holding the last sample.
    """
    time_step = float(time_step)
    if not (math.isfinite(time_step) and time_step > 0):
        raise ValueError(f"resample_cycle: time_step = {time_step!r} s; allowed: a finite number > 0")
    if abs(time_step - cycle.time_step) <= 1e-9 * cycle.time_step:
        return dataclasses.replace(cycle, speed=cycle.speed.copy(), slope=cycle.slope.copy())
    old = cycle.time_step * np.arange(cycle.speed.shape[0])
    n = max(1, math.ceil(cycle.duration / time_step - 1e-9))
    grid = time_step * np.arange(n + 1)
    return Cycle(name=cycle.name, speed=np.interp(grid, old, cycle.speed),
                 slope=np.interp(grid, old, cycle.slope), time_step=time_step)


def check_time_step(cycles: "Cycle | list[Cycle]", time_step) -> None:
    """Raise ``ValueError`` unless every cycle is sampled every ``time_step`` s.

    ``time_step``: seconds, or anything with a ``time_step`` attribute (e.g.
    :class:`VehicleParams`, whose step comes from the config's ``simulation.time_step_s``).
    Skipped when the step is traced (inside ``jit``).
    """
    step = getattr(time_step, "time_step", time_step)
    if isinstance(step, jax.core.Tracer):
        return
    steps = np.unique(np.asarray(step, dtype=float))
    for cycle in [cycles] if isinstance(cycles, Cycle) else cycles:
        for s in steps:
            if abs(cycle.time_step - s) > 1e-6 * s:
                raise ValueError(
                    f"cycle {cycle.name!r} is sampled every {cycle.time_step:g} s but the vehicle's time step "
                    f"is {s:g} s (simulation.time_step_s); resample the cycle (resample_cycle / CLI "
                    f"--resample) or change the vehicle's simulation.time_step_s")


RANDOM100 = "random100"


def _random100_dir():
    return resources.files("hevjax") / "data" / RANDOM100


def random100_names() -> list[str]:
    """Names of the 100 cycles of the default benchmark set, in order."""
    with resources.as_file(_random100_dir() / "index.csv") as p, open(p, newline="") as fh:
        return [row["name"] for row in csv.DictReader(fh)]


def random100_kinds() -> dict[str, str]:
    """Kind (urban, suburban, mixed) of each cycle of the default benchmark set."""
    with resources.as_file(_random100_dir() / "index.csv") as p, open(p, newline="") as fh:
        return {row["name"]: row["kind"] for row in csv.DictReader(fh)}


def load_random100() -> list[Cycle]:
    """The default benchmark set: 100 generated cycles (see :func:`hevjax.generate_random100`)."""
    out = []
    for name in random100_names():
        with resources.as_file(_random100_dir() / f"{name}.csv") as p:
            out.append(load_cycle_csv(p, name=name))
    return out


def reference_cycles() -> list[Cycle]:
    """The reference database: every shipped regulatory and real-world cycle."""
    return [load_cycle(name) for name in shipped_cycles()]


def load_cycle(name_or_path: "str | os.PathLike") -> Cycle:
    """A shipped cycle by name, or a CSV file by path (an unknown name: ``ValueError`` suggesting close names)."""
    text = os.fspath(name_or_path)
    if text in shipped_cycles():
        with resources.as_file(_cycle_dir() / f"{text}.csv") as p:
            return load_cycle_csv(p, name=text)
    if text.startswith(RANDOM100 + "_") and text in random100_names():
        with resources.as_file(_random100_dir() / f"{text}.csv") as p:
            return load_cycle_csv(p, name=text)
    if os.path.exists(text):
        return load_cycle_csv(text)
    close = _close_names(text)
    hint = f"did you mean {', '.join(close)}? " if close else ""
    raise ValueError(f"cycle {text!r} is neither a shipped cycle nor an existing CSV file; {hint}"
                     f"shipped: {', '.join(shipped_cycles())}, {RANDOM100} (the set) or its members")


def _close_names(text: str, n: int = 3) -> list[str]:
    """Up to ``n`` shipped cycle names (and random100 members) close to ``text``."""
    names = shipped_cycles() + [RANDOM100] + random100_names()
    lower = {x.lower(): x for x in names}
    key = os.path.splitext(os.path.basename(text))[0].lower()
    hits = [x for x in shipped_cycles() if len(key) >= 3 and key in x.lower()]
    hits += [lower[x] for x in difflib.get_close_matches(key, list(lower), n=n, cutoff=0.5)]
    return list(dict.fromkeys(hits))[:n]


def load_cycles(spec: "str | list") -> list[Cycle]:
    """Cycles from a comma-separated list (or a list) of shipped names, ``random100`` and CSV paths."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    items = [os.fspath(i).strip() for i in items]
    if not items or any(not i for i in items):
        raise ValueError(f"--cycles {spec!r}: an empty name; allowed: shipped names or CSV paths, comma separated")
    out = []
    for item in items:
        out.extend(load_random100() if item == RANDOM100 else [load_cycle(item)])
    return out


def cycle_csv_text(cycle: Cycle) -> str:
    """CSV text of a cycle: ``time_s,speed_kmh`` (and ``slope_rad`` when not flat), speeds to 0.001 km/h."""
    flat = not np.any(cycle.slope)
    lines = ["time_s,speed_kmh" + ("" if flat else ",slope_rad")]
    for k, v in enumerate(cycle.speed):
        t = k * cycle.time_step
        time = f"{t:g}"
        lines.append(f"{time},{v * 3.6:.3f}" + ("" if flat else f",{float(cycle.slope[k])!r}"))
    return "\n".join(lines) + "\n"


def cycle_statistics(cycle: Cycle) -> dict:
    """Duration (s), distance (km), mean / max / mean-moving speed (km/h), stop share, stops,
    relative positive acceleration RPA (m/s^2) and the extreme accelerations (m/s^2)."""
    v = cycle.speed
    a = np.diff(v) / cycle.time_step
    vm = 0.5 * (v[1:] + v[:-1])
    stop = v == 0
    moving = v[~stop]
    distance = cycle.distance
    edges = np.diff(np.concatenate([[0], stop.astype(int), [0]]))
    return dict(duration_s=cycle.duration, distance_km=distance / 1e3,
                mean_speed_kmh=distance / cycle.duration * 3.6 if cycle.duration else 0.0,
                max_speed_kmh=float(v.max() * 3.6),
                mean_moving_speed_kmh=float(moving.mean() * 3.6) if moving.size else 0.0,
                stop_share=float(stop.mean()), stops=int((edges == 1).sum()),
                rpa_m_s2=float(np.sum(vm * np.maximum(a, 0)) * cycle.time_step / distance) if distance else 0.0,
                max_acceleration_m_s2=float(a.max()), max_deceleration_m_s2=float(a.min()))


class CycleBatch(eqx.Module):
    """Cycles padded to a common length. Leading axis: cycle.

    ``speed``/``slope`` hold samples (n_samples = max steps + 1); ``n_steps`` the
    true number of steps of each cycle; :attr:`mask` marks valid steps.
    """

    speed: Float[Array, "batch n_samples"]  # m/s
    slope: Float[Array, "batch n_samples"]  # rad
    n_steps: Int[Array, " batch"]

    @property
    def mask(self):
        n = self.speed.shape[-1] - 1
        return jnp.arange(n) < self.n_steps[..., None]


def batch_cycles(cycles: "list[Cycle]", length: int | None = None) -> CycleBatch:
    """Pad ``cycles`` to ``length`` samples (default: the longest) by repeating the last sample."""
    if not cycles:
        raise ValueError("batch_cycles: no cycles; allowed: at least one")
    steps = {c.time_step for c in cycles}
    if len(steps) != 1:
        raise ValueError(f"batch_cycles: time steps {sorted(steps)}; allowed: one common time step")
    n = max(c.speed.shape[0] for c in cycles) if length is None else length
    if n < max(c.speed.shape[0] for c in cycles):
        raise ValueError(f"batch_cycles: length {n} is shorter than the longest cycle")

    def pad(x):
        return np.concatenate([x, np.full(n - x.shape[0], x[-1])])

    return CycleBatch(speed=jnp.asarray(np.stack([pad(c.speed) for c in cycles]), dtype=float),
                      slope=jnp.asarray(np.stack([pad(c.slope) for c in cycles]), dtype=float),
                      n_steps=jnp.asarray([c.n_steps for c in cycles], dtype=jnp.int32))
