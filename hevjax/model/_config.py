"""Vehicle configuration: read a YAML file (or dict), validate it, convert to SI.

The YAML keys carry their units (``mass_kg``, ``max_power_kw``, ``max_speed_rpm``
...); the dataclasses below hold SI values only (kg, m, s, rad/s, N m, W, J/kg,
kg/m^3, C).  Conversion happens once, here.  Validation is table-driven: one
schema per section (:data:`_SCHEMA`), one generic field checker, then a few
cross-field checks.  Every problem is a ``ValueError`` naming the dotted key,
the offending value and what is allowed.

Values that are valid but far outside what a passenger car has (a unit slip such
as ``mass_kg: 1.93``) issue a :class:`PlausibilityWarning` instead; make them
errors with :func:`plausibility_errors` (or ``warnings.simplefilter("error",
PlausibilityWarning)``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import numbers
import os
import pathlib
import re
import sys
import warnings
from typing import Any, Mapping

import yaml

from ._data import data_path, resolve_map

__all__ = [
    "ChassisSpec",
    "EnvironmentSpec",
    "FuelSpec",
    "TransmissionSpec",
    "EngineSpec",
    "MotorSpec",
    "BatterySpec",
    "SimulationSpec",
    "VehicleSpec",
    "default_config_path",
    "load_config",
    "PlausibilityWarning",
    "plausibility_errors",
]

_RPM = math.pi / 30.0  # rpm -> rad/s


class PlausibilityWarning(UserWarning, ValueError):
    """A valid input far outside what a passenger car has (likely a unit slip).

    Also a ``ValueError``: when made an error (:func:`plausibility_errors`), the
    usual ``except ValueError`` handlers report it like any invalid input.
    """


@contextlib.contextmanager
def plausibility_errors(enabled: bool = True):
    """Context manager: inside it, a :class:`PlausibilityWarning` raises (strict mode).

    ``enabled=False`` leaves the warning filters as they are (handy for a CLI flag:
    ``with plausibility_errors(args.strict): ...``). The filters are restored on exit.
    """
    if not enabled:
        yield
        return
    with warnings.catch_warnings():
        warnings.simplefilter("error", PlausibilityWarning)
        yield


_PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__))) + os.sep  # hevjax/


def warn_implausible(message: str) -> None:
    """Issue a :class:`PlausibilityWarning` attributed to the first caller outside hevjax."""
    frame, level = sys._getframe(0), 1
    while frame.f_back is not None and frame.f_code.co_filename.startswith(_PACKAGE_DIR):
        frame, level = frame.f_back, level + 1
    warnings.warn(message, PlausibilityWarning, stacklevel=level)


@dataclasses.dataclass(frozen=True)
class ChassisSpec:
    """Chassis. mass [kg], wheel_radius [m], wheel_inertia [kg m^2] (each of 4
    wheels), drag_area [m^2] (A_f c_d), rolling_coefficient [-],
    rolling_coefficient_speed [s/m], brake_torque_limit [N m] (<= 0, at the wheels)."""

    mass: float
    wheel_radius: float
    wheel_inertia: float
    drag_area: float
    rolling_coefficient: float
    rolling_coefficient_speed: float
    brake_torque_limit: float


@dataclasses.dataclass(frozen=True)
class EnvironmentSpec:
    """Environment. air_density [kg/m^3], gravity [m/s^2]."""

    air_density: float
    gravity: float


@dataclasses.dataclass(frozen=True)
class FuelSpec:
    """Fuel. density [kg/m^3], lhv (lower heating value) [J/kg]."""

    density: float
    lhv: float


@dataclasses.dataclass(frozen=True)
class TransmissionSpec:
    """Gearbox and couplings. gear_ratios [-] (gear 1 first, strictly
    decreasing), gear_efficiencies [-], differential_ratio [-],
    differential_efficiency [-], motor_coupling_ratio [-],
    motor_coupling_efficiency [-], shift_down_speed / shift_up_speed [rad/s]
    (engine-speed thresholds per gear)."""

    gear_ratios: tuple[float, ...]
    gear_efficiencies: tuple[float, ...]
    differential_ratio: float
    differential_efficiency: float
    motor_coupling_ratio: float
    motor_coupling_efficiency: float
    shift_down_speed: tuple[float, ...]
    shift_up_speed: tuple[float, ...]


@dataclasses.dataclass(frozen=True)
class EngineSpec:
    """Engine. map_path (test-point CSV), torque_scale [-], fuel_scale [-],
    max_torque [N m], max_power [W], max_speed [rad/s], idle_speed [rad/s],
    idle_fuel_speed [rad/s] (speed at which the map gives idle fuel at 0 N m),
    launch_speed [rad/s] (engine speed held while the clutch slips to pull away with more
    than the idle-speed torque; hevjax/data/SOURCES.md)."""

    map_path: pathlib.Path
    torque_scale: float
    fuel_scale: float
    max_torque: float
    max_power: float
    max_speed: float
    idle_speed: float
    idle_fuel_speed: float
    launch_speed: float


@dataclasses.dataclass(frozen=True)
class MotorSpec:
    """Motor. map_path (long efficiency CSV), torque_scale [-], speed_scale [-],
    max_torque [N m] (> 0), min_torque [N m] (< 0), max_power [W]."""

    map_path: pathlib.Path
    torque_scale: float
    speed_scale: float
    max_torque: float
    min_torque: float
    max_power: float


@dataclasses.dataclass(frozen=True)
class BatterySpec:
    """Battery pack. map_path (module table CSV), modules_in_series [-],
    module_capacity [C] (capacity the module table was measured at),
    capacity [C] (pack capacity Q), faradaic_efficiency [-], soc_min, soc_max,
    soc_initial, soc_target [-]."""

    map_path: pathlib.Path
    modules_in_series: int
    module_capacity: float
    capacity: float
    faradaic_efficiency: float
    soc_min: float
    soc_max: float
    soc_initial: float
    soc_target: float


@dataclasses.dataclass(frozen=True)
class TraceMissSpec:
    """Trace-miss tolerances (FASTSim's ``SimDriveParams`` defaults): distance_fraction [-] (missed
    distance / cycle distance), time_fraction [-] (delay / cycle duration), speed [m/s] (largest
    speed shortfall). A cycle whose unmet demand stays within all three is feasible."""

    distance_fraction: float
    time_fraction: float
    speed: float


@dataclasses.dataclass(frozen=True)
class SimulationSpec:
    """Simulation. time_step [s]."""

    time_step: float


@dataclasses.dataclass(frozen=True)
class VehicleSpec:
    """A whole validated vehicle, SI units. ``source`` is the config file path
    (or ``"<dict>"``)."""

    name: str
    chassis: ChassisSpec
    environment: EnvironmentSpec
    fuel: FuelSpec
    transmission: TransmissionSpec
    engine: EngineSpec
    motor: MotorSpec
    battery: BatterySpec
    simulation: SimulationSpec
    trace_miss: TraceMissSpec
    source: str


# ------------------------------------------------------------------- schema
# rule name -> (predicate on the value as written in YAML, allowed-text)
_RULES = {
    "pos": (lambda x: x > 0, "> 0"),
    "nonneg": (lambda x: x >= 0, ">= 0"),
    "nonpos": (lambda x: x <= 0, "<= 0"),
    "neg": (lambda x: x < 0, "< 0"),
    "eff": (lambda x: 0 < x <= 1, "in (0, 1]"),
    "unit": (lambda x: 0 <= x <= 1, "in [0, 1]"),
}

# kinds: "num" number, "nums" list of numbers, "int" integer, "map" map name/path
# section -> (dataclass, {yaml key: (field, kind, factor to SI, rule)})
_SCHEMA: dict[str, tuple[type, dict[str, tuple[str, str, float, str | None]]]] = {
    "chassis": (ChassisSpec, {
        "mass_kg": ("mass", "num", 1.0, "pos"),
        "wheel_radius_m": ("wheel_radius", "num", 1.0, "pos"),
        "wheel_inertia_kgm2": ("wheel_inertia", "num", 1.0, "pos"),
        "drag_area_m2": ("drag_area", "num", 1.0, "pos"),
        "rolling_coefficient": ("rolling_coefficient", "num", 1.0, "nonneg"),
        "rolling_coefficient_speed_s_per_m": ("rolling_coefficient_speed", "num", 1.0, "nonneg"),
        "brake_torque_limit_nm": ("brake_torque_limit", "num", 1.0, "nonpos"),
    }),
    "environment": (EnvironmentSpec, {
        "air_density_kg_m3": ("air_density", "num", 1.0, "pos"),
        "gravity_m_s2": ("gravity", "num", 1.0, "pos"),
    }),
    "fuel": (FuelSpec, {
        "density_kg_per_l": ("density", "num", 1000.0, "pos"),
        "lhv_mj_per_kg": ("lhv", "num", 1e6, "pos"),
    }),
    "transmission": (TransmissionSpec, {
        "gear_ratios": ("gear_ratios", "nums", 1.0, "pos"),
        "gear_efficiencies": ("gear_efficiencies", "nums", 1.0, "eff"),
        "differential_ratio": ("differential_ratio", "num", 1.0, "pos"),
        "differential_efficiency": ("differential_efficiency", "num", 1.0, "eff"),
        "motor_coupling_ratio": ("motor_coupling_ratio", "num", 1.0, "pos"),
        "motor_coupling_efficiency": ("motor_coupling_efficiency", "num", 1.0, "eff"),
        "shift_down_speed_rpm": ("shift_down_speed", "nums", _RPM, "pos"),
        "shift_up_speed_rpm": ("shift_up_speed", "nums", _RPM, "pos"),
    }),
    "engine": (EngineSpec, {
        "map": ("map_path", "map", 1.0, None),
        "torque_scale": ("torque_scale", "num", 1.0, "pos"),
        "fuel_scale": ("fuel_scale", "num", 1.0, "pos"),
        "max_torque_nm": ("max_torque", "num", 1.0, "pos"),
        "max_power_kw": ("max_power", "num", 1e3, "pos"),
        "max_speed_rpm": ("max_speed", "num", _RPM, "pos"),
        "idle_speed_rpm": ("idle_speed", "num", _RPM, "pos"),
        "idle_fuel_speed_rpm": ("idle_fuel_speed", "num", _RPM, "pos"),
        "launch_speed_rpm": ("launch_speed", "num", _RPM, "pos"),
    }),
    "motor": (MotorSpec, {
        "map": ("map_path", "map", 1.0, None),
        "torque_scale": ("torque_scale", "num", 1.0, "pos"),
        "speed_scale": ("speed_scale", "num", 1.0, "pos"),
        "max_torque_nm": ("max_torque", "num", 1.0, "pos"),
        "min_torque_nm": ("min_torque", "num", 1.0, "neg"),
        "max_power_kw": ("max_power", "num", 1e3, "pos"),
    }),
    "battery": (BatterySpec, {
        "map": ("map_path", "map", 1.0, None),
        "modules_in_series": ("modules_in_series", "int", 1, "pos"),
        "module_capacity_ah": ("module_capacity", "num", 3600.0, "pos"),
        "capacity_ah": ("capacity", "num", 3600.0, "pos"),
        "faradaic_efficiency": ("faradaic_efficiency", "num", 1.0, "eff"),
        "soc_min": ("soc_min", "num", 1.0, "unit"),
        "soc_max": ("soc_max", "num", 1.0, "unit"),
        "soc_initial": ("soc_initial", "num", 1.0, "unit"),
        "soc_target": ("soc_target", "num", 1.0, "unit"),
    }),
    "simulation": (SimulationSpec, {
        "time_step_s": ("time_step", "num", 1.0, "pos"),
    }),
    "trace_miss": (TraceMissSpec, {
        "distance_fraction": ("distance_fraction", "num", 1.0, "nonneg"),
        "time_fraction": ("time_fraction", "num", 1.0, "nonneg"),
        "speed_mps": ("speed", "num", 1.0, "nonneg"),
    }),
}
_TOP_KEYS = ("name", *_SCHEMA)
# keys that may be left out, with the value taken then (as written in YAML); their sources are in
# hevjax/data/SOURCES.md: the launch speed, and FASTSim's default trace-miss tolerances
DEFAULTS = {
    "engine": {"launch_speed_rpm": 1500.0},
    "trace_miss": {"distance_fraction": 1e-3, "time_fraction": 1e-3, "speed_mps": 1.0},
}
_OPTIONAL_SECTIONS = ("trace_miss",)
_MAX_GEARS = 10

# dotted key -> (low, high, unit as written in YAML): the range of a passenger car;
# a value outside it is valid but issues a PlausibilityWarning
_PLAUSIBLE = {
    "chassis.mass_kg": (500.0, 5000.0, "kg"),
    "engine.max_power_kw": (5.0, 1000.0, "kW"),
    "motor.max_power_kw": (5.0, 1000.0, "kW"),
    "battery.capacity_ah": (0.5, 200.0, "Ah"),
    "battery.module_capacity_ah": (0.5, 200.0, "Ah"),
}


def _is_number(x: Any) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _number(key: str, x: Any, rule: str | None, integer: bool = False) -> float | int:
    """Check one scalar: a real number (int only if ``integer``), finite, obeying ``rule``."""
    allowed = _RULES[rule][1] if rule else ""
    what = ("an integer " if integer else "a finite number ") + allowed
    if not _is_number(x) or (integer and not isinstance(x, numbers.Integral)):
        got = "bool, which is not a number" if isinstance(x, bool) else type(x).__name__
        raise ValueError(f"{key} = {x!r}: must be {what.strip()}; got {got}")
    if not math.isfinite(x):
        raise ValueError(f"{key} = {x!r}: must be {what.strip()}")
    if rule and not _RULES[rule][0](x):
        raise ValueError(f"{key} = {x!r}: out of range; must be {allowed}")
    return int(x) if integer else float(x)


def _field(key: str, kind: str, factor: float, rule: str | None, x: Any, base_dir):
    """Validate one config entry and convert it to SI."""
    if kind == "num":
        if isinstance(x, (list, tuple)):
            raise ValueError(f"{key} = {x!r}: must be a single number {_RULES[rule][1]}, not a list")
        return _number(key, x, rule) * factor
    if kind == "int":
        return _number(key, x, rule, integer=True)
    if kind == "bool":
        if not isinstance(x, bool):
            raise ValueError(f"{key} = {x!r}: must be true or false")
        return x
    if kind == "auto":  # a number, or the word auto (computed later)
        if x == "auto":
            return None
        if isinstance(x, str):
            raise ValueError(f"{key} = {x!r}: must be 'auto' or a finite number {_RULES[rule][1]}")
        return _number(key, x, rule) * factor
    if kind == "nums":
        if not isinstance(x, (list, tuple)):
            raise ValueError(
                f"{key} = {x!r}: must be a list of numbers, each {_RULES[rule][1]}; "
                f"got {type(x).__name__}"
            )
        if not 1 <= len(x) <= _MAX_GEARS:
            raise ValueError(f"{key} = {x!r}: must have 1 to {_MAX_GEARS} entries, got {len(x)}")
        return tuple(_number(f"{key}[{i}]", v, rule) * factor for i, v in enumerate(x))
    if kind == "map":
        if not isinstance(x, str) or not x.strip():
            raise ValueError(f"{key} = {x!r}: must be a shipped map name or a path to a CSV file (string)")
        return resolve_map(key.split(".")[0], x, key, base_dir)
    raise AssertionError(kind)


def _with_defaults(name: str, raw: Any) -> Any:
    """``raw`` with the :data:`DEFAULTS` of section ``name`` for the keys it leaves out."""
    if not isinstance(raw, Mapping) or name not in DEFAULTS:
        return raw
    return {**DEFAULTS[name], **raw}


def _section(name: str, raw: Any, base_dir, schema=None) -> Any:
    cls, fields = (_SCHEMA if schema is None else schema)[name]
    if schema is None:
        raw = _with_defaults(name, raw)
    if not isinstance(raw, Mapping):
        raise ValueError(f"{name} = {raw!r}: must be a mapping with keys {', '.join(fields)}")
    for k in raw:
        if k not in fields:
            raise ValueError(
                f"{name}.{k}: unknown key (value {raw[k]!r}); allowed keys of {name}: {', '.join(fields)}"
            )
    values = {}
    for k, (attr, kind, factor, rule) in fields.items():
        if k not in raw:
            raise ValueError(f"{name}.{k}: missing key; section {name} needs: {', '.join(fields)}")
        values[attr] = _field(f"{name}.{k}", kind, factor, rule, raw[k], base_dir)
    return cls(**values)


def _cross_checks(raw: Mapping[str, Any]) -> None:
    """Relations between fields (on the values as written, after per-field checks)."""
    t, e, b = raw["transmission"], raw["engine"], raw["battery"]
    g = t["gear_ratios"]
    for i in range(1, len(g)):
        if not g[i] < g[i - 1]:
            raise ValueError(
                f"transmission.gear_ratios = {list(g)!r}: must be sorted strictly decreasing "
                f"(gear 1 first); entry {i} ({g[i]!r}) is not < entry {i - 1} ({g[i - 1]!r})"
            )
    for k in ("gear_efficiencies", "shift_down_speed_rpm", "shift_up_speed_rpm"):
        if len(t[k]) != len(g):
            raise ValueError(
                f"transmission.{k} = {list(t[k])!r}: must have the same length as "
                f"transmission.gear_ratios ({len(g)} entries), got {len(t[k])}"
            )
    for i, (lo, hi) in enumerate(zip(t["shift_down_speed_rpm"], t["shift_up_speed_rpm"])):
        if not lo < hi:
            raise ValueError(
                f"transmission.shift_down_speed_rpm[{i}] = {lo!r}: must be < "
                f"transmission.shift_up_speed_rpm[{i}] = {hi!r} (gear {i + 1})"
            )
    if not e["idle_speed_rpm"] < e["max_speed_rpm"]:
        raise ValueError(
            f"engine.idle_speed_rpm = {e['idle_speed_rpm']!r}: must be < "
            f"engine.max_speed_rpm = {e['max_speed_rpm']!r}"
        )
    if not e["idle_speed_rpm"] <= e["launch_speed_rpm"] < e["max_speed_rpm"]:
        raise ValueError(
            f"engine.launch_speed_rpm = {e['launch_speed_rpm']!r}: must lie in [engine.idle_speed_rpm, "
            f"engine.max_speed_rpm) = [{e['idle_speed_rpm']!r}, {e['max_speed_rpm']!r})"
        )
    if not b["soc_min"] < b["soc_max"]:
        raise ValueError(
            f"battery.soc_min = {b['soc_min']!r}: must be < battery.soc_max = {b['soc_max']!r}"
        )
    for k in ("soc_initial", "soc_target"):
        if not b["soc_min"] <= b[k] <= b["soc_max"]:
            raise ValueError(
                f"battery.{k} = {b[k]!r}: must lie in [battery.soc_min, battery.soc_max] = "
                f"[{b['soc_min']!r}, {b['soc_max']!r}]"
            )


def _plausibility_checks(raw: Mapping[str, Any], label: str) -> None:
    """Warn (:class:`PlausibilityWarning`) for each value outside :data:`_PLAUSIBLE`."""
    for key, (lo, hi, unit) in _PLAUSIBLE.items():
        section, k = key.split(".")
        x = raw[section][k]
        if not lo <= x <= hi:
            warn_implausible(
                f"{key} = {x!r} {unit}: implausible for a passenger car; plausible: "
                f"{lo:g} to {hi:g} {unit} (config {label}; check the unit)"
            )


class _AliasError(yaml.YAMLError):
    """A YAML anchor or alias, refused by :class:`_UniqueKeyLoader`."""

    def __init__(self, what: str, name: str, mark):
        super().__init__(what)
        self.what, self.name, self.mark = what, name, mark


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate mapping keys instead of keeping the last,
    refuses anchors and aliases (no alias bombs), and reads YAML 1.2 floats
    such as ``1e-3``, ``1E+5``, ``-.5`` (YAML 1.1 takes them for strings)."""

    def compose_node(self, parent, index):
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            raise _AliasError("alias", "*" + str(event.anchor), event.start_mark)
        if getattr(event, "anchor", None) is not None:
            raise _AliasError("anchor", "&" + str(event.anchor), event.start_mark)
        return super().compose_node(parent, index)

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            k = self.construct_object(key_node, deep=deep)
            if k in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {k!r}", key_node.start_mark
                )
            seen.add(k)
        return super().construct_mapping(node, deep=deep)


