"""Generic deterministic dynamic programming on a state grid (thesis 2.3.3), in JAX.

Usable without hevjax's vehicle. The user gives

* ``model(state, control, exogenous_k) -> (next_state, stage_cost, feasible)``,
  pure and traceable, for one state ``(d,)`` and one control ``(c,)``;
* ``state_grids``: a tuple of ``d`` sorted 1-D grids (``d`` = 1 or 2), the
  tensor grid of the cost-to-go;
* ``controls``: the candidate controls, ``(n_controls, c)`` (for two control
  dimensions, e.g. gear x torque split, use :func:`product_grid`);
* ``exogenous``: a pytree with a leading time axis ``N`` (a driving cycle's
  demand, say), and optionally ``mask`` ``(N,)`` marking valid steps (padding:
  an invalid step is the identity with zero cost, so padded cycles batch);
* ``target``: ``(low, high)`` arrays ``(d,)``, the box of admissible final
  states, and optionally ``terminal_cost(state)``.

Backward recursion ``J_k(x) = min_u cost(x, u) + J_{k+1}(f(x, u))`` on the
grid, ``J_N = terminal cost`` inside the target, ``+inf`` outside.
``J_{k+1}`` is interpolated (multi-)linearly between grid nodes.

Infeasibility (boundary treatment): infeasible controls, next states outside
the grid, and next states whose interpolation touches an infinite node with a
positive weight all get ``+inf``: no finite penalty ever enters the cost-to-go,
and a finite ``J_k(x)`` is always the cost of a feasible control sequence of
the interpolated problem. The price is conservatism at the edge of the
feasible set (a state one grid cell from an unreachable one is treated as
unreachable), which vanishes as the grid is refined.

The forward pass starts from a continuous initial state and re-optimises the
control at every step against the stored ``J_{k+1}``; states stay continuous
(no snapping to the grid). Everything is ``vmap``-able over a batch of
exogenous series (cycles).
"""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int


class DPSolution(eqx.Module):
    """Result of :func:`dp_solve`. ``N`` steps, grid shape ``G``, state dim ``d``."""

    cost_to_go: Float[Array, "N+1 ..."]  # J_k on the grid, +inf where infeasible
    states: Float[Array, "N+1 d"]  # forward pass
    controls: Int[Array, " N"]  # index into the control grid
    stage_costs: Float[Array, " N"]
    total_cost: Float[Array, ""]  # sum of stage costs + terminal cost (inf if infeasible)
    feasible: Bool[Array, ""]  # the forward pass found a finite-cost path


def product_grid(*axes) -> Float[Array, "n c"]:
    """All combinations of the 1-D ``axes`` as a control grid ``(prod(len), len(axes))``."""
    mesh = jnp.meshgrid(*[jnp.asarray(a) for a in axes], indexing="ij")
    return jnp.stack([m.ravel() for m in mesh], axis=-1)


def _bracket(x, grid):
    n = grid.shape[0]
    i = jnp.clip(jnp.searchsorted(grid, x, side="right") - 1, 0, n - 2)
    w = (x - grid[i]) / (grid[i + 1] - grid[i])
    return i, jnp.clip(w, 0.0, 1.0), (x < grid[0]) | (x > grid[-1])


def interpolate_cost(cost, grids, x):
    """Multi-linear interpolation of ``cost`` (grid-shaped) at ``x`` (d,), ``+inf`` when outside
    the grid or when a node with positive weight is infinite."""
    d = len(grids)
    brackets = [_bracket(x[k], grids[k]) for k in range(d)]
    outside = jnp.any(jnp.stack([b[2] for b in brackets]))
    value = jnp.zeros((), cost.dtype)
    bad = outside
    for corner in range(2**d):
        idx, weight = [], jnp.ones((), cost.dtype)
        for k in range(d):
            up = (corner >> k) & 1
            i, w, _ = brackets[k]
            idx.append(i + up)
            weight = weight * (w if up else 1.0 - w)
        node = cost[tuple(idx)]
        finite = jnp.isfinite(node)
        bad = bad | (~finite & (weight > 0))
        value = value + jnp.where(finite, node, 0.0) * weight
    return jnp.where(bad, jnp.inf, value)


