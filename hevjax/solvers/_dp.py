"""Generic deterministic dynamic programming on a state grid (thesis 2.3.3), in JAX.

Usable without hevjax's vehicle; see docs/dp.md for the methods and a worked
comparison. The user gives

* ``model(state, control, exogenous_k) -> (next_state, stage_cost, feasible)``,
  pure and traceable, for one state ``(d,)`` and one control ``(c,)``; any ``d``
  and ``c``;
* ``state_grids``: ``d`` sorted 1-D grids (arrays, or :class:`UniformGrid` for a
  faster bracket), the tensor grid of the cost-to-go;
* ``controls``: the candidate controls, ``(n_controls, c)`` (:func:`product_grid`
  combines axes, e.g. gear x torque split);
* ``exogenous``: a pytree with a leading time axis ``N``, and optionally ``mask``
  ``(N,)`` of valid steps (an invalid step is the identity with zero cost, so
  padded cycles batch);
* ``target``: ``(low, high)`` arrays ``(d,)``, the box of admissible final states
  (``-inf``/``inf`` for a free dimension), and optionally ``terminal_cost(state)``.

Backward recursion ``J_k(x) = min_u cost(x, u) + J_{k+1}(f(x, u))`` on the grid,
``J_{k+1}`` interpolated multilinearly. The boundary method decides what an
infeasible candidate, a next state off the grid and the target do to ``J``:

* :class:`Strict`: ``+inf``; an interpolation touching an infinite node with a
  positive weight is ``+inf``. Conservative by one cell per step where the state
  moves by less than a cell.
* :class:`LevelSet` (Elbert et al. 2013): a level-set function
  ``I_k(x) = min_u I_{k+1}(f(x, u))``, ``I_N`` the signed distance to the target,
  carries reachability; the cost is minimised over the controls with
  ``I_{k+1} <= 0``, else the ``I``-minimising control is taken. No cell is lost
  to the interpolation of ``+inf``.
* :class:`Penalty` (DynaProg's default): a finite penalty ``value`` for infeasible
  and off-grid candidates and, ``"rift"`` or ``"linear"``, outside the target;
  the cost-to-go is interpolated (and extrapolated) linearly.

The forward pass starts from a continuous initial state and re-optimises the
control at every step (``store="cost_to_go"``) or reads the stored policy at the
nearest grid node (``store="policy"``). Whatever the method, the path is judged
as it is: :attr:`DPSolution.result` says whether a step had no feasible control,
left the grid or missed the target, and ``total_cost`` is ``inf`` unless the path
is feasible. Everything is ``vmap``-able over a batch of exogenous series.
"""

from __future__ import annotations

import functools
import math
from typing import Callable, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int


# ---------------------------------------------------------------------------------------------
# Options


class AbstractBoundary(eqx.Module):
    """How the backward pass treats infeasible candidates, the grid's edge and the target."""


class Strict(AbstractBoundary):
    """``+inf`` for infeasible candidates, next states off the grid, states outside the target,
    and interpolations that touch an infinite node with a positive weight."""


class LevelSet(AbstractBoundary):
    """Level-set DP (Elbert, Ebbesen and Guzzella 2013; DynaProg's ``UseLevelSet``).

    ``I_N(x) = max_i max(low_i - x_i, x_i - high_i)`` (<= 0 inside the target, in the
    state's units); ``I_k(x) = min_u I_{k+1}(f(x, u))`` over the feasible candidates
    (``inf`` for an infeasible one; off the grid, the distance off it plus the value at
    the edge: never reachable, yet finite). ``J_k`` is minimised over candidates with
    ``I_{k+1}(f(x, u)) <= 0``; where there is none, ``J_k`` is the cost of the
    ``I``-minimising candidate (ties within 1e-9 of a cell: the cheapest), finite, so
    interpolation near the edge of the reachable set stays finite. The target needs at
    least one cell."""


class Penalty(AbstractBoundary):
    """DynaProg's penalty rule (``VFPenalty`` ``"rift"`` or ``"linear"``, ``myInf``).

    * terminal cost plus, outside the target, ``value`` (``"rift"``) or
      ``factors[i] * distance_i`` summed over dimensions (``"linear"``; default
      factors: 10 x the grid's span);
    * a candidate that is infeasible, or whose next state leaves the grid when
      ``enforce_state_grid``, costs exactly ``value``;
    * the cost-to-go is interpolated linearly, extrapolated linearly off the grid.
    """

    value: Float[Array, ""] = eqx.field(default=1e6, converter=jnp.asarray)
    shape: Literal["rift", "linear"] = eqx.field(default="rift", static=True)
    factors: Float[Array, " d"] | None = None
    enforce_state_grid: bool = eqx.field(default=True, static=True)

    def __check_init__(self):
        if self.shape not in ("rift", "linear"):
            raise ValueError(f"Penalty.shape {self.shape!r}; allowed: 'rift' or 'linear'")


