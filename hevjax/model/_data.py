"""Package data files and readers of the raw component-map CSV files.

Host-side helpers (plain Python + numpy, no JAX). Every reader returns numpy
``float64`` arrays and raises ``ValueError`` naming the file, the 1-based data
row and/or column, the offending value and what is allowed.

Units of the returned arrays:

* engine test points: speed [rpm], torque [N m], fuel mass flow [g/s]
* motor map: speed [rpm], torque [N m], efficiency [-]
* battery table: state of charge [-], open-circuit voltage [V per module],
  internal resistances [ohm per module]
"""

from __future__ import annotations

import csv
import importlib.resources
import math
import pathlib

import numpy as np

__all__ = [
    "data_path",
    "shipped_maps",
    "resolve_map",
    "read_engine_testpoints",
    "read_motor_map",
    "read_battery_table",
]

_MAP_KINDS = ("engine", "motor", "battery")


def data_path(*parts: str) -> pathlib.Path:
    """Path of a package data file, ``hevjax/data/<parts...>``."""
    root = importlib.resources.files("hevjax") / "data"
    return pathlib.Path(str(root.joinpath(*parts)))


def _maps_dir() -> pathlib.Path:
    return data_path("maps")


def shipped_maps(kind: str) -> dict[str, pathlib.Path]:
    """Shipped map names of one ``kind`` ("engine", "motor", "battery") -> file."""
    if kind not in _MAP_KINDS:
        raise ValueError(f"map kind {kind!r} unknown; allowed: {', '.join(_MAP_KINDS)}")
    out: dict[str, pathlib.Path] = {}
    for f in sorted(_maps_dir().glob("*.csv")):
        stem = f.stem
        if kind == "engine" and stem.endswith("_testpoints"):
            out[stem[: -len("_testpoints")]] = f
        elif kind == "motor" and stem.endswith("_efficiency_long"):
            out[stem[: -len("_efficiency_long")]] = f
        elif kind == "battery" and stem.startswith("battery_"):
            # name = file stem up to the last "_" (e.g. the "_25C" temperature suffix)
            out[stem.rsplit("_", 1)[0]] = f
    return out


def resolve_map(kind: str, value: str, key: str, base_dir: pathlib.Path | None = None) -> pathlib.Path:
    """File of the map named by a config value.

    ``value`` is either a shipped map name (engine: ``<name>_testpoints.csv``,
    motor: ``<name>_efficiency_long.csv``, battery: the single
    ``<name>_*.csv``) or a filesystem path to a CSV file; a relative path is
    taken relative to ``base_dir`` (the config file's folder) when given,
    else to the working directory.  ``key`` (e.g. ``"engine.map"``) is named
    in the error raised when neither exists.
    """
    if kind not in _MAP_KINDS:
        raise ValueError(f"map kind {kind!r} unknown; allowed: {', '.join(_MAP_KINDS)}")
    shipped = shipped_maps(kind)
    if kind == "battery":
        files = sorted(_maps_dir().glob("battery_*.csv"))
        hits = [f for f in files if value and f.name.startswith(f"{value}_")]
        if len(hits) > 1:
            raise ValueError(
                f"{key} = {value!r}: ambiguous, several shipped files match: "
                f"{', '.join(h.name for h in hits)}"
            )
        if hits:
            return hits[0]
    elif value in shipped:
        return shipped[value]
    path = pathlib.Path(value).expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = pathlib.Path(base_dir) / path
    if value and path.is_file():
        return path
    names = ", ".join(shipped) or "(none)"
    raise ValueError(
        f"{key} = {value!r}: neither a shipped {kind} map nor an existing CSV file; "
        f"allowed: one of the shipped names [{names}] or a path to a CSV file"
    )


# --------------------------------------------------------------------------- CSV


