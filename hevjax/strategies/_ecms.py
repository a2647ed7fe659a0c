"""Adaptive ECMS (thesis 2.34-2.38) and the per-cycle matching of its event cost psi (3.2.2)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._results import PsiMatch
from ..model._powertrain import CandidateTable, soc_derivative_current
from ._control import AbstractController
from ._pmp import _minimise, pmp_solve


class ECMS(AbstractController):
    """Adaptive ECMS (thesis 2.34-2.38): minimise ``H = fuel + psi (e_{k+1} - e_k)^2 + s_k P dt / LHV``
    over the candidates (engine off included), ``s_k = s0 - kp (x_k - x_target)``.

    ``P`` is the battery's internal (chemical) power ``V_oc I_eff`` (> 0 discharging), with the
    charging current times the faradaic efficiency: the power that changes the SOC, so that for
    a constant ``s`` the Hamiltonian is PMP's (:func:`equivalence_factor`). ``e`` is the engine
    state of the powertrain state. ``psi`` in kg per engine event; ``psi = 0`` is unconstrained ECMS.
    """

    s0: Float[Array, ""]
    kp: Float[Array, ""]
    psi: Float[Array, ""]
    n_torques: int = eqx.field(static=True, default=41)

    def step_table(self, params, demand):
        return CandidateTable.build(params, demand, self.n_torques)

    def equivalent_fuel(self, params, soc, engine_on, results, controls):
        """H (kg) of every candidate at SOC ``soc`` with the engine in state ``engine_on``.

        ``engine_on`` may be a probability in [0, 1] (the relaxation of
        :mod:`hevjax._calibrate`): the event term is then the probability of an event,
        ``on (1 - p) + (1 - on) p``, which is the indicator for ``p`` in {0, 1}."""
        s = self.s0 - self.kp * (soc - params.soc_target)
        dtype = results.fuel.dtype
        on, before = controls.engine_on.astype(dtype), jnp.asarray(engine_on).astype(dtype)
        event = on * (1 - before) + (1 - on) * before
        chemical = results.open_circuit_voltage * soc_derivative_current(params.battery, results.battery_current)
        return results.fuel + self.psi * event + s * chemical * params.time_step / params.fuel_lhv

    def step_constrained(self, params, state, controller_state, demand, constraint):
        """Minimises H over the candidates the driveability constraint allows."""
        def equivalent_fuel(r, controls):
            return self.equivalent_fuel(params, state.soc, state.engine_on, r, controls)

        return _minimise(params, state, demand, self.n_torques, equivalent_fuel, constraint), controller_state


def default_ecms_factor(params, cycles=None) -> float:
    """s0: the mean PMP-equivalent factor over reference cycles (default: every shipped cycle)."""
    from ..cycles._cycles import reference_cycles

    r = pmp_solve(params, reference_cycles() if cycles is None else cycles)
    return float(np.mean(r.equivalence_factor[r.reachable]))


def match_psi(params, cycles: list, target_events, *, s0: float, kp: float, n_torques: int = 41,
              psi_range=(1e-7, 1e-2), grid_points: int = 12, iterations: int = 16, jump_tolerance: float = 1e-4,
              bucket_steps: int = 1200, progress=None) -> PsiMatch:
    """Per cycle, the ECMS event cost psi that gives ``target_events`` engine events (thesis 3.2.2).

    The event count is a step function of psi, not always monotone: a single decision that
    flips at some psi changes the SOC trajectory from there on, and with it the count by
    more than two events. The search therefore (1) evaluates ``grid_points`` log-spaced psi
    in ``psi_range``, (2) brackets the target per cycle between the last grid psi above it and
    the next one, (3) bisects ``iterations`` times on log psi inside the bracket, vectorised
    over cycles, and (4) keeps the evaluated psi (psi = 0 included) whose count is closest to
    the target. Each evaluation is one compiled run over every cycle.

    Returns a :class:`hevjax.PsiMatch`, NumPy arrays per cycle:

    * ``psi`` [kg/event] and ``events``: the chosen value and its event count;
    * ``in_range``: the target lies between the counts at psi = 0 and at ``psi_range[1]``;
    * ``jump``: in range, but the count jumps across the target inside a bracket narrower
      than ``jump_tolerance`` (relative) — no psi there gives the target, so it is
      unreachable by psi (``jump_psi`` is that psi, ``jump_events`` the counts either side);
    * ``reachable`` = ``in_range & ~jump``; ``matched``: within one event of the target.
    """
    from .._simulate import simulate_cycles

    target = np.asarray(target_events, float)
    n = len(cycles)
    if target.shape != (n,):
        raise ValueError(f"target_events has shape {target.shape}; allowed: one value per cycle ({n},)")
    if not (0 < psi_range[0] < psi_range[1]):
        raise ValueError(f"psi_range {psi_range!r}; allowed: 0 < low < high (kg per event)")
    if grid_points < 2:
        raise ValueError(f"grid_points {grid_points}; allowed: an integer >= 2")

    def events(psi):
        ctrl = ECMS(s0=jnp.full(n, s0), kp=jnp.full(n, kp), psi=jnp.asarray(psi, float), n_torques=n_torques)
        s = simulate_cycles(params, ctrl, cycles, per_cycle=True, bucket_steps=bucket_steps)
        return np.asarray(s.engine_events, float)

    return _search_psi(events, target, psi_range, grid_points, iterations, jump_tolerance, progress)


def _search_psi(events, target, psi_range, grid_points, iterations, jump_tolerance, progress=None) -> PsiMatch:
    """The search of :func:`match_psi` for any ``events(psi (n,)) -> counts (n,)``."""
    n = target.shape[0]
    rows = np.arange(n)
    total = 1 + grid_points + iterations
    tried_psi, tried_events = [np.zeros(n)], [events(np.zeros(n))]
    grid = np.log(np.geomspace(psi_range[0], psi_range[1], grid_points))
    grid_events = []
    for i, g in enumerate(grid):
        grid_events.append(events(np.full(n, np.exp(g))))
        tried_psi.append(np.full(n, np.exp(g)))
        tried_events.append(grid_events[-1])
        if progress is not None:
            progress(i + 2, total)
    grid_events = np.stack(grid_events)                     # (grid, cycle)
    e_free, e_max = tried_events[0], grid_events[-1]
    in_range = (target <= e_free) & (target >= e_max)
    # bracket: the first grid point whose count is at or below the target, and the one before it
    at_or_below = grid_events <= target
    first = np.where(at_or_below.any(0), np.argmax(at_or_below, axis=0), grid_points - 1)
    hi = grid[first]
    lo = np.where(first > 0, grid[np.maximum(first - 1, 0)], np.log(psi_range[0]) - 1.0)
    e_lo = np.where(first > 0, grid_events[np.maximum(first - 1, 0), rows], e_free)
    e_hi = grid_events[first, rows]
    for it in range(iterations):
        mid = 0.5 * (lo + hi)
        e_mid = events(np.exp(mid))
        tried_psi.append(np.exp(mid))
        tried_events.append(e_mid)
        above = e_mid > target
        lo, e_lo = np.where(above, mid, lo), np.where(above, e_mid, e_lo)
        hi, e_hi = np.where(above, hi, mid), np.where(above, e_hi, e_mid)
        if progress is not None:
            progress(grid_points + 2 + it, total)
    tried_psi, tried_events = np.stack(tried_psi), np.stack(tried_events)
    miss = np.abs(tried_events - target)
    best = np.argmin(miss + 1e-9 * tried_psi, axis=0)      # ties: the smallest psi
    got = tried_events[best, rows]
    matched = np.abs(got - target) <= 1.0
    narrow = (hi - lo) <= np.log1p(jump_tolerance)
    jump = in_range & ~matched & narrow & (e_lo > target + 1) & (e_hi < target - 1)
    return PsiMatch(psi=tried_psi[best, rows], events=got, in_range=in_range, jump=jump,
                    jump_psi=np.where(jump, np.exp(0.5 * (lo + hi)), np.nan),
                    jump_events=np.stack([np.where(jump, e_lo, np.nan), np.where(jump, e_hi, np.nan)], axis=-1),
                    reachable=in_range & ~jump, matched=matched)