_BOUNDARIES = {"strict": Strict, "level_set": LevelSet, "penalty": Penalty}


def boundary_method(boundary) -> AbstractBoundary:
    """``"strict"``, ``"level_set"``, ``"penalty"`` or an :class:`AbstractBoundary` instance."""
    if isinstance(boundary, AbstractBoundary):
        return boundary
    if isinstance(boundary, str) and boundary in _BOUNDARIES:
        return _BOUNDARIES[boundary]()
    raise ValueError(f"boundary {boundary!r}; allowed: 'strict', 'level_set', 'penalty', or "
                     "hevjax.dp.Strict(), LevelSet(), Penalty(value=..., shape='rift'|'linear')")


class UniformGrid(eqx.Module):
    """``n`` evenly spaced nodes on ``[low, high]``: brackets by arithmetic, not search."""

    low: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    high: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    n: int = eqx.field(static=True)

    def __check_init__(self):
        if self.n < 2:
            raise ValueError(f"UniformGrid.n {self.n}; allowed: an integer >= 2")

    @property
    def nodes(self) -> Float[Array, " n"]:
        return jnp.linspace(self.low, self.high, self.n)


class DPResult(eqx.Enumeration):
    """Outcome of the forward pass of :func:`dp_solve`."""

    successful = "the path is feasible and ends inside the target"
    infeasible_step = "a step of the path had no feasible control"
    outside_grid = "the path left the state grid"
    missed_target = "the path ends outside the target"


class DPSolution(eqx.Module):
    """Result of :func:`dp_solve`. ``N`` steps, grid shape ``G``, state dimension ``d``.

    ``cost_to_go`` ``(N+1, *G)`` and, for :class:`LevelSet`, ``level_set`` ``(N+1, *G)``
    are stored with ``store="cost_to_go"``; ``policy`` ``(N, *G)`` (index of the
    minimising control per node) with ``store="policy"``; the others are ``None``.
    ``controls[k] = -1`` on masked steps. ``path_cost`` is the stage costs plus the
    terminal cost of the path as simulated (``inf`` if a step had no feasible control
    or left the grid; finite for a path that only misses the target); ``total_cost``
    equals it when the path is feasible and is ``inf`` otherwise."""

    states: Float[Array, "N+1 d"]
    controls: Int[Array, " N"]
    stage_costs: Float[Array, " N"]
    path_cost: Float[Array, ""]
    total_cost: Float[Array, ""]
    feasible: Bool[Array, ""]
    result: DPResult
    cost_to_go: Float[Array, "N+1 ..."] | None = None
    level_set: Float[Array, "N+1 ..."] | None = None
    policy: Int[Array, "N ..."] | None = None


def product_grid(*axes) -> Float[Array, "n c"]:
    """All combinations of the 1-D ``axes`` as a control grid ``(prod(len), len(axes))``."""
    mesh = jnp.meshgrid(*[jnp.asarray(a) for a in axes], indexing="ij")
    return jnp.stack([m.ravel() for m in mesh], axis=-1)


# ---------------------------------------------------------------------------------------------
# Interpolation


def _nodes(grid):
    return grid.nodes if isinstance(grid, UniformGrid) else jnp.asarray(grid)


def _bracket(x, grid, extrapolate=False):
    """Cell index ``i``, weight ``w`` of node ``i + 1``, and the distance of ``x`` off the grid."""
    if isinstance(grid, UniformGrid):
        n = grid.n
        h = (grid.high - grid.low) / (n - 1)
        t = (x - grid.low) / h
        i = jnp.clip(jnp.floor(t), 0, n - 2)
        w = t - i
        off = jnp.maximum(jnp.maximum(grid.low - x, x - grid.high), 0.0)
        i = i.astype(jnp.int32)
    else:
        g = jnp.asarray(grid)
        n = g.shape[0]
        method = "compare_all" if n <= 64 else "scan"
        i = jnp.clip(jnp.searchsorted(g, x, side="right", method=method) - 1, 0, n - 2).astype(jnp.int32)
        w = (x - g[i]) / (g[i + 1] - g[i])
        off = jnp.maximum(jnp.maximum(g[0] - x, x - g[-1]), 0.0)
    return i, (w if extrapolate else jnp.clip(w, 0.0, 1.0)), off


def _brackets(x, grids, extrapolate=False):
    """Per dimension the cell index and weight of ``x`` ``(d,)`` (tuples), and its distance off
    the grid (largest over dimensions; 0 on the grid)."""
    brackets = [_bracket(x[k], grids[k], extrapolate) for k in range(len(grids))]
    off = brackets[0][2]
    for br in brackets[1:]:
        off = jnp.maximum(off, br[2])
    return tuple(br[0] for br in brackets), tuple(br[1] for br in brackets), off


