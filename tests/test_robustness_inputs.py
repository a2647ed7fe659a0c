"""Inputs checked with clear messages (issue 15): YAML floats and aliases, plausibility
warnings, cycle files (encoding, blank lines, names, slopes) and the time-step check."""

import copy
import math
import pathlib
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

import hevjax
from hevjax._config import (
    PlausibilityWarning,
    _UniqueKeyLoader,
    default_config_path,
    load_config,
    load_strategy_config,
    plausibility_errors,
)
from hevjax._cycles import MAX_SLOPE, check_time_step, resample_cycle
from hevjax._data import read_engine_testpoints

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture
def raw():
    return yaml.safe_load(default_config_path().read_text())


@pytest.fixture(scope="module")
def wltc():
    return hevjax.load_cycle("wltc_class3b")


def _csv(tmp_path, text, name="c.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


# ------------------------------------------------------------------ YAML 1.2 floats


@pytest.mark.parametrize("text, value", [
    ("1e-3", 1e-3), ("1E+5", 1e5), (".5", 0.5), ("-2.5e-4", -2.5e-4), ("-.5", -0.5), ("1.5e3", 1500.0),
    ("+2e0", 2.0), ("9.48e-5", 9.48e-5),
])
def test_yaml_12_floats(text, value):
    got = yaml.load(f"x: {text}", Loader=_UniqueKeyLoader)["x"]
    assert isinstance(got, float) and got == value


@pytest.mark.parametrize("text, value", [("53", 53), ("-3", -3), ("1e", "1e"), ("e5", "e5"), ("abc", "abc")])
def test_yaml_non_floats_unchanged(text, value):
    got = yaml.load(f"x: {text}", Loader=_UniqueKeyLoader)["x"]
    assert got == value and type(got) is type(value)


def test_yaml_float_resolver_is_subclass_local():
    assert yaml.safe_load("x: 1e-3")["x"] == "1e-3"  # PyYAML's own SafeLoader untouched


def test_config_with_exponent_floats(tmp_path):
    text = default_config_path().read_text()
    text = text.replace("rolling_coefficient_speed_s_per_m: 9.48e-5", "rolling_coefficient_speed_s_per_m: 1e-4")
    text = text.replace("mass_kg: 1930.0", "mass_kg: 1.93e3")
    text = text.replace("soc_min: 0.30", "soc_min: .30")
    cfg = _csv(tmp_path, text, "car.yaml")
    spec = load_config(cfg)
    assert spec.chassis.rolling_coefficient_speed == 1e-4
    assert spec.chassis.mass == 1930.0
    assert spec.battery.soc_min == 0.30
    assert spec.battery.modules_in_series == 53 and isinstance(spec.battery.modules_in_series, int)


# ------------------------------------------------------------------ YAML anchors and aliases


def test_alias_bomb_fails_fast(tmp_path):
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, 10):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    bomb = _csv(tmp_path, "\n".join(lines) + "\n", "bomb.yaml")
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"bomb\.yaml: line 1, column 5: YAML anchor &a0: "
                                         r"anchors and aliases are not allowed"):
        load_config(bomb)
    with pytest.raises(ValueError, match=r"bomb\.yaml: .*anchors and aliases are not allowed"):
        load_strategy_config(bomb)
    assert time.perf_counter() - start < 5


def test_alias_refused(tmp_path):
    # an alias to an undefined anchor is refused as an alias (before the composer's own error)
    cfg = _csv(tmp_path, "name: *car\n", "alias.yaml")
    with pytest.raises(ValueError, match=r"alias\.yaml: line 1, column 7: YAML alias \*car: "
                                         r"anchors and aliases are not allowed"):
        load_config(cfg)


# ------------------------------------------------------------------ plausibility warnings


