"""The two-stage step (drive_stage, battery_stage) reproduces the single-function step bit for bit.

The reference ``_old_step`` is a copy of ``hevjax._powertrain.step`` before the split, with the
clutch-slip launch added in the same single function.
Eagerly every field is identical bit for bit. Under ``jit`` over a batch of candidates the integer
and boolean fields are identical and the floats within a few units in the last place: the drive
stage reads the fuel map at the speed of a running engine, which is the same for every
candidate of a step, so XLA evaluates the bilinear formula with that speed's weights once per step,
and may round (contract multiply-adds) differently from the per-candidate formula of the old step.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hevjax
from hevjax import Control, Demand, PowertrainState, Status, StepResult
from hevjax._powertrain import (
    DrivePoint,
    battery_current,
    battery_stage,
    drive_stage,
    engine_fuel_rate,
    engine_max_torque,
    motor_electric_power,
    motor_torque_limits,
    open_circuit_voltage,
    soc_derivative_current,
    step,
    wheel_demand,
)


def _old_step(params, state, control, demand):
    """The step before it was split in two stages, with the launch (the reference)."""
    tr, en, mo, ba = params.transmission, params.engine, params.motor, params.battery
    dt = params.time_step
    wheel_torque, wheel_speed = wheel_demand(params, demand)
    moving = wheel_speed > 0

    # engine path (thesis 1.17-1.19): power always flows engine -> wheels
    gi = jnp.clip(demand.gear - 1, 0, tr.gear_ratios.shape[0] - 1)
    engine_ratio = tr.gear_ratios[gi] * tr.differential_ratio
    engine_eff = tr.gear_efficiencies[gi] * tr.differential_efficiency
    engaged = (demand.gear > 0) & moving
    on = control.engine_on
    running = on & engaged
    idle = on & ~engaged
    geared_speed = wheel_speed * engine_ratio
    low = jnp.maximum(geared_speed, en.idle_speed)
    t_low, t_launch = engine_max_torque(params, low), engine_max_torque(params, en.launch_speed)
    requested = control.engine_torque
    # the clutch-slip launch (added to the copy): beyond the torque at max(geared, idle), the launch speed
    launching = (geared_speed < en.launch_speed) & (t_launch > t_low) & (requested > t_low)
    engine_speed = jnp.where(running, jnp.where(launching, en.launch_speed, low), jnp.where(idle, en.idle_speed, 0.0))
    t_max = engine_max_torque(params, engine_speed)
    engine_torque = jnp.where(running, jnp.clip(requested, 0.0, t_max), 0.0)
    saturated = running & (requested > t_max)
    cutoff = (engine_torque <= 0) & (wheel_torque <= 0)
    fuel_rate = jnp.where(idle, en.idle_fuel_rate,
                          jnp.where(running & ~cutoff, engine_fuel_rate(params, engine_speed, engine_torque), 0.0))

    # motor path: the rest of the wheel torque, brakes for what the motor cannot absorb
    motor_ratio = tr.motor_coupling_ratio * tr.differential_ratio
    motor_eff = tr.motor_coupling_efficiency * tr.differential_efficiency
    motor_speed = wheel_speed * motor_ratio
    rest = wheel_torque - engine_torque * engine_ratio * engine_eff
    needed = jnp.where(rest >= 0, rest / (motor_ratio * motor_eff), rest * motor_eff / motor_ratio)
    t_min_m, t_max_m = motor_torque_limits(params, motor_speed)
    motor_torque = jnp.clip(needed, t_min_m, t_max_m)

    # battery (thesis 1.24-1.28); the SOC window is a physical limit of the pack
    motor_power = motor_electric_power(params, motor_speed, motor_torque)
    current, power_ok = battery_current(ba, state.soc, motor_power)
    soc_next = state.soc - soc_derivative_current(ba, current) * dt / ba.capacity
    generating = motor_torque < 0
    # braking the battery cannot take goes to the brakes (admissible)
    curtail = (wheel_torque < 0) & generating & (~power_ok | (soc_next > ba.soc_max))
    # charging by the engine beyond the window: the generator is cut, the excess goes to the brakes
    overcharge = (wheel_torque >= 0) & generating & (soc_next > ba.soc_max)
    # discharging beyond the window: the motor gives nothing, the rest is unmet unless the engine meets it
    starved = (motor_power > 0) & (soc_next < ba.soc_min)
    cut = curtail | overcharge | starved
    motor_torque = jnp.where(cut, 0.0, motor_torque)
    motor_power = jnp.where(cut, 0.0, motor_power)
    current = jnp.where(cut, 0.0, current)
    soc_next = jnp.where(cut, state.soc, soc_next)
    power_ok = power_ok | curtail
    motor_at_wheel = jnp.where(motor_torque >= 0, motor_torque * motor_ratio * motor_eff,
                               motor_torque * motor_ratio / motor_eff)
    shortfall = rest - motor_at_wheel
    unmet = shortfall > 1e-6 * jnp.maximum(1.0, jnp.abs(wheel_torque))
    brake = jnp.minimum(shortfall, 0.0)

    S = Status
    status = (jnp.where(unmet, S.DEMAND_UNMET, 0)
              | jnp.where(brake < params.chassis.brake_torque_limit, S.BRAKE_LIMIT, 0)
              | jnp.where(power_ok, 0, S.BATTERY_POWER)
              | jnp.where(starved | (soc_next < ba.soc_min), S.SOC_LOW, 0)
              | jnp.where(overcharge | (soc_next > ba.soc_max), S.SOC_HIGH, 0)
              | jnp.where(running & (geared_speed > en.max_speed), S.ENGINE_OVERSPEED, 0)
              | jnp.where(motor_speed > mo.max_speed, S.MOTOR_OVERSPEED, 0)
              | jnp.where(idle & (requested > 0), S.NEUTRAL_TORQUE, 0))
    return StepResult(fuel=fuel_rate * dt, wheel_torque=wheel_torque, wheel_speed=wheel_speed,
                      engine_torque=engine_torque, engine_speed=engine_speed,
                      clutch_speed=jnp.where(running, geared_speed, 0.0), motor_torque=motor_torque,
                      motor_speed=motor_speed, brake_torque=brake, motor_power=motor_power,
                      battery_current=current, open_circuit_voltage=open_circuit_voltage(ba, state.soc),
                      soc=soc_next, engine_on=on, status=status.astype(jnp.int32),
                      engine_saturated=saturated, regen_curtailed=curtail,
                      unmet_torque=jnp.where(unmet, shortfall, 0.0))


_FIELDS = [f for f in StepResult.__dataclass_fields__]


@pytest.fixture(scope="module")
def packs(params):
    """The shipped vehicle and one with a weak pack (4x the resistances), whose power limit
    binds (BATTERY_POWER) on the cycle."""
    weak = eqx.tree_at(lambda p: (p.battery.discharge_resistance, p.battery.charge_resistance), params,
                       (4.0 * params.battery.discharge_resistance, 4.0 * params.battery.charge_resistance))
    return {"shipped": params, "weak": weak}


def _assert_identical(new: StepResult, old: StepResult, ulp: int = 0):
    """Identical; with ``ulp``, floats within ``ulp`` units in the last place (see the module docstring)."""
    for name in _FIELDS:
        a, b = np.asarray(getattr(new, name)), np.asarray(getattr(old, name))
        assert a.dtype == b.dtype, name
        assert a.shape == b.shape, name
        if ulp and a.dtype.kind == "f":
            np.testing.assert_array_max_ulp(a, b, maxulp=ulp)
            continue
        np.testing.assert_array_equal(a, b, err_msg=name, strict=True)
        if a.dtype.kind == "f":  # bit for bit, the sign of zeros included
            np.testing.assert_array_equal(a.view(np.uint64), b.view(np.uint64), err_msg=name)


def _demand(speed, acceleration, slope, gear):
    return Demand(speed=jnp.asarray(speed, float), acceleration=jnp.asarray(acceleration, float),
                  slope=jnp.asarray(slope, float), gear=jnp.asarray(gear, jnp.int32))


def _soc(params, kind, x):
    """SOCs inside the window, at and just off its edges (where the cuts fire)."""
    lo, hi = float(params.battery.soc_min), float(params.battery.soc_max)
    return {"inside": lo + x * (hi - lo), "low_edge": lo + x * 0.02, "high_edge": hi - x * 0.02,
            "min": lo, "max": hi, "below": lo - x * 0.05, "above": hi + x * 0.05, "any": x}[kind]


socs = st.tuples(st.sampled_from(["inside", "low_edge", "high_edge", "min", "max", "below", "above", "any"]),
                 st.floats(0.0, 1.0))
demands = st.tuples(st.one_of(st.just(0.0), st.floats(0.0, 45.0)), st.floats(-5.0, 5.0),
                    st.one_of(st.just(0.0), st.floats(-0.2, 0.2)), st.integers(0, 6))
controls = st.tuples(st.booleans(), st.one_of(st.just(0.0), st.floats(0.0, 400.0)))


@settings(max_examples=40, deadline=None)
@given(demand=demands, control=controls, soc=socs, pack=st.sampled_from(["shipped", "weak"]))
def test_step_equals_old_step(packs, demand, control, soc, pack):
    params = packs[pack]
    d = _demand(*demand)
    c = Control(engine_on=jnp.asarray(control[0]), engine_torque=jnp.asarray(control[1], float))
    state = PowertrainState(soc=jnp.asarray(_soc(params, *soc), float), engine_on=jnp.asarray(True))
    _assert_identical(step(params, state, c, d), _old_step(params, state, c, d))


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(demand=demands, soc=socs, pack=st.sampled_from(["shipped", "weak"]))
def test_candidates_equal_old_step(packs, demand, soc, pack):
    """Every candidate of the DP's control set, stage by stage, equals the old step."""
    params = packs[pack]
    d = _demand(*demand)
    cs = hevjax.engine_candidates(params, d, 41)
    state = PowertrainState(soc=jnp.asarray(_soc(params, *soc), float), engine_on=jnp.asarray(True))
    points = jax.vmap(drive_stage, in_axes=(None, 0, None))(params, cs, d)
    new = jax.vmap(battery_stage, in_axes=(None, None, 0))(params, state.soc, points)
    old = jax.vmap(_old_step, in_axes=(None, None, 0, None))(params, state, cs, d)
    _assert_identical(new, old)


