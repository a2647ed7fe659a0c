"""PMP on hevjax's vehicle (thesis 2.20-2.25): ``H = fuel - lambda I_eff dt / Q`` minimised at
every step over the candidates of :func:`hevjax.engine_candidates` (engine off, or on at
``n_torques`` torques on ``[0, T_max]``), evaluated by the one powertrain step; ``lambda``
constant per cycle, found by bisection on the final SOC, vectorised over cycles with a fixed
number of iterations. The equivalent ECMS factor ``s = -lambda LHV / (Q V_oc(x_target))``
converts it to ``H = fuel + s P dt / LHV`` (:func:`equivalence_factor`).

A control is admissible when the step reports no Status bit; where no control can meet the
wheel demand at all (engine and motor at their limits), the full-torque controls are admitted
with the demand unmet (counted, as for every strategy).
"""

from __future__ import annotations

import threading

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._packing import pack_cycles
from .._results import PMPSolution
from .._simulate import bucket_threads, length_buckets, map_buckets, simulate_per_cycle
from ..model._powertrain import (
    CandidateTable,
    Control,
    Status,
    candidate_count,
    open_circuit_voltage,
)
from ._control import AbstractController, EngineConstraint, constrained_minimum

_UNMET = Status.DEMAND_UNMET


def _minimise(params, state, demand, n_torques, score, constraint=None) -> Control:
    """The admissible candidate of :func:`hevjax.engine_candidates` with the lowest
    ``score(results, controls)`` (within ``constraint`` when given); the least unmet demand when
    none is admissible (:func:`hevjax._control.least_unmet`)."""
    constraint = EngineConstraint.free() if constraint is None else constraint
    return constrained_minimum(params, state, demand, n_torques, score, constraint)


PMP_CANDIDATES = ("all", "grid", "pinned")


class PMP(AbstractController):
    """Pontryagin's minimum principle with a constant co-state ``costate`` (kg per unit SOC, < 0).

    ``candidates`` (static) chooses among :func:`hevjax.engine_candidates`: ``"all"`` (the
    default); ``"grid"``, without the exact-demand torque (the candidate set before it was
    added; for sensitivity studies); ``"pinned"``, engine off or exactly meeting the wheel
    demand alone (full torque where that saturates): the optimum without load-point
    shifting, to measure what shifting is worth."""

    costate: Float[Array, ""]
    n_torques: int = eqx.field(static=True, default=41)
    candidates: str = eqx.field(static=True, default="all")

    def __check_init__(self):
        if self.candidates not in PMP_CANDIDATES:
            raise ValueError(f"PMP.candidates = {self.candidates!r}; allowed: {', '.join(PMP_CANDIDATES)}")

    def step_table(self, params, demand):
        return CandidateTable.build(params, demand, self.n_torques)

    def step_constrained(self, params, state, controller_state, demand, constraint):
        n = self.n_torques

        def hamiltonian(r, controls):
            h = r.fuel + self.costate * (r.soc - state.soc)
            index = jnp.arange(candidate_count(n))
            if self.candidates == "grid":
                return jnp.where(index == n + 1, jnp.inf, h)
            if self.candidates == "pinned":
                saturated = controls.engine_torque[n + 1] >= controls.engine_torque[n]
                return jnp.where((index == 0) | (index == n + 1) | ((index == n) & saturated), h, jnp.inf)
            return h

        return _minimise(params, state, demand, n, hamiltonian, constraint), controller_state


def equivalence_factor(params, costate):
    """ECMS factor s equivalent to the PMP co-state (dimensionless)."""
    voc = open_circuit_voltage(params.battery, params.soc_target)
    return -np.asarray(costate) * float(params.fuel_lhv) / (float(params.battery.capacity) * float(voc))


def pmp_solve(params, cycles: list, *, n_torques: int = 41, iterations: int = 16, costate_range=(-2.0, 0.0),
              soc_tolerance: float = 0.002, bucket_steps: int = 1200, candidates: str = "all",
              progress=None, threads: int | None = None, pack: bool = True) -> PMPSolution:
    """Co-state per cycle by bisection on the final SOC (a :class:`hevjax.PMPSolution`).

    ``candidates``: see :class:`PMP`. ``threads``: the length buckets' bisections run side by side
    on this many threads (:func:`hevjax.map_buckets`; default one per CPU core; the result does
    not depend on it). ``progress(done, total)``: bisection steps done over all buckets (of
    ``total`` = buckets x ``iterations``), called from those threads.
    ``pack``: the cycles laid end to end in lanes (:func:`hevjax.pack_cycles`, one part per thread)
    instead of length buckets of ``bucket_steps``.

    ``reachable``: the target lies between the final SOCs at the two ends of
    ``costate_range``; ``converged``: the final SOC is within ``soc_tolerance``.
    """
    from ..cycles._cycles import check_time_step

    check_time_step(cycles, params)
    target = float(params.soc_target)
    n = len(cycles)
    lam = np.zeros(n)
    final = np.zeros(n)
    reachable = np.zeros(n, bool)
    if pack:
        buckets = pack_cycles(cycles, parts=bucket_threads(len(cycles), threads))
    else:
        buckets = length_buckets(cycles, bucket_steps)
    steps = dict(done=0, total=len(buckets) * iterations, lock=threading.Lock())

    def bisect(idx, batch):  # one bucket's bisection (the buckets run side by side: map_buckets)
        m = len(idx)
        extra = batch.n_steps.shape[0] - m  # a packed part's unused padding cycles

        def run(values):
            values = np.concatenate([values, np.full(extra, values[0])]) if extra else values
            s = simulate_per_cycle(params, PMP(costate=jnp.asarray(values), n_torques=n_torques,
                                               candidates=candidates), batch).summary
            return np.asarray(s.soc_final)[:m]

        lo = np.full(m, costate_range[0])  # most negative: charges most, highest final SOC
        hi = np.full(m, costate_range[1])
        x_lo, x_hi = run(lo), run(hi)
        ok = (x_lo >= target) & (x_hi <= target)
        for it in range(iterations):
            mid = 0.5 * (lo + hi)
            x_mid = run(mid)
            above = x_mid >= target
            lo = np.where(above, mid, lo)
            x_lo = np.where(above, x_mid, x_lo)
            hi = np.where(above, hi, mid)
            x_hi = np.where(above, x_hi, x_mid)
            if progress is not None:
                with steps["lock"]:
                    steps["done"] += 1
                    done = steps["done"]
                progress(done, steps["total"])
        pick_lo = np.abs(x_lo - target) <= np.abs(x_hi - target)
        return np.where(pick_lo, lo, hi), np.where(pick_lo, x_lo, x_hi), ok

    for (idx, _), (lam_b, final_b, ok_b) in zip(buckets, map_buckets(bisect, buckets, threads)):
        lam[idx], final[idx], reachable[idx] = lam_b, final_b, ok_b
    return PMPSolution(costate=lam, equivalence_factor=equivalence_factor(params, lam), soc_final=final,
                       reachable=reachable, converged=reachable & (np.abs(final - target) <= soc_tolerance))