@pytest.mark.parametrize("section, key, value, message", [
    ("chassis", "mass_kg", 1.93, r"chassis\.mass_kg = 1\.93 kg: implausible for a passenger car; "
                                 r"plausible: 500 to 5000 kg"),
    ("chassis", "mass_kg", 19300.0, r"chassis\.mass_kg = 19300\.0 kg: .*500 to 5000 kg"),
    ("engine", "max_power_kw", 150000.0, r"engine\.max_power_kw = 150000\.0 kW: .*plausible: 5 to 1000 kW"),
    ("engine", "max_power_kw", 0.15, r"engine\.max_power_kw = 0\.15 kW: .*plausible: 5 to 1000 kW"),
    ("motor", "max_power_kw", 42000.0, r"motor\.max_power_kw = 42000\.0 kW: .*plausible: 5 to 1000 kW"),
    ("battery", "capacity_ah", 5000.0, r"battery\.capacity_ah = 5000\.0 Ah: .*plausible: 0\.5 to 200 Ah"),
    ("battery", "module_capacity_ah", 6500.0, r"battery\.module_capacity_ah = 6500\.0 Ah: .*0\.5 to 200 Ah"),
])
def test_implausible_config_warns(raw, section, key, value, message):
    bad = copy.deepcopy(raw)
    bad[section][key] = value
    with pytest.warns(PlausibilityWarning, match=message) as record:
        spec = load_config(bad)
    assert spec.name == "scenic"  # a warning, not an error: the spec is built
    assert "(config <dict>; check the unit)" in str(record[0].message)
    assert record[0].filename == __file__  # attributed to the caller, not to hevjax
    with plausibility_errors(), pytest.raises(ValueError, match=message):
        load_config(bad)
    with plausibility_errors(), pytest.raises(PlausibilityWarning):
        load_config(bad)


def test_plausibility_errors_restores_filters(raw):
    bad = copy.deepcopy(raw)
    bad["chassis"]["mass_kg"] = 1.93
    with plausibility_errors(False), pytest.warns(PlausibilityWarning):
        load_config(bad)
    with plausibility_errors():
        pass
    with pytest.warns(PlausibilityWarning):  # strict mode ended with the block
        load_config(bad)


def test_config_file_warning_names_the_file(tmp_path):
    text = default_config_path().read_text().replace("mass_kg: 1930.0", "mass_kg: 1.93")
    cfg = _csv(tmp_path, text, "slip.yaml")
    with pytest.warns(PlausibilityWarning, match=r"chassis\.mass_kg = 1\.93 kg: .*config .*slip\.yaml"):
        load_config(cfg)


