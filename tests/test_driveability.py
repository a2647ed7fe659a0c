"""Driveability rules (thesis chapter 4) on hand-built traces: each fires, and does not fire,
where the thesis says; overrides are counted; short dwells are all attributed."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import Array, Bool, Float

import hevjax

KMH = 1 / 3.6


class Script(hevjax.AbstractController):
    """Wants the engine state and torque of a script, step by step."""

    on: Bool[Array, " n"]
    torque: Float[Array, " n"]

    def init(self, params):
        return jnp.zeros((), jnp.int32)

    def step(self, params, state, k, demand):
        return hevjax.Control(engine_on=self.on[k], engine_torque=self.torque[k]), k + 1


SAMPLES = 122  # every trace padded to this many samples (padded equals unpadded: tests/test_simulate.py),
# so that the tests of one controller share its program


def _script(on, torque=40.0):
    on = np.asarray(on, bool)
    on = np.concatenate([on, np.zeros(max(SAMPLES - on.size, 0), bool)])  # past the trace: never read
    return Script(on=jnp.asarray(on), torque=jnp.full(on.shape, float(torque)))


def _run(params, controller, speed_kmh, soc0=None):
    speed = np.asarray(speed_kmh, float) * KMH
    cycle = hevjax.Cycle(name="trace", speed=speed, slope=np.zeros_like(speed))
    batch = hevjax.batch_cycles([cycle], length=max(SAMPLES, speed.size))
    sol = hevjax.simulate(params, controller, batch, trajectory=True, initial_soc=soc0)
    n = cycle.n_steps
    assert not np.asarray(sol.mask[0, n:]).any()
    on = np.asarray(sol.trajectory.engine_on[0, :n])
    torque = np.asarray(sol.trajectory.engine_torque[0, :n])
    rules = {k: int(v[0]) for k, v in sol.summary.rules.items()}
    return on, torque, rules, sol.summary


def _dwell(inner, seconds=20.0, margin=0.02, steep=1.5):
    return hevjax.MinimumDwell(inner=inner, min_dwell=jnp.asarray(seconds), soc_margin=jnp.asarray(margin),
                               steep_deceleration=jnp.asarray(steep))


def _dwells(on):
    changes = np.flatnonzero(on[1:] != on[:-1]) + 1
    return np.diff(changes)


CRUISE = [0.0] + [40.0] * 120  # a start from rest, then 40 km/h cruising


def test_dwell_holds_the_engine_state_for_20_s(params):
    wants = (np.arange(121) // 5) % 2 == 1                      # the strategy toggles every 5 s
    free_on, *_ = _run(params, _script(wants), CRUISE)
    on, _, rules, s = _run(params, _dwell(_script(wants)), CRUISE)
    assert np.min(_dwells(free_on)) == 5
    assert np.all(_dwells(on) >= 20), _dwells(on)
    assert int(s.short_dwells[0]) == 0 and rules["dwell_held_steps"] > 0
    assert sum(v for k, v in rules.items() if k.startswith("short_by")) == 0


def test_dwell_does_not_fire_on_long_dwells(params):
    wants = (np.arange(121) // 25) % 2 == 1                     # every dwell is 25 s already
    free_on, free_t, *_ = _run(params, _script(wants), CRUISE)
    on, torque, rules, _ = _run(params, _dwell(_script(wants)), CRUISE)
    np.testing.assert_array_equal(on, free_on)
    np.testing.assert_array_equal(torque, free_t)


@pytest.mark.slow
def test_dwell_gives_way_at_standstill(params):
    speed = [0.0] * 30 + [20.0] * 10 + [0.0] * 30
    wants = np.zeros(70, bool)
    wants[5:8] = True                                           # engine on then off while standing
    on, _, rules, s = _run(params, _dwell(_script(wants)), speed)
    assert on[5] and not on[8]                                  # the 3 s dwell is allowed at standstill
    assert rules["short_by_standstill"] >= 1
    assert int(s.short_dwells[0]) == sum(v for k, v in rules.items() if k.startswith("short_by"))


@pytest.mark.slow
def test_dwell_gives_way_near_the_soc_bounds(params):
    wants = (np.arange(121) // 5) % 2 == 1
    on, _, rules, s = _run(params, _dwell(_script(wants)), CRUISE, soc0=0.31)
    assert np.min(_dwells(on)) < 20 and rules["short_by_soc_bound"] >= 1
    on_mid, *_ = _run(params, _dwell(_script(wants)), CRUISE, soc0=0.50)
    assert np.all(_dwells(on_mid) >= 20)


def test_dwell_gives_way_when_the_motor_alone_cannot_meet_the_demand(params):
    # cruising at 80 km/h, then a hard acceleration the 42 kW motor alone cannot give
    speed = np.concatenate([np.linspace(0, 80, 30), np.full(20, 80.0), 80 + 3.6 * 3.0 * np.arange(1, 8)])
    wants = np.zeros(speed.size, bool)
    wants[:45] = True                                           # off at 45 s, on again needed at 50 s
    wants[50:] = True
    on, _, rules, _ = _run(params, _dwell(_script(wants, torque=150.0)), speed)
    assert not on[46] and on[50]
    assert rules["short_by_motor_alone"] >= 1


def test_steep_deceleration_forces_the_engine_off(params):
    speed = np.concatenate([[0.0], np.full(40, 60.0), 60 - 3.6 * 2.0 * np.arange(1, 6), np.full(10, 24.0)])
    wants = np.ones(speed.size, bool)
    on, _, rules, _ = _run(params, _dwell(_script(wants)), speed)
    steep = np.arange(41, 46)                                  # the steps decelerating at 2 m/s^2
    assert not np.any(on[steep]) and rules["dwell_steep_off_steps"] == 5
    mild, _, rules_mild, _ = _run(params, _dwell(_script(wants), steep=2.5), speed)
    assert np.all(mild[steep]) and rules_mild["dwell_steep_off_steps"] == 0


def _noise(inner, margin=0.02):
    return hevjax.NoiseRules(inner=inner, off_below=jnp.asarray(20 * KMH), cap_until=jnp.asarray(50 * KMH),
                             reference_acceleration=jnp.asarray(1.0), soc_margin=jnp.asarray(margin))


@pytest.mark.slow
def test_noise_rule_1_engine_off_below_20_kmh(params):
    speed = [0.0] + [15.0] * 30 + [60.0] * 30
    on, _, rules, _ = _run(params, _noise(_script(np.ones(61, bool))), speed)
    assert not np.any(on[1:30]) and np.all(on[32:])            # off below 20 km/h, untouched above 50
    assert on[30] and rules["noise_off_steps"] == 29            # step 30 (15 -> 60 km/h): the motor alone fails
    on_low, _, rules_low, _ = _run(params, _noise(_script(np.ones(61, bool))), speed, soc0=0.305)
    assert np.any(on_low[1:31]) and rules_low["noise_suspended_steps"] > 0   # SOC near its bound: gives way


def test_noise_rule_2_caps_the_torque_between_20_and_50_kmh(params):
    rule = _noise(_script(np.ones(61, bool), torque=200.0))
    speed = [0.0] + [35.0] * 30 + [70.0] * 30
    _, torque, rules, _ = _run(params, rule, speed)
    cap = float(rule.torque_cap(params, jnp.asarray(35 * KMH)))
    assert 0 < cap < 200
    assert np.all(torque[2:30] <= cap + 1e-9) and rules["noise_capped_steps"] >= 28  # step 30: 35 -> 70 km/h
    assert np.all(torque[32:] > cap + 1.0)                      # above 50 km/h the strategy's torque stands
    lo, hi = (float(rule.torque_cap(params, jnp.asarray(v * KMH))) for v in (20.0, 50.0))
    assert lo < cap < hi                                        # a line from the 20 to the 50 km/h torque


def test_high_speed_rule_with_hysteresis(params):
    speed = np.concatenate([np.linspace(0, 110, 40), np.full(10, 110.0), np.full(10, 90.0), np.full(10, 70.0)])
    wants = np.arange(speed.size) < 30                          # the strategy: engine on to 85 km/h, then off
    rule = hevjax.HighSpeedRule(inner=_script(wants), on_above=jnp.asarray(100 * KMH),
                                release_below=jnp.asarray(80 * KMH))
    on, _, rules, _ = _run(params, rule, speed)
    v = speed[:-1]
    first = int(np.argmax(v > 100))
    assert not np.any(on[30:first])                             # below 100 km/h the strategy's "off" stands
    assert np.all(on[first:60])                                 # on above 100 km/h, held at 90 km/h
    assert not np.any(on[60:])                                  # released below 80 km/h
    assert rules["high_speed_on_steps"] == 60 - first


@pytest.mark.slow
def test_deceleration_rule_engine_off_after_3_s(params):
    speed = np.concatenate([[0.0], np.full(20, 50.0), 50 - 3.6 * 0.5 * np.arange(1, 9), np.full(10, 35.6)])
    rule = hevjax.DecelerationRule(inner=_script(np.ones(speed.size, bool), torque=0.0), after=jnp.asarray(3.0))
    on, _, rules, _ = _run(params, rule, speed)
    braking = np.arange(20, 28)                                 # negative wheel torque from step 20
    assert np.all(on[braking[:3]]) and not np.any(on[braking[3:]])
    assert rules["deceleration_off_steps"] == 5
    short = np.concatenate([[0.0], np.full(20, 50.0), 50 - 3.6 * 0.5 * np.arange(1, 3), np.full(10, 48.2)])
    on_short, _, rules_short, _ = _run(params, hevjax.DecelerationRule(
        inner=_script(np.ones(short.size, bool), torque=0.0), after=jnp.asarray(3.0)), short)
    assert np.all(on_short[1:]) and rules_short["deceleration_off_steps"] == 0


@pytest.mark.slow
def test_rules_compose_and_outer_rules_win(params):
    speed = [0.0] + [15.0] * 60
    wants = np.zeros(61, bool)
    wants[10:] = True
    dwell = _dwell(_script(wants))
    both = _noise(dwell)
    on, _, rules, s = _run(params, both, speed)
    assert not np.any(on)                                       # the noise rule keeps it off at 15 km/h
    assert {"dwell_held_steps", "noise_off_steps"} <= set(rules)


def test_with_driveability_builds_from_config(params):
    spec = hevjax.load_strategy_config().driveability
    base = _script(np.ones(5, bool))
    assert hevjax.with_driveability(base, spec) is base
    on_all = dataclasses.replace(spec, minimum_dwell=True, noise=True, high_speed=True, deceleration=True)
    c = hevjax.with_driveability(base, on_all)
    assert isinstance(c, hevjax.DecelerationRule) and isinstance(c.inner, hevjax.HighSpeedRule)
    assert isinstance(c.inner.inner, hevjax.NoiseRules) and isinstance(c.inner.inner.inner, hevjax.MinimumDwell)


@pytest.mark.slow
def test_ecms_with_20_s_dwell_attributes_every_short_dwell(params):
    cycles = hevjax.load_cycles("wltc_class3b,artemis_urban")
    ecms = hevjax.ECMS(s0=jnp.asarray(2.97), kp=jnp.asarray(3.0), psi=jnp.asarray(0.0))
    s = hevjax.simulate_cycles(params, _dwell(ecms), cycles)
    free = hevjax.simulate_cycles(params, ecms, cycles)
    attributed = sum(np.asarray(v) for k, v in s.rules.items() if k.startswith("short_by"))
    np.testing.assert_array_equal(np.asarray(s.short_dwells), attributed)
    assert np.all(np.asarray(s.short_dwells) < np.asarray(free.short_dwells) / 3)


@pytest.mark.parametrize("key, value, message", [
    ("minimum_dwell", "yes", r"driveability.minimum_dwell = 'yes': must be true or false"),
    ("minimum_dwell_s", -20.0, r"driveability.minimum_dwell_s = -20.0: out of range; must be > 0"),
    ("noise_torque_cap_until_kmh", 10.0, r"driveability.noise_engine_off_below_kmh = 20.0: must be < "
                                         r"driveability.noise_torque_cap_until_kmh = 10.0"),
    ("high_speed_release_below_kmh", 120.0, r"driveability.high_speed_release_below_kmh = 120.0: must be <="),
    ("soc_margin", 2.0, r"driveability.soc_margin = 2.0: out of range; must be in \[0, 1\]"),
])
def test_bad_driveability_config(key, value, message):
    import yaml

    raw = yaml.safe_load(hevjax._config.default_strategies_path().read_text())
    raw["driveability"][key] = value
    with pytest.raises(ValueError, match=message):
        hevjax.load_strategy_config(raw)


def test_wrapped_controller_without_rules_is_unchanged(params):
    cycles = hevjax.load_cycles("nedc")
    ecms = hevjax.ECMS(s0=jnp.asarray(2.97), kp=jnp.asarray(3.0), psi=jnp.asarray(0.0))
    never = hevjax.HighSpeedRule(inner=ecms, on_above=jnp.asarray(1e3), release_below=jnp.asarray(1e3))
    a, b = hevjax.simulate_cycles(params, ecms, cycles), hevjax.simulate_cycles(params, never, cycles)
    np.testing.assert_array_equal(np.asarray(a.fuel), np.asarray(b.fuel))


@pytest.mark.slow
def test_cli_simulate_with_rules_from_config(tmp_path):
    import json

    import yaml

    from hevjax._cli import main

    raw = yaml.safe_load(hevjax._config.default_strategies_path().read_text())
    raw["driveability"]["minimum_dwell"] = True
    cfg = tmp_path / "strategies.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    out = tmp_path / "sim.json"
    assert main(["simulate", "--strategy", "ecms", "--cycles", "artemis_urban", "--strategy-config", str(cfg),
                 "--json", str(out), "--quiet"]) == 0
    r = json.loads(out.read_text())
    assert r["driveability"] == ["minimum_dwell"] and r["rule_counts"]["dwell_held_steps"] > 0
    shorts = sum(v for k, v in r["rule_counts"].items() if k.startswith("short_by"))
    assert shorts == r["short_dwell_times"]