# YAML 1.2 core-schema floats that YAML 1.1 misses: no dot (1e-3), unsigned exponent
# (1.5e3), sign before a leading dot (-.5). Integers stay integers (a dot or exponent is needed).
_UniqueKeyLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:(?:[0-9]+\.[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?|[0-9]+[eE][-+]?[0-9]+)$"),
    list("-+0123456789."),
)


def default_config_path() -> pathlib.Path:
    """Path of the shipped reference config (``hevjax/data/configs/scenic.yaml``)."""
    return data_path("configs", "scenic.yaml")


def _read_yaml(path: pathlib.Path) -> Any:
    if not path.is_file():
        raise ValueError(f"config file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
        raw = yaml.load(text, Loader=_UniqueKeyLoader)
    except _AliasError as exc:
        m = exc.mark
        raise ValueError(
            f"{path}: line {m.line + 1}, column {m.column + 1}: YAML {exc.what} {exc.name}: "
            f"anchors and aliases are not allowed in config files; write the values out"
        ) from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ValueError(f"{path}: cannot parse config as YAML: {exc}") from exc
    if not isinstance(raw, Mapping):
        raise ValueError(
            f"{path}: top level must be a mapping with keys {', '.join(_TOP_KEYS)}; "
            f"got {type(raw).__name__}"
        )
    return raw


def _read_source(source, default, who: str):
    """``(raw mapping, label, folder for relative paths)`` from a path, a dict or None (``default()``)."""
    if source is None:
        source = default()
    if isinstance(source, Mapping):
        return source, "<dict>", None
    if isinstance(source, (str, pathlib.Path)):
        path = pathlib.Path(source).expanduser()
        return _read_yaml(path), str(path), path.parent
    raise TypeError(f"{who}: source must be a path, a dict or None, got {type(source).__name__}")


def load_config(source: str | pathlib.Path | Mapping[str, Any] | None = None) -> VehicleSpec:
    """Load and validate a vehicle config, converting every value to SI.

    ``source``: path (str or Path) of a YAML file, a dict with the structure of
    ``scenic.yaml``, or ``None`` for the shipped default
    (:func:`default_config_path`).  Relative map paths in a YAML file are taken
    relative to that file's folder; in a dict, relative to the working directory.
    Raises ``ValueError`` naming the offending dotted key, its value and what is
    allowed; issues a :class:`PlausibilityWarning` for a mass, power or battery
    capacity far outside a passenger car's (errors inside :func:`plausibility_errors`).
    """
    raw, label, base_dir = _read_source(source, default_config_path, "load_config")

    for k in raw:
        if k not in _TOP_KEYS:
            raise ValueError(
                f"{k}: unknown section (value {raw[k]!r}); allowed top-level keys: {', '.join(_TOP_KEYS)}"
            )
    required = [k for k in _TOP_KEYS if k not in _OPTIONAL_SECTIONS]
    for k in required:
        if k not in raw:
            raise ValueError(f"{k}: missing top-level key; top level needs: {', '.join(required)}"
                             f" (optional: {', '.join(_OPTIONAL_SECTIONS)})")
    name = raw["name"]
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"name = {name!r}: must be a non-empty string")
    raw = {**raw, **{s: raw.get(s, {}) for s in _OPTIONAL_SECTIONS}}
    sections = {s: _section(s, raw[s], base_dir) for s in _SCHEMA}
    _cross_checks({s: _with_defaults(s, v) for s, v in raw.items()})
    _plausibility_checks(raw, label)
    return VehicleSpec(name=name, **sections, source=label)


