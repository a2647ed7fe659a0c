"""Benchmark and agreement of the optimal benchmarks: PMP (co-state bisection) and DP.

Times, compilation apart: PMP on all of random100, DP on WLTC class 3b
(401 SOC points), DP on all of random100, and a plain NumPy DP of the same
problem on WLTC class 3b (``experiments/numpy_heuristic.py``). Prints the PMP
and DP fuel on WLTC 3b and on the random100 aggregate and their difference.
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from numpy_heuristic import NumpyModel, dp_cycle  # noqa: E402


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def _pmp_fuel(params, cycles, costate):
    s = hevjax.simulate_cycles(params, hevjax.PMP(costate=jnp.asarray(costate)), cycles, per_cycle=True,
                               bucket_steps=1200)
    return np.asarray(s.fuel), np.asarray(s.distance), np.asarray(s.soc_final)


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--skip-random100-dp", action="store_true")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    params = hevjax.load_vehicle()
    wltc = [hevjax.load_cycle("wltc_class3b")]
    r100 = hevjax.load_random100()
    out = dict(machine=f"{platform.machine()} {os.cpu_count()} cores", backend=jax.default_backend(),
               jax=jax.__version__, dtype="float64", n_torques=41, n_soc=401)

    _, first = _timed(lambda: hevjax.pmp_solve(params, r100))
    pmp, run = _timed(lambda: hevjax.pmp_solve(params, r100))
    out.update(pmp_random100_first_s=first, pmp_random100_s=run, pmp_reachable=int(pmp["reachable"].sum()),
               pmp_converged=int(pmp["converged"].sum()))
    fuel, dist, soc = _pmp_fuel(params, r100, pmp["costate"])
    out.update(pmp_random100_l100=float(hevjax.fuel_l_per_100km(params, fuel.sum(), dist.sum())),
               pmp_max_soc_error_reachable=float(np.abs(soc - 0.5)[pmp["reachable"]].max()))

    _, first = _timed(lambda: hevjax.dp_solve_cycles(params, wltc))
    dpw, run = _timed(lambda: hevjax.dp_solve_cycles(params, wltc))
    pw = hevjax.pmp_solve(params, wltc)
    fw, dw, sw = _pmp_fuel(params, wltc, pw["costate"])
    out.update(dp_wltc_first_s=first, dp_wltc_s=run, dp_wltc_fuel_kg=float(dpw["fuel"][0]),
               pmp_wltc_fuel_kg=float(fw[0]), pmp_wltc_soc_final=float(sw[0]),
               dp_wltc_l100=float(hevjax.fuel_l_per_100km(params, dpw["fuel"][0], dw[0])),
               pmp_wltc_l100=float(hevjax.fuel_l_per_100km(params, fw[0], dw[0])),
               pmp_vs_dp_wltc_pct=100 * (fw[0] / dpw["fuel"][0] - 1),
               wltc_grid_cells_per_s=1800 * 401 * hevjax.candidate_count(41) / run)
    model = NumpyModel(params)
    np_fuel, np_run = _timed(lambda: dp_cycle(model, wltc[0].speed))
    out.update(numpy_dp_wltc_s=np_run, numpy_dp_wltc_fuel_kg=np_fuel, ratio_numpy_dp_to_jax_dp=np_run / run)

    if not args.skip_random100_dp:
        dpr, run = _timed(lambda: hevjax.dp_solve_cycles(params, r100))
        ok = dpr["feasible"]
        out.update(dp_random100_s=run, dp_random100_feasible=int(ok.sum()),
                   dp_random100_refined=int((dpr["soc_points"] > 401).sum()),
                   dp_random100_l100=float(hevjax.fuel_l_per_100km(params, dpr["fuel"][ok].sum(), dist[ok].sum())),
                   pmp_random100_l100_same_cycles=float(hevjax.fuel_l_per_100km(params, fuel[ok].sum(),
                                                                                dist[ok].sum())),
                   pmp_vs_dp_random100_pct=100 * (fuel[ok].sum() / dpr["fuel"][ok].sum() - 1))
    for k, v in out.items():
        print(f"{k:34s} {v:.5g}" if isinstance(v, float) else f"{k:34s} {v}")
    if args.json:
        hevjax._io.write_json(args.json, out)


if __name__ == "__main__":
    main()
