"""Benchmark on whatever JAX backend is available (CPU, GPU, several devices), as JSON.

Parts (``--only``, comma-separated; default ``compare,sdp``):

* ``compare``: the on-line strategies and PMP on ``--cycles`` (default ``random100``) as
  ``hevjax compare`` runs them (``build_strategy`` then the nominal run plus the SOC-correction
  runs, 1200-step buckets); per strategy the off-line build (PMP bisection, ECMS s0, SDP map;
  compilation included), the simulation's first call (compilation included) and the best of
  ``--repeat`` further calls (run only), and cycle-steps/s (cycle-steps x initial SOCs / run time). DP is left out
  unless named in ``--strategies``.
* ``sdp``: policy iteration on the default SDP grid (alpha 10, beta 5e-4), compiled apart from
  the run (``lower().compile()``), grid cells x iterations per second; and one whole
  ``hevjax.sdp_solve`` call (stage tables, compilation and solve).
* ``ecms-sweep``: a small ECMS calibration sweep (``calibrate_ecms``, ``--kp`` x ``--psi``),
  first call and best of ``--repeat``; with several devices it is sharded over them (see hevjax.simulate).

Every timing uses ``jax.block_until_ready`` (or host arrays). ``--devices N`` limits the
sharding to the first N devices (``1``: none). The figures go to ``--out`` (JSON, written
atomically; ``-`` or nothing: standard output).

    python experiments/bench_devices.py --out bench.json
    python experiments/bench_devices.py --only compare --cycles nedc --strategies thermal,heuristic
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python experiments/bench_devices.py --only ecms-sweep
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hevjax  # noqa: E402
hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)
from hevjax import write_json  # noqa: E402

PARTS = ("compare", "sdp", "ecms-sweep")
ONLINE_AND_PMP = ("thermal", "heuristic", "ecms", "sdp", "pmp")


def _log(*a):
    print(*a, file=sys.stderr, flush=True)


def _timed(f):
    t = time.perf_counter()
    out = jax.block_until_ready(f())
    return out, time.perf_counter() - t


def machine() -> dict:
    devs = jax.devices()
    return dict(machine=f"{platform.machine()}, {os.cpu_count()} cores, {platform.processor() or 'cpu'}",
                python=platform.python_version(), jax=jax.__version__, backend=jax.default_backend(),
                device_count=len(devs), devices=[str(d) for d in devs],
                device_kind=devs[0].device_kind, x64=bool(jax.config.jax_enable_x64),
                xla_flags=os.environ.get("XLA_FLAGS", ""))


def bench_compare(params, cycles, strategies, strategy_config, devices, repeat=3) -> dict:
    from hevjax import simulate_cycles, simulate_initial_soc
    from hevjax import SOC_CORRECTION_OFFSETS, build_strategy, summarize_runs
    from hevjax import to_numpy

    steps = sum(c.n_steps for c in cycles)
    x0 = float(params.soc_initial)
    socs = np.asarray([x0, *(x0 + o for o in SOC_CORRECTION_OFFSETS)], float)
    out = dict(cycles=len(cycles), cycle_steps=steps, initial_socs=socs.tolist(), bucket_steps=1200, strategies={})
    for name in strategies:
        _log(f"compare: {name}: building ...")
        t = time.perf_counter()
        ctrl, per_cycle, info = build_strategy(name, params, cycles, strategy_config)
        build_s = time.perf_counter() - t

        def run():
            return simulate_cycles(params, ctrl, cycles, bucket_steps=1200, runner=simulate_initial_soc,
                                   initial_socs=socs, per_cycle=per_cycle, devices=devices)

        _log(f"compare: {name}: simulating (first call, then run) ...")
        _, first = _timed(run)
        runs = [_timed(run) for _ in range(repeat)]
        summary, run_s = runs[0][0], min(t for _, t in runs)
        figures = summarize_runs(params, cycles, to_numpy(summary), name=name, info=None)
        out["strategies"][name] = dict(
            build_s=build_s, first_call_s=first, run_s=run_s, compile_s_estimate=max(first - run_s, 0.0),
            cycle_steps_per_s=steps * socs.size / run_s,
            fuel_l_per_100km=figures["fuel_l_per_100km"],
            fuel_l_per_100km_corrected=figures["fuel_l_per_100km_corrected"],
            engine_events_per_min=figures["engine_events_per_min"])
        _log(f"compare: {name}: build {build_s:.2f} s, first {first:.2f} s, run {run_s:.3f} s, "
             f"{steps * socs.size / run_s:.3g} cycle-steps/s")
    return out


def bench_sdp(params) -> dict:
    import equinox as eqx

    from hevjax import SDP_GMRES_CYCLES, SDP_GMRES_RESTART

    model = hevjax.reference_driver_model()
    grid = hevjax.sdp_grid(params)
    n_torques = 21
    cells = int(np.prod(grid.shape))
    out = dict(grid=list(grid.shape), cells=cells, controls=hevjax.candidate_count(n_torques), alpha=10.0, beta=5e-4)
    _log("sdp: stage tables ...")
    mdp, out["build_s"] = _timed(lambda: jax.jit(hevjax.build_sdp, static_argnames="n_torques")(
        params, model, grid, n_torques=n_torques))
    pi0 = jax.jit(lambda m: m.initial_policy())(mdp)

    def solve(m, a, b, p0):
        m = eqx.tree_at(lambda m: (m.alpha, m.beta), m, (a, b))
        return hevjax.policy_iteration(m, max_iterations=40, tolerance=1e-6, evaluation_tolerance=1e-5,
                                       restart=SDP_GMRES_RESTART, max_restarts=SDP_GMRES_CYCLES, initial_policy=p0)

    a, b = jnp.asarray(10.0), jnp.asarray(5e-4)
    _log("sdp: compiling policy iteration ...")
    t = time.perf_counter()
    compiled = jax.jit(solve).lower(mdp, a, b, pi0).compile()
    out["compile_s"] = time.perf_counter() - t
    _log("sdp: solving ...")
    sol, out["run_s"] = _timed(lambda: compiled(mdp, a, b, pi0))
    it = int(sol.iterations)
    out.update(iterations=it, result=hevjax.PIResult[sol.result], residual=float(sol.residual),
               cells_per_s=cells / out["run_s"], cell_iterations_per_s=cells * it / out["run_s"])
    _log("sdp: hevjax.sdp_solve (whole call) ...")
    (m, info), wall = _timed(lambda: hevjax.sdp_solve(params, model, grid, alpha=10.0, beta=5e-4))
    out["sdp_solve"] = dict(wall_s=wall, build_s=info["build_s"], solve_s_compile_included=info["solve_s"],
                            iterations=int(m.iterations), result=hevjax.pi_result_code(m.result))
    _log(f"sdp: compile {out['compile_s']:.2f} s, run {out['run_s']:.2f} s ({it} iterations), "
         f"sdp_solve {wall:.2f} s")
    return out


def bench_ecms_sweep(params, cycles, kps, psis, s0, devices, repeat=3) -> dict:
    from hevjax import calibrate_ecms

    steps = sum(c.n_steps for c in cycles)
    times = []
    for _ in range(1 + repeat):
        t = time.perf_counter()
        res = calibrate_ecms(params, cycles, kps, psis, s0=s0, devices=devices)
        times.append(time.perf_counter() - t)
    settings = len(kps) * len(psis)
    return dict(settings=settings, cycles=len(cycles), cycle_steps=steps, initial_socs=3, s0=s0,
                first_call_s=times[0], run_s=min(times[1:]), run_s_all=times[1:],
                compile_s_estimate=max(times[0] - min(times[1:]), 0.0),
                cycle_steps_per_s=settings * steps * 3 / min(times[1:]),
                fuel_l_per_100km=[r["fuel_l_per_100km"] for r in res])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="compare,sdp", help=f"comma list of {', '.join(PARTS)}")
    ap.add_argument("--cycles", default="random100", help="cycles for compare and ecms-sweep (hevjax --cycles)")
    ap.add_argument("--strategies", default=",".join(ONLINE_AND_PMP), help="compare: comma list")
    ap.add_argument("--strategy-config", default=None, help="strategies YAML (default: shipped)")
    ap.add_argument("--devices", type=int, default=None, help="shard over the first N devices (1: none)")
    ap.add_argument("--kp", default="1,3", help="ecms-sweep: k_p values")
    ap.add_argument("--psi", default="0,1e-4", help="ecms-sweep: psi values (kg/event)")
    ap.add_argument("--s0", type=float, default=2.973, help="ecms-sweep: s0")
    ap.add_argument("--repeat", type=int, default=3, help="runs after the first call (the best is reported)")
    ap.add_argument("--out", default="-", help="JSON output path ('-': standard output)")
    args = ap.parse_args(argv)
    parts = [p.strip() for p in args.only.split(",") if p.strip()]
    bad = [p for p in parts if p not in PARTS]
    if bad or not parts:
        ap.error(f"--only {args.only!r}; allowed: a comma list of {', '.join(PARTS)}")

    params = hevjax.load_vehicle()
    out = dict(machine(), parts=parts, sharding_devices=args.devices or jax.device_count())
    _log(f"backend {out['backend']}, {out['device_count']} device(s): {', '.join(out['devices'])}")
    if "compare" in parts or "ecms-sweep" in parts:
        cycles = hevjax.load_cycles(args.cycles)
        out["cycles"] = args.cycles
    if "compare" in parts:
        names = [s.strip() for s in args.strategies.split(",") if s.strip()]
        out["compare"] = bench_compare(params, cycles, names, args.strategy_config, args.devices, args.repeat)
    if "ecms-sweep" in parts:
        kps = [float(x) for x in args.kp.split(",")]
        psis = [float(x) for x in args.psi.split(",")]
        out["ecms_sweep"] = bench_ecms_sweep(params, cycles, kps, psis, args.s0, args.devices, args.repeat)
    if "sdp" in parts:
        out["sdp"] = bench_sdp(params)
    write_json(args.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
