"""Vehicle config loading/validation and component-map readers."""

import copy
import dataclasses
import math
import pathlib

import numpy as np
import pytest
import yaml

from hevjax._config import VehicleSpec, default_config_path, load_config
from hevjax._data import (
    data_path,
    read_battery_table,
    read_engine_testpoints,
    read_motor_map,
    resolve_map,
)

REPO = pathlib.Path(__file__).resolve().parents[1]
RPM = math.pi / 30


@pytest.fixture
def raw():
    """The shipped config as a plain dict, fresh for each test."""
    return yaml.safe_load(default_config_path().read_text())


# ------------------------------------------------------------ shipped config


def test_shipped_copy_identical_to_configs_dir():
    assert default_config_path().read_bytes() == (REPO / "configs" / "scenic.yaml").read_bytes()


def test_shipped_config_loads_and_converts():
    spec = load_config()
    assert isinstance(spec, VehicleSpec)
    assert spec.name == "scenic"
    assert spec.source == str(default_config_path())
    assert spec.chassis.mass == 1930.0
    assert spec.chassis.brake_torque_limit == -4000.0
    assert spec.engine.max_power == 150000.0
    assert spec.motor.max_power == 42000.0
    assert spec.engine.max_speed == pytest.approx(6300 * math.pi / 30)
    assert spec.engine.idle_speed == pytest.approx(750 * RPM)
    assert spec.fuel.density == pytest.approx(745.0)
    assert spec.fuel.lhv == pytest.approx(42.23e6)
    assert spec.battery.capacity == pytest.approx(18000.0)
    assert spec.battery.module_capacity == pytest.approx(6.5 * 3600)
    assert spec.battery.modules_in_series == 53 and isinstance(spec.battery.modules_in_series, int)
    tr = spec.transmission
    assert isinstance(tr.gear_ratios, tuple) and len(tr.gear_ratios) == 6
    assert tr.shift_up_speed[-1] == pytest.approx(5000 * RPM)
    assert spec.simulation.time_step == 1.0
    for m in (spec.engine, spec.motor, spec.battery):
        assert m.map_path.is_file()
    assert spec.battery.map_path.name == "battery_advisor_ess_nimh7_panasonic_prismatic_6p5ah_rc_26C.csv"
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.chassis.mass = 1.0


def test_load_from_path_str_and_dict_agree(raw):
    a = load_config(str(REPO / "configs" / "scenic.yaml"))
    b = load_config(raw)
    assert b.source == "<dict>"
    assert dataclasses.replace(a, source="") == dataclasses.replace(b, source="")


def test_map_given_as_path(raw, tmp_path):
    src = data_path("maps", "engine_epa_2013_ford_1p6l_ecoboost_testpoints.csv")
    dst = tmp_path / "my_engine.csv"
    dst.write_bytes(src.read_bytes())
    raw["engine"]["map"] = str(dst)
    assert load_config(raw).engine.map_path == dst
    # relative to the YAML file's folder
    raw["engine"]["map"] = "my_engine.csv"
    cfg = tmp_path / "car.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    assert load_config(cfg).engine.map_path == dst


# ---------------------------------------------------------------- bad configs


def _set(d, path, value):
    *head, last = path
    for k in head:
        d = d[k]
    d[last] = value


def _del(d, path):
    *head, last = path
    for k in head:
        d = d[k]
    del d[last]


