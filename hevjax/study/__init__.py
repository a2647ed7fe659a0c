"""The study (thesis chapters 3 and 4) as a pipeline: calibration grids and rules, tables, figures.

``reproduce`` composes them; ``experiments/*_report.py`` call the same pieces.
"""

from ._calibration import (
    BETAS as BETAS,
    DWELL_BETAS as DWELL_BETAS,
    DWELL_TIMES as DWELL_TIMES,
    ECMS_KPS as ECMS_KPS,
    ECMS_KPS_DWELL_EXTRA as ECMS_KPS_DWELL_EXTRA,
    ECMS_KPS_FINE as ECMS_KPS_FINE,
    ECMS_PSI_CAL as ECMS_PSI_CAL,
    EVENT_LIMIT as EVENT_LIMIT,
    MATCH_EVENTS_PER_MIN as MATCH_EVENTS_PER_MIN,
    SDP_ALPHA_BETA as SDP_ALPHA_BETA,
    SDP_ALPHAS as SDP_ALPHAS,
    StudyCalibration as StudyCalibration,
    events_target as events_target,
    lowest_fuel as lowest_fuel,
    lowest_fuel_meeting_soc as lowest_fuel_meeting_soc,
    meets_soc_constraints as meets_soc_constraints,
    smallest_meeting_soc as smallest_meeting_soc,
    smallest_within_events as smallest_within_events,
)

# the rest on first use: the command line reads the grids at start-up, and needs no more of the study
_LAZY = {"reproduce": ("_pipeline", "reproduce"), "Study": ("_pipeline", "Study"),
         "EcmsGrid": ("_pipeline", "EcmsGrid"), "ecms_grid": ("_pipeline", "ecms_grid"),
         "matched_kp": ("_pipeline", "matched_kp"), "sdp_calibration": ("_pipeline", "sdp_calibration"),
         "sdp_sweep_figures": ("_pipeline", "sdp_sweep_figures"),
         "ecms_sweep_figures": ("_pipeline", "ecms_sweep_figures"), "sweep_panels": ("_figures", "sweep_panels"),
         "Table": ("_tables", "Table"), "strategy_row": ("_tables", "strategy_row"),
         "sweep_table": ("_tables", "sweep_table"),
         "write_tables": ("_tables", "write_tables"), "figures": ("_figures", None), "tables": ("_tables", None)}


def __getattr__(name):
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    module, attr = _LAZY[name]
    found = importlib.import_module(f"{__name__}.{module}")
    return found if attr is None else getattr(found, attr)


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
