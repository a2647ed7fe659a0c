"""hevjax: energy management of charge-sustaining parallel hybrids, at array speed.

The public API is re-exported here from private modules.
"""

from ._runtime import configure_xla_cpu as _configure_xla_cpu

_configure_xla_cpu()  # before any JAX computation starts the CPU backend (hevjax._runtime)

from ._moved import install as _install_old_paths, old_module as _old_module

_install_old_paths()  # hevjax._sdp and the other flat paths of earlier versions still import

from ._artefact import ArtefactError, CacheWarning
from ._results import (DPSolution, PMPSolution, PolicyAgreement, PolicyFit, PolicySizes, PsiMatch, Result,
                       SDPSolveInfo, StrategySummary)
from ._cache import (
    cache_dir,
    cache_info,
    clear_cache,
    compilation_cache_wanted,
    default_compilation_cache,
    disable_compilation_cache,
    enable_compilation_cache,
)
from .model._config import (
    PlausibilityWarning,
    VehicleSpec,
    default_config_path,
    default_strategies_path,
    load_config,
    load_strategy_config,
    plausibility_errors,
)
from .strategies._control import AbstractController, EngineConstraint, Heuristic, Thermal, enforce, least_unmet
from .strategies._ecms import ECMS, default_ecms_factor, match_psi
from .strategies._pmp import PMP, equivalence_factor, pmp_solve
from .cycles._cycles import (
    Cycle,
    CycleBatch,
    batch_cycles,
    check_time_step,
    cycle_csv_text,
    cycle_statistics,
    load_cycle,
    load_cycle_csv,
    load_cycles,
    load_random100,
    random100_kinds,
    random100_names,
    reference_cycles,
    resample_cycle,
    shipped_cycles,
)
from .model._params import (
    Battery,
    Chassis,
    Engine,
    Motor,
    TraceMissTolerance,
    Transmission,
    VehicleParams,
    load_vehicle,
    params_from_spec,
)
from .model._powertrain import (
    Control,
    Demand,
    DrivePoint,
    battery_stage,
    drive_stage,
    PowertrainState,
    Status,
    StepResult,
    battery_current,
    candidate_count,
    cycle_demand,
    engine_candidates,
    engine_fuel_rate,
    engine_max_torque,
    engine_speed,
    engine_torque_for_demand,
    engine_torque_limit,
    evaluate_candidates,
    gear_ratio,
    grid_demand,
    model_gear,
    motor_electric_power,
    motor_torque_limits,
    open_circuit_voltage,
    shift_gears,
    step,
    trace_miss_step,
    traction_force,
    wheel_demand,
)
from .model._metrics import trace_miss
from ._packing import PackedBatch, lane_layout, pack_cycles
from ._simulate import (
    Solution,
    Summary,
    fuel_l_per_100km,
    length_buckets,
    map_buckets,
    simulate,
    simulate_cycles,
    simulate_initial_soc,
    simulate_per_cycle,
    simulate_sweep,
    stack_controllers,
    to_numpy,
)
from ._sharding import device_mesh, resolve_devices
from .model._interp import interp1d, interp2d
from ._io import save_figure, write_atomic, write_csv, write_json
from ._provenance import provenance, spec_fingerprint
from .model._data import read_engine_testpoints
from . import _io
from ._limits import memory_limit_gb

__version__ = "0.1.0"

from ._runtime import freeze_imported_objects as _freeze_imported_objects

_freeze_imported_objects()  # last: the objects of the import, out of the collector's reach (hevjax._runtime)


# Imported on first use (PEP 562): simulating needs none of these modules (SDP, MLP policy, DP,
# driveability, calibration, cycle generation, the study), and importing them all would cost
# every process about 0.2 s. ``from hevjax import SDP`` and ``hevjax.SDP`` work as before.
_LAZY_NAMES = {
    ".strategies._calibrate": ("GradientCalibration", "calibrate_ecms_gradient",
        "calibrate_heuristic_gradient", "relaxed_heuristic_step", "relaxed_rollout", "relaxed_step"),
    "._derived": ("cached_driver_model", "cached_ecms_factor", "cached_lookahead_table", "cached_pmp_solve"),
    ".strategies._driveability": ("DecelerationRule", "HighSpeedRule", "MinimumDwell", "NoiseRules",
        "with_driveability"),
    ".strategies._ecms_predictive": ("LookaheadTable", "PredictiveECMS", "lookahead_table"),
    ".strategies._vehicle_dp": ("Replay", "dp_controls", "dp_solve_cycles", "vehicle_dp_model"),
    ".strategies._dwell_dp": ("dp_solve_cycles_dwell", "dwell_dp_model", "dwell_rules", "hold_steps",
        "replay_under_rules", "resolve_cycles_dwell"),
    ".cycles._generate": ("RANDOM100_MIX", "RANDOM100_SEED", "Plausibility", "classify",
        "compare_to_reference", "generate_cycles", "generate_random100", "random100_criteria", "ks_distance",
        "plausible", "reference_driver_model", "sample_traces", "write_cycle_set"),
    ".cycles._markov": ("DriverModel", "fit_driver_model", "load_driver_model", "save_driver_model",
        "describe_driver_model"),
    ".solvers._policy_iteration": ("AbstractMDP", "PIResult", "PISolution", "TabularMDP", "evaluate_policy",
        "evaluate_policy_krylov", "pi_result", "policy_iteration", "pi_result_code"),
    ".strategies._sdp": ("SDP", "SDP_GMRES_CYCLES", "SDP_GMRES_RESTART", "HybridSDP", "SDPGrid", "SDPMap",
        "build_sdp", "cached_sdp_map", "load_sdp_map", "save_sdp_map", "sdp_grid", "sdp_map_from_solution",
        "sdp_policy_iteration", "sdp_solve", "sdp_stage_tables", "fingerprint"),
    ".strategies._sdp_mlp": ("SDPMLP", "PolicyNet", "PolicyTraining", "SDPPolicy", "cached_sdp_policy",
        "fit_sdp_policy", "load_sdp_policy", "policy_nbytes", "read_policy_info", "save_sdp_policy",
        "size_report", "visit_weights", "sdp_policy_training_cycles"),
    ".study._runs": ("DEFAULT_COMPARE", "SOC_BOUND_MARGIN", "SOC_CORRECTION_OFFSETS", "add_gains",
        "build_strategy", "calibrate_ecms", "calibrate_sdp", "run_strategy", "summarize_runs", "sweep"),
    ".model._validation": ("engine_fit_report",),
}
_ALIASES = {"describe_driver_model": "describe", "pi_result_code": "result_code",  # name here: name there
            "sdp_stage_tables": "stage_tables", "sdp_policy_training_cycles": "training_cycles"}
_LAZY = {name: module for module, names in _LAZY_NAMES.items() for name in names} | {"plot": ".plot"}


def __getattr__(name):  # the names of _LAZY, then hevjax._sdp and the other old module paths, as attributes
    if name in _LAZY:
        import importlib

        module = importlib.import_module(_LAZY[name], __name__)
        value = module if name == "plot" else getattr(module, _ALIASES.get(name, name))
        globals()[name] = value  # later lookups find it without this function
        return value
    module = _old_module(name)
    if module is None:
        raise AttributeError(f"module 'hevjax' has no attribute {name!r}")
    return module


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