# ------------------------------------------------------------------- strategies


@dataclasses.dataclass(frozen=True)
class HeuristicSpec:
    """Thresholds of the rule-based strategy (thesis Fig. 2.3), SI units."""

    soc_low: float  # charge mode from here (until soc_high)
    soc_high: float  # electric-first mode from here (until soc_low)
    engine_min_power: float  # W, P_eng,min
    acceleration_max: float  # m/s^2, a_max: full engine power at or above
    charge_power_max: float  # W, battery charge-power limit (> 0)
    discharge_power_max: float  # W, battery discharge-power limit (> 0)
    soc_assist: float  # assist mode from here (until soc_high): hevjax's extension, docs/heuristic.md
    assist_power: float  # W, the motor's share of the demand in assist mode (0: Fig. 2.3 as printed)
    candidates: int  # engine-torque candidates per step


@dataclasses.dataclass(frozen=True)
class EcmsSpec:
    """Adaptive ECMS (thesis 2.34-2.38). ``s0`` None: computed from PMP over the reference cycles."""

    s0: float | None
    kp: float  # per unit SOC (SOC as a fraction)
    psi: float  # kg per engine event
    torques: int  # engine-torque candidates per step (plus engine off)


@dataclasses.dataclass(frozen=True)
class EcmsPredictiveSpec:
    """ECMS with a look-ahead engine state (:class:`hevjax.PredictiveECMS`). ``s0`` None: as ECMS's auto."""

    s0: float | None
    kp: float  # per unit SOC
    psi: float  # kg per engine event
    lookahead_weight: float  # lambda, dimensionless: 0 is ECMS
    horizon_s: float  # s, the look-ahead window
    torques: int  # engine-torque candidates per step (plus engine off)