def _wltc_grid(params, n_soc):
    c = hevjax.load_cycle("wltc_class3b")
    demand = hevjax.cycle_demand(params, jnp.asarray(c.speed), jnp.asarray(c.slope))
    controls = jax.vmap(hevjax.engine_candidates, in_axes=(None, 0, None))(params, demand, 41)
    lo, hi = params.battery.soc_min, params.battery.soc_max
    soc = jnp.concatenate([jnp.linspace(lo, lo + 0.01, n_soc), jnp.linspace(hi - 0.01, hi, n_soc),
                           jnp.asarray([0.5, lo - 0.01, hi + 0.01])])
    return demand, controls, soc


def _old_grid(params, demand, controls, soc):
    def one(d, cs, s):
        state = PowertrainState(soc=s, engine_on=jnp.asarray(True))
        return jax.vmap(_old_step, in_axes=(None, None, 0, None))(params, state, cs, d)
    return jax.vmap(lambda d, cs: jax.vmap(lambda s: one(d, cs, s))(soc))(demand, controls)


def _new_grid(params, demand, controls, soc):
    points = jax.vmap(jax.vmap(drive_stage, in_axes=(None, 0, None)), in_axes=(None, 0, 0))(params, controls, demand)
    per_soc = jax.vmap(jax.vmap(battery_stage, in_axes=(None, None, 0)), in_axes=(None, 0, None))
    return jax.vmap(lambda p: per_soc(params, soc, p))(points)


