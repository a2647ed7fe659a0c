"""Generic deterministic dynamic programming (public module): ``from hevjax import dp``.

See :mod:`hevjax._dp` for the method and its treatment of infeasibility.
"""

from ._dp import DPSolution, dp_backward, dp_forward, dp_solve, interpolate_cost, product_grid

__all__ = ["DPSolution", "dp_backward", "dp_forward", "dp_solve", "interpolate_cost", "product_grid"]
