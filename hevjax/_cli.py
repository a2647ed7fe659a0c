"""The ``hevjax`` command."""

from __future__ import annotations

import argparse
import sys
import time


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


STRATEGIES = ("thermal",)


def _strategy(name: str):
    from ._control import Thermal

    if name == "thermal":
        return Thermal()
    raise ValueError(f"--strategy {name!r}; allowed: {', '.join(STRATEGIES)}")


def _simulate(args) -> int:
    import numpy as np

    from ._cycles import batch_cycles, load_cycles
    from ._io import write_json
    from ._params import load_vehicle
    from ._powertrain import Status
    from ._simulate import fuel_l_per_100km, simulate

    params = load_vehicle(args.config)
    controller = _strategy(args.strategy)
    cycles = load_cycles(args.cycles)
    batch = batch_cycles(cycles)
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))  # noqa: E731
    log(f"hevjax simulate: {args.strategy} on {len(cycles)} cycle(s), {int(batch.n_steps.sum())} steps")
    t0 = time.perf_counter()
    sol = simulate(params, controller, batch)
    s = {k: np.asarray(v) for k, v in vars(sol.summary).items()}
    elapsed = time.perf_counter() - t0
    log(f"hevjax simulate: done in {elapsed:.2f} s (compilation included)")

    per_cycle = {}
    for i, c in enumerate(cycles):
        minutes = s["duration"][i] / 60.0
        per_cycle[c.name] = dict(
            fuel_l_per_100km=float(fuel_l_per_100km(params, s["fuel"][i], s["distance"][i])),
            distance_km=float(s["distance"][i] / 1e3), duration_s=float(s["duration"][i]),
            fuel_kg=float(s["fuel"][i]), soc_final=float(s["soc_final"][i]), soc_min=float(s["soc_min"][i]),
            soc_max=float(s["soc_max"][i]), engine_events=int(s["engine_events"][i]),
            engine_events_per_min=float(s["engine_events"][i] / minutes) if minutes > 0 else 0.0,
            unmet_steps=int(s["unmet_steps"][i]), infeasible_steps=int(s["infeasible_steps"][i]),
            saturated_steps=int(s["saturated_steps"][i]), status=Status.describe(int(s["status"][i])))
    fuel, dist = float(s["fuel"].sum()), float(s["distance"].sum())
    result = dict(strategy=args.strategy, vehicle=str(args.config or "scenic (shipped)"),
                  fuel_l_per_100km=float(fuel_l_per_100km(params, fuel, dist)), distance_km=dist / 1e3,
                  duration_s=float(s["duration"].sum()), fuel_kg=fuel,
                  unmet_steps=int(s["unmet_steps"].sum()), per_cycle=per_cycle)
    if args.json:
        write_json(args.json, result)
    if args.json != "-":
        print(f"{'cycle':28s} {'l/100km':>8s} {'km':>8s} {'s':>6s} {'unmet':>5s}")
        for name, r in per_cycle.items():
            print(f"{name:28s} {r['fuel_l_per_100km']:8.3f} {r['distance_km']:8.3f} {r['duration_s']:6.0f} "
                  f"{r['unmet_steps']:5d}")
        print(f"{'total':28s} {result['fuel_l_per_100km']:8.3f} {result['distance_km']:8.3f} "
              f"{result['duration_s']:6.0f} {result['unmet_steps']:5d}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hevjax", description="Energy management of parallel hybrids, in JAX.")
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="simulate a strategy on driving cycles")
    sim.add_argument("--strategy", default="thermal", choices=STRATEGIES, help="energy-management strategy")
    sim.add_argument("--cycles", default="wltc_class3b",
                     help="shipped cycle name, comma-separated list, or CSV path (default: wltc_class3b)")
    sim.add_argument("--config", default=None, help="vehicle YAML (default: the study's vehicle, configs/scenic.yaml)")
    sim.add_argument("--json", default=None, metavar="FILE", help="write results as JSON to FILE ('-': stdout)")
    sim.add_argument("--quiet", action="store_true", help="no progress output")
    sim.set_defaults(func=_simulate)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _enable_x64()
    try:
        return args.func(args)
    except ValueError as err:
        print(f"hevjax: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