BAD = [
    # (id, mutation, regex matching key, value and allowed)
    ("unknown_key", lambda d: _set(d, ["chassis", "mass_lb"], 4000),
     r"chassis\.mass_lb: unknown key \(value 4000\); allowed keys of chassis: mass_kg, wheel_radius_m"),
    ("missing_key", lambda d: _del(d, ["engine", "max_power_kw"]),
     r"engine\.max_power_kw: missing key; section engine needs: .*max_power_kw"),
    ("unknown_section", lambda d: _set(d, ["trailer"], {}),
     r"trailer: unknown section .*allowed top-level keys: name, chassis"),
    ("missing_section", lambda d: _del(d, ["fuel"]),
     r"fuel: missing top-level key; top level needs: .*fuel"),
    ("string_number", lambda d: _set(d, ["chassis", "mass_kg"], "1930"),
     r"chassis\.mass_kg = '1930': must be a finite number > 0; got str"),
    ("bool_number", lambda d: _set(d, ["environment", "gravity_m_s2"], True),
     r"environment\.gravity_m_s2 = True: must be a finite number > 0; got bool, which is not a number"),
    ("nan", lambda d: _set(d, ["chassis", "drag_area_m2"], float("nan")),
     r"chassis\.drag_area_m2 = nan: must be a finite number > 0"),
    ("inf_in_list", lambda d: _set(d, ["transmission", "gear_ratios", 2], float("inf")),
     r"transmission\.gear_ratios\[2\] = inf: must be a finite number > 0"),
    ("negative_mass", lambda d: _set(d, ["chassis", "mass_kg"], -1930.0),
     r"chassis\.mass_kg = -1930\.0: out of range; must be > 0"),
    ("efficiency_gt_1", lambda d: _set(d, ["transmission", "differential_efficiency"], 1.02),
     r"transmission\.differential_efficiency = 1\.02: out of range; must be in \(0, 1\]"),
    ("list_efficiency_gt_1", lambda d: _set(d, ["transmission", "gear_efficiencies", 0], 1.5),
     r"transmission\.gear_efficiencies\[0\] = 1\.5: out of range; must be in \(0, 1\]"),
    ("soc_outside_unit", lambda d: _set(d, ["battery", "soc_max"], 1.2),
     r"battery\.soc_max = 1\.2: out of range; must be in \[0, 1\]"),
    ("soc_min_ge_max", lambda d: _set(d, ["battery", "soc_min"], 0.7),
     r"battery\.soc_min = 0\.7: must be < battery\.soc_max = 0\.7"),
    ("soc_initial_outside_window", lambda d: _set(d, ["battery", "soc_initial"], 0.9),
     r"battery\.soc_initial = 0\.9: must lie in \[battery\.soc_min, battery\.soc_max\] = \[0\.3, 0\.7\]"),
    ("unsorted_gears", lambda d: _set(d, ["transmission", "gear_ratios", 3], 1.5),
     r"transmission\.gear_ratios = \[3\.9091, 2\.1053, 1\.3871, 1\.5, .*: must be sorted strictly decreasing"),
    ("wrong_length_gear_eff", lambda d: d["transmission"]["gear_efficiencies"].pop(),
     r"transmission\.gear_efficiencies = \[0\.97, 0\.97, 0\.97, 0\.97, 0\.97\]: must have the same length "
     r"as transmission\.gear_ratios \(6 entries\), got 5"),
    ("too_many_gears", lambda d: _set(d, ["transmission", "gear_ratios"], [11.0 - i for i in range(11)]),
     r"transmission\.gear_ratios = \[11\.0, .*: must have 1 to 10 entries, got 11"),
    ("shift_down_ge_up", lambda d: _set(d, ["transmission", "shift_down_speed_rpm", 3], 3000),
     r"transmission\.shift_down_speed_rpm\[3\] = 3000: must be < transmission\.shift_up_speed_rpm\[3\] = 3000"),
    ("unknown_map", lambda d: _set(d, ["engine", "map"], "engine_v12_unobtainium"),
     r"engine\.map = 'engine_v12_unobtainium': neither a shipped engine map nor an existing CSV file; "
     r"allowed: one of the shipped names \[engine_epa_2013_ford_1p6l_ecoboost\]"),
    ("motor_min_torque_positive", lambda d: _set(d, ["motor", "min_torque_nm"], 140.0),
     r"motor\.min_torque_nm = 140\.0: out of range; must be < 0"),
    ("brake_limit_positive", lambda d: _set(d, ["chassis", "brake_torque_limit_nm"], 10.0),
     r"chassis\.brake_torque_limit_nm = 10\.0: out of range; must be <= 0"),
    ("negative_rolling", lambda d: _set(d, ["chassis", "rolling_coefficient"], -0.01),
     r"chassis\.rolling_coefficient = -0\.01: out of range; must be >= 0"),
    ("list_for_scalar", lambda d: _set(d, ["fuel", "lhv_mj_per_kg"], [42.0]),
     r"fuel\.lhv_mj_per_kg = \[42\.0\]: must be a single number > 0, not a list"),
    ("scalar_for_list", lambda d: _set(d, ["transmission", "gear_ratios"], 3.9),
     r"transmission\.gear_ratios = 3\.9: must be a list of numbers, each > 0; got float"),
    ("idle_ge_max_speed", lambda d: _set(d, ["engine", "idle_speed_rpm"], 7000.0),
     r"engine\.idle_speed_rpm = 7000\.0: must be < engine\.max_speed_rpm = 6300\.0"),
    ("modules_float", lambda d: _set(d, ["battery", "modules_in_series"], 50.5),
     r"battery\.modules_in_series = 50\.5: must be an integer > 0; got float"),
    ("modules_zero", lambda d: _set(d, ["battery", "modules_in_series"], 0),
     r"battery\.modules_in_series = 0: out of range; must be > 0"),
    ("zero_scale", lambda d: _set(d, ["motor", "speed_scale"], 0.0),
     r"motor\.speed_scale = 0\.0: out of range; must be > 0"),
    ("zero_time_step", lambda d: _set(d, ["simulation", "time_step_s"], 0),
     r"simulation\.time_step_s = 0: out of range; must be > 0"),
    ("empty_name", lambda d: _set(d, ["name"], ""),
     r"name = '': must be a non-empty string"),
    ("section_not_mapping", lambda d: _set(d, ["environment"], [1.2, 9.8]),
     r"environment = \[1\.2, 9\.8\]: must be a mapping with keys air_density_kg_m3, gravity_m_s2"),
    ("map_not_string", lambda d: _set(d, ["motor", "map"], 42),
     r"motor\.map = 42: must be a shipped map name or a path to a CSV file"),
    ("launch_below_idle", lambda d: _set(d, ["engine", "launch_speed_rpm"], 600.0),
     r"engine\.launch_speed_rpm = 600\.0: must lie in \[engine\.idle_speed_rpm, engine\.max_speed_rpm\) = "
     r"\[750\.0, 6300\.0\)"),
    ("launch_negative", lambda d: _set(d, ["engine", "launch_speed_rpm"], -1500.0),
     r"engine\.launch_speed_rpm = -1500\.0: out of range; must be > 0"),
    ("trace_miss_negative", lambda d: _set(d, ["trace_miss", "speed_mps"], -1.0),
     r"trace_miss\.speed_mps = -1\.0: out of range; must be >= 0"),
    ("trace_miss_unknown_key", lambda d: _set(d, ["trace_miss", "distance_m"], 5.0),
     r"trace_miss\.distance_m: unknown key \(value 5\.0\); allowed keys of trace_miss: distance_fraction, "
     r"time_fraction, speed_mps"),
]


