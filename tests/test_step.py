"""The powertrain step: battery model, torque balance, feasibility flags, jit/vmap equivalence."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import hevjax
from hevjax import Control, Demand, PowertrainState, Status

soc_values = st.floats(0.0, 1.0)


def _pack_limit(battery, soc):
    voc = hevjax.open_circuit_voltage(battery, soc)
    r = jnp.interp(soc, battery.soc, battery.discharge_resistance)
    return float(voc**2 / (4 * r))


def _resistance(battery, soc, power):
    table = battery.discharge_resistance if power > 0 else battery.charge_resistance
    return float(jnp.interp(soc, battery.soc, table))


@given(soc=soc_values, fraction=st.floats(-3.0, 0.999))
def test_battery_current_recovers_power(params, soc, fraction):
    b = params.battery
    power = fraction * _pack_limit(b, soc)
    current, ok = hevjax.battery_current(b, jnp.asarray(soc), jnp.asarray(power))
    assert bool(ok)
    voc = float(hevjax.open_circuit_voltage(b, soc))
    r = _resistance(b, soc, power)
    recovered = voc * float(current) - r * float(current) ** 2
    assert recovered == pytest.approx(power, rel=1e-9, abs=1e-9)
    if abs(power) > 1e-6:  # XLA flushes subnormals to zero
        assert np.sign(float(current)) == np.sign(power)


@given(soc=soc_values, fraction=st.floats(1.0001, 10.0))
def test_battery_power_beyond_limit_is_flagged(params, soc, fraction):
    b = params.battery
    power = fraction * _pack_limit(b, soc)
    current, ok = hevjax.battery_current(b, jnp.asarray(soc), jnp.asarray(power))
    assert not bool(ok)
    assert np.isfinite(float(current))


def test_battery_zero_power_zero_current(params):
    current, ok = hevjax.battery_current(params.battery, jnp.asarray(0.5), jnp.asarray(0.0))
    assert float(current) == 0.0 and bool(ok)


def _demand(speed, acceleration, gear, slope=0.0):
    return Demand(speed=jnp.asarray(speed, float), acceleration=jnp.asarray(acceleration, float),
                  slope=jnp.asarray(slope, float), gear=jnp.asarray(gear, jnp.int32))


def _state(soc=0.5, on=False):
    return PowertrainState(soc=jnp.asarray(soc, float), engine_on=jnp.asarray(on))


def _control(on, torque):
    return Control(engine_on=jnp.asarray(on), engine_torque=jnp.asarray(torque, float))


demands = st.builds(_demand, speed=st.floats(0.0, 40.0), acceleration=st.floats(-3.0, 3.0),
                    gear=st.integers(0, 6), slope=st.floats(-0.06, 0.06))
controls = st.builds(_control, on=st.booleans(), torque=st.floats(0.0, 320.0))

_step = jax.jit(hevjax.step)


@given(demand=demands, control=controls, soc=st.floats(0.3, 0.7))
def test_step_invariants(params, demand, control, soc):
    r = _step(params, _state(soc), control, demand)
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(r)]
    assert all(np.all(np.isfinite(x)) for x in leaves if x.dtype.kind == "f")
    assert float(r.fuel) >= 0 and float(r.brake_torque) <= 0
    t = params.transmission
    gi = max(int(demand.gear), 1) - 1
    eng = float(r.engine_torque * t.gear_ratios[gi] * t.differential_ratio * t.gear_efficiencies[gi]
                * t.differential_efficiency)
    i_m = float(t.motor_coupling_ratio * t.differential_ratio)
    e_m = float(t.motor_coupling_efficiency * t.differential_efficiency)
    tm = float(r.motor_torque)
    mot = tm * i_m * e_m if tm >= 0 else tm * i_m / e_m
    delivered = eng + mot + float(r.brake_torque)
    if not int(r.status) & Status.DEMAND_UNMET:
        assert delivered == pytest.approx(float(r.wheel_torque), abs=1e-6 * max(1.0, abs(float(r.wheel_torque))))
    else:
        assert delivered < float(r.wheel_torque)
    if not bool(control.engine_on):
        assert float(r.fuel) == 0.0 and float(r.engine_torque) == 0.0
    # SOC update (thesis 1.27-1.28)
    i = float(r.battery_current)
    i2 = i * float(params.battery.faradaic_efficiency) if i < 0 else i
    assert float(r.soc) == pytest.approx(soc - i2 * float(params.time_step) / float(params.battery.capacity),
                                         abs=1e-15)
    # motor power sign follows the motor torque
    assert np.sign(float(r.motor_power)) == np.sign(tm) or (tm == 0 and float(r.motor_power) == 0)
    # the SOC window is physical: from inside it no control leaves it; a cut is flagged
    assert 0.3 <= float(r.soc) <= 0.7
    if int(r.status) & (Status.SOC_LOW | Status.SOC_HIGH):
        assert float(r.motor_torque) == 0.0 and float(r.soc) == soc
    assert float(r.unmet_torque) >= 0.0
    assert (float(r.unmet_torque) > 0) == bool(int(r.status) & Status.DEMAND_UNMET)


def test_engine_off_motor_only_launch(params):
    r = hevjax.step(params, _state(), _control(False, 0.0), _demand(0.0, 1.0, 1))
    assert int(r.status) == 0 and float(r.fuel) == 0.0
    assert float(r.motor_torque) > 0 and float(r.soc) < 0.5


def test_idle_in_neutral(params):
    r = hevjax.step(params, _state(on=True), _control(True, 0.0), _demand(0.0, 0.0, 0))
    assert float(r.fuel) == pytest.approx(float(params.engine.idle_fuel_rate * params.time_step))
    assert float(r.engine_speed) == pytest.approx(750 * np.pi / 30)
    bad = hevjax.step(params, _state(on=True), _control(True, 50.0), _demand(0.0, 0.0, 0))
    assert int(bad.status) & Status.NEUTRAL_TORQUE


def test_fuel_cut_off_when_braking(params):
    r = hevjax.step(params, _state(on=True), _control(True, 0.0), _demand(20.0, -1.5, 4))
    assert float(r.wheel_torque) < 0 and float(r.fuel) == 0.0 and float(r.motor_torque) < 0


def test_low_soc_motoring_is_infeasible(params):
    r = hevjax.step(params, _state(soc=0.30), _control(False, 0.0), _demand(10.0, 1.0, 2))
    assert int(r.status) & Status.SOC_LOW and int(r.status) & Status.DEMAND_UNMET
    # the pack gives nothing below the window: the motor is cut, the SOC stays, the demand is unmet
    assert float(r.soc) == 0.30 and float(r.motor_torque) == 0.0
    assert float(r.unmet_torque) == pytest.approx(float(r.wheel_torque))


def test_low_soc_engine_supplies_the_rest(params):
    d = _demand(10.0, 1.0, 2)
    exact = hevjax.engine_torque_for_demand(params, d)
    r = hevjax.step(params, _state(soc=0.30), _control(True, float(exact)), d)
    assert int(r.status) == 0 and float(r.soc) == 0.30 and float(r.unmet_torque) == 0.0


def test_engine_charging_beyond_the_window_is_cut(params):
    # full engine torque at a cruise, battery full: the generator is cut, the excess goes to the brakes
    d = _demand(15.0, 0.0, 4)
    r = hevjax.step(params, _state(soc=0.70), _control(True, 200.0), d)
    assert int(r.status) & Status.SOC_HIGH and not int(r.status) & Status.DEMAND_UNMET
    assert float(r.soc) == 0.70 and float(r.motor_torque) == 0.0 and float(r.brake_torque) < 0


def test_full_battery_sends_braking_to_brakes(params):
    r = hevjax.step(params, _state(soc=0.70), _control(False, 0.0), _demand(20.0, -1.5, 4))
    assert int(r.status) == 0 and bool(r.regen_curtailed)
    assert float(r.motor_torque) == 0.0 and float(r.soc) == 0.70
    assert float(r.brake_torque) == pytest.approx(float(r.wheel_torque))


def test_battery_power_limit_flagged_in_step(params):
    # strong launch at high speed, motor only: more electric power than the pack gives
    weak = eqx.tree_at(lambda p: p.battery.discharge_resistance, params, params.battery.discharge_resistance * 20)
    r = hevjax.step(weak, _state(), _control(False, 0.0), _demand(15.0, 1.0, 3))
    assert int(r.status) & Status.BATTERY_POWER


def test_engine_saturates_and_demand_unmet(params):
    thermal = params.without_motor()
    r = hevjax.step(thermal, _state(on=True), _control(True, 1000.0), _demand(25.0, 3.0, 3))
    assert bool(r.engine_saturated) and int(r.status) & Status.DEMAND_UNMET
    assert float(r.engine_torque) == pytest.approx(float(hevjax.engine_max_torque(params, r.engine_speed)))


def test_engine_overspeed_flagged(params):
    r = hevjax.step(params, _state(on=True), _control(True, 50.0), _demand(40.0, 0.0, 1))
    assert int(r.status) & Status.ENGINE_OVERSPEED


def _random_states_and_demands(n, seed=0):
    rng = np.random.default_rng(seed)
    states = PowertrainState(soc=jnp.asarray(rng.uniform(0.3, 0.7, n)), engine_on=jnp.asarray(rng.random(n) < 0.5))
    demand = Demand(speed=jnp.asarray(rng.uniform(0, 35, n)), acceleration=jnp.asarray(rng.uniform(-2, 2, n)),
                    slope=jnp.asarray(rng.uniform(-0.03, 0.03, n)), gear=jnp.asarray(rng.integers(0, 7, n), jnp.int32))
    controls = Control(engine_on=jnp.asarray(rng.random(n) < 0.7), engine_torque=jnp.asarray(rng.uniform(0, 300, n)))
    return states, controls, demand


def _assert_tree_equal(a, b, exact=True):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        if exact:
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        else:
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-12)


def test_jit_equals_eager(params):
    states, controls, demand = _random_states_and_demands(16)
    for i in range(16):
        pick = lambda t: jax.tree_util.tree_map(lambda x: x[i], t)  # noqa: E731
        eager = hevjax.step(params, pick(states), pick(controls), pick(demand))
        jitted = _step(params, pick(states), pick(controls), pick(demand))
        _assert_tree_equal(eager, jitted, exact=False)


def test_vmap_over_16_states_equals_loop(params):
    states, controls, demand = _random_states_and_demands(16, seed=1)
    batched = jax.vmap(hevjax.step, in_axes=(None, 0, 0, 0))(params, states, controls, demand)
    for i in range(16):
        pick = lambda t: jax.tree_util.tree_map(lambda x: x[i], t)  # noqa: E731
        single = hevjax.step(params, pick(states), pick(controls), pick(demand))
        _assert_tree_equal(pick(batched), single, exact=False)


def test_candidates_batch(params):
    demand = _demand(12.0, 0.4, 3)
    candidates = hevjax.engine_candidates(params, demand, 21)
    assert candidates.engine_torque.shape == (23,) and not bool(candidates.engine_on[0])
    # the last candidate: the engine alone meets the wheel demand
    exact = float(hevjax.engine_torque_for_demand(params, demand))
    assert bool(candidates.engine_on[22]) and float(candidates.engine_torque[22]) == pytest.approx(exact, rel=1e-12)
    states = PowertrainState(soc=jnp.linspace(0.3, 0.7, 5), engine_on=jnp.zeros(5, bool))
    grid = jax.vmap(hevjax.evaluate_candidates, in_axes=(None, 0, None, None))(params, states, candidates, demand)
    assert grid.fuel.shape == (5, 23)
    assert float(grid.fuel[0, 0]) == 0.0
    assert np.all(np.diff(np.asarray(grid.fuel[2, 1:22])) >= 0)
    # more engine torque, less battery discharge
    assert np.all(np.diff(np.asarray(grid.battery_current[2, :22])) <= 1e-12)
    # engine alone: no motor torque, no battery current
    assert abs(float(grid.motor_torque[2, 22])) < 1e-9 and abs(float(grid.battery_current[2, 22])) < 1e-9


def _one_step_cycle(speeds):
    return hevjax.batch_cycles([hevjax.Cycle(name="launch", speed=np.asarray(speeds, float), slope=np.zeros(len(speeds)))])


def test_launch_at_3p5_m_s2_is_met_by_the_pure_thermal_vehicle_with_the_slip_loss_accounted(params):
    """From standstill at 3.5 m/s^2 on a flat road: first gear, the clutch slips with the engine at the
    launch speed (the idle-speed torque is short), the demand is met; the slip power is >= 0 and the
    step's energy balance closes with it to 1e-9."""
    thermal = params.without_motor()
    demand = hevjax.cycle_demand(thermal, jnp.asarray([0.0, 3.5, 3.5]), jnp.zeros(3))
    d0 = jax.tree_util.tree_map(lambda x: x[0], demand)
    assert int(d0.gear) == 1
    torque = hevjax.engine_torque_for_demand(thermal, d0)
    idle_limit = hevjax.engine_max_torque(thermal, jnp.maximum(hevjax.wheel_demand(thermal, d0)[1]
                                                                * hevjax.gear_ratio(thermal, d0.gear)[0],
                                                                thermal.engine.idle_speed))
    assert float(torque) > float(idle_limit)  # beyond the engine at its geared (or idle) speed
    r = hevjax.step(thermal, _state(on=True), _control(True, torque), d0)
    assert int(r.status) == 0 and float(r.unmet_torque) == 0.0
    assert float(r.engine_speed) == pytest.approx(float(thermal.engine.launch_speed))
    assert float(r.clutch_speed) < float(r.engine_speed)
    slip = float(r.slip_power)
    assert slip > 0
    ratio, eff = (float(x) for x in hevjax.gear_ratio(thermal, d0.gear))
    engine = float(r.engine_torque * r.engine_speed)
    gearbox_loss = (1 - eff) * float(r.engine_torque * r.clutch_speed)
    wheel = float(r.wheel_torque * r.wheel_speed)
    assert engine == pytest.approx(slip + gearbox_loss + wheel, rel=1e-9)
    assert float(r.fuel) == pytest.approx(float(hevjax.engine_fuel_rate(thermal, r.engine_speed, r.engine_torque)
                                                * thermal.time_step), rel=1e-12)
    # and through the simulator, with the strategy's own choice
    sol = hevjax.simulate(params, hevjax.Thermal(), _one_step_cycle([0.0, 3.5, 3.5]))
    assert int(sol.summary.unmet_steps[0]) == 0 and float(sol.summary.slip_energy[0]) > 0


