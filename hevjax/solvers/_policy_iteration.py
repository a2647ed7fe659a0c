"""Policy iteration for stochastic shortest-path problems, as batched array programs.

An MDP here is any :class:`AbstractMDP`: a state array of any shape ``S``, ``U``
controls, and a Bellman operator that is affine in the cost-to-go,
``Q(J)[s, u] = c[s, u] + sum_s' P[s, u, s'] J[s']`` with sub-stochastic ``P``
(the missing mass ends the trip). Inadmissible controls have ``Q = +inf``; every
state keeps at least one finite control.

:func:`policy_iteration` alternates

* evaluation: solve ``(I - P_pi) J = c_pi`` for the current policy, matrix-free (each
  product is one Bellman sweep under ``pi``; preconditioned where the MDP offers one),
  warm-started from the improved cost-to-go. Two methods (``evaluation=``):

  - ``"krylov"`` (default, :func:`evaluate_policy_krylov`): restarted GMRES with right
    preconditioning and modified Gram-Schmidt, stopped on the Bellman residual
    ``max |J - T_pi J|`` itself (the quantity the convergence criterion is stated in),
    checked at every restart and estimated within a cycle;
  - ``"jax-gmres"`` (the method before issue 17, :func:`evaluate_policy`):
    ``jax.scipy.sparse.linalg.gmres``, stopped on the 2-norm of the preconditioned
    residual.

  The evaluation may be inexact (modified policy iteration); its residual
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

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

EVALUATIONS = ("krylov", "jax-gmres")  # policy-evaluation methods of policy_iteration


class PIResult(eqx.Enumeration):
    """Result codes of :func:`policy_iteration` (an ``eqx.Enumeration``: compare items with
    ``==``, read the message with ``PIResult[item]``; :func:`result_code` gives the stored integer)."""

    converged = "converged"  # improvement below tolerance, policy stable, its evaluation within evaluation_tolerance
    max_iterations = "max_iterations reached"  # stopped at max_iterations
    # out of iterations, the last policy evaluation short of the residual asked of it
    evaluation_failed = "policy evaluation did not converge"
    not_finite = "non-finite cost-to-go"  # an inadmissible control was chosen


PI_RESULTS = (PIResult.converged, PIResult.max_iterations, PIResult.evaluation_failed, PIResult.not_finite)


def result_code(item) -> int:
    """The integer of a concrete :class:`PIResult` item (0 converged, 1 max_iterations,
    2 evaluation_failed, 3 not_finite: the code stored in SDP map files and JSON)."""
    return next(i for i, r in enumerate(PI_RESULTS) if bool(r == item))


def pi_result(code):
    """The :class:`PIResult` item of an integer code (concrete or traced; see :func:`result_code`)."""
    code = jnp.asarray(code)
    out = PI_RESULTS[-1]
    for i in range(len(PI_RESULTS) - 2, -1, -1):
        out = PIResult.where(code == i, PI_RESULTS[i], out)
    return out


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
    ``result``: a :class:`PIResult` item; ``products``: sweeps under a policy (operator
    products) spent in all evaluations (``-1``: not counted, ``"jax-gmres"``).
    """

    cost_to_go: Array
    policy: Array
    iterations: Int[Array, ""]
    improvement_history: Float[Array, " max_iterations"]
    changed_history: Int[Array, " max_iterations"]
    residual: Float[Array, ""]
    result: PIResult
    products: Int[Array, ""]


def evaluate_policy(mdp: AbstractMDP, policy, initial=None, *, tolerance: float = 1e-11, restart: int = 40,
                    max_restarts: int = 50):
    """Cost-to-go of ``policy``: ``jax.scipy.sparse.linalg.gmres`` on ``(I - P_pi) J = c_pi``, stopped
    at a 2-norm ``tolerance`` of the preconditioned residual; returns ``(J, residual)``
    (``residual = max |J - T_pi J|``)."""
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


