"""Benchmark of the SDP solver on the default grid (compile time apart from run time).

Prints: the stage tables (powertrain step evaluations/s), one Bellman backup over the
whole grid (grid cells x controls per second), one policy evaluation product, and
policy iteration for alpha = 10, beta = 0.0005 by both policy-evaluation methods
(``hevjax.sdp_policy_iteration``): the default ``"krylov"`` and the baseline
``"jax-gmres"`` (the solver before issue 17), each compiled apart and then run
``--repeat`` times, interleaved, in this process (the figures of one run share its
machine load); each figure is printed beside its baseline with the ratio.

Then the two maps are compared: the policies (the control index per grid state) on all
states and on the states visited on random100, and the on-line fuel of the SDP controller
on random100. Visited states: every simulated step's state ``(x_k, v_k, a_k, e_k)`` of
the baseline map's controller; "nearest" is the grid cell nearest to it (``e_k`` exact),
"read" the 8 ``(x, v, a)`` neighbours that the controller interpolates between, weighted
by their multilinear weights (as :func:`hevjax.visit_weights`).

``--no-random100`` skips the comparison on random100 (about 1 minute). ``--json PATH``
writes every figure. Machine: what ``platform`` reports.
"""

import argparse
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
from hevjax import sdp_map_from_solution, sdp_policy_iteration, sdp_stage_tables as stage_tables  # noqa: E402

NEW, BASE = "krylov", "jax-gmres"


def timed(f, *a, repeat=1):
    t = time.perf_counter()
    for _ in range(repeat):
        out = jax.block_until_ready(f(*a))
    return out, (time.perf_counter() - t) / repeat