@pytest.mark.parametrize("gear", [1, 2, 3, 4, 5, 6])
def test_a_demand_beyond_full_load_in_every_gear_stays_unmet(params, gear):
    """The launch does not hide a real shortfall: 6 m/s^2 at 20 m/s asks about 270 kW of a 150 kW
    engine, in any gear (the launch speed included)."""
    thermal = params.without_motor()
    d = _demand(20.0, 6.0, gear)
    limit = hevjax.engine_torque_limit(thermal, hevjax.wheel_demand(thermal, d)[1], d.gear)
    r = hevjax.step(thermal, _state(on=True), _control(True, 1e4), d)
    assert int(r.status) & Status.DEMAND_UNMET and float(r.unmet_torque) > 0
    assert float(r.engine_torque) <= float(limit) + 1e-9


def test_an_unmet_step_is_counted_and_judged_by_the_trace_miss_tolerance(params):
    """One impossible second in a cycle: counted (unmet_steps, unmet distance, speed shortfall); within
    FASTSim's default tolerance on a long enough cycle it is feasible with a note, with zero
    tolerances (or far beyond them) infeasible with its reason."""
    speeds = np.concatenate([np.linspace(0.0, 20.0, 41), [22.5], np.full(2000, 22.5), np.linspace(22.5, 0.0, 27)])
    cycle = hevjax.Cycle(name="kick", speed=speeds, slope=np.zeros(speeds.size))
    sol = hevjax.simulate(params, hevjax.Thermal(), hevjax.batch_cycles([cycle]))
    s = sol.summary
    assert int(s.unmet_steps[0]) == 1
    assert float(s.unmet_distance[0]) > 0 and 0 < float(s.speed_deficit_max[0]) < 1.0
    summary = hevjax.run_strategy(params, hevjax.Thermal(), [cycle], name="thermal")
    row = summary.per_cycle["kick"]
    assert summary.feasible and row["feasible"] and row["trace_miss_within_tolerance"]
    assert "within the trace-miss tolerance" in row["trace_miss_note"] and summary.trace_miss_cycles == ["kick"]
    strict = eqx.tree_at(lambda p: p.trace_miss, params,
                         hevjax.TraceMissTolerance(distance_fraction=jnp.asarray(0.0), time_fraction=jnp.asarray(0.0),
                                                   speed=jnp.asarray(0.0)))
    summary = hevjax.run_strategy(strict, hevjax.Thermal(), [cycle], name="thermal")
    assert not summary.feasible and summary.infeasible_cycles == ["kick"]
    assert "beyond the trace-miss tolerance" in summary.per_cycle["kick"]["infeasible_reasons"][0]
    # 0 to 40 m/s in 4 s: a speed shortfall far beyond 1 m/s
    fast = np.concatenate([[0.0, 10.0, 20.0, 30.0, 40.0], np.full(600, 40.0)])
    hard = hevjax.Cycle(name="hard", speed=fast, slope=np.zeros(fast.size))
    summary = hevjax.run_strategy(params, hevjax.Thermal(), [hard], name="thermal")
    assert not summary.feasible and summary.per_cycle["hard"]["trace_miss_speed_mps"] > 1.0
