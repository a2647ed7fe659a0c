"""``hevjax reproduce`` (kept for old imports): the pipeline is :mod:`hevjax.study`."""

from .study import reproduce as reproduce, sweep_panels as sweep_panels  # noqa: F401
from .study._calibration import (
    BETAS,
    DWELL_BETAS,
    DWELL_TIMES,
    ECMS_KPS,
    ECMS_KPS_FINE,
    ECMS_PSI_CAL,
    EVENT_LIMIT,
    SDP_ALPHA_BETA,
    SDP_ALPHAS,
)
