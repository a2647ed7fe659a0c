"""Component maps built on the host (NumPy) from the shipped raw data.

Every map is tabulated once on a grid that covers the whole operating range,
with the extrapolation rules written here, then handed to JAX as array leaves
of the parameter modules. Data sources and licences: ``hevjax/data/SOURCES.md``.

Engine (MODEL.md section 2, "Engine")
    EPA test points of the 2013 Ford 1.6 L EcoBoost, scaled to 2.0 L at equal
    BMEP and BSFC (torque and fuel flow times ``torque_scale``/``fuel_scale`` at
    equal speed). Each measured speed becomes one row of a regular torque grid by
    piecewise-linear interpolation through its test points; below the lowest and
    above the highest measured torque of a row the line through the two end
    points is extended. Rows are made monotone non-decreasing in torque. Below
    the lowest (above the highest) measured speed the edge row is scaled by the
    speed ratio, i.e. equal fuel per revolution at equal torque. The full-load
    curve is the highest measured torque at each speed (scaled), extended
    linearly at the ends, and capped at ``max_torque`` and ``max_power / omega``.
Motor
    ADVISOR combined motor + inverter efficiency map, torque and speed axes
    scaled. Queries beyond the table's torque range take the efficiency at the
    table edge (constant extrapolation in torque); speed is checked by the step.
Battery
    ADVISOR NiMH module table; pack = ``modules_in_series`` modules in series,
    resistance scaled by module capacity / pack capacity.
"""

from __future__ import annotations

import dataclasses

import numpy as np

RPM = np.pi / 30.0  # rad/s per rpm

ENGINE_TORQUE_STEP_NM = 2.0


@dataclasses.dataclass(frozen=True)
class EngineTable:
    """Host-side engine map. SI units: rad/s, N*m, kg/s."""

    speed: np.ndarray  # (n_speed,) rad/s, sorted
    torque: np.ndarray  # (n_torque,) N*m, regular from 0
    fuel_rate: np.ndarray  # (n_speed, n_torque) kg/s
    full_load_speed: np.ndarray  # (n_wot,) rad/s
    full_load_torque: np.ndarray  # (n_wot,) N*m, before the torque/power caps
    test_speed: np.ndarray  # scaled test points, for the fit report
    test_torque: np.ndarray
    test_fuel_rate: np.ndarray


def _extend_row(t_points, f_points, t_grid):
    """Piecewise-linear through the points, end segments extended, made monotone."""
    order = np.argsort(t_points, kind="stable")
    t = t_points[order]
    f = f_points[order]
    row = np.interp(t_grid, t, f)
    lo = t_grid < t[0]
    row[lo] = f[0] + (t_grid[lo] - t[0]) * (f[1] - f[0]) / (t[1] - t[0])
    hi = t_grid > t[-1]
    row[hi] = f[-1] + (t_grid[hi] - t[-1]) * (f[-1] - f[-2]) / (t[-1] - t[-2])
    return np.maximum.accumulate(row)


def build_engine_table(points: dict, *, torque_scale, fuel_scale, idle_speed, max_speed, max_torque) -> EngineTable:
    """Engine fuel-rate table from raw test points (rpm, N*m, g/s)."""
    speed_rpm = np.asarray(points["speed_rpm"], float)
    torque = np.asarray(points["torque_nm"], float) * torque_scale
    fuel = np.asarray(points["fuel_g_per_s"], float) * fuel_scale * 1e-3
    speeds = np.unique(speed_rpm)
    t_top = max(max_torque, torque.max()) * 1.05
    t_grid = np.arange(0.0, t_top + ENGINE_TORQUE_STEP_NM, ENGINE_TORQUE_STEP_NM)
    rows = [_extend_row(torque[speed_rpm == s], fuel[speed_rpm == s], t_grid) for s in speeds]
    wot = np.array([torque[speed_rpm == s].max() for s in speeds])
    speed = speeds * RPM
    if idle_speed < speed[0]:
        rows.insert(0, rows[0] * idle_speed / speed[0])
        slope = (wot[1] - wot[0]) / (speed[1] - speed[0])
        wot_lo = wot[0] + slope * (idle_speed - speed[0])
        speed = np.concatenate([[idle_speed], speed])
        wot = np.concatenate([[wot_lo], wot])
    if max_speed > speed[-1]:
        rows.append(rows[-1] * max_speed / speed[-1])
        slope = (wot[-1] - wot[-2]) / (speed[-1] - speed[-2])
        wot_hi = wot[-1] + slope * (max_speed - speed[-1])
        speed = np.concatenate([speed, [max_speed]])
        wot = np.concatenate([wot, [wot_hi]])
    fuel_rate = np.stack(rows)
    if not np.all(fuel_rate > 0):
        raise ValueError("engine map: the extrapolated fuel rate is not positive everywhere; "
                         "the test points do not support extrapolation to zero torque")
    return EngineTable(speed=speed, torque=t_grid, fuel_rate=fuel_rate, full_load_speed=speed.copy(),
                       full_load_torque=np.maximum(wot, 0.0), test_speed=speed_rpm * RPM,
                       test_torque=torque, test_fuel_rate=fuel)


@dataclasses.dataclass(frozen=True)
class MotorTable:
    speed: np.ndarray  # (n,) rad/s
    torque: np.ndarray  # (m,) N*m
    efficiency: np.ndarray  # (n, m)


def build_motor_table(raw: dict, *, torque_scale, speed_scale) -> MotorTable:
    return MotorTable(speed=np.asarray(raw["speed_rpm"], float) * speed_scale * RPM,
                      torque=np.asarray(raw["torque_nm"], float) * torque_scale,
                      efficiency=np.asarray(raw["efficiency"], float))


@dataclasses.dataclass(frozen=True)
class BatteryTable:
    soc: np.ndarray
    open_circuit_voltage: np.ndarray  # V, pack
    discharge_resistance: np.ndarray  # ohm, pack
    charge_resistance: np.ndarray  # ohm, pack


def build_battery_table(raw: dict, *, modules_in_series, module_capacity, capacity) -> BatteryTable:
    r_scale = modules_in_series * module_capacity / capacity
    return BatteryTable(soc=np.asarray(raw["soc"], float),
                        open_circuit_voltage=np.asarray(raw["voc_v"], float) * modules_in_series,
                        discharge_resistance=np.asarray(raw["r_discharge_ohm"], float) * r_scale,
                        charge_resistance=np.asarray(raw["r_charge_ohm"], float) * r_scale)
