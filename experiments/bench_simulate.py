"""Benchmark: forward simulation of the pure-thermal and heuristic strategies on random100.

Reports compile time apart from run time (``jax.block_until_ready``, best of
``--repeat`` runs), throughput in cycle-steps/s and candidate evaluations/s, and
the ratio to a plain NumPy per-step loop of the same heuristic
(``experiments/numpy_heuristic.py``) timed in the same run.

Thermal runs as one padded batch; the heuristic runs in length buckets of
600 steps (``hevjax.simulate_cycles``), which is what ``hevjax compare`` does.
"""

import argparse
import os
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import hevjax  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from numpy_heuristic import NumpyModel, heuristic_cycle, optimal_line, thermal_cycle  # noqa: E402


def _time(fn, repeat):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    return first - min(runs), min(runs)


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--numpy-cycles", type=int, default=100, help="cycles of random100 for the NumPy loop")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    params = hevjax.load_vehicle()
    cycles = hevjax.load_random100()
    steps = sum(c.n_steps for c in cycles)
    heuristic = hevjax.Heuristic.from_config()
    batch = hevjax.batch_cycles(cycles)
    n_cand = 1 + hevjax.candidate_count(heuristic.candidates)  # the rule's target + the candidates

    th_compile, th_run = _time(lambda: hevjax.simulate(params, hevjax.Thermal(), batch), args.repeat)
    he_compile, he_run = _time(lambda: hevjax.simulate_cycles(params, heuristic, cycles, bucket_steps=600),
                               args.repeat)

    model = NumpyModel(params)
    line = optimal_line(model)
    subset = cycles[: args.numpy_cycles]
    t0 = time.perf_counter()
    for c in subset:
        heuristic_cycle(model, heuristic, c.speed, line=line)
    np_run = time.perf_counter() - t0
    t0 = time.perf_counter()
    for c in subset:
        thermal_cycle(model, c.speed)
    np_thermal = time.perf_counter() - t0
    np_steps = sum(c.n_steps for c in subset)
    np_full = np_run * steps / np_steps  # the whole of random100 (equal when --numpy-cycles 100)
    np_thermal_full = np_thermal * steps / np_steps

    result = dict(
        machine=f"{platform.machine()} {os.cpu_count()} cores", backend=jax.default_backend(), jax=jax.__version__,
        dtype="float64", cycles=len(cycles), cycle_steps=steps, padded_steps_thermal=int(batch.mask.size),
        thermal_compile_s=th_compile, thermal_run_s=th_run, thermal_cycle_steps_per_s=steps / th_run,
        heuristic_candidates_per_step=n_cand, heuristic_compile_s=he_compile, heuristic_run_s=he_run,
        heuristic_cycle_steps_per_s=steps / he_run, heuristic_candidate_evals_per_s=steps * n_cand / he_run,
        jax_thermal_plus_heuristic_s=th_run + he_run,
        numpy_heuristic_cycles=len(subset), numpy_heuristic_s=np_run, numpy_cycle_steps_per_s=np_steps / np_run,
        numpy_heuristic_random100_s=np_full, numpy_thermal_random100_s=np_thermal_full,
        ratio_thermal_plus_heuristic=(np_full + np_thermal_full) / (th_run + he_run),
        ratio_heuristic=np_full / he_run, ratio_thermal=np_thermal_full / th_run,
        ratio_numpy_heuristic_to_jax_thermal_plus_heuristic=np_full / (th_run + he_run))
    for k, v in result.items():
        print(f"{k:52s} {v:.4g}" if isinstance(v, float) else f"{k:52s} {v}")
    if args.json:
        hevjax._io.write_json(args.json, result)


if __name__ == "__main__":
    main()