@dataclasses.dataclass(frozen=True)
class SdpSpec:
    """Stochastic dynamic programming (thesis 2.39-2.41): weights and grid of the map."""

    alpha: float  # kg per unit SOC^2 (terminal cost alpha (x - 0.50)^2 at key-off)
    beta: float  # kg per engine event
    soc_points: int  # SOC grid over the window
    speed_step: float  # m/s
    acceleration_step: float  # m/s^2
    acceleration_limit: float  # m/s^2, grid spans -limit..limit
    torques: int  # engine-torque candidates (plus engine off)


@dataclasses.dataclass(frozen=True)
class DriveabilitySpec:
    """Driveability rules (thesis chapter 4), each on its own switch; SI inside."""

    minimum_dwell: bool
    minimum_dwell_s: float
    soc_margin: float  # SOC fraction: within it of a window bound, the rules give way
    steep_deceleration: float  # m/s^2 (> 0): at or beyond it the engine is forced off
    noise: bool
    noise_off_below: float  # m/s
    noise_cap_until: float  # m/s
    noise_reference_acceleration: float  # m/s^2
    high_speed: bool
    high_speed_on_above: float  # m/s
    high_speed_release_below: float  # m/s
    deceleration: bool
    deceleration_after_s: float


@dataclasses.dataclass(frozen=True)
class StrategiesSpec:
    heuristic: HeuristicSpec
    ecms: EcmsSpec
    ecms_predictive: EcmsPredictiveSpec
    sdp: SdpSpec
    driveability: DriveabilitySpec
    source: str


