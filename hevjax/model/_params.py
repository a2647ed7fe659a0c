"""Parameter pytrees of the vehicle model.

Every physical quantity is an array leaf (so sweeps and gradients can vary it
without recompiling); nothing here is static. Units are SI throughout:
kg, m, s, N*m, rad/s, W, J, A, V, ohm, C (coulomb). Build them with
:func:`hevjax.load_vehicle`.
"""

from __future__ import annotations

import os
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _config, _data, _maps


def _f(x):
    return jnp.asarray(np.asarray(x, dtype=np.float64), dtype=float)


class Chassis(eqx.Module):
    """Road-load and wheel parameters (thesis 1.2-1.9, Annex 1)."""

    mass: Float[Array, ""]  # kg
    wheel_radius: Float[Array, ""]  # m
    wheel_inertia: Float[Array, ""]  # kg m^2, each of 4 wheels
    drag_area: Float[Array, ""]  # m^2, A_f * c_d
    rolling_coefficient: Float[Array, ""]  # f_r1, -
    rolling_coefficient_speed: Float[Array, ""]  # f_r2, s/m
    brake_torque_limit: Float[Array, ""]  # N m at the wheels, <= 0
    air_density: Float[Array, ""]  # kg/m^3
    gravity: Float[Array, ""]  # m/s^2

    @property
    def equivalent_mass(self):
        """m_eq = m + 4 J / r^2 (thesis 1.2), kg."""
        return self.mass + 4.0 * self.wheel_inertia / self.wheel_radius**2


class Transmission(eqx.Module):
    """Gearbox, differential and motor coupling gear; shift-law thresholds (Annex 2)."""

    gear_ratios: Float[Array, " n_gears"]
    gear_efficiencies: Float[Array, " n_gears"]
    differential_ratio: Float[Array, ""]
    differential_efficiency: Float[Array, ""]
    motor_coupling_ratio: Float[Array, ""]
    motor_coupling_efficiency: Float[Array, ""]
    shift_down_speed: Float[Array, " n_gears"]  # rad/s, engine speed
    shift_up_speed: Float[Array, " n_gears"]  # rad/s, engine speed


class Engine(eqx.Module):
    """Fuel-rate map and limits. ``fuel_rate[i, j]`` is kg/s at ``speed[i]``, ``torque[j]``."""

    speed: Float[Array, " n_speed"]  # rad/s
    torque: Float[Array, " n_torque"]  # N m
    fuel_rate: Float[Array, "n_speed n_torque"]  # kg/s
    full_load_speed: Float[Array, " n_wot"]  # rad/s
    full_load_torque: Float[Array, " n_wot"]  # N m, before caps
    max_torque: Float[Array, ""]  # N m
    max_power: Float[Array, ""]  # W
    max_speed: Float[Array, ""]  # rad/s
    idle_speed: Float[Array, ""]  # rad/s
    idle_fuel_rate: Float[Array, ""]  # kg/s
    launch_speed: Float[Array, ""]  # rad/s, held while the clutch slips to pull away (>= idle_speed)


class Motor(eqx.Module):
    """Combined motor + inverter efficiency map and limits (motor shaft)."""

    speed: Float[Array, " n_speed"]  # rad/s
    torque: Float[Array, " n_torque"]  # N m, < 0 generating
    efficiency: Float[Array, "n_speed n_torque"]
    max_torque: Float[Array, ""]  # N m, >= 0
    min_torque: Float[Array, ""]  # N m, <= 0
    max_power: Float[Array, ""]  # W, >= 0
    max_speed: Float[Array, ""]  # rad/s, top of the map


class Battery(eqx.Module):
    """Pack open-circuit voltage and resistances versus SOC (thesis 1.24-1.28)."""

    soc: Float[Array, " n"]
    open_circuit_voltage: Float[Array, " n"]  # V
    discharge_resistance: Float[Array, " n"]  # ohm
    charge_resistance: Float[Array, " n"]  # ohm
    capacity: Float[Array, ""]  # C
    faradaic_efficiency: Float[Array, ""]
    soc_min: Float[Array, ""]
    soc_max: Float[Array, ""]


class TraceMissTolerance(eqx.Module):
    """How far a cycle's unmet demand may go before the cycle counts as not driven (FASTSim's
    convention and defaults, hevjax/data/SOURCES.md): missed distance / cycle distance, delay /
    cycle duration (both fractions) and the largest speed shortfall (m/s). Zeros: any unmet step
    is infeasible."""

    distance_fraction: Float[Array, ""]
    time_fraction: Float[Array, ""]
    speed: Float[Array, ""]  # m/s


class VehicleParams(eqx.Module):
    """The whole vehicle. Pass it first to every model function."""

    chassis: Chassis
    transmission: Transmission
    engine: Engine
    motor: Motor
    battery: Battery
    fuel_density: Float[Array, ""]  # kg/m^3
    fuel_lhv: Float[Array, ""]  # J/kg
    time_step: Float[Array, ""]  # s
    soc_initial: Float[Array, ""]
    soc_target: Float[Array, ""]
    trace_miss: TraceMissTolerance

    def without_motor(self) -> "VehicleParams":
        """The same vehicle with the electric path removed (pure thermal baseline)."""
        zero = jnp.zeros_like(self.motor.max_torque)
        return eqx.tree_at(lambda p: (p.motor.max_torque, p.motor.min_torque, p.motor.max_power),
                           self, (zero, zero, zero))


