"""Benchmark: the 42-setting ECMS calibration sweep (`hevjax calibrate ecms` defaults) on random100.

Times ``calibrate_ecms`` (three initial SOCs x one compiled sweep per length bucket)
twice: the first call includes compilation, the second is the figure after it.
"""

import argparse
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import hevjax  # noqa: E402
hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)
from hevjax import calibrate_ecms  # noqa: E402
from hevjax.study import BETAS as PSIS, ECMS_KPS as KPS  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="the cheapest path: 2 settings on NEDC (tests)")
    args = ap.parse_args()
    params = hevjax.load_vehicle()
    cycles = hevjax.load_cycles("nedc") if args.smoke else hevjax.load_random100()
    kps, psis = (KPS[:1], PSIS[:2]) if args.smoke else (KPS, PSIS)
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        calibrate_ecms(params, cycles, kps, psis, s0=2.973)
        times.append(time.perf_counter() - t0)
    print(f"machine            {platform.machine()} {os.cpu_count()} cores, {jax.default_backend()}, jax {jax.__version__}")
    print(f"settings           {len(kps) * len(psis)} x {len(cycles)} cycles x 3 initial SOCs")
    print(f"first call s       {times[0]:.2f}")
    print(f"after compile s    {times[1]:.2f}")


if __name__ == "__main__":
    main()