_ECMS_KEYS = {  # shared by ecms and ecms_predictive
    "equivalence_factor": ("s0", "auto", 1.0, "pos"),
    "kp": ("kp", "num", 1.0, "nonneg"),
    "psi_kg_per_event": ("psi", "num", 1.0, "nonneg"),
}
_STRATEGY_SCHEMA = {
    "heuristic": (HeuristicSpec, {
        "soc_low": ("soc_low", "num", 1.0, "unit"),
        "soc_high": ("soc_high", "num", 1.0, "unit"),
        "engine_min_power_kw": ("engine_min_power", "num", 1e3, "nonneg"),
        "acceleration_max_m_s2": ("acceleration_max", "num", 1.0, "pos"),
        "battery_charge_power_max_kw": ("charge_power_max", "num", 1e3, "pos"),
        "battery_discharge_power_max_kw": ("discharge_power_max", "num", 1e3, "pos"),
        "soc_assist": ("soc_assist", "num", 1.0, "unit"),
        "assist_power_kw": ("assist_power", "num", 1e3, "nonneg"),
        "candidates": ("candidates", "int", 1, "pos"),
    }),
    "ecms": (EcmsSpec, {**_ECMS_KEYS, "torques": ("torques", "int", 1, "pos")}),
    "ecms_predictive": (EcmsPredictiveSpec, {
        **_ECMS_KEYS,
        "lookahead_weight": ("lookahead_weight", "num", 1.0, "nonneg"),
        "horizon_s": ("horizon_s", "num", 1.0, "pos"),
        "torques": ("torques", "int", 1, "pos"),
    }),
    "sdp": (SdpSpec, {
        "alpha_kg": ("alpha", "num", 1.0, "nonneg"),
        "beta_kg_per_event": ("beta", "num", 1.0, "nonneg"),
        "soc_points": ("soc_points", "int", 1, "pos"),
        "speed_step_m_s": ("speed_step", "num", 1.0, "pos"),
        "acceleration_step_m_s2": ("acceleration_step", "num", 1.0, "pos"),
        "acceleration_limit_m_s2": ("acceleration_limit", "num", 1.0, "pos"),
        "torques": ("torques", "int", 1, "pos"),
    }),
    "driveability": (DriveabilitySpec, {
        "minimum_dwell": ("minimum_dwell", "bool", 1, None),
        "minimum_dwell_s": ("minimum_dwell_s", "num", 1.0, "pos"),
        "soc_margin": ("soc_margin", "num", 1.0, "unit"),
        "steep_deceleration_m_s2": ("steep_deceleration", "num", 1.0, "pos"),
        "noise": ("noise", "bool", 1, None),
        "noise_engine_off_below_kmh": ("noise_off_below", "num", 1 / 3.6, "pos"),
        "noise_torque_cap_until_kmh": ("noise_cap_until", "num", 1 / 3.6, "pos"),
        "noise_reference_acceleration_m_s2": ("noise_reference_acceleration", "num", 1.0, "pos"),
        "high_speed": ("high_speed", "bool", 1, None),
        "high_speed_on_above_kmh": ("high_speed_on_above", "num", 1 / 3.6, "pos"),
        "high_speed_release_below_kmh": ("high_speed_release_below", "num", 1 / 3.6, "pos"),
        "deceleration": ("deceleration", "bool", 1, None),
        "deceleration_after_s": ("deceleration_after_s", "num", 1.0, "nonneg"),
    }),
}


