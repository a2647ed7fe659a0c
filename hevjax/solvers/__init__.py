"""The generic solvers, usable without the vehicle: deterministic DP (public as ``hevjax.dp``)
and policy iteration for stochastic shortest paths. Private modules; the API is ``hevjax``.
"""
