"""Road load, energy balance, shift law and component maps."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hevjax
from hevjax._maps import RPM
from reference import annex2_gears, road_load_energies


def _demand(params, cycle):
    return hevjax.cycle_demand(params, jnp.asarray(cycle.speed), jnp.asarray(cycle.slope))


def _check_energy_balance(params, cycles, slopes):
    """Traction energy of the model vs. an independent NumPy energy balance, one batch."""
    c = params.chassis
    batch = hevjax.batch_cycles([hevjax.Cycle(x.name, x.speed, s) for x, s in zip(cycles, slopes)])

    def traction_power(speed, slope):
        demand = hevjax.cycle_demand(params, speed, slope)
        torque, wheel_speed = jax.vmap(hevjax.wheel_demand, in_axes=(None, 0))(params, demand)
        return torque * wheel_speed

    power = np.asarray(jax.jit(jax.vmap(traction_power))(batch.speed, batch.slope))
    mask = np.asarray(batch.mask)
    for i, (cycle, slope) in enumerate(zip(cycles, slopes)):
        traction = float(np.sum(power[i][mask[i]]) * float(params.time_step))
        kinetic, resistive, potential = road_load_energies(
            cycle.speed, slope, float(params.time_step), float(c.mass), float(c.equivalent_mass),
            float(c.air_density), float(c.drag_area), float(c.rolling_coefficient),
            float(c.rolling_coefficient_speed), float(c.gravity))
        expected = kinetic + resistive + potential
        scale = abs(resistive) + abs(kinetic) + abs(potential)
        assert abs(traction - expected) <= 1e-9 * scale, (cycle.name, traction, expected)


def test_energy_balance_every_shipped_cycle(params, all_cycles):
    _check_energy_balance(params, all_cycles, [c.slope for c in all_cycles])


def test_energy_balance_with_slope(params, all_cycles):
    rng = np.random.default_rng(0)
    slopes = [np.cumsum(rng.normal(0, 0.002, c.speed.shape)).clip(-0.08, 0.08) for c in all_cycles]
    _check_energy_balance(params, all_cycles, slopes)


def test_equivalent_mass(params):
    assert float(params.chassis.equivalent_mass) == pytest.approx(1930 + 4 * 1.1 / 0.317**2)


def test_shift_law_equals_annex2_transcription_with_the_launch(params, all_cycles):
    t = params.transmission
    batch = hevjax.batch_cycles(all_cycles)

    def gears_and_torque(speed, slope):
        demand = hevjax.cycle_demand(params, speed, slope)
        torque, _ = jax.vmap(hevjax.wheel_demand, in_axes=(None, 0))(params, demand)
        return demand.gear, torque

    gears, torque = map(np.asarray, jax.jit(jax.vmap(gears_and_torque))(batch.speed, batch.slope))
    for i, cycle in enumerate(all_cycles):
        n = cycle.n_steps
        # Torque_Wheels per sample: steps 0..N-1; the last sample has no step (never read)
        torque_per_sample = np.concatenate([torque[i, :n], [0.0]])
        args = (cycle.speed, torque_per_sample, float(params.chassis.wheel_radius),
                [float(x) for x in t.gear_ratios], float(t.differential_ratio),
                [750, 1500, 1500, 1500, 1500, 1500], [3000, 3000, 3000, 3000, 3000, 5000])
        ref = annex2_gears(*args, launch=True)
        np.testing.assert_array_equal(gears[i, :n], ref[:-1], err_msg=cycle.name)
        # against Annex 2 as printed: each run of differences starts at a launch (v_k = 0, T_pwt > 0)
        study = annex2_gears(*args)[:-1]
        differ = gears[i, :n] != study
        starts = np.flatnonzero(differ & ~np.concatenate([[False], differ[:-1]]))
        assert np.all((cycle.speed[starts] == 0) & (torque[i, starts] > 0)), cycle.name
        assert gears[i, :n].min() == 0 and 3 <= gears[i, :n].max() <= 6


def test_shift_law_unpadded_equals_padded(params, all_cycles):
    cycle = all_cycles[0]
    alone = hevjax.cycle_demand(params, jnp.asarray(cycle.speed), jnp.asarray(cycle.slope))
    batch = hevjax.batch_cycles([cycle], length=cycle.speed.shape[0] + 37)
    padded = hevjax.cycle_demand(params, batch.speed[0], batch.slope[0])
    np.testing.assert_array_equal(np.asarray(alone.gear), np.asarray(padded.gear)[: cycle.n_steps])


def test_engine_fit_error():
    report = hevjax.engine_fit_report()
    assert report["n_points"] == 334
    assert report["in_sample_median"] <= 0.03
    assert report["leave_one_speed_out_median"] <= 0.03


def test_engine_map_monotone_in_torque_at_every_speed(params):
    speeds = jnp.linspace(750 * RPM, 6300 * RPM, 223)
    frac = jnp.linspace(0.0, 1.0, 400)
    torque = frac[None, :] * hevjax.engine_max_torque(params, speeds)[:, None]
    fuel = np.asarray(hevjax.engine_fuel_rate(params, speeds[:, None], torque))
    assert np.all(np.diff(fuel, axis=1) >= 0)
    assert np.all(fuel > 0) and np.all(np.isfinite(fuel))


def test_engine_full_load_curve(params):
    speeds = jnp.linspace(750 * RPM, 6300 * RPM, 500)
    tmax = np.asarray(hevjax.engine_max_torque(params, speeds))
    assert tmax.max() == pytest.approx(304.0, abs=0.5)
    assert np.all(tmax * np.asarray(speeds) <= 150e3 + 1e-6)
    assert (tmax * np.asarray(speeds)).max() == pytest.approx(150e3, rel=0.01)
    assert np.all(tmax > 100)


def test_idle_fuel_is_map_at_1000rpm_zero_torque(params):
    expected = hevjax.engine_fuel_rate(params, 1000 * RPM, 0.0)
    assert float(params.engine.idle_fuel_rate) == pytest.approx(float(expected), rel=1e-12)


def test_motor_limits_and_coverage(params, all_cycles):
    t = params.transmission
    top = max(float(c.speed.max()) for c in all_cycles)
    motor_speed = top / float(params.chassis.wheel_radius) * float(t.motor_coupling_ratio * t.differential_ratio)
    assert motor_speed <= float(params.motor.max_speed)
    speeds = jnp.linspace(0.0, float(params.motor.max_speed), 300)
    lo, hi = hevjax.motor_torque_limits(params, speeds)
    assert float(hi.max()) == pytest.approx(140.0) and float(lo.min()) == pytest.approx(-140.0)
    assert np.all(np.asarray(hi * speeds) <= 42e3 + 1e-6)
    assert np.all(np.asarray(-lo * speeds) <= 42e3 + 1e-6)


def test_motor_electric_power_signs(params):
    w = jnp.linspace(10.0, float(params.motor.max_speed), 50)
    lo, hi = hevjax.motor_torque_limits(params, w)
    p_mot = np.asarray(hevjax.motor_electric_power(params, w, hi))
    p_gen = np.asarray(hevjax.motor_electric_power(params, w, lo))
    assert np.all(p_mot > np.asarray(hi * w))  # losses drawn from the battery
    assert np.all(p_gen > np.asarray(lo * w))  # less is returned than taken from the shaft
    assert np.all(p_gen < 0)
    assert float(hevjax.motor_electric_power(params, 300.0, 0.0)) == 0.0


def test_battery_pack_size(params):
    b = params.battery
    soc = np.linspace(0, 1, 1001)
    voc = np.asarray(hevjax.open_circuit_voltage(b, jnp.asarray(soc)))
    # rated as packs are: modules x 7.2 V nominal x 5 Ah (the study: 1.9 kWh, 5 Ah)
    modules = round(float(voc[500]) / 7.886)  # V_oc of one NIMH7 module at SOC 0.5
    assert modules == 53 and modules * 7.2 * 5 / 1e3 == pytest.approx(1.9, rel=0.05)
    assert float(b.capacity) == pytest.approx(5 * 3600)
    # the energy between the full and the empty OCV is larger: 2.08 kWh (docs/validation.md)
    energy_kwh = float(np.trapezoid(voc, soc)) * float(b.capacity) / 3.6e6
    assert energy_kwh == pytest.approx(2.083, rel=0.01)


def test_demand_carries_the_wheel_demand_of_its_fields_bit_for_bit(params, all_cycles):
    """``cycle_demand`` keeps ``(T_pwt, wheel speed)`` per step in ``Demand.wheel``; ``wheel_demand``
    returns it, and it is what the fields give without it (on a hilly trace, under ``jit``)."""
    cycle = all_cycles[0]
    slope = 0.04 * np.sin(np.arange(cycle.speed.shape[0]) / 30.0)

    def both(speed, slope):
        demand = hevjax.cycle_demand(params, speed, slope)
        bare = dataclasses.replace(demand, wheel=None)
        return demand.wheel, jax.vmap(hevjax.wheel_demand, in_axes=(None, 0))(params, bare)

    (torque, speed), (torque_bare, speed_bare) = jax.jit(both)(jnp.asarray(cycle.speed), jnp.asarray(slope))
    np.testing.assert_array_equal(np.asarray(torque), np.asarray(torque_bare))
    np.testing.assert_array_equal(np.asarray(speed), np.asarray(speed_bare))
    assert np.any(np.asarray(torque) != 0.0)
