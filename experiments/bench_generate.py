"""Benchmark: generating random driving cycles from the driver's Markov chain.

Times ``hevjax.generate_random100()`` (100 plausible cycles: chain sampling in
rounds of 256 candidate traces of up to 3600 s, plausibility, kind quotas),
compilation apart, and the raw chain throughput in cycle-steps per second.
"""

import argparse
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import hevjax  # noqa: E402
hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", default=None)
    parser.add_argument("--smoke", action="store_true", help="the cheapest path: 4 cycles, 8 traces (tests)")
    args = parser.parse_args()
    model = hevjax.reference_driver_model()
    generate = (lambda: hevjax.generate_cycles(model, 4, seed=0, batch=32)) if args.smoke else (
        lambda: hevjax.generate_random100(model))
    traces = 8 if args.smoke else 256
    repeat = 1 if args.smoke else args.repeat

    t0 = time.perf_counter()
    generate()
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        cycles, _ = generate()
        runs.append(time.perf_counter() - t0)
    key = jax.random.PRNGKey(0)
    jax.block_until_ready(hevjax.sample_traces(model, key, traces))
    t0 = time.perf_counter()
    jax.block_until_ready(hevjax.sample_traces(model, key, traces))
    raw = time.perf_counter() - t0
    result = dict(benchmark="generate random100", first_call_s=first, after_compilation_s=min(runs),
                  cycles=len(cycles), cycle_steps=sum(c.n_steps for c in cycles),
                  chain_traces=traces, chain_steps=traces * 3599, chain_run_s=raw,
                  chain_steps_per_s=traces * 3599 / raw,
                  machine=f"{platform.machine()} {os.cpu_count()} cores", backend=jax.default_backend(),
                  jax=jax.__version__)
    for k, v in result.items():
        print(f"{k:20s} {v:.4g}" if isinstance(v, float) else f"{k:20s} {v}")
    if args.json:
        hevjax.write_json(args.json, result)


if __name__ == "__main__":
    main()
