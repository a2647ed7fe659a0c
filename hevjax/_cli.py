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
    log = _log(args)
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


def _log(args):
    return (lambda msg: None) if getattr(args, "quiet", False) else (
        lambda msg: print(msg, file=sys.stderr, flush=True))


def _cycles_list(args) -> int:
    from ._cycles import load_random100, reference_cycles

    cycles = reference_cycles() + (load_random100() if args.all else [])
    return _print_stats(args, cycles)


def _print_stats(args, cycles) -> int:
    from ._cycles import cycle_statistics
    from ._io import write_json

    rows = {c.name: cycle_statistics(c) for c in cycles}
    if args.json:
        write_json(args.json, rows)
    if args.json != "-":
        print(f"{'name':28s} {'s':>6s} {'km':>8s} {'mean km/h':>9s} {'max km/h':>8s} {'stop share':>10s}")
        for name, r in rows.items():
            print(f"{name:28s} {r['duration_s']:6.0f} {r['distance_km']:8.3f} {r['mean_speed_kmh']:9.1f} "
                  f"{r['max_speed_kmh']:8.1f} {r['stop_share']:10.3f}")
    return 0


def _cycles_show(args) -> int:
    from ._cycles import cycle_statistics, load_cycles
    from ._io import write_atomic_bytes, write_json

    cycles = load_cycles(args.name)
    if len(cycles) != 1:
        return _print_stats(args, cycles)
    cycle = cycles[0]
    stats = cycle_statistics(cycle)
    if args.json:
        write_json(args.json, {cycle.name: stats})
    if args.json != "-":
        print(cycle.name)
        for key, value in stats.items():
            print(f"  {key:24s} {value:.4g}" if isinstance(value, float) else f"  {key:24s} {value}")
    if args.plot:
        import io

        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np

        fig, ax = plt.subplots(figsize=(10, 3.5), dpi=110)
        ax.plot(np.arange(cycle.speed.size) * cycle.time_step, cycle.speed * 3.6, lw=0.9)
        ax.set(xlabel="time, s", ylabel="speed, km/h",
               title=f"{cycle.name}: {stats['distance_km']:.2f} km, {stats['duration_s']:.0f} s")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
        plt.close(fig)
        write_atomic_bytes(args.plot, buf.getvalue())
        _log(args)(f"hevjax cycles show: plot written to {args.plot}")
    return 0


def _cycles_generate(args) -> int:
    from ._generate import generate_cycles, reference_driver_model, write_cycle_set
    from ._io import write_json
    from ._markov import load_driver_model

    log = _log(args)
    if args.n < 1:
        raise ValueError(f"--n {args.n}; allowed: >= 1")
    model = load_driver_model(args.model) if args.model else reference_driver_model()
    mix = {args.kind: args.n} if args.kind != "all" else None
    log(f"hevjax cycles generate: {args.n} cycles, seed {args.seed}, kinds {args.kind}")
    cycles, kinds = generate_cycles(model, args.n, seed=args.seed, mix=mix,
                                    progress=lambda r, got, total: log(f"  round {r}: {got}/{total} cycles"))
    write_cycle_set(args.out, cycles, kinds, seed=args.seed)
    log(f"hevjax cycles generate: wrote {len(cycles)} cycles and index.csv to {args.out}")
    if args.json:
        write_json(args.json, {c.name: k for c, k in zip(cycles, kinds)})
    return 0


def _cycles_model(args) -> int:
    from ._cycles import load_cycles
    from ._generate import reference_driver_model
    from ._io import write_json
    from ._markov import describe, fit_driver_model, save_driver_model

    model = fit_driver_model(load_cycles(args.cycles)) if args.cycles else reference_driver_model()
    save_driver_model(model, args.out)
    summary = describe(model)
    if args.json:
        write_json(args.json, summary)
    if args.json != "-":
        for key, value in summary.items():
            print(f"{key:24s} {value}")
    _log(args)(f"hevjax cycles model: written to {args.out}")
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

    cyc = sub.add_parser("cycles", help="driving cycles: list, show, generate, fit the driver model")
    csub = cyc.add_subparsers(dest="cycles_command", required=True)
    lst = csub.add_parser("list", help="statistics of the shipped cycles")
    lst.add_argument("--all", action="store_true", help="also the 100 cycles of random100")
    lst.add_argument("--json", default=None, metavar="FILE", help="write JSON to FILE ('-': stdout)")
    lst.set_defaults(func=_cycles_list)
    show = csub.add_parser("show", help="statistics (and a plot) of one cycle")
    show.add_argument("name", help="shipped cycle name, random100 member, or CSV path")
    show.add_argument("--plot", default=None, metavar="FILE", help="write a PNG of the speed trace")
    show.add_argument("--json", default=None, metavar="FILE", help="write JSON to FILE ('-': stdout)")
    show.add_argument("--quiet", action="store_true")
    show.set_defaults(func=_cycles_show)
    gen = csub.add_parser("generate", help="random cycles from the driver's Markov chain")
    gen.add_argument("--n", type=int, default=100, help="number of cycles (default 100)")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--kind", default="all", choices=("all", "urban", "suburban", "mixed"),
                     help="one kind, or 'all': the random100 mix")
    gen.add_argument("--model", default=None, help="driver model .npz (default: fitted on the shipped cycles)")
    gen.add_argument("--out", required=True, help="output folder: one CSV per cycle and index.csv")
    gen.add_argument("--json", default=None, metavar="FILE", help="write the name -> kind map as JSON")
    gen.add_argument("--quiet", action="store_true")
    gen.set_defaults(func=_cycles_generate)
    mod = csub.add_parser("model", help="fit the driver's Markov model and save it (.npz)")
    mod.add_argument("--cycles", default=None, help="reference cycles (default: every shipped cycle)")
    mod.add_argument("--out", required=True, help="output .npz")
    mod.add_argument("--json", default=None, metavar="FILE")
    mod.add_argument("--quiet", action="store_true")
    mod.set_defaults(func=_cycles_model)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _enable_x64()
    try:
        return args.func(args)
    except ValueError as err:
        print(f"hevjax: error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. piped into head
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