def _expand(cells, weights, shape):
    """Flat node indices and weights of the ``2^d`` corners of a cell (tuples of arrays, kept
    apart: no stacking in the inner loop)."""
    strides = [math.prod(shape[k + 1:]) for k in range(len(shape))]
    idx, wts = [], []
    for corner in range(2 ** len(shape)):
        flat, weight = None, None
        for k, (i, w) in enumerate(zip(cells, weights)):
            up = (corner >> k) & 1
            term = (i + up) * strides[k] if strides[k] != 1 else i + up
            flat = term if flat is None else flat + term
            wk = w if up else 1.0 - w
            weight = wk if weight is None else weight * wk
        idx.append(flat)
        wts.append(weight)
    return tuple(idx), tuple(wts)


def _corners(x, grids, extrapolate=False):
    """Corner indices, weights (see :func:`_expand`) and distance off the grid of ``x`` ``(d,)``."""
    cells, weights, off = _brackets(x, grids, extrapolate)
    idx, wts = _expand(cells, weights, tuple(_nodes(g).shape[0] for g in grids))
    return idx, wts, off


_NEGLIGIBLE = 1e-9  # a weight below this fraction of a cell is round-off (a state on a node)


def _gather(values, idx):
    return tuple(values[i] for i in idx)


def _combine_linear(values, weights):
    total = values[0] * weights[0]
    for v, w in zip(values[1:], weights[1:]):
        total = total + v * w
    return total


def _combine_strict(values, weights):
    """Weighted sum of node values, ``+inf`` where a weight above round-off meets an infinite node."""
    bad, total = None, None
    for v, w in zip(values, weights):
        finite = jnp.isfinite(v)
        b = ~finite & (w > _NEGLIGIBLE)
        t = jnp.where(finite, v, 0.0) * w
        bad = b if bad is None else bad | b
        total = t if total is None else total + t
    return jnp.where(bad, jnp.inf, total)


def interpolate_cost(cost, grids, x):
    """Multilinear interpolation of ``cost`` (grid-shaped) at ``x`` ``(d,)``: ``+inf`` off the
    grid or when a node with positive weight is infinite."""
    idx, w, off = _corners(jnp.asarray(x), tuple(grids))
    return jnp.where(off > 0, jnp.inf, _combine_strict(_gather(cost.reshape(-1), idx), w))


# ---------------------------------------------------------------------------------------------
# Backward pass


class SplitModel(eqx.Module):
    """A model in two parts (DynaProg's split model), for speed when most of the work does not
    depend on the state:

    * ``control_part(control, exogenous_k) -> m``: any pytree, evaluated once per control and
      step, for every step before the backward pass;
    * ``state_part(state, control, m, exogenous_k) -> (next_state, stage_cost, feasible)``.

    ``model(x, u, e) == state_part(x, u, control_part(u, e), e)``."""

    control_part: Callable = eqx.field(static=True)
    state_part: Callable = eqx.field(static=True)

    def __call__(self, state, control, exogenous_k):
        return self.state_part(state, control, self.control_part(control, exogenous_k), exogenous_k)


class Prefer(eqx.Module):
    """A model's ``feasible`` with a fallback, for rules that give way: at a state, the controls
    with ``preferred`` (and a finite cost) if there is any, else those with ``feasible``.
    ``preferred`` should imply ``feasible``. Return it as the third output of ``model``."""

    preferred: Bool[Array, ""]
    feasible: Bool[Array, ""]


def _tiers(ok, cost):
    """``(preferred, feasible)`` of a model's feasibility output (the same twice when plain)."""
    if isinstance(ok, Prefer):
        feasible = jnp.asarray(ok.feasible, bool) & jnp.isfinite(cost)
        return jnp.asarray(ok.preferred, bool) & feasible, feasible
    ok = jnp.asarray(ok, bool) & jnp.isfinite(cost)
    return ok, ok


def _give_way(preferred, feasible, any_preferred=None):
    """The feasible set over the last (control) axis: ``preferred`` where any control is
    (``feasible`` is ``preferred`` itself for a plain model: nothing to do)."""
    if feasible is preferred:
        return feasible
    any_preferred = jnp.any(preferred, axis=-1) if any_preferred is None else any_preferred
    return jnp.where(any_preferred[..., None], preferred, feasible)