def visits(params, sdp_map, cycles, bucket_steps=1200):
    """``(nearest, read)`` visit counts of grid shape (see the module docstring) and the summary
    arrays ``fuel`` (kg) and ``distance`` (m) per cycle, from one simulation of the map's controller."""
    from hevjax import cycle_demand
    from hevjax import length_buckets, simulate

    g = sdp_map.grid
    axes = [np.asarray(g.soc), np.asarray(g.speed), np.asarray(g.acceleration)]
    nearest, read = np.zeros(g.shape), np.zeros(g.shape)
    fuel, distance = np.zeros(len(cycles)), np.zeros(len(cycles))
    ctrl = hevjax.SDP(map=sdp_map)
    for idx, batch in length_buckets(cycles, bucket_steps):
        sol = simulate(params, ctrl, batch, trajectory=True)
        fuel[idx], distance[idx] = np.asarray(sol.summary.fuel), np.asarray(sol.summary.distance)
        soc_next, on_next = np.asarray(sol.trajectory.soc), np.asarray(sol.trajectory.engine_on)
        mask = np.asarray(sol.mask)
        d = jax.vmap(lambda s, z: cycle_demand(params, s, z))(batch.speed, batch.slope)
        soc = np.concatenate([np.full((soc_next.shape[0], 1), float(params.soc_initial)), soc_next[:, :-1]], axis=1)
        on = np.concatenate([np.zeros((on_next.shape[0], 1), bool), on_next[:, :-1]], axis=1)
        vals = [soc[mask], np.asarray(d.speed)[mask], np.asarray(d.acceleration)[mask]]
        e = on[mask].astype(np.int64)
        near, lo, wts = [], [], []
        for axis, val in zip(axes, vals):
            val = np.clip(val, axis[0], axis[-1])
            near.append(np.argmin(np.abs(val[:, None] - axis[None, :]), axis=1))
            i = np.clip(np.searchsorted(axis, val, side="right") - 1, 0, axis.size - 2)
            lo.append(i)
            wts.append(np.clip((val - axis[i]) / (axis[i + 1] - axis[i]), 0.0, 1.0))
        np.add.at(nearest, (near[0], near[1], near[2], e), 1.0)
        for cx in (0, 1):
            for cv in (0, 1):
                for ca in (0, 1):
                    w = ((wts[0] if cx else 1 - wts[0]) * (wts[1] if cv else 1 - wts[1])
                         * (wts[2] if ca else 1 - wts[2]))
                    np.add.at(read, (lo[0] + cx, lo[1] + cv, lo[2] + ca, e), w)
    return nearest, read, fuel, distance


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2, help="solves per method after compilation (interleaved)")
    ap.add_argument("--no-random100", action="store_true", help="skip the comparison on random100")
    ap.add_argument("--json", help="write the figures to this file")
    ap.add_argument("--smoke", action="store_true", help="the cheapest path: a tiny grid, 3 torques, NEDC instead of "
                                                         "random100, one repeat (tests)")
    args = ap.parse_args(argv)

    params = hevjax.load_vehicle()
    model = hevjax.reference_driver_model()
    grid = (hevjax.sdp_grid(params, n_soc=5, speed_step=8.0, acceleration_step=1.0, acceleration_limit=2.0)
            if args.smoke else hevjax.sdp_grid(params))
    n_torques = 3 if args.smoke else 21
    if args.smoke:
        args.repeat = 1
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

    def solver(evaluation):
        def solve(m, a, b, p0):
            m = eqx.tree_at(lambda m: (m.alpha, m.beta), m, (a, b))
            return sdp_policy_iteration(m, evaluation=evaluation, max_iterations=40, tolerance=1e-6, initial_policy=p0)
        return solve

    a, b = jnp.asarray(10.0), jnp.asarray(5e-4)
    compiled, sols, runs = {}, {}, {NEW: [], BASE: []}
    for method in (NEW, BASE):
        t = time.perf_counter()
        compiled[method] = jax.jit(solver(method)).lower(mdp, a, b, pi).compile()
        out[f"{method}_compile_s"] = time.perf_counter() - t
    for _ in range(args.repeat):
        for method in (BASE, NEW):
            sols[method], t_run = timed(compiled[method], mdp, a, b, pi)
            runs[method].append(t_run)
    for method in (NEW, BASE):
        s = sols[method]
        out[method] = dict(compile_s=out.pop(f"{method}_compile_s"), run_s=runs[method], run_min_s=min(runs[method]),
                           iterations=int(s.iterations), result=hevjax.PIResult[s.result],
                           residual=float(s.residual), products=int(s.products),
                           improvement=float(np.nanmin(np.asarray(s.improvement_history))))
    pn, pb = np.asarray(sols[NEW].policy), np.asarray(sols[BASE].policy)
    same = pn == pb
    jn, jb = np.asarray(sols[NEW].cost_to_go), np.asarray(sols[BASE].cost_to_go)
    out.update(policy_agreement_all=float(same.mean()), policy_differences=int((~same).sum()),
               cost_to_go_max_abs_difference_kg=float(np.max(np.abs(jn - jb))),
               cost_to_go_max_relative_difference=float(np.max(np.abs(jn - jb) / np.maximum(np.abs(jb), 1e-12))))
    free = ~np.broadcast_to(np.asarray(tables.fallback)[..., None], same.shape)
    out["policy_agreement_admissible"] = float(same[free].mean())

    if not args.no_random100:
        cycles = hevjax.load_cycles("nedc") if args.smoke else hevjax.load_random100()
        maps = {m: sdp_map_from_solution(params, model, grid, tables, sols[m], 10.0, 5e-4, n_torques) for m in sols}
        t = time.perf_counter()
        nearest, read, fb, dist = visits(params, maps[BASE], cycles)
        _, _, fn, _ = visits(params, maps[NEW], cycles)
        out["random100_s"] = time.perf_counter() - t
        vis = nearest > 0
        rd = read > 0
        per_cycle = {m: hevjax.fuel_l_per_100km(params, f, dist) for m, f in ((NEW, fn), (BASE, fb))}
        total = {m: float(hevjax.fuel_l_per_100km(params, f.sum(), dist.sum())) for m, f in ((NEW, fn), (BASE, fb))}
        out.update(
            visited_nearest_cells=int(vis.sum()), policy_agreement_visited_nearest=float(same[vis].mean()),
            policy_agreement_visited_nearest_weighted=float((same * nearest).sum() / nearest.sum()),
            visited_read_cells=int(rd.sum()), policy_agreement_visited_read=float(same[rd].mean()),
            policy_agreement_visited_read_weighted=float((same * read).sum() / read.sum()),
            random100_fuel_l_per_100km={m: total[m] for m in total},
            random100_fuel_difference=total[NEW] / total[BASE] - 1,
            random100_per_cycle_mean_l_per_100km={m: float(np.mean(v)) for m, v in per_cycle.items()},
            random100_per_cycle_mean_difference=float(np.mean(per_cycle[NEW]) / np.mean(per_cycle[BASE]) - 1),
            random100_per_cycle_max_abs_difference=float(np.max(np.abs(per_cycle[NEW] / per_cycle[BASE] - 1))))

    n, bl = out[NEW], out[BASE]
    print(f"machine: {out['machine']}; jax {out['jax']} ({out['backend']}); grid {out['grid']} = {cells} states, "
          f"{out['controls']} controls")
    print(f"stage tables {t_tab:.3f} s ({t_first:.2f} s first call); Bellman backup {1e3 * t_q:.1f} ms; "
          f"policy product {1e3 * t_a:.1f} ms")
    print(f"{'policy iteration, alpha 10, beta 5e-4':42s} {'new (' + NEW + ')':>16s} {'baseline (' + BASE + ')':>22s} "
          f"{'ratio':>8s}")
    rows = [("compile s", n["compile_s"], bl["compile_s"]),
            ("solve s after compilation (best run)", n["run_min_s"], bl["run_min_s"]),
            ("solve s, every run (interleaved)", ", ".join(f"{x:.2f}" for x in n["run_s"]),
             ", ".join(f"{x:.2f}" for x in bl["run_s"])),
            ("  ratio of each interleaved pair",
             ", ".join(f"{x / y:.3f}" for x, y in zip(n["run_s"], bl["run_s"])), ""),
            ("iterations", n["iterations"], bl["iterations"]), ("result", n["result"], bl["result"]),
            ("final evaluation residual kg (max-norm)", f"{n['residual']:.2e}", f"{bl['residual']:.2e}"),
            ("sweeps under a policy (-1: not counted)", n["products"], bl["products"])]
    for name, x, y in rows:
        ratio = f"{x / y:8.3f}" if isinstance(x, float) and isinstance(y, float) and y else ""  # times only
        fx = f"{x:16.4g}" if isinstance(x, float) else f"{x!s:>16s}"
        fy = f"{y:22.4g}" if isinstance(y, float) else f"{y!s:>22s}"
        print(f"{name:42s} {fx} {fy} {ratio}")
    print(f"policy agreement, all {cells} states: {out['policy_agreement_all']:.5f} "
          f"({out['policy_differences']} differ); "
          f"states with an admissible control: {out['policy_agreement_admissible']:.5f}; "
          f"cost-to-go max |difference| {out['cost_to_go_max_abs_difference_kg']:.2e} kg")
    if not args.no_random100:
        print(f"random100, visited (nearest cell): {out['visited_nearest_cells']} cells, agreement "
              f"{out['policy_agreement_visited_nearest']:.5f} (visit-weighted "
              f"{out['policy_agreement_visited_nearest_weighted']:.5f})")
        print(f"random100, read (8 neighbours): {out['visited_read_cells']} cells, agreement "
              f"{out['policy_agreement_visited_read']:.5f} "
              f"(weighted {out['policy_agreement_visited_read_weighted']:.5f})")
        fl = out["random100_fuel_l_per_100km"]
        pc = out["random100_per_cycle_mean_l_per_100km"]
        print(f"random100 fuel (sum fuel / sum distance): new {fl[NEW]:.5f}, baseline {fl[BASE]:.5f} l/100 km, "
              f"difference {100 * out['random100_fuel_difference']:+.4f} %; per-cycle mean new {pc[NEW]:.5f}, baseline "
              f"{pc[BASE]:.5f} ({100 * out['random100_per_cycle_mean_difference']:+.4f} %, largest per cycle "
              f"{100 * out['random100_per_cycle_max_abs_difference']:.4f} %)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    else:
        json.dump(out, sys.stdout, indent=1)
        print()


if __name__ == "__main__":
    main()
