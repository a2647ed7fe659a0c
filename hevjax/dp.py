"""Generic deterministic dynamic programming (public module): ``from hevjax import dp``.

See :mod:`hevjax._dp` and docs/dp.md for the methods and their treatment of infeasibility.
"""

from .solvers._dp import (
    AbstractBoundary,
    DPResult,
    DPSolution,
    LevelSet,
    Penalty,
    Prefer,
    SplitModel,
    Strict,
    UniformGrid,
    boundary_method,
    dp_backward,
    dp_forward,
    dp_solve,
    interpolate_cost,
    product_grid,
)

__all__ = ["AbstractBoundary", "DPResult", "DPSolution", "LevelSet", "Penalty", "Prefer", "SplitModel", "Strict", "UniformGrid",
           "boundary_method", "dp_backward", "dp_forward", "dp_solve", "interpolate_cost", "product_grid"]
