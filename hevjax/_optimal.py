"""The old import path of PMP, ECMS and the vehicle DP (kept for users' imports): they live in
:mod:`hevjax.strategies._pmp`, :mod:`hevjax.strategies._ecms` and :mod:`hevjax.strategies._vehicle_dp`."""

from __future__ import annotations

from .strategies._control import (  # noqa: F401
    admissible,
    demand_impossible,
)
from .strategies._ecms import (  # noqa: F401
    ECMS,
    _search_psi,
    default_ecms_factor,
    match_psi,
)
from .strategies._pmp import (  # noqa: F401
    PMP,
    PMP_CANDIDATES,
    _UNMET,
    _minimise,
    equivalence_factor,
    pmp_solve,
)
from .strategies._vehicle_dp import (  # noqa: F401
    Replay,
    _dp_batch,
    _dp_into,
    dp_controls,
    dp_solve_cycles,
    vehicle_dp_model,
)