@pytest.mark.parametrize("pack, jit", [pytest.param("shipped", False, marks=pytest.mark.slow), ("shipped", True),
                                       pytest.param("weak", False, marks=pytest.mark.slow), ("weak", True)])
def test_wltc_grid_equals_old_step(packs, pack, jit):
    """The whole WLTC x candidates x SOCs at the window's edges (every cut fires), batched
    as the DP batches it, equals the old step -- eagerly and under jit."""
    params = packs[pack]
    demand, controls, soc = _wltc_grid(params, 6)
    old_fn, new_fn = (jax.jit(f) if jit else f for f in (_old_grid, _new_grid))
    old = old_fn(params, demand, controls, soc)
    new = new_fn(params, demand, controls, soc)
    status = np.asarray(old.status)
    bits = [Status.DEMAND_UNMET, Status.SOC_LOW, Status.SOC_HIGH, Status.NEUTRAL_TORQUE]
    for bit in bits + ([Status.BATTERY_POWER] if pack == "weak" else []):
        assert (status & bit).any(), Status.describe(bit)
    assert np.asarray(old.regen_curtailed).any()
    _assert_identical(new, old, ulp=4 if jit else 0)


def test_drive_point_is_soc_independent(params):
    """drive_stage takes no SOC; one DrivePoint serves every SOC."""
    d = _demand(12.0, 0.8, 0.0, 3)
    c = Control(engine_on=jnp.asarray(True), engine_torque=jnp.asarray(40.0))
    point = drive_stage(params, c, d)
    assert isinstance(point, DrivePoint)
    for s in (0.3, 0.31, 0.5, 0.7):
        state = PowertrainState(soc=jnp.asarray(s), engine_on=jnp.asarray(True))
        _assert_identical(battery_stage(params, state.soc, point), _old_step(params, state, c, d))