def _gmres_cycle(linear, precondition, x, r, r_max, target_max, restart: int):
    """One cycle of right-preconditioned GMRES(``restart``) for ``linear(x) = b`` from ``x`` with
    residual ``r = b - linear(x)`` (flat, length n), ``r_max = max |r|``. Modified Gram-Schmidt;
    Givens rotations give the residual 2-norm after each step; the cycle ends after ``restart``
    steps, at a breakdown, or once that norm is below ``target_max * |r|_2 / r_max / 2`` (the
    2-norm at which the max-norm is expected below ``target_max``). Returns ``(x, steps)``."""
    n, m, dtype = r.shape[0], restart, r.dtype
    beta = jnp.linalg.norm(r)
    target = 0.5 * target_max * beta / jnp.maximum(r_max, jnp.finfo(dtype).tiny)
    basis = jnp.zeros((m + 1, n), dtype).at[0].set(r / jnp.where(beta > 0, beta, 1.0))
    upper = jnp.zeros((m, m), dtype)  # R of the QR factorisation of the Hessenberg matrix
    rotations = jnp.zeros((m, 2), dtype)  # (cos, sin)
    g = jnp.zeros(m + 1, dtype).at[0].set(beta)  # rotated right-hand side; |g[k]| = residual norm
    eps = jnp.finfo(dtype).eps

    def cond(s):
        k, _, _, _, g, live = s
        return (k < m) & live & (jnp.abs(g[k]) > target)

    def step(s):
        k, basis, upper, rotations, g, _ = s
        w = linear(precondition(basis[k]))
        w_norm = jnp.linalg.norm(w)

        def mgs(i, wh):
            w, h = wh
            hi = basis[i] @ w
            return w - hi * basis[i], h.at[i].set(hi)

        w, h = jax.lax.fori_loop(0, k + 1, mgs, (w, jnp.zeros(m + 1, dtype)))
        hn = jnp.linalg.norm(w)
        live = hn > eps * w_norm  # else: breakdown, the Krylov space is invariant (exact solution)
        basis = basis.at[k + 1].set(jnp.where(live, w / jnp.where(live, hn, 1.0), 0.0))
        h = h.at[k + 1].set(hn)

        def rotate(i, h):
            c, s_ = rotations[i]
            return h.at[i].set(c * h[i] + s_ * h[i + 1]).at[i + 1].set(-s_ * h[i] + c * h[i + 1])

        h = jax.lax.fori_loop(0, k, rotate, h)
        d = jnp.hypot(h[k], h[k + 1])
        ok = d > 0
        c, s_ = jnp.where(ok, h[k] / jnp.where(ok, d, 1.0), 1.0), jnp.where(ok, h[k + 1] / jnp.where(ok, d, 1.0), 0.0)
        rotations = rotations.at[k].set(jnp.stack([c, s_]))
        h = h.at[k].set(jnp.where(ok, d, 1.0)).at[k + 1].set(0.0)
        upper = upper.at[:, k].set(h[:m])
        gk = g[k]
        g = g.at[k].set(c * gk).at[k + 1].set(-s_ * gk)
        return k + 1, basis, upper, rotations, g, live & ok

    k, basis, upper, _, g, _ = jax.lax.while_loop(cond, step, (jnp.zeros((), jnp.int32), basis, upper, rotations,
                                                               g, beta > 0))
    used = jnp.arange(m) < k
    upper = jnp.where(used[:, None] & used[None, :], upper, jnp.eye(m, dtype=dtype))
    y = jax.scipy.linalg.solve_triangular(upper, jnp.where(used, g[:m], 0.0), lower=False)
    return x + precondition(y @ basis[:m]), k


def evaluate_policy_krylov(mdp: AbstractMDP, policy, initial=None, *, tolerance: float = 1e-11,
                           relative_tolerance: float = 0.0, restart: int = 30, max_restarts: int = 20):
    """Cost-to-go of ``policy``: restarted, right-preconditioned GMRES on ``(I - P_pi) J = c_pi``
    (see :func:`_gmres_cycle`), stopped once the Bellman residual ``max |J - T_pi J|`` (checked
    exactly at every restart) is at most ``max(tolerance, relative_tolerance * residual of
    initial)``, or after ``max_restarts`` cycles. ``initial``: the start (default ``c_pi``).

    Returns ``(J, residual, products)``: ``products`` counts the sweeps under ``policy``."""
    zero = mdp.zero_cost_to_go()
    shape = zero.shape
    c_pi = mdp.apply_policy(zero, policy)
    x0 = (c_pi if initial is None else initial).reshape(-1)

    def residual_of(x):
        return (mdp.apply_policy(x.reshape(shape), policy) - x.reshape(shape)).reshape(-1)

    def linear(v):  # (I - P_pi) v
        return v - (mdp.apply_policy(v.reshape(shape), policy) - c_pi).reshape(-1)

    apply = mdp.preconditioner(policy)
    precondition = (lambda r: r) if apply is None else (lambda r: apply(r.reshape(shape)).reshape(-1))
    r = residual_of(x0)
    r_max = jnp.max(jnp.abs(r))
    target = jnp.maximum(tolerance, relative_tolerance * r_max)

    def cond(s):
        _, _, r_max, cycles, _ = s
        return (r_max > target) & (cycles < max_restarts)

    def body(s):
        x, r, r_max, cycles, products = s
        x, steps = _gmres_cycle(linear, precondition, x, r, r_max, target, restart)
        r = residual_of(x)
        return x, r, jnp.max(jnp.abs(r)), cycles + 1, products + steps + 1

    x, _, r_max, _, products = jax.lax.while_loop(cond, body, (x0, r, r_max, jnp.zeros((), jnp.int32),
                                                               jnp.full((), 2, jnp.int32)))
    return x.reshape(shape), r_max, products