def _grid_states(grids):
    mesh = jnp.meshgrid(*grids, indexing="ij")
    return jnp.stack([m.ravel() for m in mesh], axis=-1)


def _q_values(model, grids, controls, exo, cost_next, states):
    """Stage cost + interpolated cost-to-go for every (state, control): (n_states, n_controls)."""

    def one(x, u):
        nxt, cost, ok = model(x, u, exo)
        future = interpolate_cost(cost_next, grids, nxt)
        return jnp.where(ok & jnp.isfinite(cost), cost + future, jnp.inf), nxt, cost

    return jax.vmap(lambda x: jax.vmap(lambda u: one(x, u))(controls))(states)


def dp_backward(model: Callable, state_grids, controls, exogenous, target, *, terminal_cost=None, mask=None):
    """Cost-to-go ``J_k`` for ``k = 0..N`` on the grid, shape ``(N+1, *grid_shape)``."""
    grids = tuple(jnp.asarray(g) for g in state_grids)
    shape = tuple(g.shape[0] for g in grids)
    states = _grid_states(grids)
    low, high = (jnp.asarray(t) for t in target)
    inside = jnp.all((states >= low) & (states <= high), axis=-1)
    final = jnp.zeros(states.shape[0], states.dtype) if terminal_cost is None else jax.vmap(terminal_cost)(states)
    j_final = jnp.where(inside, final, jnp.inf).reshape(shape)
    n = jax.tree_util.tree_leaves(exogenous)[0].shape[0]
    valid = jnp.ones(n, bool) if mask is None else jnp.asarray(mask)

    def body(j_next, x):
        exo, ok = x
        q, _, _ = _q_values(model, grids, controls, exo, j_next, states)
        j = jnp.min(q, axis=-1).reshape(shape)
        j = jnp.where(ok, j, j_next)
        return j, j

    _, js = jax.lax.scan(body, j_final, (exogenous, valid), reverse=True)
    return jnp.concatenate([js, j_final[None]], axis=0)


def dp_forward(model: Callable, state_grids, controls, exogenous, cost_to_go, initial_state, *, terminal_cost=None,
               mask=None):
    """Forward pass from a continuous ``initial_state`` (d,), re-optimising the control at every step."""
    grids = tuple(jnp.asarray(g) for g in state_grids)
    n = jax.tree_util.tree_leaves(exogenous)[0].shape[0]
    valid = jnp.ones(n, bool) if mask is None else jnp.asarray(mask)
    x0 = jnp.asarray(initial_state, cost_to_go.dtype)

    def body(x, inp):
        exo, j_next, ok = inp
        q, nxt, cost = _q_values(model, grids, controls, exo, j_next, x[None])
        best = jnp.argmin(q[0])
        x_new = jnp.where(ok, nxt[0, best], x)
        c = jnp.where(ok, jnp.where(jnp.isfinite(q[0, best]), cost[0, best], jnp.inf), 0.0)
        return x_new, (x_new, jnp.where(ok, best, -1), c)

    x_final, (xs, us, costs) = jax.lax.scan(body, x0, (exogenous, cost_to_go[1:], valid))
    tail = jnp.zeros((), x0.dtype) if terminal_cost is None else terminal_cost(x_final)
    total = costs.sum() + tail
    return jnp.concatenate([x0[None], xs]), us.astype(jnp.int32), costs, total


def dp_solve(model: Callable, state_grids, controls, exogenous, target, initial_state, *, terminal_cost=None,
             mask=None) -> DPSolution:
    """Backward recursion then forward pass; see the module docstring. ``vmap`` over
    ``exogenous``/``mask``/``initial_state`` to solve a batch of cycles."""
    j = dp_backward(model, state_grids, controls, exogenous, target, terminal_cost=terminal_cost, mask=mask)
    xs, us, costs, total = dp_forward(model, state_grids, controls, exogenous, j, initial_state,
                                      terminal_cost=terminal_cost, mask=mask)
    low, high = (jnp.asarray(t) for t in target)
    reached = jnp.all((xs[-1] >= low) & (xs[-1] <= high))
    feasible = jnp.isfinite(total) & reached
    return DPSolution(cost_to_go=j, states=xs, controls=us, stage_costs=costs,
                      total_cost=jnp.where(feasible, total, jnp.inf), feasible=feasible)