def params_from_spec(spec: _config.VehicleSpec) -> VehicleParams:
    """Build the parameter pytree from a validated spec (host side)."""
    c, e, m, b, t = spec.chassis, spec.engine, spec.motor, spec.battery, spec.transmission
    engine_table = _maps.build_engine_table(
        _data.read_engine_testpoints(e.map_path), torque_scale=e.torque_scale, fuel_scale=e.fuel_scale,
        idle_speed=e.idle_speed, max_speed=e.max_speed, max_torque=e.max_torque)
    motor_table = _maps.build_motor_table(_data.read_motor_map(m.map_path), torque_scale=m.torque_scale,
                                          speed_scale=m.speed_scale)
    battery_table = _maps.build_battery_table(_data.read_battery_table(b.map_path),
                                              modules_in_series=b.modules_in_series,
                                              module_capacity=b.module_capacity, capacity=b.capacity)
    # idle fuel = the map at (idle_fuel_speed, 0 N m), thesis 1.2.2
    idle_fuel = float(np.interp(e.idle_fuel_speed, engine_table.speed, engine_table.fuel_rate[:, 0]))
    _check_coverage(spec, engine_table, motor_table)
    return VehicleParams(
        chassis=Chassis(mass=_f(c.mass), wheel_radius=_f(c.wheel_radius), wheel_inertia=_f(c.wheel_inertia),
                        drag_area=_f(c.drag_area), rolling_coefficient=_f(c.rolling_coefficient),
                        rolling_coefficient_speed=_f(c.rolling_coefficient_speed),
                        brake_torque_limit=_f(c.brake_torque_limit), air_density=_f(spec.environment.air_density),
                        gravity=_f(spec.environment.gravity)),
        transmission=Transmission(gear_ratios=_f(t.gear_ratios), gear_efficiencies=_f(t.gear_efficiencies),
                                  differential_ratio=_f(t.differential_ratio),
                                  differential_efficiency=_f(t.differential_efficiency),
                                  motor_coupling_ratio=_f(t.motor_coupling_ratio),
                                  motor_coupling_efficiency=_f(t.motor_coupling_efficiency),
                                  shift_down_speed=_f(t.shift_down_speed), shift_up_speed=_f(t.shift_up_speed)),
        engine=Engine(speed=_f(engine_table.speed), torque=_f(engine_table.torque),
                      fuel_rate=_f(engine_table.fuel_rate), full_load_speed=_f(engine_table.full_load_speed),
                      full_load_torque=_f(engine_table.full_load_torque), max_torque=_f(e.max_torque),
                      max_power=_f(e.max_power), max_speed=_f(e.max_speed), idle_speed=_f(e.idle_speed),
                      idle_fuel_rate=_f(idle_fuel), launch_speed=_f(e.launch_speed)),
        motor=Motor(speed=_f(motor_table.speed), torque=_f(motor_table.torque), efficiency=_f(motor_table.efficiency),
                    max_torque=_f(m.max_torque), min_torque=_f(m.min_torque), max_power=_f(m.max_power),
                    max_speed=_f(motor_table.speed[-1])),
        battery=Battery(soc=_f(battery_table.soc), open_circuit_voltage=_f(battery_table.open_circuit_voltage),
                        discharge_resistance=_f(battery_table.discharge_resistance),
                        charge_resistance=_f(battery_table.charge_resistance), capacity=_f(b.capacity),
                        faradaic_efficiency=_f(b.faradaic_efficiency), soc_min=_f(b.soc_min), soc_max=_f(b.soc_max)),
        fuel_density=_f(spec.fuel.density), fuel_lhv=_f(spec.fuel.lhv), time_step=_f(spec.simulation.time_step),
        soc_initial=_f(b.soc_initial), soc_target=_f(b.soc_target),
        trace_miss=TraceMissTolerance(distance_fraction=_f(spec.trace_miss.distance_fraction),
                                      time_fraction=_f(spec.trace_miss.time_fraction),
                                      speed=_f(spec.trace_miss.speed)))


def _check_coverage(spec, engine_table, motor_table):
    """The maps must cover the operating range the config declares."""
    e = spec.engine
    if engine_table.speed[0] > e.idle_speed or engine_table.speed[-1] < e.max_speed:
        raise ValueError(f"engine.map: speed range {engine_table.speed[0] / _maps.RPM:.0f}-"
                         f"{engine_table.speed[-1] / _maps.RPM:.0f} rpm does not cover idle_speed_rpm to max_speed_rpm")
    top = float(motor_table.speed[-1])
    if top <= 0:
        raise ValueError(f"motor.map: top speed {top} rad/s; allowed: > 0")
    if motor_table.speed[0] > 0:
        raise ValueError(f"motor.map: lowest speed {motor_table.speed[0] / _maps.RPM:.0f} rpm; allowed: 0 rpm")


def load_vehicle(source: "str | os.PathLike | dict[str, Any] | None" = None) -> VehicleParams:
    """Load and validate a vehicle config (YAML path or dict; ``None``: the study's vehicle).

    Raises ``ValueError`` naming the key, the value and what is allowed.
    """
    return params_from_spec(_config.load_config(source))