class _Problem(eqx.Module):
    model: Callable = eqx.field(static=True)
    grids: tuple
    controls: Array
    states: Array  # (S, d) grid nodes
    boundary: AbstractBoundary

    @property
    def tie(self):
        """Level-set values this close (1e-9 of the smallest cell) are ties: round-off."""
        return 1e-9 * jnp.min(jnp.stack([jnp.min(jnp.diff(_nodes(g))) for g in self.grids]))

    @property
    def shape(self):
        return tuple(_nodes(g).shape[0] for g in self.grids)

    def intermediates(self, exogenous):
        """The split model's control part for every step and control, ``(N, n_controls, ...)``."""
        if not isinstance(self.model, SplitModel):
            return None
        part = self.model.control_part
        return jax.vmap(lambda e: jax.vmap(lambda u: part(u, e))(self.controls))(exogenous)

    def evaluate(self, x, u, m, exo):
        if isinstance(self.model, SplitModel):
            return self.model.state_part(x, u, m, exo)
        return self.model(x, u, exo)

    def tiered(self, exo, inter) -> bool:
        """Whether the model's feasibility is a :class:`Prefer` (static, from its output's type)."""
        m = jax.tree_util.tree_map(lambda a: a[0], inter)
        out = jax.eval_shape(lambda: self.evaluate(self.states[0], self.controls[0], m, exo))
        return isinstance(out[2], Prefer)

    def preferred_any(self, exo, inter, controls, states, mask):
        """Per state: whether any of ``controls`` where ``mask`` is preferred (:class:`Prefer`)."""
        def one(x, u, m):
            nxt, cost, ok = self.evaluate(x, u, m, exo)
            return _tiers(ok, cost)[0]

        pref = jax.vmap(lambda x: jax.vmap(lambda u, m: one(x, u, m))(controls, inter))(states)
        return jnp.any(pref & mask[None, :], axis=-1)

    def transitions(self, exo, inter, controls, states, any_preferred=None):
        """Per (state, control): cell indices and weights per dimension, stage cost, feasibility
        (on the grid unless the boundary extrapolates), and for the level set the distance off
        the grid. A :class:`Prefer` feasibility gives way per state, over ``controls`` unless
        ``any_preferred`` (per state) says whether any control is preferred."""
        extrapolate = isinstance(self.boundary, Penalty) and not self.boundary.enforce_state_grid
        level = isinstance(self.boundary, LevelSet)

        def one(x, u, m):
            nxt, cost, ok = self.evaluate(x, u, m, exo)
            cells, weights, off = _brackets(jnp.asarray(nxt, x.dtype), self.grids, extrapolate)
            return cells, weights, jnp.asarray(cost, x.dtype), _tiers(ok, cost), off

        cells, weights, cost, (preferred, feasible), off = jax.vmap(
            lambda x: jax.vmap(lambda u, m: one(x, u, m))(controls, inter))(states)
        ok = _give_way(preferred, feasible if self.tiered(exo, inter) else preferred, any_preferred)
        if level:
            return cells, weights, cost, ok, off
        if not extrapolate:
            ok = ok & (off <= 0)
        return cells, weights, cost, ok


def _level_value(nodes, w, ok, off):
    """Level set of candidates: interpolated on the grid; off the grid the distance off it plus
    the value at the edge, and never below that distance (so off-grid is never reachable, yet
    finite: the grid's edge does not eat a cell per step as ``+inf`` would); ``inf`` if infeasible."""
    inner = _combine_strict(nodes, w)
    value = jnp.where(off > 0, jnp.maximum(inner + off, off), inner)
    return jnp.where(ok, value, jnp.inf)


def _first_at(a, v):
    """The first index along the last axis where ``a`` equals ``v`` (``a``'s minimum there): what
    ``argmin`` gives, by two plain reductions (XLA:CPU's variadic argmin reduction is several times
    slower); 0 where there is none (a NaN minimum, which the backward pass never produces)."""
    n = a.shape[-1]
    i = jnp.min(jnp.where(a == v[..., None], jnp.arange(n, dtype=jnp.int32), n), axis=-1)
    return jnp.where(i < n, i, 0).astype(jnp.int32)


def _argmin(a):
    return _first_at(a, jnp.min(a, axis=-1))


def _min_argmin(q):
    v = jnp.min(q, axis=-1)
    return v, _first_at(q, v)


def _reduce(boundary, trans, j_next, i_next, tie, shape):
    """Bellman update of one step for one chunk of controls, per state.

    ``(best value, its control)``, and for the level set the smallest level-set value: the
    cheapest candidate with ``I_{k+1} <= 0``, else the cheapest of those closest to reachable
    (within ``tie``, round-off)."""
    cells, weights, cost, ok = trans[:4]
    idx, w = _expand(cells, weights, shape)
    if isinstance(boundary, Penalty):
        q = jnp.where(ok, cost + _combine_linear(_gather(j_next, idx), w), boundary.value)
        return _min_argmin(q)
    if isinstance(boundary, Strict):
        return _min_argmin(jnp.where(ok, cost + _combine_strict(_gather(j_next, idx), w), jnp.inf))
    # level set: j_next is finite where I is (0 where I is inf, never selected), so no inf checks
    q = jnp.where(ok, cost + _combine_linear(_gather(j_next, idx), w), jnp.inf)
    lev = _level_value(_gather(i_next, idx), w, ok, trans[4])
    lev_min = jnp.min(lev, axis=-1)
    v, u = _min_argmin(jnp.where(lev <= jnp.maximum(lev_min, 0.0)[:, None] + tie, q, jnp.inf))
    return v, u, lev_min