def policy_iteration(mdp: AbstractMDP, *, max_iterations: int = 30, tolerance: float = 1e-9,
                     tie_tolerance: float = 1e-12, evaluation_tolerance: float = 1e-8, restart: int = 40,
                     max_restarts: int = 50, forcing: float = 0.05, initial_policy=None,
                     progress=None, progress_args: tuple = (), evaluation: str = "krylov") -> PISolution:
    """Solve ``mdp`` by policy iteration (see the module docstring). ``tolerance`` and
    ``evaluation_tolerance`` are in the units of the cost (kg of fuel for hevjax's SDP).

    Each evaluation stops at a residual of ``max(evaluation_tolerance / 10, forcing *
    improvement)``: loose while the policy is far from optimal, tight near the end (inexact
    policy iteration; ``forcing = 0`` evaluates every policy to the tolerance). With
    ``"krylov"`` that residual is ``max |J - T_pi J|``, and the first evaluation (of the
    initial policy, from ``c_pi``) stops at ``forcing`` times its initial residual; with
    ``"jax-gmres"`` it is the 2-norm of the preconditioned residual, and the first
    evaluation is to ``evaluation_tolerance / 10``. ``restart`` and ``max_restarts``: the
    Krylov dimension of one GMRES cycle and the cycles at most per evaluation.

    ``progress``: optional host callback ``progress(*progress_args, iteration, improvement)`` (via
    ``jax.debug.callback``; not under ``vmap``); ``progress_args``: arrays passed first (traced: a
    token that picks the caller's callback keeps one program for every caller).
    """
    if evaluation not in EVALUATIONS:
        raise ValueError(f"evaluation {evaluation!r}; allowed: {', '.join(map(repr, EVALUATIONS))}")
    krylov = evaluation == "krylov"

    def evaluate(pi, start, tol, relative=0.0):
        if krylov:
            return evaluate_policy_krylov(mdp, pi, start, tolerance=tol, relative_tolerance=relative,
                                          restart=restart, max_restarts=max_restarts)
        j, res = evaluate_policy(mdp, pi, start, tolerance=tol, restart=restart, max_restarts=max_restarts)
        return j, res, jnp.full((), -1, jnp.int32)

    pi0 = mdp.initial_policy() if initial_policy is None else jnp.asarray(initial_policy, jnp.int32)
    j0, res0, n0 = evaluate(pi0, None, evaluation_tolerance * 0.1, forcing if krylov else 0.0)
    nan = jnp.full(max_iterations, jnp.nan, j0.dtype)
    init = dict(j=j0, pi=pi0, it=jnp.zeros((), jnp.int32), hist=nan, changed=jnp.full(max_iterations, -1, jnp.int32),
                res=res0, asked=jnp.full((), jnp.inf, res0.dtype),  # the residual the last evaluation was asked for
                done=jnp.zeros((), bool), code=PIResult.max_iterations, products=n0)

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
            jax.debug.callback(progress, *progress_args, s["it"] + 1, improvement)
        # stable: no improvement of a policy evaluated to the tolerance (an inexact evaluation can leave
        # J below T J everywhere, no improvement in sight: it is evaluated again, to the tolerance)
        stable = (improvement <= tolerance) & (changed == 0) & (s["res"] <= evaluation_tolerance)
        asked = jnp.maximum(evaluation_tolerance * 0.1, forcing * improvement).astype(s["asked"].dtype)
        j, res, n = jax.lax.cond(stable, lambda: (s["j"], s["res"], jnp.zeros((), jnp.int32)),
                                 lambda: evaluate(pi, best, asked))
        finite = jnp.all(jnp.isfinite(j))
        code = PIResult.where(~finite, PIResult.not_finite,
                              PIResult.where(stable, PIResult.converged, PIResult.max_iterations))
        return dict(j=j, pi=pi, it=s["it"] + 1, hist=s["hist"].at[s["it"]].set(improvement),
                    changed=s["changed"].at[s["it"]].set(changed), res=res, asked=jnp.where(stable, s["asked"], asked),
                    done=stable | ~finite, code=code,
                    products=jnp.where(krylov, s["products"] + n, -1).astype(jnp.int32))

    s = jax.lax.while_loop(cond, body, init)
    code = PIResult.where(jnp.all(jnp.isfinite(j0)) | s["done"], s["code"], PIResult.not_finite)
    # out of iterations with the last evaluation short of the residual it was asked for: it is what failed
    code = PIResult.where((code == PIResult.max_iterations) & (s["res"] > s["asked"]), PIResult.evaluation_failed, code)
    return PISolution(cost_to_go=s["j"], policy=s["pi"], iterations=s["it"], improvement_history=s["hist"],
                      changed_history=s["changed"], residual=s["res"], result=code,
                      products=s["products"])
