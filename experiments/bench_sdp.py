"""Benchmark of the SDP solver on the default grid (compile time apart from run time).

Prints: the stage tables (powertrain step evaluations/s), one Bellman backup over the
whole grid (grid cells x controls per second), one policy evaluation product, and
policy iteration for alpha = 10, beta = 0.0005: compilation, then the solve, with
its iterations and result code. Machine: what ``platform`` reports.
"""

import json
import os
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hevjax  # noqa: E402
from hevjax._sdp import SDP_GMRES_CYCLES, SDP_GMRES_RESTART, stage_tables  # noqa: E402


def timed(f, *a, repeat=1):
    t = time.perf_counter()
    for _ in range(repeat):
        out = jax.block_until_ready(f(*a))
    return out, (time.perf_counter() - t) / repeat


def main():
    params = hevjax.load_vehicle()
    model = hevjax.reference_driver_model()
    grid = hevjax.sdp_grid(params)
    n_torques = 21
    cells = int(np.prod(grid.shape))
    out = dict(machine=f"{platform.machine()}, {os.cpu_count()} cores, {platform.processor() or 'cpu'}",
               jax=jax.__version__, backend=jax.default_backend(), grid=list(grid.shape), states=cells,
               controls=hevjax.candidate_count(n_torques))
    tables_fn = jax.jit(stage_tables, static_argnums=2)
    _, t_first = timed(tables_fn, params, grid, n_torques)
    tables, t_tab = timed(tables_fn, params, grid, n_torques, repeat=3)
    evals = cells // 2 * (hevjax.candidate_count(n_torques))
    out.update(tables_first_call_s=t_first, tables_s=t_tab, step_evaluations_per_s=evals / t_tab)
    mdp = hevjax.build_sdp(params, model, grid, n_torques=n_torques, tables=tables, alpha=10.0, beta=5e-4)
    j = mdp.zero_cost_to_go() + 1.0
    q_fn = jax.jit(lambda m, j: m.q_values(j))
    timed(q_fn, mdp, j)
    _, t_q = timed(q_fn, mdp, j, repeat=10)
    pi = jax.jit(lambda m: m.initial_policy())(mdp)
    a_fn = jax.jit(lambda m, j, p: m.apply_policy(j, p))
    timed(a_fn, mdp, j, pi)
    _, t_a = timed(a_fn, mdp, j, pi, repeat=20)
    out.update(bellman_backup_s=t_q, backup_cell_controls_per_s=cells * (hevjax.candidate_count(n_torques)) / t_q,
               policy_product_s=t_a, policy_product_cells_per_s=cells / t_a)

    def solve(m, a, b, p0):
        m = eqx.tree_at(lambda m: (m.alpha, m.beta), m, (a, b))
        return hevjax.policy_iteration(m, max_iterations=40, tolerance=1e-6, evaluation_tolerance=1e-5,
                                       restart=SDP_GMRES_RESTART, max_restarts=SDP_GMRES_CYCLES, initial_policy=p0)

    a, b = jnp.asarray(10.0), jnp.asarray(5e-4)
    t = time.perf_counter()
    compiled = jax.jit(solve).lower(mdp, a, b, pi).compile()
    out["solve_compile_s"] = time.perf_counter() - t
    sol, t_run = timed(compiled, mdp, a, b, pi)
    out.update(solve_run_s=t_run, iterations=int(sol.iterations), result=hevjax.PIResult.describe(sol.result),
               residual=float(sol.residual), states_x_iterations_per_s=cells * int(sol.iterations) / t_run)
    json.dump(out, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