def _merge(boundary, a, b, offset, tie=0.0):
    """Combine the running reduction ``a`` with chunk ``b`` (indices of ``b`` shifted by ``offset``)."""
    take_b = b[0] < a[0]
    if isinstance(boundary, LevelSet):
        reach_a, reach_b = jnp.maximum(a[2], 0.0), jnp.maximum(b[2], 0.0)
        take_b = jnp.where(jnp.abs(reach_a - reach_b) <= tie, take_b, reach_b < reach_a)
    out = (jnp.where(take_b, b[0], a[0]), jnp.where(take_b, b[1] + offset, a[1]))
    return out + (jnp.minimum(a[2], b[2]),) if isinstance(boundary, LevelSet) else out


def _finish(boundary, red):
    """(J_k, I_k or None, policy) per state from a reduction over all controls."""
    return red[0], (red[2] if isinstance(boundary, LevelSet) else None), red[1]


def _terminal(problem, target, terminal_cost):
    states = problem.states
    low, high = (jnp.asarray(t, states.dtype) for t in target)
    final = jnp.zeros(states.shape[0], states.dtype) if terminal_cost is None else \
        jax.vmap(terminal_cost)(states).astype(states.dtype)
    inside = jnp.all((states >= low) & (states <= high), axis=-1)
    b = problem.boundary
    if isinstance(b, Strict):
        return jnp.where(inside, final, jnp.inf), None
    if isinstance(b, LevelSet):
        dist = jnp.maximum(jnp.where(jnp.isfinite(low), low - states, -1e30),
                           jnp.where(jnp.isfinite(high), states - high, -1e30))
        return final, jnp.max(dist, axis=-1)
    if b.shape == "rift":
        return jnp.where(inside, final, b.value), None
    span = jnp.stack([_nodes(g)[-1] - _nodes(g)[0] for g in problem.grids])
    factors = 10.0 * span if b.factors is None else jnp.asarray(b.factors, states.dtype)
    outside = jnp.where(jnp.isfinite(low), jnp.maximum(low - states, 0.0), 0.0) + \
        jnp.where(jnp.isfinite(high), jnp.maximum(states - high, 0.0), 0.0)
    return final + jnp.sum(factors * outside, axis=-1), None


