"""Benchmark: the on-line strategies of this checkout beside an earlier revision of hevjax, in one process.

``python experiments/bench_previous.py [--revision b26feb5] [--repeat 5]`` copies the revision's
``hevjax/`` (``git archive``, so it needs this git checkout) into a temporary folder as the
package ``hevjax_prev``, imports it beside ``hevjax`` and runs ECMS (the config's k_p, psi and
torques; s0 = 2.6) and the heuristic on random100 in length buckets of 600 steps
(``simulate_cycles``, what ``hevjax compare`` does) with both, the runs interleaved. It prints
compile time (first call less the best run) apart from the best run (``block_until_ready``),
cycle-steps/s, the ratio new/previous and the largest difference of the summaries (each field
relative to its largest value over the cycles, at least 1). The default revision is the HEAD
before issue 17 ("today's" implementation of that issue). Both read the package data of this
checkout (the copy's ``importlib.resources`` name ``hevjax``), except the configs: the vehicle is
each revision's own shipped one (an older parser refuses sections added after it, such as
``trace_miss``), ECMS runs this checkout's k_p, psi and torques in both, the heuristic each
revision's own shipped settings (its rule has changed since: an assist mode). The model has changed
since (the launch from standstill), so the difference of the summaries is a figure, not a check.
"""

import argparse
import importlib
import os
import platform
import subprocess
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hevjax  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_simulate import _agree  # noqa: E402  (each field relative to its largest value, at least 1)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def previous_package(revision: str, folder: str):
    """Import ``revision``'s ``hevjax/`` as ``hevjax_prev`` from a copy under ``folder``."""
    archive = subprocess.run(["git", "-C", ROOT, "archive", revision, "hevjax"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", folder], input=archive, check=True)
    os.rename(os.path.join(folder, "hevjax"), os.path.join(folder, "hevjax_prev"))
    sys.path.insert(0, folder)
    return importlib.import_module("hevjax_prev")


def previous_strategy_config(folder: str) -> str:
    """The copied revision's own shipped strategy config (its parser refuses later sections)."""
    return os.path.join(folder, "hevjax_prev", "data", "configs", "strategies.yaml")


def previous_vehicle_config(folder: str) -> str:
    """The copied revision's own shipped vehicle config (its parser refuses later sections, such as
    ``trace_miss``)."""
    return os.path.join(folder, "hevjax_prev", "data", "configs", "scenic.yaml")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--revision", default="b26feb5", help="git revision to compare with (default: before issue 17)")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--strategies", default="ecms,heuristic")
    parser.add_argument("--smoke", action="store_true", help="the cheapest path: the heuristic on NEDC, one repeat "
                                                             "(tests)")
    args = parser.parse_args()
    if args.smoke:
        args.repeat, args.strategies = 1, "heuristic"
    load = (lambda pkg: pkg.load_cycles("nedc")) if args.smoke else (lambda pkg: pkg.load_random100())
    hevjax.default_compilation_cache()
    with tempfile.TemporaryDirectory() as folder:
        try:
            prev = previous_package(args.revision, folder)
        except (OSError, subprocess.CalledProcessError) as err:
            print(f"bench_previous: cannot copy revision {args.revision!r} ({err}); skipped")
            return
        cycles = load(hevjax)
        steps = sum(c.n_steps for c in cycles)
        print(f"machine {platform.machine()} {os.cpu_count()} cores, jax {jax.__version__} {jax.default_backend()}, "
              f"float64; random100, {steps} cycle-steps; previous = {args.revision}")
        print(f"{'':26s} {'compile s':>10s} {'run s':>8s} {'cycle-steps/s':>14s}")
        for name in args.strategies.split(","):
            runs = {}
            for label, pkg in (("new", hevjax), ("previous", prev)):
                params = pkg.load_vehicle() if pkg is hevjax else pkg.load_vehicle(previous_vehicle_config(folder))
                pcycles = load(pkg)
                if name == "ecms":
                    e = hevjax.load_strategy_config().ecms
                    ctrl = pkg.ECMS(s0=jnp.asarray(2.6), kp=jnp.asarray(e.kp), psi=jnp.asarray(e.psi),
                                    n_torques=e.torques)
                else:
                    ctrl = pkg.Heuristic.from_config(None if pkg is hevjax else previous_strategy_config(folder))
                runs[label] = (lambda pkg=pkg, params=params, ctrl=ctrl, pc=pcycles:
                               pkg.simulate_cycles(params, ctrl, pc, bucket_steps=600))
            first, best, out = {}, {k: np.inf for k in runs}, {}
            for label, fn in runs.items():
                t0 = time.perf_counter()
                out[label] = jax.block_until_ready(fn())
                first[label] = time.perf_counter() - t0
            for _ in range(args.repeat):
                for label, fn in runs.items():
                    t0 = time.perf_counter()
                    jax.block_until_ready(fn())
                    best[label] = min(best[label], time.perf_counter() - t0)
            for label in runs:
                print(f"{name + ', ' + label:26s} {first[label] - best[label]:10.2f} {best[label]:8.3f} "
                      f"{steps / best[label]:14.4g}")
            print(f"{name + ': new / previous':26s} {'':10s} {'':8s} {best['previous'] / best['new']:13.2f}x"
                  f"   largest difference {_agree(out['new'], out['previous']):.2g}"
                  + ("" if name == "ecms" else " (each revision's own settings: not a check)"))


if __name__ == "__main__":
    main()
