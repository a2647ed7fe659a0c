"""Policy iteration for stochastic shortest-path problems, as batched array programs.

An MDP here is any :class:`AbstractMDP`: a state array of any shape ``S``, ``U``
controls, and a Bellman operator that is affine in the cost-to-go,
``Q(J)[s, u] = c[s, u] + sum_s' P[s, u, s'] J[s']`` with sub-stochastic ``P``
(the missing mass ends the trip). Inadmissible controls have ``Q = +inf``; every
state keeps at least one finite control.

:func:`policy_iteration` alternates

* evaluation: solve ``(I - P_pi) J = c_pi`` for the current policy with restarted
  GMRES (matrix-free: each product is one Bellman sweep under ``pi``; preconditioned
  where the MDP offers one), warm-started from the improved cost-to-go. The
  evaluation may be inexact (modified policy iteration); its residual
  ``max |J - T_pi J|`` is recorded and must be below ``evaluation_tolerance`` at the end;
* improvement: ``pi' = argmin_u Q(J)``, keeping the current control where it is
  within ``tie_tolerance`` of the minimum (no cycling between equal controls);

until the cost improvement ``max_s (J - min_u Q(J))`` falls below ``tolerance`` and
the policy no longer changes. Iteration counts and modes are static; the loop is a
``lax.while_loop``, so ``jax.vmap`` over parameters of the MDP solves a batch of
problems in one call.
"""

from __future__ import annotations

import abc
import enum

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int


class PIResult(enum.IntEnum):
    """Result codes of :func:`policy_iteration`."""

    CONVERGED = 0  # improvement below tolerance and policy stable
    MAX_ITERATIONS = 1  # stopped at max_iterations
    EVALUATION_FAILED = 2  # a policy evaluation left a residual above evaluation_tolerance
    NOT_FINITE = 3  # a non-finite cost-to-go (an inadmissible control was chosen)

    @classmethod
    def describe(cls, code) -> str:
        return {0: "converged", 1: "max_iterations reached", 2: "policy evaluation did not converge",
                3: "non-finite cost-to-go"}[int(code)]


class AbstractMDP(eqx.Module):
    """Interface of a stochastic shortest-path problem for :func:`policy_iteration`."""

    @abc.abstractmethod
    def q_values(self, cost_to_go: Array) -> Array:
        """``Q(J)``: shape ``S + (U,)``; ``+inf`` for inadmissible controls."""

    def apply_policy(self, cost_to_go: Array, policy: Array) -> Array:
        """``T_pi J = c_pi + P_pi J``, shape ``S``. Default: select from :meth:`q_values`."""
        q = self.q_values(cost_to_go)
        return jnp.take_along_axis(q, policy[..., None], axis=-1)[..., 0]

    def initial_policy(self) -> Array:
        """A proper, admissible starting policy: the myopic one (``J = 0``)."""
        return jnp.argmin(self.q_values(self.zero_cost_to_go()), axis=-1).astype(jnp.int32)

    @abc.abstractmethod
    def zero_cost_to_go(self) -> Array:
        """Zeros of the state shape ``S``."""

    def preconditioner(self, policy: Array):
        """A function applying an approximation of ``(I - P_pi)^-1`` to a residual of shape
        ``S``, for GMRES; ``None`` (the default) for none."""
        return None


class TabularMDP(AbstractMDP):
    """Dense MDP: ``cost[s, u]`` (``inf`` where inadmissible), ``transition[s, u, s']`` sub-stochastic."""

    cost: Float[Array, "s u"]
    transition: Float[Array, "s u s2"]

    def q_values(self, cost_to_go):
        return self.cost + jnp.einsum("sut,t->su", self.transition, cost_to_go)

    def zero_cost_to_go(self):
        return jnp.zeros(self.cost.shape[0], self.cost.dtype)


class PISolution(eqx.Module):
    """Output of :func:`policy_iteration`.

    ``cost_to_go`` shape ``S``; ``policy`` int32 shape ``S`` (control index);
    ``improvement_history[i]``: the cost improvement found after evaluation ``i``
    (``nan`` past ``iterations``); ``residual``: of the last evaluation;
    ``result``: a :class:`PIResult` code.
    """

    cost_to_go: Array
    policy: Array
    iterations: Int[Array, ""]
    improvement_history: Float[Array, " max_iterations"]
    changed_history: Int[Array, " max_iterations"]
    residual: Float[Array, ""]
    result: Int[Array, ""]