@pytest.mark.parametrize("path", [default_config_path(), REPO / "configs" / "scenic.yaml"])
def test_shipped_configs_do_not_warn(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_config(path)
        load_strategy_config(path.with_name("strategies.yaml"))


def test_shipped_cycles_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in hevjax.shipped_cycles():
            hevjax.load_cycle(name)
        assert len(hevjax.load_random100()) == 100


# ------------------------------------------------------------------ cycle slopes


@pytest.mark.parametrize("column, value, message", [
    ("slope_rad", "3", r"row 2 column slope_rad: 3 rad \(172 deg\) \(1 sample\(s\) beyond the range\); "
                       r"implausible for a road; plausible: within \+-0\.4229 rad \(\+-24\.2 deg, \+-45 % grade\)"),
    ("slope_rad", "-0.5", r"row 2 column slope_rad: -0\.5 rad"),
    ("grade_pct", "50", r"row 2 column grade_pct: 50 % grade .*within \+-0\.4229 rad"),
    ("grade_pct", "-300", r"row 2 column grade_pct: -300 % grade"),
])
def test_steep_slope_warns(tmp_path, column, value, message):
    path = _csv(tmp_path, f"time_s,speed_kmh,{column}\n0,0,0\n1,3.6,{value}\n2,0,0\n")
    with pytest.warns(PlausibilityWarning, match=message):
        cycle = hevjax.load_cycle_csv(path)
    assert cycle.n_steps == 2
    with plausibility_errors(), pytest.raises(ValueError, match=r"c\.csv.*" + message):
        hevjax.load_cycle_csv(path)


@pytest.mark.parametrize("column, value", [("grade_pct", "45"), ("grade_pct", "-45"),
                                           ("slope_rad", repr(MAX_SLOPE)), ("slope_rad", "-0.42")])
def test_slope_at_the_limit_is_quiet(tmp_path, column, value):
    path = _csv(tmp_path, f"time_s,speed_kmh,{column}\n0,0,0\n1,3.6,{value}\n2,0,0\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        hevjax.load_cycle_csv(path)
    assert MAX_SLOPE == pytest.approx(math.atan(0.45))


# ------------------------------------------------------------------ cycle files


def test_binary_cycle_file(tmp_path):
    path = tmp_path / "binary.csv"
    path.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(ValueError, match=r"cycle file '.*binary\.csv' is not a text CSV file: it cannot be "
                                         r"decoded as UTF-8 \(byte 0x80 at line 2, offset 128\)"):
        hevjax.load_cycle_csv(path)
    path.write_bytes(b"time_s,speed_kmh\n0,0\n1,\xff\xfe\n")
    with pytest.raises(ValueError, match=r"cycle file '.*binary\.csv' is not a text CSV file: it cannot be "
                                         r"decoded as UTF-8 \(byte 0xff at line 3, offset 23\); allowed: a "
                                         r"UTF-8 text CSV file"):
        hevjax.load_cycle_csv(path)
    path.write_bytes(b"\xef\xbb\xbftime_s,speed_kmh\n0,0\n1,\xff\n")
    with pytest.raises(ValueError, match=r"\(byte 0xff at line 3, offset 26\)"):
        hevjax.load_cycle_csv(path)
    path.write_bytes(b"time_s,speed_kmh\n0,0\n1,\x002\n")
    with pytest.raises(ValueError, match=r"cycle file '.*binary\.csv' is not a text CSV file: it holds NUL "
                                         r"bytes"):
        hevjax.load_cycle(path)


def test_binary_map_file(tmp_path):
    path = tmp_path / "engine.csv"
    path.write_bytes(b"speed_rpm,torque_Nm,fuel_g_per_s\n1000,\xff\n")
    with pytest.raises(ValueError, match=r"engine\.csv: not a text CSV file"):
        read_engine_testpoints(path)


@pytest.mark.parametrize("tail", ["\n", "\n\n\n", "\r\n\r\n", "  \n,\n", " "])
def test_trailing_blank_lines_accepted(tmp_path, tail):
    path = tmp_path / "c.csv"
    path.write_bytes(("time_s,speed_kmh\n0,0\n1,3.6\n2,0\n" + tail).encode())
    cycle = hevjax.load_cycle_csv(path)
    np.testing.assert_allclose(cycle.speed, [0, 1, 0])


def test_blank_line_in_the_middle(tmp_path):
    path = _csv(tmp_path, "time_s,speed_kmh\n0,0\n\n1,3.6\n2,0\n")
    with pytest.raises(ValueError, match=r"c\.csv' row 2: blank line; allowed: blank lines only at the end"):
        hevjax.load_cycle_csv(path)


def test_utf8_bom_accepted(tmp_path):
    path = tmp_path / "bom.csv"
    path.write_bytes(b"\xef\xbb\xbftime_s,speed_kmh\n0,0\n1,3.6\n")
    assert hevjax.load_cycle_csv(path).n_steps == 1


@pytest.mark.parametrize("name, close", [
    ("wltc", r"did you mean wltc_class3a, wltc_class3b\?"),
    ("udds2", r"did you mean udds\?"),
    ("WLTC_class3b", r"did you mean wltc_class3b, wltc_class3a\?"),
    ("ftp75", r"did you mean ftp75_nosoak\?"),
])
def test_unknown_cycle_suggests_names(name, close):
    with pytest.raises(ValueError, match=rf"cycle '{name}' is neither a shipped cycle nor an existing CSV "
                                         rf"file; {close} shipped: artemis"):
        hevjax.load_cycles(f"udds,{name}")
    with pytest.raises(ValueError, match=close):
        hevjax.load_cycle(name)


def test_unknown_cycle_without_close_name():
    with pytest.raises(ValueError, match=r"cycle 'zzzzqqq' is neither .*CSV file; shipped: ") as err:
        hevjax.load_cycle("zzzzqqq")
    assert "did you mean" not in str(err.value)


def test_sampling_message_names_the_cli_flag(tmp_path):
    path = _csv(tmp_path, "time_s,speed_kmh\n0,0\n1,3.6\n3,10.8\n4,0\n")
    with pytest.raises(ValueError, match=r"row 3: time_s 3 after 1; allowed: increasing in uniform steps of "
                                         r"1 s; to interpolate onto 1 s steps, pass resample=True "
                                         r"\(CLI: --resample\)"):
        hevjax.load_cycle_csv(path)


def test_zero_distance_cycle_loads(tmp_path):
    path = _csv(tmp_path, "time_s,speed_kmh\n0,0\n1,0\n2,0\n3,0\n")
    cycle = hevjax.load_cycle_csv(path)
    assert cycle.n_steps == 3 and cycle.distance == 0.0
    s = hevjax.cycle_statistics(cycle)
    assert s["distance_km"] == 0 and s["mean_speed_kmh"] == 0 and s["stop_share"] == 1


# ------------------------------------------------------------------ time step


def test_check_time_step(params, wltc):
    check_time_step(wltc, params)
    check_time_step([wltc, wltc], 1.0)
    slow = eqx.tree_at(lambda p: p.time_step, params, jnp.asarray(2.0))
    message = (r"cycle 'wltc_class3b' is sampled every 1 s but the vehicle's time step is 2 s "
               r"\(simulation\.time_step_s\); resample the cycle \(resample_cycle / CLI --resample\) "
               r"or change the vehicle's simulation\.time_step_s")
    with pytest.raises(ValueError, match=message):
        check_time_step([wltc], slow)
    with pytest.raises(ValueError, match=r"cycle 'wltc_class3b' is sampled every 0\.5 s but the vehicle's "
                                         r"time step is 1 s"):
        check_time_step(resample_cycle(wltc, 0.5), params)
    check_time_step(resample_cycle(wltc, 2.0), slow)


def test_check_time_step_under_jit(wltc):
    out = jax.jit(lambda dt: (check_time_step(wltc, dt), dt)[1])(2.0)  # traced: skipped
    assert float(out) == 2.0


def test_check_time_step_on_loaded_half_second_cycle(tmp_path, params, wltc):
    path = tmp_path / "wltc.csv"
    path.write_text(hevjax.cycle_csv_text(wltc))
    half = hevjax.load_cycle_csv(path, time_step=0.5, resample=True)
    assert half.time_step == 0.5 and half.distance == pytest.approx(wltc.distance, rel=1e-6)
    with pytest.raises(ValueError, match=r"sampled every 0\.5 s but the vehicle's time step is 1 s"):
        check_time_step(half, params)


def test_resample_cycle(wltc):
    half = resample_cycle(wltc, 0.5)
    assert half.name == wltc.name and half.time_step == 0.5
    assert half.duration == wltc.duration and half.n_steps == 2 * wltc.n_steps
    assert half.distance == pytest.approx(wltc.distance, rel=1e-12)  # exact for a finer grid
    np.testing.assert_allclose(resample_cycle(half, 1.0).speed, wltc.speed, atol=1e-12)
    double = resample_cycle(wltc, 2.0)
    assert double.duration == wltc.duration and double.time_step == 2.0
    assert double.distance == pytest.approx(wltc.distance, rel=0.01)
    same = resample_cycle(wltc, 1.0)
    np.testing.assert_array_equal(same.speed, wltc.speed)
    assert same.speed is not wltc.speed


def test_resample_cycle_duration_not_a_multiple():
    c = hevjax.Cycle(name="c", speed=np.array([0.0, 2.0, 4.0, 4.0]), slope=np.array([0.0, 0.1, 0.2, 0.2]))
    r = resample_cycle(c, 2.0)
    assert r.duration == 4.0  # 3 s rounded up to the next multiple, last sample held
    np.testing.assert_allclose(r.speed, [0.0, 4.0, 4.0])
    np.testing.assert_allclose(r.slope, [0.0, 0.2, 0.2])


@pytest.mark.parametrize("step", [0, -1, float("nan"), float("inf")])
def test_resample_cycle_bad_step(wltc, step):
    with pytest.raises(ValueError, match=r"resample_cycle: time_step = .* s; allowed: a finite number > 0"):
        resample_cycle(wltc, step)