def test_launch_speed_and_trace_miss_may_be_left_out_with_their_documented_defaults(raw):
    """A vehicle config written before the launch and the trace-miss tolerance still loads: the
    defaults (hevjax/data/SOURCES.md) are those of the shipped config."""
    old = copy.deepcopy(raw)
    del old["engine"]["launch_speed_rpm"]
    del old["trace_miss"]
    a, b = load_config(old), load_config(raw)
    assert a.engine.launch_speed == b.engine.launch_speed == pytest.approx(1500 * 3.141592653589793 / 30)
    assert a.trace_miss == b.trace_miss
    assert (b.trace_miss.distance_fraction, b.trace_miss.time_fraction, b.trace_miss.speed) == (1e-3, 1e-3, 1.0)


@pytest.mark.parametrize("mutate, pattern", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_config(raw, mutate, pattern):
    bad = copy.deepcopy(raw)
    mutate(bad)
    with pytest.raises(ValueError, match=pattern):
        load_config(bad)


def test_bad_yaml_file(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("chassis: [1, 2\n")
    with pytest.raises(ValueError, match=r"broken\.yaml: cannot parse config as YAML"):
        load_config(p)
    p.write_text("- just\n- a list\n")
    with pytest.raises(ValueError, match=r"broken\.yaml: top level must be a mapping .*got list"):
        load_config(p)
    p.write_text("name: a\nname: b\n")
    with pytest.raises(ValueError, match=r"broken\.yaml: .*duplicate key 'name'"):
        load_config(p)


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match=r"config file not found: .*nope\.yaml"):
        load_config(tmp_path / "nope.yaml")


def test_bad_source_type():
    with pytest.raises(TypeError):
        load_config(42)


# ---------------------------------------------------------------- map files


def test_resolve_shipped_names():
    assert resolve_map("engine", "engine_epa_2013_ford_1p6l_ecoboost", "engine.map").name == (
        "engine_epa_2013_ford_1p6l_ecoboost_testpoints.csv")
    assert resolve_map("motor", "motor_advisor_mc_pm49_honda_49kw", "motor.map").name == (
        "motor_advisor_mc_pm49_honda_49kw_efficiency_long.csv")
    with pytest.raises(ValueError, match=r"battery\.map = 'engine_epa_2013_ford_1p6l_ecoboost'"):
        resolve_map("battery", "engine_epa_2013_ford_1p6l_ecoboost", "battery.map")


def test_shipped_maps_read():
    spec = load_config()
    e = read_engine_testpoints(spec.engine.map_path)
    assert e["speed_rpm"].dtype == np.float64 and e["speed_rpm"].shape == e["fuel_g_per_s"].shape
    assert len(np.unique(e["speed_rpm"])) == 17
    m = read_motor_map(spec.motor.map_path)
    assert m["efficiency"].shape == (m["speed_rpm"].size, m["torque_nm"].size) == (18, 20)
    assert np.all(np.diff(m["speed_rpm"]) > 0) and np.all(np.diff(m["torque_nm"]) > 0)
    assert m["torque_nm"][0] < 0 < m["torque_nm"][-1]
    b = read_battery_table(spec.battery.map_path)
    assert set(b) == {"soc", "voc_v", "r_discharge_ohm", "r_charge_ohm"}
    assert b["soc"][0] == 0.0 and b["soc"][-1] == 1.0 and b["voc_v"][7] == pytest.approx(7.886)  # SOC 0.5
    # the RC model's instantaneous resistance Rt + Re Rc / (Re + Rc), for charge and discharge alike
    r = 0.009304 + 0.009488 * 0.004005 / (0.009488 + 0.004005)
    assert b["r_discharge_ohm"][7] == pytest.approx(r, rel=1e-12) and b["r_charge_ohm"][7] == pytest.approx(r, rel=1e-12)
    old = read_battery_table(spec.battery.map_path.parent / "battery_advisor_ess_nimh6_panasonic_spiral_6p5ah_25C.csv")
    assert old["voc_v"][5] == pytest.approx(7.6909) and old["r_charge_ohm"][5] == pytest.approx(0.0196)


ENGINE_OK = "speed_rpm,torque_Nm,fuel_g_per_s\n1000,10,0.2\n1000,50,0.6\n2000,10,0.4\n2000,50,1.1\n"
MOTOR_OK = ("speed_rpm,torque_Nm,efficiency\n"
            "0,-10,0.6\n0,10,0.6\n1000,-10,0.9\n1000,10,0.9\n")
BATTERY_OK = ("soc,voc_V_per_module,r_discharge_ohm_per_module,r_charge_ohm_per_module\n"
              "0.0,7.2,0.03,0.02\n0.5,7.6,0.03,0.02\n1.0,8.3,0.03,0.02\n")

BAD_MAPS = [
    ("engine_ok", read_engine_testpoints, ENGINE_OK, None),
    ("engine_nan_fuel", read_engine_testpoints, ENGINE_OK.replace("1000,50,0.6", "1000,50,nan"),
     r"row 2, column fuel_g_per_s: value nan is not finite; allowed: finite numbers"),
    ("engine_text", read_engine_testpoints, ENGINE_OK.replace("2000,10,0.4", "2000,abc,0.4"),
     r"row 3, column torque_Nm: value 'abc' is not a number"),
    ("engine_missing_col", read_engine_testpoints, ENGINE_OK.replace("fuel_g_per_s", "fuel"),
     r"missing column\(s\) fuel_g_per_s; required columns: speed_rpm, torque_Nm, fuel_g_per_s"),
    ("engine_neg_torque", read_engine_testpoints, ENGINE_OK.replace("2000,50,1.1", "2000,-5,1.1"),
     r"row 4, column torque_Nm: value -5\.0 not allowed; must be >= 0"),
    ("engine_one_speed", read_engine_testpoints, ENGINE_OK.replace("2000", "1000"),
     r"column speed_rpm: 1 distinct speed.*must have at least 2 distinct speeds"),
    ("engine_lone_point", read_engine_testpoints, ENGINE_OK + "3000,10,0.5\n",
     r"row 5, column speed_rpm: speed\(s\) \[3000\.0\] have a single test point; must have at least 2 points per speed"),
    ("motor_ok", read_motor_map, MOTOR_OK, None),
    ("motor_not_rectangular", read_motor_map, MOTOR_OK.replace("1000,10,0.9\n", ""),
     r"not a rectangular grid: 1 missing point\(s\), first speed_rpm=1000\.0, torque_Nm=10\.0"),
    ("motor_duplicate", read_motor_map, MOTOR_OK + "0,10,0.7\n",
     r"row 5: duplicate grid point speed_rpm=0\.0, torque_Nm=10\.0"),
    ("motor_eff_gt_1", read_motor_map, MOTOR_OK.replace("1000,10,0.9", "1000,10,1.5"),
     r"row 4, column efficiency: value 1\.5 not allowed; must be in \(0, 1\]"),
    ("motor_positive_only", read_motor_map, MOTOR_OK.replace("-10", "5"),
     r"column torque_Nm: torque axis spans \[5\.0, 10\.0\]; must span negative and positive values"),
    ("battery_ok", read_battery_table, BATTERY_OK, None),
    ("battery_soc_not_increasing", read_battery_table, BATTERY_OK.replace("1.0,8.3", "0.5,8.3"),
     r"row 3, column soc: value 0\.5 not allowed; must be strictly increasing \(previous row: 0\.5\)"),
    ("battery_soc_gt_1", read_battery_table, BATTERY_OK.replace("1.0,8.3", "1.1,8.3"),
     r"row 3, column soc: value 1\.1 not allowed; must be in \[0, 1\]"),
    ("battery_zero_r", read_battery_table, BATTERY_OK.replace("0.5,7.6,0.03", "0.5,7.6,0.0"),
     r"row 2, column r_discharge_ohm_per_module: value 0\.0 not allowed; must be > 0"),
]


@pytest.mark.parametrize("reader, text, pattern", [b[1:] for b in BAD_MAPS], ids=[b[0] for b in BAD_MAPS])
def test_map_reader(tmp_path, reader, text, pattern):
    p = tmp_path / "map.csv"
    p.write_text(text)
    if pattern is None:
        out = reader(p)
        assert all(v.dtype == np.float64 for v in out.values())
        return
    with pytest.raises(ValueError, match=r"map\.csv: " + pattern):
        reader(p)


def test_strategy_config_fingerprint_is_of_the_settings_not_of_the_file(tmp_path):
    import hevjax

    shipped = hevjax.load_strategy_config()
    copy_path = tmp_path / "elsewhere" / "strategies.yaml"
    copy_path.parent.mkdir()
    copy_path.write_text(pathlib.Path(shipped.source).read_text())
    moved = hevjax.load_strategy_config(copy_path)
    assert moved.source != shipped.source
    assert hevjax.spec_fingerprint(moved) == hevjax.spec_fingerprint(shipped)
    raw = yaml.safe_load(copy_path.read_text())
    raw["ecms"]["kp"] = float(raw["ecms"]["kp"]) + 1.0
    copy_path.write_text(yaml.safe_dump(raw))
    assert hevjax.spec_fingerprint(hevjax.load_strategy_config(copy_path)) != hevjax.spec_fingerprint(shipped)
