"""The study's figures (MODEL.md sections 6 and 8; thesis 3.1-3.17 and 4.1).

Per-step quantities that the simulator accumulates inside its scan
(:func:`pathway_energies`), and host-side reductions of summaries and
trajectories.

Pathway efficiency analysis (thesis 3.2-3.17). Per step, with fuel energy
``E_fuel = m_fuel * LHV`` and the engine's power at the gearbox output
``P_go = T_eng w_eng * eta_clutch * eta_gear`` (``eta_clutch`` = gearbox-input /
engine speed, below 1 only while the clutch slips):

* energy split ``ES`` (3.9): the share of ``P_go`` that does not go to the motor.
  The motor takes engine power when it generates while the wheels ask for
  traction (``T_pwt >= 0``); under braking its energy is attributed to
  regeneration, which the thesis's analysis neglects.
* direct pathway (3.2): input ``E_fuel * ES``, efficiency
  ``eta_engine * eta_clutch * eta_gear * eta_diff``. Fuel burnt with no engine
  output (idle, zero torque) is direct-pathway input with zero efficiency, so
  the direct and indirect inputs add up to the fuel energy.
* indirect pathway, recharge leg (3.3): input ``E_fuel * (1 - ES)``, efficiency
  ``eta_engine * eta_clutch * eta_gear * eta_coupling * eta_motor`` (fuel to DC).
* indirect pathway, discharge leg (3.4): input the chemical energy
  ``V_oc I dt`` drawn from the battery while it discharges, efficiency
  ``eta_battery * eta_motor * eta_coupling * eta_diff``, with
  ``eta_battery = 1 - R I / V_oc``.
* averages (3.12-3.17): ``eta_avg = 1 - E_lost / E_input`` per pathway. The
  thesis's (3.5) gives the indirect pathway one efficiency per step but no
  input for discharge steps, where no fuel is burnt; hevjax chains the two
  legs, ``eta_indirect = eta_recharge * eta_discharge`` (fuel -> battery ->
  wheels), and ``Z_direct = E_direct / (E_direct + E_recharge)`` (3.16),
  ``eta_powertrain = eta_direct Z + eta_indirect (1 - Z)`` (3.17).

Dwell time (thesis 4.1): the time between two consecutive engine events (state
changes); the engine starts off, so the first start is an event, and the
periods before the first and after the last event are not dwell times.

SOC correction (thesis 3.1): an on-line strategy ends away from its target SOC.
The cycle is run again from other initial SOCs; fuel is fitted linearly
against the SOC deviation ``x_N - x_0`` over those runs (least squares) and read
at zero deviation (:func:`soc_corrected_fuel`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._params import VehicleParams
from ._powertrain import Demand, StepResult

DWELL_BIN_EDGES_S = (0.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, float("inf"))
SHORT_DWELL_S = 20.0

PATHWAY_KEYS = ("direct_in", "direct_lost", "recharge_in", "recharge_lost", "discharge_in", "discharge_lost")


def _safe_div(a, b):
    ok = b > 0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


def pathway_energies(params: VehicleParams, demand: Demand, r: StepResult) -> dict:
    """Inputs and losses of the direct and indirect pathways over one step, J."""
    tr = params.transmission
    dt = params.time_step
    gi = jnp.clip(demand.gear - 1, 0, tr.gear_ratios.shape[0] - 1)
    eta_gear = tr.gear_efficiencies[gi]
    eta_diff = tr.differential_efficiency
    eta_coupling = tr.motor_coupling_efficiency
    e_fuel = r.fuel * params.fuel_lhv
    p_engine = r.engine_torque * r.engine_speed
    eta_clutch = _safe_div(r.clutch_speed, r.engine_speed)
    eta_engine = _safe_div(p_engine * dt, e_fuel)
    p_go = p_engine * eta_clutch * eta_gear
    p_mech = r.motor_torque * r.motor_speed
    generating = (p_mech < 0) & (r.wheel_torque >= 0)
    to_motor = jnp.where(generating, jnp.minimum(-p_mech / eta_coupling, p_go), 0.0)
    split = jnp.where(p_go > 0, 1.0 - _safe_div(to_motor, p_go), 1.0)
    eta_motor_gen = _safe_div(-r.motor_power, -p_mech)
    eta_direct = eta_engine * eta_clutch * eta_gear * eta_diff
    eta_recharge = eta_engine * eta_clutch * eta_gear * eta_coupling * eta_motor_gen
    direct_in = e_fuel * split
    recharge_in = e_fuel * (1.0 - split)
    discharging = (r.motor_power > 0) & (r.battery_current > 0)
    chemical = jnp.where(discharging, r.open_circuit_voltage * r.battery_current * dt, 0.0)
    eta_battery = _safe_div(r.motor_power * dt, chemical)
    eta_motor = _safe_div(p_mech, r.motor_power)
    eta_discharge = eta_battery * eta_motor * eta_coupling * eta_diff
    return dict(direct_in=direct_in, direct_lost=(1.0 - eta_direct) * direct_in,
                recharge_in=recharge_in, recharge_lost=(1.0 - eta_recharge) * recharge_in,
                discharge_in=chemical, discharge_lost=(1.0 - eta_discharge) * chemical)


def pathway_efficiencies(energies: dict) -> dict:
    """Thesis 3.14-3.17 from summed pathway energies (arrays of any shape; NaN where undefined)."""
    e = {k: np.asarray(v, float) for k, v in energies.items()}

    def avg(lost, inp):
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(inp > 0, 1.0 - lost / np.where(inp > 0, inp, 1.0), np.nan)

    direct = avg(e["direct_lost"], e["direct_in"])
    recharge = avg(e["recharge_lost"], e["recharge_in"])
    discharge = avg(e["discharge_lost"], e["discharge_in"])
    total = e["direct_in"] + e["recharge_in"]
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(total > 0, e["direct_in"] / np.where(total > 0, total, 1.0), np.nan)
    indirect = recharge * discharge
    powertrain = np.where(z < 1, direct * z + np.nan_to_num(indirect) * (1 - z), direct)
    return dict(eta_direct=direct, eta_indirect=indirect, eta_recharge=recharge, eta_discharge=discharge,
                z_direct=z, eta_powertrain=powertrain)


def dwell_bin(dwell_s):
    """Index of the histogram bin of ``DWELL_BIN_EDGES_S`` holding ``dwell_s``."""
    edges = jnp.asarray(DWELL_BIN_EDGES_S[1:-1])
    return jnp.searchsorted(edges, dwell_s, side="right")


def dwell_times(engine_on, mask=None, time_step: float = 1.0) -> np.ndarray:
    """All dwell times (s) of one engine-state trace (host side); the engine starts off."""
    on = np.asarray(engine_on, bool)
    if mask is not None:
        on = on[np.asarray(mask, bool)]
    prev = np.concatenate([[False], on[:-1]])
    events = np.flatnonzero(on != prev)
    return np.diff(events) * time_step


def soc_corrected_fuel(fuel, delta_soc, tol: float = 1e-9):
    """Fuel at zero SOC deviation from runs ``(runs, ...)`` of fuel and ``x_N - x_0``.

    Least-squares line through the runs of each cycle, evaluated at 0; where the
    deviation does not vary across runs (e.g. pure thermal) the mean fuel.
    """
    f = np.asarray(fuel, float)
    d = np.asarray(delta_soc, float)
    dm = d.mean(axis=0)
    fm = f.mean(axis=0)
    var = ((d - dm) ** 2).sum(axis=0)
    cov = ((d - dm) * (f - fm)).sum(axis=0)
    ok = var > tol**2
    slope = np.where(ok, cov / np.where(ok, var, 1.0), 0.0)
    return fm - slope * dm


def engine_operating_points(solution, time_step: float = 1.0):
    """(speed rad/s, torque N m) of every step with the engine delivering torque (needs a trajectory)."""
    if solution.trajectory is None:
        raise ValueError("engine_operating_points: run simulate(..., trajectory=True)")
    t = solution.trajectory
    keep = np.asarray(solution.mask) & (np.asarray(t.engine_torque) > 0)
    return np.asarray(t.engine_speed)[keep], np.asarray(t.engine_torque)[keep]


def trace_miss(params: VehicleParams, unmet_s, distance_m, duration_s, unmet_distance_m, unmet_delay_s,
               speed_deficit_mps) -> dict:
    """The trace-miss figures of one cycle (host side, plain floats) against the vehicle's
    tolerances (:class:`hevjax.TraceMissTolerance`; FASTSim's convention, docs/validation.md):
    ``distance_fraction`` (missed distance / cycle distance), ``time_fraction`` (delay / duration),
    ``speed_mps`` (the largest speed shortfall) and ``within_tolerance`` (all three within, or no
    unmet step at all)."""
    tol = params.trace_miss
    distance_fraction = unmet_distance_m / distance_m if distance_m > 0 else (0.0 if unmet_distance_m == 0 else np.inf)
    time_fraction = unmet_delay_s / duration_s if duration_s > 0 else 0.0
    within = unmet_s == 0 or (distance_fraction <= float(tol.distance_fraction)
                              and time_fraction <= float(tol.time_fraction)
                              and speed_deficit_mps <= float(tol.speed))
    return dict(unmet_s=float(unmet_s), distance_m=float(unmet_distance_m), distance_fraction=float(distance_fraction),
                delay_s=float(unmet_delay_s), time_fraction=float(time_fraction), speed_mps=float(speed_deficit_mps),
                within_tolerance=bool(within))


def trace_miss_text(params: VehicleParams, miss: dict) -> str:
    """One line on a cycle's trace miss and the tolerances it is judged by."""
    tol = params.trace_miss
    return (f"demand unmet on {miss['unmet_s']:g} s: {miss['distance_m']:.3g} m behind the trace "
            f"({100 * miss['distance_fraction']:.3g} % of the distance; tolerance {100 * float(tol.distance_fraction):g} %), "
            f"{miss['delay_s']:.3g} s late ({100 * miss['time_fraction']:.3g} % of the duration; tolerance "
            f"{100 * float(tol.time_fraction):g} %), speed shortfall up to {miss['speed_mps']:.3g} m/s (tolerance "
            f"{float(tol.speed):g} m/s)")

