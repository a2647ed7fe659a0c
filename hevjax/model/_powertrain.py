"""The backward quasi-static powertrain model: the only place the physics lives.

Conventions (MODEL.md section 2; thesis 1.2):

* Step ``k`` lasts ``dt`` with constant acceleration ``a_k = (v_{k+1} - v_k) / dt``;
  the road load and every shaft speed use the mean speed ``v_k + a_k dt / 2``, so
  traction energy summed over a cycle equals the kinetic-energy change plus the
  resistive losses plus ``m g dh`` exactly.
* Torques are positive when driving the vehicle. Motor torque ``< 0`` is
  generating. Battery current and power are positive when discharging.
* At zero mean speed the vehicle is held by the brakes: no traction demand.
* Engine: ``engine_on`` with no gear engaged (neutral, or standing still) is idle:
  idle speed, zero torque, idle fuel. With a gear engaged the engine runs at
  ``max(geared speed, idle speed)`` (the clutch slips below idle), its torque is
  saturated to ``[0, T_max(omega)]`` (reported in ``engine_saturated``), and a
  running engine at zero torque while the wheels do not ask for traction is in
  fuel cut-off. ``engine_on = False`` opens the clutch: zero torque, zero fuel.
* Launch (clutch slip): while the geared speed is below ``engine.launch_speed``, a torque
  request above what the engine gives at ``max(geared, idle)`` raises the engine to the
  launch speed, where it delivers up to ``T_max(launch speed)`` through the slipping clutch
  (the torque passes, the speed does not). Fuel is taken at the engine's actual speed and
  torque; the slip power ``T_eng (omega_eng - omega_clutch) >= 0`` is dissipated
  (:attr:`StepResult.slip_power`). A step that pulls away from standstill (``v_k = 0``,
  ``T_pwt > 0``) is in first gear (:func:`shift_gears`). docs/validation.md, "Launch".
* Given the engine torque the motor takes the rest of the wheel torque; the
  brakes take only what the motor cannot absorb, or all of a braking demand when
  the battery cannot accept the regenerated power (``regen_curtailed``).
* The SOC window ``[soc_min, soc_max]`` is a physical limit: from a state inside it
  no control leaves it. A discharge that would go below it is not given (motor torque
  0, ``SOC_LOW``: the wheel torque the engine does not supply is unmet); charging by
  the engine beyond it is cut (``SOC_HIGH``: the excess engine torque goes to the
  brakes); regeneration beyond it goes to the brakes, as ``regen_curtailed``.

Core functions are written for one state and one control; batch them with
``jax.vmap`` (see :func:`evaluate_candidates`). :func:`step` is two stages:
:func:`drive_stage` (everything that does not depend on the SOC, per control) and
:func:`battery_stage` (battery current, next SOC and the SOC window, per SOC and
control), so that a grid over the SOC evaluates the drive once per control.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._interp import interp1d, interp2d
from ._params import Battery, VehicleParams


class Status:
    """Bits of :attr:`StepResult.status`; 0 means feasible."""

    DEMAND_UNMET = 1  # engine + motor at their limits cannot deliver the wheel torque
    BRAKE_LIMIT = 2  # braking beyond regeneration plus the mechanical brake limit
    BATTERY_POWER = 4  # electric power beyond the pack's limit (negative discriminant)
    SOC_LOW = 8  # the motor's discharge would leave the SOC window: the motor was cut (gives nothing)
    SOC_HIGH = 16  # the engine's charging would leave the SOC window: the generator was cut
    ENGINE_OVERSPEED = 32  # geared engine speed above the maximum
    MOTOR_OVERSPEED = 64  # motor speed above the top of its map
    NEUTRAL_TORQUE = 128  # engine torque asked while no gear is engaged

    NAMES = {1: "demand_unmet", 2: "brake_limit", 4: "battery_power", 8: "soc_low", 16: "soc_high",
             32: "engine_overspeed", 64: "motor_overspeed", 128: "neutral_torque"}

    @classmethod
    def describe(cls, code: int) -> list[str]:
        """Names of the bits set in ``code`` (host side)."""
        return [name for bit, name in cls.NAMES.items() if int(code) & bit]


class Demand(eqx.Module):
    """Exogenous input of one step: cycle sample, slope and the imposed gear.

    ``candidates``: the step's :class:`CandidateTable` when the simulator evaluated it for every
    step before the loop over time (:meth:`hevjax.AbstractController.step_table`), else ``None``.
    Derived from the other fields; no physics reads it (see :func:`candidate_table`).
    ``wheel``: ``(T_pwt N m, wheel speed rad/s)`` of the step when :func:`cycle_demand` computed
    them for every step (:func:`wheel_demand` of the other fields, bit for bit), else ``None``:
    :func:`wheel_demand` returns it instead of evaluating the road load again for every reader.
    """

    speed: Float[Array, ""]  # v_k, m/s
    acceleration: Float[Array, ""]  # a_k, m/s^2
    slope: Float[Array, ""]  # rad, > 0 uphill
    gear: Int[Array, ""]  # 0 neutral, 1..n_gears
    candidates: "CandidateTable | None" = None
    wheel: "tuple[Float[Array, ''], Float[Array, '']] | None" = None


class PowertrainState(eqx.Module):
    """Dynamic state carried from step to step."""

    soc: Float[Array, ""]
    engine_on: Bool[Array, ""]


class Control(eqx.Module):
    """One control candidate u = engine torque (thesis 2.8); ``engine_on=False`` is engine off."""

    engine_on: Bool[Array, ""]
    engine_torque: Float[Array, ""]  # N m requested at the crankshaft, >= 0


class StepResult(eqx.Module):
    """Everything one step of one candidate yields. Energies over the step, SI units."""

    fuel: Float[Array, ""]  # kg burnt over the step
    wheel_torque: Float[Array, ""]  # T_pwt demanded, N m
    wheel_speed: Float[Array, ""]  # rad/s
    engine_torque: Float[Array, ""]  # N m applied
    engine_speed: Float[Array, ""]  # rad/s (0 when off)
    clutch_speed: Float[Array, ""]  # gearbox input shaft speed, rad/s (0 in neutral; < engine speed when slipping)
    motor_torque: Float[Array, ""]  # N m, < 0 generating
    motor_speed: Float[Array, ""]  # rad/s
    brake_torque: Float[Array, ""]  # N m at the wheels, <= 0
    motor_power: Float[Array, ""]  # electric power drawn by the inverter, W (< 0 charging)
    battery_current: Float[Array, ""]  # terminal current, A (> 0 discharge)
    open_circuit_voltage: Float[Array, ""]  # V, at the step's SOC
    soc: Float[Array, ""]  # next SOC
    engine_on: Bool[Array, ""]  # next engine state
    status: Int[Array, ""]  # Status bits, 0 = feasible
    engine_saturated: Bool[Array, ""]  # requested engine torque was cut to the full-load curve
    regen_curtailed: Bool[Array, ""]  # braking demand sent to the brakes: battery could not accept it
    unmet_torque: Float[Array, ""]  # wheel torque not delivered, N m (>= 0; > 0 only with DEMAND_UNMET)

    @property
    def feasible(self) -> Bool[Array, ""]:
        return self.status == 0

    @property
    def slip_power(self) -> Float[Array, ""]:
        """Power dissipated in the slipping clutch, W (>= 0): engine torque times the speed difference
        between the engine and the gearbox input (0 with the clutch closed, in neutral or engine off)."""
        return jnp.where(self.clutch_speed > 0, self.engine_torque * (self.engine_speed - self.clutch_speed), 0.0)


def mean_speed(params: VehicleParams, demand: Demand):
    """Mean speed over the step, m/s."""
    return demand.speed + 0.5 * demand.acceleration * params.time_step


def traction_force(params: VehicleParams, speed, acceleration, slope):
    """F_traction = m_eq a + 1/2 rho A c_d v^2 + (f_r1 + f_r2 v) m g cos(theta) + m g sin(theta), N.

    ``speed`` is the mean speed of the step; rolling resistance is zero at standstill.
    """
    c = params.chassis
    aero = 0.5 * c.air_density * c.drag_area * speed**2
    rolling = jnp.where(speed > 0, (c.rolling_coefficient + c.rolling_coefficient_speed * speed)
                        * c.mass * c.gravity * jnp.cos(slope), 0.0)
    return c.equivalent_mass * acceleration + aero + rolling + c.mass * c.gravity * jnp.sin(slope)


def wheel_demand(params: VehicleParams, demand: Demand):
    """Wheel torque T_pwt (N m) and wheel speed (rad/s) of the step (thesis 1.9, 1.14): ``demand.wheel``
    when the demand carries it (:func:`cycle_demand`), else computed."""
    if demand.wheel is not None:
        return demand.wheel
    return _wheel_demand(params, demand)


def _wheel_demand(params: VehicleParams, demand: Demand):
    v = mean_speed(params, demand)
    force = traction_force(params, v, demand.acceleration, demand.slope)
    torque = jnp.where(v > 0, force * params.chassis.wheel_radius, 0.0)
    return torque, v / params.chassis.wheel_radius


def engine_max_torque(params: VehicleParams, speed):
    """Full-load torque at engine speed ``speed`` (rad/s): curve capped by max torque and power."""
    e = params.engine
    curve = interp1d(speed, e.full_load_speed, e.full_load_torque)
    power_cap = e.max_power / jnp.maximum(speed, 1e-6)
    return jnp.clip(jnp.minimum(jnp.minimum(curve, e.max_torque), power_cap), 0.0, None)


def engine_optimal_torque(params: VehicleParams, speed, n: int = 64):
    """Torque of minimum BSFC at engine ``speed`` (the optimal operating line), N m.

    Searched on ``n`` (static) torques between 0 and the full-load torque.
    """
    levels = jnp.linspace(1.0 / n, 1.0, n) * engine_max_torque(params, speed)
    bsfc = engine_fuel_rate(params, speed, levels) / (levels * jnp.maximum(speed, 1e-6))
    return levels[jnp.argmin(bsfc)]


def engine_fuel_rate(params: VehicleParams, speed, torque):
    """Fuel rate of a running engine from the map, kg/s (no idle or cut-off logic)."""
    e = params.engine
    return interp2d(speed, torque, e.speed, e.torque, e.fuel_rate)


def motor_torque_limits(params: VehicleParams, speed):
    """(min, max) motor torque at motor speed ``speed`` (rad/s): torque and power limits."""
    m = params.motor
    safe = jnp.where(speed > 0, speed, 1.0)
    power_cap = jnp.where(speed > 0, m.max_power / safe, jnp.inf)
    return jnp.maximum(m.min_torque, -power_cap), jnp.minimum(m.max_torque, power_cap)


def motor_electric_power(params: VehicleParams, speed, torque):
    """Inverter DC power (W, > 0 drawn) for shaft ``torque`` at ``speed`` (thesis 1.22-1.23)."""
    m = params.motor
    eta = interp2d(speed, torque, m.speed, m.torque, m.efficiency)
    mech = torque * speed
    return jnp.where(torque > 0, mech / eta, jnp.where(torque < 0, mech * eta, 0.0))


def open_circuit_voltage(battery: Battery, soc):
    return interp1d(soc, battery.soc, battery.open_circuit_voltage)


def battery_current(battery: Battery, soc, power):
    """Terminal current (A, > 0 discharge) for electric power ``power`` (W) (thesis 1.26).

    I = (V_oc - sqrt(V_oc^2 - 4 P R)) / (2 R), written as 2 P / (V_oc + sqrt(.)) for
    accuracy at small P. R is the discharge resistance for P > 0, the charge
    resistance otherwise. Returns ``(current, feasible)``: ``feasible`` is False
    where the discriminant is negative (power beyond the pack's limit); the
    current there is the one at the limit, never the square root of ``|.|``.
    """
    return _terminal_current(*_battery_curves(battery, soc), power)


def _battery_curves(battery: Battery, soc):
    """``(V_oc, R_discharge, R_charge)`` at ``soc`` (any shape): the three :func:`interp1d` of the pack's
    curves, with one search of the SOC axis for the three."""
    curves = jnp.stack([battery.open_circuit_voltage, battery.discharge_resistance, battery.charge_resistance], -1)
    at = jnp.vectorize(lambda x: interp1d(x, battery.soc, curves), signature="()->(k)")(soc)
    return at[..., 0], at[..., 1], at[..., 2]


def _terminal_current(voc, r_discharge, r_charge, power):
    """:func:`battery_current` from the pack's curves at the SOC."""
    r = jnp.where(power > 0, r_discharge, r_charge)
    disc = voc**2 - 4.0 * power * r
    feasible = disc >= 0
    root = jnp.sqrt(jnp.where(feasible, disc, 0.0))
    return 2.0 * power / (voc + root), feasible


def soc_derivative_current(battery: Battery, current):
    """Current that changes the charge (thesis 1.27): charging current times faradaic efficiency."""
    return jnp.where(current < 0, current * battery.faradaic_efficiency, current)


def gear_ratio(params: VehicleParams, gear):
    """``(ratio, efficiency)`` from the crankshaft to the wheels in ``gear`` (1..n; neutral, 0, reads
    gear 1's): the gear's times the differential's, dimensionless."""
    t = params.transmission
    gi = jnp.clip(gear - 1, 0, t.gear_ratios.shape[0] - 1)
    return t.gear_ratios[gi] * t.differential_ratio, t.gear_efficiencies[gi] * t.differential_efficiency


def engine_speed(params: VehicleParams, wheel_speed, gear):
    """Speed of a running engine (rad/s) at ``wheel_speed`` (rad/s) in ``gear``: through the gear and
    the differential, idle speed at least."""
    t = params.transmission
    gi = jnp.clip(gear - 1, 0, t.gear_ratios.shape[0] - 1)
    # the gear's ratio, then the differential's (not gear_ratio's product): the same rounding as the rules read
    return jnp.maximum(wheel_speed * t.gear_ratios[gi] * t.differential_ratio, params.engine.idle_speed)


def _launch_speeds(params: VehicleParams, geared_speed):
    """``(speed, T_max, T_max at the launch speed, launch possible)`` of a running engine whose gearbox
    input turns at ``geared_speed`` (rad/s): the speed is ``max(geared, idle)``; below the launch speed
    the clutch may slip with the engine at ``engine.launch_speed`` instead (where that gives more torque)."""
    e = params.engine
    speed = jnp.maximum(geared_speed, e.idle_speed)
    t_max = engine_max_torque(params, speed)
    t_launch = engine_max_torque(params, e.launch_speed)
    return speed, t_max, t_launch, (geared_speed < e.launch_speed) & (t_launch > t_max)


def _fuel_at(params: VehicleParams, launching, low_speed, torque):
    """Fuel rate at ``torque`` and the launch speed where ``launching``, else ``low_speed``: each map read
    at a speed that is the same for every candidate of a step, so XLA finds its speed weights once per step."""
    return jnp.where(launching, engine_fuel_rate(params, params.engine.launch_speed, torque),
                     engine_fuel_rate(params, low_speed, torque))


def engine_torque_limit(params: VehicleParams, wheel_speed, gear):
    """The most crankshaft torque the engine can give at ``wheel_speed`` (rad/s) in ``gear`` (N m):
    ``T_max`` at :func:`engine_speed`, or at the launch speed where the clutch may slip there."""
    ratio, _ = gear_ratio(params, gear)
    _, t_max, t_launch, launch = _launch_speeds(params, wheel_speed * ratio)
    return jnp.where(launch, t_launch, t_max)


def model_gear(params: VehicleParams, speed, acceleration):
    """Memoryless gear at ``speed`` (m/s) and ``acceleration`` (m/s^2), as the SDP model drives it:
    the lowest gear below its up-shift speed when accelerating, else the highest above its
    down-shift speed; int32, 0 = neutral (standstill, not pulling away)."""
    t = params.transmission
    n = t.gear_ratios.shape[0]
    w = speed / params.chassis.wheel_radius * t.gear_ratios * t.differential_ratio   # per gear, rad/s
    g = jnp.arange(1, n + 1)
    below_up = (w <= t.shift_up_speed) | (g == n)
    above_down = (w >= t.shift_down_speed) | (g == 1)
    lowest = jnp.min(jnp.where(below_up, g, n))
    highest = jnp.max(jnp.where(above_down, g, 1))
    gear = jnp.where(acceleration > 0, lowest, highest)
    return jnp.where(speed > 0, gear, jnp.where(acceleration > 0, 1, 0)).astype(jnp.int32)


def trace_miss_step(params: VehicleParams, demand: Demand, r: StepResult) -> dict:
    """How far step ``r`` falls behind the trace when its demand is unmet: ``speed`` (m/s, the speed
    lost over the step: unmet force / m_eq x dt), ``distance`` (m, half of it times dt), ``delay`` (s,
    that distance at the trace's speed at the step's end, at most dt) and ``energy`` (J, unmet torque
    x wheel speed x dt). A backward model re-joins the trace at the next step, so these are per step;
    FASTSim's tolerances on them decide whether a cycle counts as driven (docs/validation.md)."""
    dt = params.time_step
    c = params.chassis
    speed = r.unmet_torque / c.wheel_radius / c.equivalent_mass * dt
    distance = 0.5 * speed * dt
    v_end = demand.speed + demand.acceleration * dt
    delay = jnp.where(v_end > 0, jnp.minimum(distance / jnp.where(v_end > 0, v_end, 1.0), dt),
                      jnp.where(distance > 0, dt, 0.0))
    return dict(speed=speed, distance=distance, delay=delay, energy=r.unmet_torque * r.wheel_speed * dt)


def grid_demand(params: VehicleParams, speed, acceleration) -> Demand:
    """The :class:`Demand` of a driver state ``(v, a)`` on a flat road: ``a >= -v/dt``, :func:`model_gear`."""
    a = jnp.maximum(acceleration, -speed / params.time_step)
    return Demand(speed=speed, acceleration=a, slope=jnp.zeros_like(speed), gear=model_gear(params, speed, a))


def engine_torque_for_demand(params: VehicleParams, demand: Demand):
    """Crankshaft torque that alone meets a positive wheel demand in the step's gear (N m, >= 0)."""
    torque, _ = wheel_demand(params, demand)
    ratio, eff = gear_ratio(params, demand.gear)
    return jnp.where((demand.gear > 0) & (torque > 0), torque / (ratio * eff), 0.0)


class DrivePoint(eqx.Module):
    """The SOC-independent part of one step of one control candidate (:func:`drive_stage`).

    Everything :func:`battery_stage` needs to finish the step at any SOC: the quantities
    of the step with the motor as requested and, where the SOC window may cut the motor,
    the wheel-side result with the motor cut, so that the per-SOC stage only selects.
    Energies over the step, SI units.
    """

    fuel: Float[Array, ""]  # kg burnt over the step
    wheel_torque: Float[Array, ""]  # T_pwt demanded, N m
    wheel_speed: Float[Array, ""]  # rad/s
    engine_torque: Float[Array, ""]  # N m applied
    engine_speed: Float[Array, ""]  # rad/s (0 when off)
    clutch_speed: Float[Array, ""]  # gearbox input shaft speed, rad/s (0 in neutral; < engine speed when slipping)
    engine_on: Bool[Array, ""]  # next engine state
    engine_saturated: Bool[Array, ""]  # requested engine torque was cut to the full-load curve
    motor_speed: Float[Array, ""]  # rad/s
    motor_torque: Float[Array, ""]  # N m asked of the motor, clipped to its limits (< 0 generating), before any SOC cut
    motor_power: Float[Array, ""]  # inverter DC power for motor_torque, W (< 0 charging), before any SOC cut
    regenerating: Bool[Array, ""]  # the wheels brake and the motor generates: curtailed if the pack cannot take it
    engine_charging: Bool[Array, ""]  # the wheels do not brake and the motor generates: cut beyond the SOC window
    discharging: Bool[Array, ""]  # motor_power > 0: cut below the SOC window
    brake_torque: Float[Array, ""]  # N m at the wheels (<= 0) with the motor as asked
    brake_torque_cut: Float[Array, ""]  # N m at the wheels (<= 0) with the motor cut (0 N m)
    unmet_torque: Float[Array, ""]  # wheel torque not delivered (N m, >= 0) with the motor as asked
    unmet_torque_cut: Float[Array, ""]  # wheel torque not delivered (N m, >= 0) with the motor cut
    status: Int[Array, ""]  # int32 bits DEMAND_UNMET, BRAKE_LIMIT, *_OVERSPEED, NEUTRAL_TORQUE, motor as asked
    status_cut: Int[Array, ""]  # the same bits with the motor cut


def drive_stage(params: VehicleParams, control: Control, demand: Demand) -> DrivePoint:
    """The part of :func:`step` that does not depend on the SOC, for one control and one demand.

    Wheel demand, engine path and fuel, the motor torque that takes the rest of the wheel
    torque (clipped to the motor's limits) and its electric power, and the wheel-side
    result (brakes, unmet torque, Status bits) both with the motor as asked and with the
    motor cut by the SOC window. ``step(params, state, control, demand)`` is
    ``battery_stage(params, state.soc, drive_stage(params, control, demand))``; evaluate
    this once per control and :func:`battery_stage` per (SOC, control).
    """
    tr, en, mo = params.transmission, params.engine, params.motor
    dt = params.time_step
    wheel_torque, wheel_speed = wheel_demand(params, demand)
    moving = wheel_speed > 0

    # engine path (thesis 1.17-1.19): power always flows engine -> wheels
    engine_ratio, engine_eff = gear_ratio(params, demand.gear)
    engaged = (demand.gear > 0) & moving
    on = control.engine_on
    running = on & engaged
    idle = on & ~engaged
    geared_speed = wheel_speed * engine_ratio
    # the speed of a running engine, and what depends on it alone, are the same for every control
    # (computed from it, not from engine_speed, they stay per step under a vmap over controls)
    low_speed, t_max_low, t_max_launch, launch_possible = _launch_speeds(params, geared_speed)
    requested = control.engine_torque
    # the clutch slips at the launch speed when the torque asked is beyond the engine at low_speed
    launching = launch_possible & (requested > t_max_low)
    running_speed = jnp.where(launching, en.launch_speed, low_speed)
    t_max = jnp.where(launching, t_max_launch, t_max_low)  # read only where the engine runs
    engine_speed = jnp.where(running, running_speed, jnp.where(idle, en.idle_speed, 0.0))
    engine_torque = jnp.where(running, jnp.clip(requested, 0.0, t_max), 0.0)
    saturated = running & (requested > t_max)
    cutoff = (engine_torque <= 0) & (wheel_torque <= 0)
    fuel_rate = jnp.where(idle, en.idle_fuel_rate,
                          jnp.where(running & ~cutoff, _fuel_at(params, launching, low_speed, engine_torque), 0.0))

    # motor path: the rest of the wheel torque, brakes for what the motor cannot absorb
    motor_ratio = tr.motor_coupling_ratio * tr.differential_ratio
    motor_eff = tr.motor_coupling_efficiency * tr.differential_efficiency
    motor_speed = wheel_speed * motor_ratio
    rest = wheel_torque - engine_torque * engine_ratio * engine_eff
    needed = jnp.where(rest >= 0, rest / (motor_ratio * motor_eff), rest * motor_eff / motor_ratio)
    t_min_m, t_max_m = motor_torque_limits(params, motor_speed)
    motor_torque = jnp.clip(needed, t_min_m, t_max_m)
    motor_power = motor_electric_power(params, motor_speed, motor_torque)
    generating = motor_torque < 0

    S = Status
    fixed = (jnp.where(running & (geared_speed > en.max_speed), S.ENGINE_OVERSPEED, 0)
             | jnp.where(motor_speed > mo.max_speed, S.MOTOR_OVERSPEED, 0)
             | jnp.where(idle & (requested > 0), S.NEUTRAL_TORQUE, 0))

    def wheel_side(torque):
        """(brake torque, unmet torque, Status bits) with the motor giving ``torque``."""
        motor_at_wheel = jnp.where(torque >= 0, torque * motor_ratio * motor_eff, torque * motor_ratio / motor_eff)
        shortfall = rest - motor_at_wheel
        unmet = shortfall > 1e-6 * jnp.maximum(1.0, jnp.abs(wheel_torque))
        brake = jnp.minimum(shortfall, 0.0)
        status = (jnp.where(unmet, S.DEMAND_UNMET, 0)
                  | jnp.where(brake < params.chassis.brake_torque_limit, S.BRAKE_LIMIT, 0) | fixed)
        return brake, jnp.where(unmet, shortfall, 0.0), status.astype(jnp.int32)

    brake, unmet_torque, status = wheel_side(motor_torque)
    brake_cut, unmet_torque_cut, status_cut = wheel_side(jnp.zeros_like(motor_torque))
    return DrivePoint(fuel=fuel_rate * dt, wheel_torque=wheel_torque, wheel_speed=wheel_speed,
                      engine_torque=engine_torque, engine_speed=engine_speed,
                      clutch_speed=jnp.where(running, geared_speed, 0.0), engine_on=on, engine_saturated=saturated,
                      motor_speed=motor_speed, motor_torque=motor_torque, motor_power=motor_power,
                      regenerating=(wheel_torque < 0) & generating, engine_charging=(wheel_torque >= 0) & generating,
                      discharging=motor_power > 0, brake_torque=brake, brake_torque_cut=brake_cut,
                      unmet_torque=unmet_torque, unmet_torque_cut=unmet_torque_cut, status=status,
                      status_cut=status_cut)


def battery_stage(params: VehicleParams, soc, point: DrivePoint) -> StepResult:
    """The SOC-dependent rest of :func:`step`: battery current, next SOC and the SOC window.

    ``soc`` is the SOC at the start of the step, ``point`` the :func:`drive_stage` of the
    control. The SOC window is a physical limit of the pack (thesis 1.24-1.28): braking the
    battery cannot take goes to the brakes (``regen_curtailed``), charging by the engine
    beyond the window cuts the generator (``SOC_HIGH``, the excess to the brakes), a
    discharge below it cuts the motor (``SOC_LOW``, the rest unmet unless the engine meets it).
    Per (SOC, control) this is the battery current and a few selects.

    Under ``jit``, let the DrivePoints cross a loop or program boundary (compute them for
    every step before the ``lax.scan`` over time, say) to evaluate the drive once per
    control: within one fused program XLA (CPU) fuses their elementwise producers back
    into the per-(SOC, control) loops, ``lax.optimization_barrier`` notwithstanding.
    """
    return _battery_stage(params, soc, point)


def _battery_stage(params: VehicleParams, soc, point: DrivePoint, materialise: bool = False) -> StepResult:
    """:func:`battery_stage`; ``materialise`` (static): the battery current and the SOC-window cuts cross
    an ``optimization_barrier``, so that XLA computes them once for every consumer (the results of many
    candidates at once feed several reductions, each of whose fusions would recompute them)."""
    ba = params.battery
    voc, r_discharge, r_charge = _battery_curves(ba, soc)
    current, power_ok = _terminal_current(voc, r_discharge, r_charge, point.motor_power)
    soc_next = soc - soc_derivative_current(ba, current) * params.time_step / ba.capacity
    above = soc_next > ba.soc_max
    curtail = point.regenerating & (~power_ok | above)
    overcharge = point.engine_charging & above
    starved = point.discharging & (soc_next < ba.soc_min)
    cut = curtail | overcharge | starved
    soc_next = jnp.where(cut, soc, soc_next)
    if materialise:
        current, power_ok, soc_next, curtail, overcharge, starved, cut = jax.lax.optimization_barrier(
            (current, power_ok, soc_next, curtail, overcharge, starved, cut))

    # int32 throughout (eager ``int32 | weak int64`` crashes this jaxlib; and narrower per element)
    bit, zero = (lambda b: jnp.int32(b)), jnp.int32(0)
    status = (jnp.where(cut, point.status_cut, point.status)
              | jnp.where(power_ok | curtail, zero, bit(Status.BATTERY_POWER))
              | jnp.where(starved | (soc_next < ba.soc_min), bit(Status.SOC_LOW), zero)
              | jnp.where(overcharge | (soc_next > ba.soc_max), bit(Status.SOC_HIGH), zero))
    return StepResult(fuel=point.fuel, wheel_torque=point.wheel_torque, wheel_speed=point.wheel_speed,
                      engine_torque=point.engine_torque, engine_speed=point.engine_speed,
                      clutch_speed=point.clutch_speed, motor_torque=jnp.where(cut, 0.0, point.motor_torque),
                      motor_speed=point.motor_speed, brake_torque=jnp.where(cut, point.brake_torque_cut,
                                                                            point.brake_torque),
                      motor_power=jnp.where(cut, 0.0, point.motor_power), battery_current=jnp.where(cut, 0.0, current),
                      open_circuit_voltage=voc, soc=soc_next, engine_on=point.engine_on,
                      status=status, engine_saturated=point.engine_saturated,
                      regen_curtailed=curtail,
                      unmet_torque=jnp.where(cut, point.unmet_torque_cut, point.unmet_torque))


def step(params: VehicleParams, state: PowertrainState, control: Control, demand: Demand) -> StepResult:
    """One step of the powertrain for one state and one control candidate.

    All inputs are scalars (0-d arrays); ``jax.vmap`` over any of them batches.
    Argument order ``(params, state, control, exogenous)`` as everywhere in hevjax.
    It is :func:`battery_stage` (the SOC-dependent part) of :func:`drive_stage` (the rest):
    batch ``drive_stage`` over controls and ``battery_stage`` over (SOC, control) to
    evaluate the SOC-independent physics once per control.
    """
    return battery_stage(params, state.soc, drive_stage(params, control, demand))


def evaluate_candidates(params: VehicleParams, state: PowertrainState, controls: Control, demand: Demand) -> StepResult:
    """:func:`step` for a batch of candidates ``controls`` (leading axis) at one state."""
    return jax.vmap(step, in_axes=(None, None, 0, None))(params, state, controls, demand)


def engine_candidates(params: VehicleParams, demand: Demand, n: int) -> Control:
    """The control candidates of every optimising strategy at one step.

    Index 0: engine off; 1..n: engine on at ``n`` torques evenly spaced on ``[0, T_max]``
    (:func:`engine_torque_limit`: at the launch speed where the clutch may slip; index ``n`` is
    full torque); ``n + 1``: engine on at exactly
    the torque that meets the wheel demand with the engine alone
    (:func:`engine_torque_for_demand`, capped at ``T_max``; 0 N m when the wheels brake).
    ``n`` is static. Returns a :class:`Control` with leading axis ``n + 2``.
    """
    _, wheel_speed = wheel_demand(params, demand)
    t_max = engine_torque_limit(params, wheel_speed, demand.gear)
    levels = jnp.linspace(0.0, 1.0, n) * t_max
    exact = jnp.minimum(engine_torque_for_demand(params, demand), t_max).astype(levels.dtype)
    return Control(engine_on=jnp.concatenate([jnp.zeros(1, bool), jnp.ones(n + 1, bool)]),
                   engine_torque=jnp.concatenate([jnp.zeros(1, levels.dtype), levels, exact[None]]))


# DrivePoint fields that do not depend on the control: a CandidateTable stores them once per step
_PER_STEP = ("wheel_torque", "wheel_speed", "motor_speed")
_NARROW = ("status", "status_cut")  # Status bits of the drive stage: all below 256, stored as uint8


def _point_axes(batched):
    """``vmap`` axes of a :class:`CandidateTable`'s point: ``batched`` for the per-candidate fields."""
    return DrivePoint(**{f.name: None if f.name in _PER_STEP else batched for f in dataclasses.fields(DrivePoint)})


def _candidate(point: DrivePoint, i) -> DrivePoint:
    """Candidate ``i``'s :class:`DrivePoint` from a point with the axes of :func:`_point_axes`."""
    return jax.tree_util.tree_map(lambda ax, a: a if ax is None else a[i], _point_axes(True), point,
                                  is_leaf=lambda ax: ax is None)


class CandidateTable(eqx.Module):
    """The SOC-independent part of one step for every candidate of :func:`engine_candidates`.

    ``controls``: the candidates (leading axis ``n_torques + 2``); ``point``: their
    :func:`drive_stage` (the wheel torque and speed and the motor speed, the same for every
    candidate, stored once; the Status bits as uint8); ``impossible``: the full-torque candidate
    leaves the demand unmet (:func:`hevjax._control.demand_impossible`). With it, a candidate's
    step at any SOC is :func:`battery_stage` alone (:meth:`results`): the simulator evaluates the
    table for blocks of steps before the loop over time, vectorised over steps and candidates, and
    the loop only finishes the step of each candidate at the SOC it reached (see
    :func:`battery_stage` on why the table must cross a loop boundary to be evaluated once).
    """

    controls: Control
    point: DrivePoint
    impossible: Bool[Array, ""]
    n_torques: int = eqx.field(static=True)

    @classmethod
    def build(cls, params: VehicleParams, demand: Demand, n_torques: int) -> "CandidateTable":
        """The table of one step (``n_torques`` static), whatever ``demand.candidates`` holds."""
        controls = engine_candidates(params, demand, n_torques)
        point = jax.vmap(drive_stage, in_axes=(None, 0, None), out_axes=_point_axes(0))(params, controls, demand)
        impossible = (battery_stage(params, params.soc_target, _candidate(point, n_torques)).status & Status.DEMAND_UNMET) != 0
        point = eqx.tree_at(lambda p: [getattr(p, k) for k in _NARROW], point,
                            [getattr(point, k).astype(jnp.uint8) for k in _NARROW])
        return cls(controls=controls, point=point, impossible=impossible, n_torques=n_torques)

    def drive_points(self) -> DrivePoint:
        """The candidates' :class:`DrivePoint` as :func:`drive_stage` gives it (per-candidate
        fields with the leading candidate axis, the per-step ones scalar)."""
        return eqx.tree_at(lambda p: [getattr(p, k) for k in _NARROW], self.point,
                           [getattr(self.point, k).astype(jnp.int32) for k in _NARROW])

    def results(self, params: VehicleParams, soc) -> StepResult:
        """:func:`step` of every candidate from SOC ``soc``: :func:`evaluate_candidates` at a state of that
        SOC (leading candidate axis), from the stored drive stage."""
        return jax.vmap(lambda p: _battery_stage(params, soc, p, materialise=True), in_axes=(_point_axes(0),))(
            self.drive_points())

    def result(self, params: VehicleParams, soc, i) -> StepResult:
        """:func:`step` of candidate ``i`` (static or traced) from SOC ``soc``."""
        return battery_stage(params, soc, _candidate(self.drive_points(), i))


def candidate_table(params: VehicleParams, demand: Demand, n_torques: int) -> CandidateTable:
    """The :class:`CandidateTable` of the step: ``demand.candidates`` when it holds the table of
    ``n_torques`` (static) grid torques (precomputed by the simulator), else built here."""
    table = demand.candidates
    if isinstance(table, CandidateTable) and table.n_torques == n_torques:
        return table
    return CandidateTable.build(params, demand, n_torques)


def candidate_count(n: int) -> int:
    """Number of candidates :func:`engine_candidates` returns for ``n`` grid torques (static)."""
    return n + 2


def full_torque_candidates(n: int) -> Bool[Array, " n_candidates"]:
    """Mask of the full-torque candidate (index ``n``) among :func:`engine_candidates`'s."""
    return jnp.arange(candidate_count(n)) == n


def shift_gears(params: VehicleParams, speed: Float[Array, " n_samples"], wheel_torque: Float[Array, " n_steps"]):
    """Annex 2 gear shift law over one cycle (``lax.scan``), with first gear for a launch; the same for
    every strategy.

    ``speed``: cycle samples v_0..v_N (m/s); ``wheel_torque``: T_pwt of steps 0..N-1.
    Returns the gear of each step (int32, 0 = neutral).
    Rule on the previous gear g (engine speed at v_{k-1} in gear g, zero in neutral):
    T_pwt > 0 and (g = 0 or v_k = 0) -> 1; above the up-shift speed and g < n -> g + 1; below the
    down-shift speed and g > 1 -> g - 1; v_k = 0 -> 0; else keep. Annex 2 reads ``g = 0`` alone in
    the first rule, so a car that stops in gear and pulls away at the next sample was left in
    neutral at the pull-away step (``v_k = 0`` in the fourth rule); the launch reads ``v_k = 0`` too.
    Step 0 is in neutral, or in first gear when it pulls away from standstill.
    """
    t = params.transmission
    n_gears = t.gear_ratios.shape[0]

    def body(g_prev, x):
        v_prev, v_now, torque = x
        gi = jnp.maximum(g_prev, 1) - 1
        w_eng = jnp.where(g_prev != 0, v_prev / params.chassis.wheel_radius * t.gear_ratios[gi]
                          * t.differential_ratio, 0.0)
        g = jnp.where((torque > 0) & ((g_prev == 0) | (v_now == 0)), 1,
             jnp.where((w_eng > t.shift_up_speed[gi]) & (g_prev < n_gears), g_prev + 1,
              jnp.where((w_eng < t.shift_down_speed[gi]) & (g_prev > 1), g_prev - 1,
               jnp.where(v_now == 0, 0, g_prev))))
        g = g.astype(jnp.int32)
        return g, g

    n_steps = wheel_torque.shape[0]
    g0 = jnp.where((wheel_torque[0] > 0) & (speed[0] == 0), 1, 0).astype(jnp.int32)
    xs = (speed[: n_steps - 1], speed[1:n_steps], wheel_torque[1:])
    _, gears = jax.lax.scan(body, g0, xs)
    return jnp.concatenate([g0[None], gears])


def cycle_demand(params: VehicleParams, speed: Float[Array, " n_samples"], slope: Float[Array, " n_samples"]) -> Demand:
    """Per-step :class:`Demand` of a cycle sampled every ``time_step`` (speeds v_0..v_N, slope per sample).

    Step k uses slope[k]. Returns a Demand with leading axis N = n_samples - 1.
    """
    acceleration = (speed[1:] - speed[:-1]) / params.time_step
    demand = Demand(speed=speed[:-1], acceleration=acceleration, slope=slope[:-1],
                    gear=jnp.zeros(speed.shape[0] - 1, jnp.int32))
    torque, wheel_speed = jax.vmap(_wheel_demand, in_axes=(None, 0))(params, demand)
    # the road load once per step: read from here, it is not evaluated again in every fusion that uses it
    return Demand(speed=demand.speed, acceleration=acceleration, slope=demand.slope,
                  gear=shift_gears(params, speed, torque), wheel=(torque, wheel_speed))