def _control_chunk(n_states, n_controls, d, memory_bytes):
    """Candidates per chunk so that one chunk's evaluation of every node stays under the budget."""
    per_pair = (2**d) * 12 + 8 + 1 + 8 * 4  # corners (int32 + f64), cost, ok, reduction temporaries
    fit = max(1, int(memory_bytes // max(1, n_states * per_pair)))
    return min(n_controls, fit)


def dp_backward_all(problem: _Problem, exogenous, valid, target, terminal_cost, store, memory_bytes):
    """The backward pass. Returns ``(J (N+1, S) | None, I (N+1, S) | None, policy (N, S) | None)``."""
    b = problem.boundary
    level = isinstance(b, LevelSet)
    n_states = problem.states.shape[0]
    n_controls = problem.controls.shape[0]
    d = problem.states.shape[1]
    j_final, i_final = _terminal(problem, target, terminal_cost)
    if i_final is None:
        i_final = jnp.zeros((0,), j_final.dtype)
    n = valid.shape[0]
    chunk = _control_chunk(n_states, n_controls, d, memory_bytes)
    n_chunks = -(-n_controls // chunk)
    policy_dtype = jnp.uint8 if n_controls <= 256 else (jnp.int16 if n_controls <= 32767 else jnp.int32)
    finish = functools.partial(_finish_step, b, level, store, policy_dtype)

    def update(carry, inp):
        (exo, inter), ok_step = inp
        j_next, i_next = carry
        if n_chunks == 1:
            tr = problem.transitions(exo, inter, problem.controls, problem.states)
            red = _reduce(b, tr, j_next, i_next, problem.tie, problem.shape)
        else:
            red = _reduce_chunked(problem, exo, inter, j_next, i_next, chunk, n_chunks)
        return finish(carry, red, ok_step)

    xs = ((exogenous, problem.intermediates(exogenous)), valid)
    # blocks of steps: the transitions of a block are computed at once, outside the inner loop
    # (stored, not recomputed by every consumer in the loop), within the memory budget
    stored = d * 12 + 8 + 1 + (8 if level else 0)
    steps = 1 if n_chunks > 1 else int(min(n, memory_bytes // max(1, n_states * n_controls * stored)))
    if steps >= 2:
        outs = _backward_blocked(problem, finish, xs, (j_final, i_final), steps)
    else:
        _, outs = jax.lax.scan(update, (j_final, i_final), xs, reverse=True)

    if store == "policy":
        return None, None, outs
    js, ls = outs
    j_all = jnp.concatenate([js, j_final[None]], axis=0)
    l_all = jnp.concatenate([ls, i_final[None]], axis=0) if level else None
    return j_all, l_all, None


def _finish_step(b, level, store, policy_dtype, carry, red, ok_step):
    """One backward step's value (and level set) from the reduction ``red``; masked steps keep ``carry``."""
    j_next, i_next = carry
    j, lev, u = _finish(b, red)
    j = jnp.where(ok_step, j, j_next)
    if level:
        lev = jnp.where(ok_step, lev, i_next)
        reachable_set = jnp.isfinite(lev)
        out_j = jnp.where(reachable_set, j, jnp.inf)
        j = jnp.where(reachable_set, j, 0.0)  # the carry stays finite (see _reduce)
    else:
        lev, out_j = i_next, j
    u = jnp.where(ok_step, u, 0).astype(policy_dtype)
    return (j, lev), (u if store == "policy" else (out_j, lev))


def _reduce_chunked(problem: _Problem, exo, inter, j_next, i_next, chunk, n_chunks):
    """:func:`_reduce` over the controls in ``n_chunks`` chunks of ``chunk`` (a loop), merged."""
    b, n_states, n_controls = problem.boundary, problem.states.shape[0], problem.controls.shape[0]

    def chunked(a):
        pad = n_chunks * chunk - n_controls
        a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a
        return a.reshape((n_chunks, chunk) + a.shape[1:])

    real = (jnp.arange(n_chunks * chunk) < n_controls).reshape(n_chunks, chunk)
    controls, inter_c = chunked(problem.controls), jax.tree_util.tree_map(chunked, inter)
    any_preferred = None
    if problem.tiered(exo, inter):  # whether the rule gives way at a state needs every chunk first
        def preferred(acc, inp):
            c, m, mask = inp
            return acc | problem.preferred_any(exo, m, c, problem.states, mask), None

        any_preferred, _ = jax.lax.scan(preferred, jnp.zeros(n_states, bool), (controls, inter_c, real))

    def body(acc, inp):
        c, m, mask, k = inp
        tr = problem.transitions(exo, m, c, problem.states, any_preferred)
        tr = tr[:3] + (tr[3] & mask[None, :],) + tr[4:]
        r = _reduce(b, tr, j_next, i_next, problem.tie, problem.shape)
        return _merge(b, acc, r, k * chunk, problem.tie), None

    inf = jnp.full(n_states, jnp.inf)
    first = jnp.zeros(n_states, jnp.int32)  # where no chunk has a finite value: control 0, as argmin over all
    init = (inf, first, inf) if isinstance(b, LevelSet) else (inf, first)
    red, _ = jax.lax.scan(body, init, (controls, inter_c, real, jnp.arange(n_chunks, dtype=jnp.int32)))
    return red


def _backward_blocked(problem: _Problem, finish, xs, carry0, steps):
    """The backward loop in blocks of ``steps`` steps: each block's transitions at once (vectorised over
    steps), then the loop over the block's steps; padding steps are identity steps."""
    b = problem.boundary
    (exogenous, intermediates), valid = xs
    n = valid.shape[0]
    n_blocks = -(-n // steps)
    steps = -(-n // n_blocks)  # the same number of blocks, the least padding
    extra = n_blocks * steps - n

    def blocked(a, fill=None):
        pad = jnp.repeat(a[-1:], extra, axis=0) if fill is None else jnp.full((extra,) + a.shape[1:], fill)
        a = jnp.concatenate([a, pad]) if extra else a
        return a.reshape((n_blocks, steps) + a.shape[1:])

    exo_p, inter_p = jax.tree_util.tree_map(blocked, (exogenous, intermediates))
    valid_p = blocked(valid, False)  # padding: identity steps

    def outer(carry, block):
        (exo_b, inter_b), valid_b = block
        trans = jax.vmap(lambda e, m: problem.transitions(e, m, problem.controls, problem.states))(exo_b, inter_b)

        def inner(c, x):
            tr, ok_step = x
            return finish(c, _reduce(b, tr, c[0], c[1], problem.tie, problem.shape), ok_step)

        return jax.lax.scan(inner, carry, (trans, valid_b), reverse=True)

    _, outs = jax.lax.scan(outer, carry0, ((exo_p, inter_p), valid_p), reverse=True)
    return jax.tree_util.tree_map(lambda a: a.reshape((n_blocks * steps,) + a.shape[2:])[:n], outs)


# ---------------------------------------------------------------------------------------------
# Forward pass


def _forward(problem: _Problem, exogenous, valid, x0, target, terminal_cost, j_all, l_all, policy):
    b = problem.boundary
    grids = problem.grids
    shape = problem.shape
    extrapolate = isinstance(b, Penalty) and not b.enforce_state_grid
    nodes = [_nodes(g) for g in grids]

    def choose(x, exo, inter, j_next, i_next, pol):
        def one(u, m):
            nxt, cost, ok = problem.evaluate(x, u, m, exo)
            nxt = jnp.asarray(nxt, x.dtype)
            idx, w, off = _corners(nxt, grids, extrapolate)
            return nxt, jnp.asarray(cost, x.dtype), _tiers(ok, cost), off, idx, w

        nxt, cost, (preferred, feasible), off, idx, w = jax.vmap(one)(problem.controls, inter)
        ok = _give_way(preferred, feasible if problem.tiered(exo, inter) else preferred)
        on_grid = ok if extrapolate else ok & (off <= 0)
        outside = off > 0
        if pol is not None:
            near = [jnp.argmin(jnp.abs(nodes[k] - x[k])) for k in range(len(grids))]
            best = pol.reshape(shape)[tuple(near)].astype(jnp.int32)
        elif isinstance(b, Penalty):
            q = jnp.where(on_grid, cost + _combine_linear(_gather(j_next, idx), w), b.value)
            best = jnp.argmin(q)
        else:
            q = jnp.where(on_grid, cost + _combine_strict(_gather(j_next, idx), w), jnp.inf)
            # nothing better: the cheapest candidate on the grid, else the cheapest feasible one (flagged)
            cheapest = jnp.where(jnp.any(on_grid), jnp.argmin(jnp.where(on_grid, cost, jnp.inf)),
                                 jnp.argmin(jnp.where(ok, cost, jnp.inf)))
            if isinstance(b, LevelSet):
                lev = _level_value(_gather(i_next, idx), w, ok, off)
                reach = lev <= 0
                near = ok & (lev <= jnp.min(lev) + problem.tie)
                q_near = jnp.where(near, cost + _combine_strict(_gather(j_next, idx), w), jnp.inf)
                closest = jnp.where(jnp.isfinite(jnp.min(q_near)), jnp.argmin(q_near), jnp.argmin(lev))
                best = jnp.where(jnp.any(reach), jnp.argmin(jnp.where(reach, q, jnp.inf)),
                                 jnp.where(jnp.isfinite(jnp.min(lev)), closest, cheapest))
            else:
                best = jnp.argmin(q)
                best = jnp.where(jnp.isfinite(q[best]), best, cheapest)
        return nxt[best], cost[best], ok[best], outside[best] & ~extrapolate, best

    n = valid.shape[0]
    empty = jnp.zeros((n, 0), x0.dtype)
    j_seq = j_all[1:] if j_all is not None else empty
    l_seq = l_all[1:] if l_all is not None else empty

    def body(x, inp):
        (exo, inter), ok_step, j_next, i_next, pol = inp
        nxt, cost, ok, off, best = choose(x, exo, inter, j_next, i_next, pol if policy is not None else None)
        x_new = jnp.where(ok_step, nxt, x)
        return x_new, (x_new, jnp.where(ok_step, best, -1).astype(jnp.int32), jnp.where(ok_step, cost, 0.0),
                       ok_step & ~ok, ok_step & off)

    pol_seq = policy if policy is not None else jnp.zeros((n, 0), jnp.int32)
    xs_in = ((exogenous, problem.intermediates(exogenous)), valid, j_seq, l_seq, pol_seq)
    x_final, (xs, us, costs, bad, off) = jax.lax.scan(body, x0, xs_in)
    tail = jnp.zeros((), x0.dtype) if terminal_cost is None else jnp.asarray(terminal_cost(x_final), x0.dtype)
    low, high = (jnp.asarray(t, x0.dtype) for t in target)
    reached = jnp.all((x_final >= low) & (x_final <= high))
    result = DPResult.where(jnp.any(bad), DPResult.infeasible_step,
                            DPResult.where(jnp.any(off), DPResult.outside_grid,
                                           DPResult.where(reached, DPResult.successful, DPResult.missed_target)))
    # a step without a feasible control has no meaningful cost: the path's cost is then inf
    path = jnp.where(jnp.any(bad) | jnp.any(off), jnp.inf, costs.sum() + tail)
    feasible = result == DPResult.successful
    return jnp.concatenate([x0[None], xs]), us, costs, path, feasible, result


# ---------------------------------------------------------------------------------------------
# Entry points


def _setup(model, state_grids, controls, boundary):
    grids = tuple(g if isinstance(g, UniformGrid) else jnp.asarray(g) for g in state_grids)
    if not grids:
        raise ValueError("state_grids is empty; allowed: one sorted 1-D grid per state dimension")
    for k, g in enumerate(grids):
        nodes = _nodes(g)
        if nodes.ndim != 1 or nodes.shape[0] < 2:
            raise ValueError(f"state_grids[{k}] has shape {nodes.shape}; allowed: a 1-D grid of >= 2 nodes")
    mesh = jnp.meshgrid(*[_nodes(g) for g in grids], indexing="ij")
    states = jnp.stack([m.ravel() for m in mesh], axis=-1)
    controls = jnp.asarray(controls)
    if controls.ndim != 2:
        raise ValueError(f"controls has shape {controls.shape}; allowed: (n_controls, control_dim)")
    return _Problem(model=model, grids=grids, controls=controls, states=states, boundary=boundary_method(boundary))


def _valid(exogenous, mask):
    n = jax.tree_util.tree_leaves(exogenous)[0].shape[0]
    return jnp.ones(n, bool) if mask is None else jnp.asarray(mask, bool)


def _store(store):
    if store not in ("cost_to_go", "policy"):
        raise ValueError(f"store {store!r}; allowed: 'cost_to_go' or 'policy'")
    return store


def dp_backward(model: Callable, state_grids, controls, exogenous, target, *, terminal_cost=None, mask=None,
                boundary="level_set", memory_mb: float = 16.0, return_level_set: bool = False):
    """Cost-to-go ``J_k`` for ``k = 0..N`` on the grid, shape ``(N+1, *grid_shape)``; with
    ``return_level_set`` (level-set boundary only), ``(J, I)``."""
    p = _setup(model, state_grids, controls, boundary)
    j, lev, _ = dp_backward_all(p, exogenous, _valid(exogenous, mask), target, terminal_cost, "cost_to_go",
                                memory_mb * 2**20)
    j = j.reshape((-1,) + p.shape)
    if return_level_set:
        if lev is None:
            raise ValueError("return_level_set=True needs boundary='level_set'")
        return j, lev.reshape((-1,) + p.shape)
    return j


def dp_forward(model: Callable, state_grids, controls, exogenous, cost_to_go, initial_state, *, target=None,
               terminal_cost=None, mask=None, boundary="strict", level_set=None):
    """Forward pass from a continuous ``initial_state`` ``(d,)`` against a stored cost-to-go
    (re-optimising the control at every step). Returns ``(states, controls, stage_costs, path_cost)``."""
    p = _setup(model, state_grids, controls, boundary)
    j = jnp.asarray(cost_to_go)
    n_nodes = p.states.shape[0]
    lev = None if level_set is None else jnp.asarray(level_set).reshape(-1, n_nodes)
    if target is None:
        target = (jnp.full(p.states.shape[1], -jnp.inf), jnp.full(p.states.shape[1], jnp.inf))
    xs, us, costs, path, _, _ = _forward(p, exogenous, _valid(exogenous, mask),
                                         jnp.asarray(initial_state, p.states.dtype), target, terminal_cost,
                                         j.reshape(-1, n_nodes), lev, None)
    return xs, us, costs, path


def dp_solve(model: Callable, state_grids, controls, exogenous, target, initial_state, *, terminal_cost=None,
             mask=None, boundary="level_set", store: str = "cost_to_go", memory_mb: float = 16.0) -> DPSolution:
    """Backward recursion then forward pass; see the module docstring.

    ``boundary``: ``"level_set"`` (default), ``"strict"``, ``"penalty"`` or an
    :class:`AbstractBoundary`. ``store``: keep the cost-to-go (and level set) ``(N+1, *G)``,
    or only the policy ``(N, *G)`` (uint8 up to 256 controls) for long horizons.
    ``memory_mb`` bounds the candidate evaluation: controls are evaluated in chunks, and
    steps in blocks, so that one block's transitions stay under it.
    ``vmap`` over ``exogenous``/``mask``/``initial_state`` to solve a batch of cycles."""
    p = _setup(model, state_grids, controls, boundary)
    store = _store(store)
    valid = _valid(exogenous, mask)
    j, lev, pol = dp_backward_all(p, exogenous, valid, target, terminal_cost, store, memory_mb * 2**20)
    x0 = jnp.asarray(initial_state, p.states.dtype)
    xs, us, costs, path, feasible, result = _forward(p, exogenous, valid, x0, target, terminal_cost, j, lev, pol)
    g = p.shape
    return DPSolution(states=xs, controls=us, stage_costs=costs, path_cost=path,
                      total_cost=jnp.where(feasible, path, jnp.inf), feasible=feasible, result=result,
                      cost_to_go=None if j is None else j.reshape((-1,) + g),
                      level_set=None if lev is None else lev.reshape((-1,) + g),
                      policy=None if pol is None else pol.reshape((-1,) + g))
