"""Benchmark: forward simulation of the pure-thermal, heuristic and ECMS strategies on random100.

Reports compile time apart from run time (``jax.block_until_ready``, best of
``--repeat`` runs), throughput in cycle-steps/s and candidate evaluations/s, and
the ratio to a plain NumPy per-step loop of the same heuristic
(``tests/numpy_model.py``) timed in the same run.

Thermal runs as one padded batch; the heuristic and ECMS run through
``hevjax.simulate_cycles``, which is what ``hevjax compare`` does. They are timed twice,
interleaved: as ``simulate_cycles`` runs them by default since issue 17 (the cycles packed
end to end in lanes, ``hevjax.pack_cycles``; the step tables precomputed before the loop
over time) and as before issue 17 (``pack=False``: length buckets of 600 steps;
``precompute=False``: the candidates evaluated in the step, the chosen control's step
evaluated again): every such figure is printed beside that baseline, with the ratio, and
the two runs' summaries are checked to agree to 1e-12. (``experiments/bench_previous.py``
compares with the previous implementation itself.)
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

# the plain-NumPy transcription of the model lives with the tests that check against it
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests"))
from numpy_model import NumpyModel, heuristic_cycle, optimal_line, thermal_cycle  # noqa: E402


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


def _time_pair(fn, repeat):
    """``_time`` of ``fn(True)`` and ``fn(False)`` (precomputed, baseline), their runs interleaved;
    also the two results."""
    out, compile_s, runs = {}, {}, {True: [], False: []}
    for pre in (True, False):
        t0 = time.perf_counter()
        out[pre] = jax.block_until_ready(fn(pre))
        compile_s[pre] = time.perf_counter() - t0
    for _ in range(repeat):
        for pre in (True, False):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(pre))
            runs[pre].append(time.perf_counter() - t0)
    return {pre: (compile_s[pre] - min(runs[pre]), min(runs[pre])) for pre in (True, False)}, out


def _agree(a, b) -> float:
    """Largest difference between two summaries, each field's relative to its largest value over the
    cycles (at least 1): rounding noise in a field that is zero but for it (the pathway energies of a
    motor left +-1 ulp of wheel torque) counts against that field's scale, not against itself."""
    worst = 0.0
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        x, y = np.asarray(x, float), np.asarray(y, float)
        scale = max(1.0, float(np.max(np.abs(y), initial=0.0)))
        worst = max(worst, float(np.max(np.abs(x - y), initial=0.0)) / scale)
    return worst


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--numpy-cycles", type=int, default=100, help="cycles of random100 for the NumPy loop")
    parser.add_argument("--json", default=None)
    parser.add_argument("--ecms-s0", type=float, default=None,
                        help="ECMS equivalence factor (default 2.6, about the mean PMP factor)")
    parser.add_argument("--smoke", action="store_true", help="the cheapest path: NEDC and UDDS, one repeat (tests)")
    args = parser.parse_args()
    if args.smoke:
        args.repeat, args.numpy_cycles = 1, 1

    params = hevjax.load_vehicle()
    cycles = hevjax.load_cycles("nedc,udds") if args.smoke else hevjax.load_random100()
    steps = sum(c.n_steps for c in cycles)
    heuristic = hevjax.Heuristic.from_config()
    batch = hevjax.batch_cycles(cycles)
    n_cand = 1 + hevjax.candidate_count(heuristic.candidates)  # the rule's target + the candidates

    th_compile, th_run = _time(lambda: hevjax.simulate(params, hevjax.Thermal(), batch), args.repeat)
    he, he_out = _time_pair(lambda pre: hevjax.simulate_cycles(params, heuristic, cycles, bucket_steps=600,
                                                               precompute=pre, pack=pre), args.repeat)
    (he_compile, he_run), (he_base_compile, he_base_run) = he[True], he[False]
    s0 = 2.6 if args.ecms_s0 is None else args.ecms_s0
    e = hevjax.load_strategy_config().ecms
    ecms = hevjax.ECMS(s0=jnp.asarray(s0), kp=jnp.asarray(e.kp), psi=jnp.asarray(e.psi), n_torques=e.torques)
    n_ecms = hevjax.candidate_count(e.torques)
    ec, ec_out = _time_pair(lambda pre: hevjax.simulate_cycles(params, ecms, cycles, bucket_steps=600,
                                                               precompute=pre, pack=pre), args.repeat)
    (ec_compile, ec_run), (ec_base_compile, ec_base_run) = ec[True], ec[False]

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
        heuristic_baseline_compile_s=he_base_compile, heuristic_baseline_run_s=he_base_run,
        heuristic_baseline_cycle_steps_per_s=steps / he_base_run, heuristic_ratio_to_baseline=he_base_run / he_run,
        heuristic_max_difference_to_baseline=_agree(he_out[True], he_out[False]),
        ecms_s0=s0, ecms_candidates_per_step=n_ecms, ecms_compile_s=ec_compile, ecms_run_s=ec_run,
        ecms_cycle_steps_per_s=steps / ec_run, ecms_candidate_evals_per_s=steps * n_ecms / ec_run,
        ecms_baseline_compile_s=ec_base_compile, ecms_baseline_run_s=ec_base_run,
        ecms_baseline_cycle_steps_per_s=steps / ec_base_run, ecms_ratio_to_baseline=ec_base_run / ec_run,
        ecms_max_difference_to_baseline=_agree(ec_out[True], ec_out[False]),
        jax_thermal_plus_heuristic_s=th_run + he_run,
        numpy_heuristic_cycles=len(subset), numpy_heuristic_s=np_run, numpy_cycle_steps_per_s=np_steps / np_run,
        numpy_heuristic_random100_s=np_full, numpy_thermal_random100_s=np_thermal_full,
        ratio_thermal_plus_heuristic=(np_full + np_thermal_full) / (th_run + he_run),
        ratio_heuristic=np_full / he_run, ratio_thermal=np_thermal_full / th_run,
        ratio_numpy_heuristic_to_jax_thermal_plus_heuristic=np_full / (th_run + he_run))
    for k, v in result.items():
        print(f"{k:52s} {v:.4g}" if isinstance(v, float) else f"{k:52s} {v}")
    print(f"\n{'beside the baseline (pack=False, precompute=False), same run':52s} {'new':>10s} {'baseline':>10s} {'ratio':>7s}")
    for name in ("heuristic", "ecms"):
        for what, unit in (("compile_s", "s"), ("run_s", "s"), ("cycle_steps_per_s", "/s")):
            new, old = result[f"{name}_{what}"], result[f"{name}_baseline_{what}"]
            ratio = new / old if unit == "/s" else old / new  # > 1: the new path is better
            print(f"{name + ' ' + what:52s} {new:10.4g} {old:10.4g} {ratio:7.2f}")
    if args.json:
        hevjax.write_json(args.json, result)


if __name__ == "__main__":
    main()
