"""Benchmark and agreement of the optimal benchmarks: PMP (co-state bisection) and DP.

Times, compilation apart: PMP on all of random100, DP on WLTC class 3b
(401 SOC points, 43 controls, 1800 steps) with each boundary method, DP on all of
random100, and a plain NumPy DP of the same problem on WLTC class 3b
(``tests/numpy_model.py``) in the same run, with the JAX/NumPy ratios.
``--profile`` adds where the DP's time goes: backward against forward pass, the
DP machinery alone (a trivial model on the same grid) against the vehicle model,
and one step at a time against blocks of steps. Prints the PMP and DP fuel on
WLTC 3b and on the random100 aggregate and their difference.
"""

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

# the plain-NumPy transcription of the model lives with the tests that check against it
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests"))
from numpy_model import NumpyModel, dp_cycle  # noqa: E402


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def _pmp_fuel(params, cycles, costate):
    s = hevjax.simulate_cycles(params, hevjax.PMP(costate=jnp.asarray(costate)), cycles, per_cycle=True,
                               bucket_steps=1200)
    return np.asarray(s.fuel), np.asarray(s.distance), np.asarray(s.soc_final)


def _profile(params, cycle):
    """Timing splits of the generic DP on WLTC (seconds after compilation, best of 3)."""
    from hevjax import dp
    from hevjax import vehicle_dp_model, dp_controls
    from hevjax import cycle_demand

    demand = cycle_demand(params, jnp.asarray(cycle.speed), jnp.asarray(cycle.slope))
    b = params.battery
    grid = dp.UniformGrid(b.soc_min, b.soc_max, 401)
    controls = dp_controls(41)
    target = (jnp.array([0.499]), jnp.array([0.501]))
    hev = vehicle_dp_model(params, 41)
    rng = np.random.default_rng(0)
    exo = jnp.asarray(rng.normal(size=demand.speed.shape[0]))

    def trivial(x, u, e):  # the machinery alone: same grid, same candidates, a two-line model
        return x - 1e-4 * (u - 21.0) * e, 1.0 + 0.01 * u[0], jnp.abs(u[0] - 21.0 * e) < 30

    def best(f, *a):
        jax.block_until_ready(f(*a))
        return min(_timed(lambda: jax.block_until_ready(f(*a)))[1] for _ in range(3))

    out = {}
    for method in ("level_set", "strict", "penalty"):
        for mb, label in ((0.5, "one_step"), (16.0, "blocks")):
            back = jax.jit(lambda d: dp.dp_backward(hev, (grid,), controls, d, target, boundary=method, memory_mb=mb))
            out[f"profile_{method}_{label}_backward_s"] = best(back, demand)
        solve = jax.jit(lambda d: dp.dp_solve(hev, (grid,), controls, d, target, jnp.array([0.5]), boundary=method))
        out[f"profile_{method}_solve_s"] = best(solve, demand)
        machinery = jax.jit(lambda d: dp.dp_backward(trivial, (grid,), controls, d, target, boundary=method))
        out[f"profile_{method}_machinery_backward_s"] = best(machinery, exo)
    plain = jax.jit(lambda d: dp.dp_backward(lambda x, u, e: hev(x, u, e), (grid,), controls, d, target))
    out["profile_level_set_unsplit_model_backward_s"] = best(plain, demand)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--skip-random100-dp", action="store_true")
    parser.add_argument("--skip-pmp", action="store_true")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--json", default=None)
    parser.add_argument("--smoke", action="store_true", help="the cheapest path: 120 s of WLTC, NEDC for random100, "
                                                              "one repeat (tests)")
    args = parser.parse_args()
    params = hevjax.load_vehicle()
    wltc = [hevjax.load_cycle("wltc_class3b")]
    r100 = hevjax.load_cycles("nedc") if args.smoke else hevjax.load_random100()
    if args.smoke:
        c = wltc[0]
        wltc = [hevjax.Cycle(name=c.name, speed=c.speed[:121], slope=c.slope[:121])]
    repeats = 1 if args.smoke else 3
    out = dict(machine=f"{platform.machine()} {os.cpu_count()} cores", backend=jax.default_backend(),
               jax=jax.__version__, dtype="float64", n_torques=41, n_soc=401)

    if not args.skip_pmp:
        _, first = _timed(lambda: hevjax.pmp_solve(params, r100))
        pmp, run = _timed(lambda: hevjax.pmp_solve(params, r100))
        out.update(pmp_random100_first_s=first, pmp_random100_s=run, pmp_reachable=int(pmp.reachable.sum()),
                   pmp_converged=int(pmp.converged.sum()))
        fuel, dist, soc = _pmp_fuel(params, r100, pmp.costate)
        out.update(pmp_random100_l100=float(hevjax.fuel_l_per_100km(params, fuel.sum(), dist.sum())),
                   pmp_max_soc_error_reachable=float(np.abs(soc - 0.5)[pmp.reachable].max()))

    model = NumpyModel(params)
    np_fuel, np_run = _timed(lambda: dp_cycle(model, wltc[0].speed))
    np_fuel, np_run2 = _timed(lambda: dp_cycle(model, wltc[0].speed))
    np_run = min(np_run, np_run2)
    out.update(numpy_dp_wltc_s=np_run, numpy_dp_wltc_fuel_kg=np_fuel)
    pw = hevjax.pmp_solve(params, wltc)
    fw, dw, sw = _pmp_fuel(params, wltc, pw.costate)
    out.update(pmp_wltc_fuel_kg=float(fw[0]), pmp_wltc_soc_final=float(sw[0]),
               pmp_wltc_l100=float(hevjax.fuel_l_per_100km(params, fw[0], dw[0])))
    pairs = 1800 * 401 * hevjax.candidate_count(41)
    for method in ("level_set", "strict", "penalty"):
        _, first = _timed(lambda: hevjax.dp_solve_cycles(params, wltc, boundary=method))
        runs = [_timed(lambda: hevjax.dp_solve_cycles(params, wltc, boundary=method)) for _ in range(repeats)]
        dpw, run = runs[0][0], min(r[1] for r in runs)
        key = f"dp_wltc_{method}"
        out.update({f"{key}_first_s": first, f"{key}_s": run, f"{key}_fuel_kg": float(dpw["fuel"][0]),
                    f"{key}_soc_final": float(dpw["soc_final"][0]), f"{key}_feasible": bool(dpw["feasible"][0]),
                    f"{key}_pairs_per_s": pairs / run, f"ratio_numpy_dp_to_{method}": np_run / run})
        if method == "level_set":
            out.update(pmp_vs_dp_wltc_pct=100 * (fw[0] / dpw["fuel"][0] - 1),
                       dp_wltc_l100=float(hevjax.fuel_l_per_100km(params, dpw["fuel"][0], dw[0])))
    if args.profile:
        out.update(_profile(params, wltc[0]))

    if not args.skip_random100_dp:
        dpr, run = _timed(lambda: hevjax.dp_solve_cycles(params, r100))
        ok = dpr["feasible"]
        if args.skip_pmp:
            fuel, dist, _ = _pmp_fuel(params, r100, hevjax.pmp_solve(params, r100).costate)
        out.update(dp_random100_s=run, dp_random100_feasible=int(ok.sum()),
                   dp_random100_refined=int((dpr["soc_points"] > 401).sum()),
                   dp_random100_l100=float(hevjax.fuel_l_per_100km(params, dpr["fuel"][ok].sum(), dist[ok].sum())),
                   pmp_random100_l100_same_cycles=float(hevjax.fuel_l_per_100km(params, fuel[ok].sum(),
                                                                                dist[ok].sum())),
                   pmp_vs_dp_random100_pct=100 * (fuel[ok].sum() / dpr["fuel"][ok].sum() - 1))
    for k, v in out.items():
        print(f"{k:34s} {v:.5g}" if isinstance(v, float) else f"{k:34s} {v}")
    # the bounds of issue 16: >= 5x the NumPy DP, <= 0.3 s after compilation on WLTC
    for method in ("level_set", "strict", "penalty"):
        ratio, run = out[f"ratio_numpy_dp_to_{method}"], out[f"dp_wltc_{method}_s"]
        print(f"bounds, {method:9s}: NumPy/JAX {ratio:.2f}x ({'met' if ratio >= 5 else 'NOT met'}: >= 5x), "
              f"{run:.3f} s after compilation ({'met' if run <= 0.3 else 'NOT met'}: <= 0.3 s)"
              + ("" if run <= 0.3 else "; where the time goes: --profile, docs/performance.md"))
    if args.json:
        hevjax.write_json(args.json, out)


if __name__ == "__main__":
    main()
