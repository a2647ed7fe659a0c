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
    meets_soc_constraints as meets_soc_constraints,
    smallest_meeting_soc as smallest_meeting_soc,
    smallest_within_events as smallest_within_events,
)
from ._figures import sweep_panels as sweep_panels
from ._pipeline import reproduce as reproduce
from ._tables import Table as Table, strategy_row as strategy_row, write_tables as write_tables
from . import _figures as figures, _tables as tables  # noqa: E402  (hevjax.study.figures.*, .tables.*)