OPTIONAL_STRATEGY_SECTIONS = ("ecms_predictive",)  # missing from a config: the shipped section's values


def default_strategies_path() -> pathlib.Path:
    """Path of the shipped strategy config (``hevjax/data/configs/strategies.yaml``)."""
    return data_path("configs", "strategies.yaml")


def load_strategy_config(source: str | pathlib.Path | Mapping[str, Any] | None = None) -> StrategiesSpec:
    """Load and validate the strategies' calibration config (YAML path, dict, or ``None``: shipped)."""
    raw, label, _ = _read_source(source, default_strategies_path, "load_strategy_config")
    for k in raw:
        if k not in _STRATEGY_SCHEMA:
            raise ValueError(f"{k}: unknown section (value {raw[k]!r}); allowed: {', '.join(_STRATEGY_SCHEMA)}")
    missing = [k for k in _STRATEGY_SCHEMA if k not in raw]
    if any(k in OPTIONAL_STRATEGY_SECTIONS for k in missing):  # sections added later: the shipped values
        shipped, _, _ = _read_source(None, default_strategies_path, "load_strategy_config")
        raw = {**raw, **{k: shipped[k] for k in missing if k in OPTIONAL_STRATEGY_SECTIONS}}
    for k in _STRATEGY_SCHEMA:
        if k not in raw:
            raise ValueError(f"{k}: missing section; the strategy config needs: "
                             f"{', '.join(k for k in _STRATEGY_SCHEMA if k not in OPTIONAL_STRATEGY_SECTIONS)}")
    sections = {k: _section(k, raw[k], None, _STRATEGY_SCHEMA) for k in _STRATEGY_SCHEMA}
    h = raw["heuristic"]
    if not h["soc_low"] < h["soc_high"]:
        raise ValueError(f"heuristic.soc_low = {h['soc_low']!r}: must be < heuristic.soc_high = {h['soc_high']!r}")
    if not h["soc_high"] < h["soc_assist"]:
        raise ValueError(f"heuristic.soc_assist = {h['soc_assist']!r}: must be > heuristic.soc_high = "
                         f"{h['soc_high']!r} (1.0: no assist mode)")
    d = raw["driveability"]
    if not d["noise_engine_off_below_kmh"] < d["noise_torque_cap_until_kmh"]:
        raise ValueError(f"driveability.noise_engine_off_below_kmh = {d['noise_engine_off_below_kmh']!r}: must be < "
                         f"driveability.noise_torque_cap_until_kmh = {d['noise_torque_cap_until_kmh']!r}")
    if not d["high_speed_release_below_kmh"] <= d["high_speed_on_above_kmh"]:
        raise ValueError(f"driveability.high_speed_release_below_kmh = {d['high_speed_release_below_kmh']!r}: must "
                         f"be <= driveability.high_speed_on_above_kmh = {d['high_speed_on_above_kmh']!r}")
    if raw["sdp"]["soc_points"] < 3:
        raise ValueError(f"sdp.soc_points = {raw['sdp']['soc_points']!r}; allowed: an integer >= 3")
    return StrategiesSpec(**sections, source=label)