def _read_columns(path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Read the named numeric columns of a CSV file (extra columns ignored).

    Checks that the columns exist and that every entry is a finite number.
    """
    path = pathlib.Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = [r for r in csv.reader(fh) if any(c.strip() for c in r)]
    except OSError as exc:
        raise ValueError(f"{path}: cannot read map file ({exc})") from exc
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{path}: not a text CSV file (cannot be decoded as UTF-8 CSV: {exc})") from None
    if not rows:
        raise ValueError(f"{path}: empty file; expected a header with columns {', '.join(columns)}")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in columns if c not in header]
    if missing:
        raise ValueError(
            f"{path}: missing column(s) {', '.join(missing)}; required columns: "
            f"{', '.join(columns)}; found: {', '.join(header)}"
        )
    if len(rows) < 2:
        raise ValueError(f"{path}: no data rows; expected at least one row below the header")
    idx = {c: header.index(c) for c in columns}
    out = {c: np.empty(len(rows) - 1, dtype=np.float64) for c in columns}
    for i, row in enumerate(rows[1:], start=1):
        for c, j in idx.items():
            raw = row[j].strip() if j < len(row) else ""
            try:
                v = float(raw)
            except ValueError:
                raise ValueError(
                    f"{path}: row {i}, column {c}: value {raw!r} is not a number; "
                    f"allowed: finite numbers"
                ) from None
            if not math.isfinite(v):
                raise ValueError(
                    f"{path}: row {i}, column {c}: value {raw} is not finite; allowed: finite numbers"
                )
            out[c][i - 1] = v
    return out


def _require(path, col: str, values: np.ndarray, ok: np.ndarray, allowed: str) -> None:
    """Raise naming the first data row whose ``values`` fail ``ok``."""
    bad = np.flatnonzero(~ok)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{path}: row {i + 1}, column {col}: value {float(values[i])!r} not allowed; must be {allowed}"
        )


def read_engine_testpoints(path) -> dict[str, np.ndarray]:
    """Engine fuel-rate test points from ``speed_rpm,torque_Nm,fuel_g_per_s``.

    Returns ``speed_rpm`` [rpm], ``torque_nm`` [N m], ``fuel_g_per_s`` [g/s],
    one entry per test point (file order).
    """
    d = _read_columns(path, ("speed_rpm", "torque_Nm", "fuel_g_per_s"))
    s, t, f = d["speed_rpm"], d["torque_Nm"], d["fuel_g_per_s"]
    _require(path, "speed_rpm", s, s > 0, "> 0")
    _require(path, "torque_Nm", t, t >= 0, ">= 0")
    _require(path, "fuel_g_per_s", f, f > 0, "> 0")
    speeds, counts = np.unique(s, return_counts=True)
    if speeds.size < 2:
        raise ValueError(
            f"{path}: column speed_rpm: {speeds.size} distinct speed(s) {speeds.tolist()}; "
            f"must have at least 2 distinct speeds"
        )
    if (counts < 2).any():
        lone = speeds[counts < 2].tolist()
        row = int(np.flatnonzero(s == lone[0])[0]) + 1
        raise ValueError(
            f"{path}: row {row}, column speed_rpm: speed(s) {lone} have a single test point; "
            f"must have at least 2 points per speed"
        )
    return {"speed_rpm": s, "torque_nm": t, "fuel_g_per_s": f}


def read_motor_map(path) -> dict[str, np.ndarray]:
    """Motor efficiency map from the long CSV ``speed_rpm,torque_Nm,efficiency``.

    Returns ``speed_rpm`` [rpm] and ``torque_nm`` [N m] (1-D, sorted, unique)
    and ``efficiency`` [-] (2-D, indexed ``[speed, torque]``).  The file must
    hold every speed x torque pair exactly once.
    """
    d = _read_columns(path, ("speed_rpm", "torque_Nm", "efficiency"))
    s, t, e = d["speed_rpm"], d["torque_Nm"], d["efficiency"]
    _require(path, "speed_rpm", s, s >= 0, ">= 0")
    _require(path, "efficiency", e, (e > 0) & (e <= 1), "in (0, 1]")
    speeds, si = np.unique(s, return_inverse=True)
    torques, ti = np.unique(t, return_inverse=True)
    if not (torques[0] < 0 < torques[-1]):
        raise ValueError(
            f"{path}: column torque_Nm: torque axis spans [{torques[0]}, {torques[-1]}]; "
            f"must span negative and positive values"
        )
    grid = np.full((speeds.size, torques.size), np.nan)
    for r, (a, b) in enumerate(zip(si, ti), start=1):
        if not np.isnan(grid[a, b]):
            raise ValueError(
                f"{path}: row {r}: duplicate grid point speed_rpm={speeds[a]}, torque_Nm={torques[b]}; "
                f"must hold every speed x torque pair exactly once"
            )
        grid[a, b] = e[r - 1]
    holes = np.argwhere(np.isnan(grid))
    if holes.size:
        a, b = holes[0]
        raise ValueError(
            f"{path}: not a rectangular grid: {len(holes)} missing point(s), first "
            f"speed_rpm={speeds[a]}, torque_Nm={torques[b]}; must hold every speed x torque "
            f"pair exactly once ({speeds.size} speeds x {torques.size} torques)"
        )
    return {"speed_rpm": speeds, "torque_nm": torques, "efficiency": grid}


def read_battery_table(path) -> dict[str, np.ndarray]:
    """Battery module table, in one of two layouts.

    * internal resistance (ADVISOR ``rint``):
      ``soc,voc_V_per_module,r_discharge_ohm_per_module,r_charge_ohm_per_module``;
    * ADVISOR RC model (``*_rc_*``): ``soc,voc_V_per_module,Re_ohm_per_module,Rc_ohm_per_module,
      Rt_ohm_per_module``. The resistance used for both charge and discharge is the model's
      instantaneous resistance ``Rt + Re Rc / (Re + Rc)`` (both capacitors hold their voltage
      over a step: Re and Rc in parallel, in series with Rt; see docs/validation.md).

    Returns ``soc`` [-], ``voc_v`` [V per module], ``r_discharge_ohm`` and
    ``r_charge_ohm`` [ohm per module].
    """
    path = pathlib.Path(path)
    rc = ("Re_ohm_per_module", "Rc_ohm_per_module", "Rt_ohm_per_module")
    rint = ("r_discharge_ohm_per_module", "r_charge_ohm_per_module")
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            header = [h.strip() for h in next(csv.reader(fh), [])]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{path}: cannot read map file ({exc})") from exc
    is_rc = all(c in header for c in rc) and not any(c in header for c in rint)
    cols = ("soc", "voc_V_per_module") + (rc if is_rc else rint)
    d = _read_columns(path, cols)
    soc = d["soc"]
    _require(path, "soc", soc, (soc >= 0) & (soc <= 1), "in [0, 1]")
    inc = np.concatenate([[True], np.diff(soc) > 0])
    bad = np.flatnonzero(~inc)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{path}: row {i + 1}, column soc: value {float(soc[i])!r} not allowed; must be strictly "
            f"increasing (previous row: {float(soc[i - 1])!r})"
        )
    if soc.size < 2:
        raise ValueError(f"{path}: column soc: {soc.size} row(s); must have at least 2 rows")
    for c in cols[1:]:
        _require(path, c, d[c], d[c] > 0, "> 0")
    if is_rc:
        re_, rc_, rt = (d[c] for c in rc)
        r_discharge = r_charge = rt + re_ * rc_ / (re_ + rc_)
    else:
        r_discharge, r_charge = d[rint[0]], d[rint[1]]
    return {"soc": soc, "voc_v": d["voc_V_per_module"], "r_discharge_ohm": r_discharge, "r_charge_ohm": r_charge}
