"""Benchmark: the pure-thermal forward simulation over a batch of cycles.

Reports compile time apart from run time (``block_until_ready``) and the
throughput in cycle-steps per second. Usage: ``python experiments/bench_simulate.py [--repeat N]``.
"""

import argparse
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import hevjax  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--copies", type=int, default=6, help="copies of the 17 shipped cycles in the batch")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    params = hevjax.load_vehicle()
    cycles = [hevjax.load_cycle(n) for n in hevjax.shipped_cycles()] * args.copies
    batch = hevjax.batch_cycles(cycles)
    steps = int(batch.n_steps.sum())
    padded = batch.speed.shape[0] * (batch.speed.shape[1] - 1)

    t0 = time.perf_counter()
    jax.block_until_ready(hevjax.simulate(params, hevjax.Thermal(), batch))
    first = time.perf_counter() - t0
    times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(hevjax.simulate(params, hevjax.Thermal(), batch))
        times.append(time.perf_counter() - t0)
    run = min(times)
    result = dict(benchmark="simulate thermal", cycles=len(cycles), cycle_steps=steps, padded_steps=padded,
                  compile_s=first - run, run_s=run, cycle_steps_per_s=steps / run,
                  machine=f"{platform.machine()} {os.cpu_count()} cores, {platform.processor() or 'cpu'}",
                  backend=jax.default_backend(), jax=jax.__version__, dtype="float64")
    for k, v in result.items():
        print(f"{k:18s} {v:.4g}" if isinstance(v, float) else f"{k:18s} {v}")
    if args.json:
        hevjax._io.write_json(args.json, result)


if __name__ == "__main__":
    main()