def evaluate_policy(mdp: AbstractMDP, policy, initial=None, *, tolerance: float = 1e-11, restart: int = 40,
                    max_restarts: int = 50):
    """Cost-to-go of ``policy``: GMRES on ``(I - P_pi) J = c_pi``; returns ``(J, residual)``."""
    zero = mdp.zero_cost_to_go()
    c_pi = mdp.apply_policy(zero, policy)
    x0 = c_pi if initial is None else initial
    shape = zero.shape

    def matvec(j):
        j = j.reshape(shape)
        return (j - (mdp.apply_policy(j, policy) - c_pi)).reshape(-1)

    apply = mdp.preconditioner(policy)
    precondition = None if apply is None else (lambda r: apply(r.reshape(shape)).reshape(-1))
    sol, _ = jax.scipy.sparse.linalg.gmres(matvec, c_pi.reshape(-1), x0=x0.reshape(-1), tol=0.0,
                                           atol=tolerance, restart=restart, maxiter=max_restarts,
                                           M=precondition, solve_method="batched")
    j = sol.reshape(shape)
    residual = jnp.max(jnp.abs(j - mdp.apply_policy(j, policy)))
    return j, residual


def policy_iteration(mdp: AbstractMDP, *, max_iterations: int = 30, tolerance: float = 1e-9,
                     tie_tolerance: float = 1e-12, evaluation_tolerance: float = 1e-8, restart: int = 40,
                     max_restarts: int = 50, forcing: float = 0.05, initial_policy=None,
                     progress=None) -> PISolution:
    """Solve ``mdp`` by policy iteration (see the module docstring). ``tolerance`` and
    ``evaluation_tolerance`` are in the units of the cost (kg of fuel for hevjax's SDP).

    Each evaluation stops at a GMRES residual of ``max(evaluation_tolerance / 10,
    forcing * improvement)``: loose while the policy is far from optimal, tight near the end
    (inexact policy iteration; ``forcing = 0`` evaluates every policy to the tolerance).

    ``progress``: optional host callback ``progress(iteration, improvement)`` (via
    ``jax.debug.callback``; not under ``vmap``).
    """
    pi0 = mdp.initial_policy() if initial_policy is None else jnp.asarray(initial_policy, jnp.int32)
    j0, res0 = evaluate_policy(mdp, pi0, tolerance=evaluation_tolerance * 0.1, restart=restart,
                               max_restarts=max_restarts)
    nan = jnp.full(max_iterations, jnp.nan, j0.dtype)
    init = dict(j=j0, pi=pi0, it=jnp.zeros((), jnp.int32), hist=nan, changed=jnp.full(max_iterations, -1, jnp.int32),
                res=res0, done=jnp.zeros((), bool), code=jnp.int32(PIResult.MAX_ITERATIONS))

    def cond(s):
        return (~s["done"]) & (s["it"] < max_iterations)

    def body(s):
        q = mdp.q_values(s["j"])
        best = jnp.min(q, axis=-1)
        current = jnp.take_along_axis(q, s["pi"][..., None], axis=-1)[..., 0]
        greedy = jnp.argmin(q, axis=-1).astype(jnp.int32)
        keep = current <= best + tie_tolerance
        pi = jnp.where(keep, s["pi"], greedy)
        improvement = jnp.max(s["j"] - best)
        changed = jnp.sum(pi != s["pi"]).astype(jnp.int32)
        if progress is not None:
            jax.debug.callback(progress, s["it"] + 1, improvement)
        stable = (improvement <= tolerance) & (changed == 0)
        j, res = jax.lax.cond(stable, lambda: (s["j"], s["res"]),
                              lambda: evaluate_policy(mdp, pi, best, tolerance=jnp.maximum(
                                                          evaluation_tolerance * 0.1, forcing * improvement),
                                                      restart=restart, max_restarts=max_restarts))
        finite = jnp.all(jnp.isfinite(j))
        eval_ok = res <= evaluation_tolerance
        code = jnp.where(~finite, PIResult.NOT_FINITE,
                         jnp.where(stable & eval_ok, PIResult.CONVERGED,
                                   jnp.where(stable, PIResult.EVALUATION_FAILED, PIResult.MAX_ITERATIONS)))
        return dict(j=j, pi=pi, it=s["it"] + 1, hist=s["hist"].at[s["it"]].set(improvement),
                    changed=s["changed"].at[s["it"]].set(changed), res=res,
                    done=stable | ~finite, code=code.astype(jnp.int32))

    s = jax.lax.while_loop(cond, body, init)
    code = jnp.where(jnp.all(jnp.isfinite(j0)) | s["done"], s["code"], PIResult.NOT_FINITE)
    return PISolution(cost_to_go=s["j"], policy=s["pi"], iterations=s["it"], improvement_history=s["hist"],
                      changed_history=s["changed"], residual=s["res"], result=code.astype(jnp.int32))
