"""The ``hevjax`` command.

Exit codes: 0 success; 1 ``sdp solve`` did not converge; 2 bad input or configuration
(a one-line message naming what is wrong, on stderr); 3 some cycle is infeasible (demand
unmet, target SOC unreachable, no DP path): results are printed and written, flagged, with a
warning on stderr (``--allow-infeasible``: exit 0); 130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import math
import os
import sys

EXIT_ERROR = 2
EXIT_INFEASIBLE = 3
EXIT_INTERRUPTED = 130


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def _vehicle(args):
    """The vehicle of ``--config`` (default: the study's), loaded once per command (its
    fingerprint goes into the JSON's provenance)."""
    if getattr(args, "_vehicle", None) is None:
        from .model._params import load_vehicle

        args._vehicle = load_vehicle(getattr(args, "config", None))
    return args._vehicle


def _provenance(args) -> dict:
    """The JSON's ``provenance``: the version, and the fingerprints of the vehicle and the strategy
    config where the command uses them (:func:`hevjax.provenance`)."""
    from ._provenance import provenance
    from .model._config import load_strategy_config

    study = args.command == "reproduce"  # the study's shipped vehicle and strategies
    uses_vehicle = study or hasattr(args, "config")
    uses_strategies = study or hasattr(args, "strategy_config")
    return provenance(params=_vehicle(args) if uses_vehicle else None,
                      strategies=load_strategy_config(getattr(args, "strategy_config", None)) if uses_strategies
                      else None)


def _run_strategies(args, names, default_cycles):
    from .study._runs import add_gains, strategy_names

    log = _log(args)
    bad = [n for n in names if n not in strategy_names()]
    if bad:
        raise ValueError(f"strategy {bad[0]!r}; allowed: {', '.join(strategy_names())}")
    _check_outputs(args, cache=("sdp" in names and getattr(args, "map", None) is None) or "sdp-mlp" in names)
    if getattr(args, "map", None) is not None and not os.path.isfile(args.map):
        raise ValueError(f"--map {args.map!r}: no such file; allowed: an SDP map written by 'hevjax sdp solve'")
    params = _vehicle(args)
    cycles = _load_cycles(args, params, default_cycles)
    if getattr(args, "plot_cycle", None) is not None:
        if not args.plot:
            raise ValueError(f"--plot-cycle {args.plot_cycle!r} without --plot; allowed: with --plot FILE.png")
        if args.plot_cycle not in [c.name for c in cycles]:
            raise ValueError(f"--plot-cycle {args.plot_cycle!r}; allowed: a cycle of the run: "
                             + ", ".join(c.name for c in cycles[:8]) + (", ..." if len(cycles) > 8 else ""))
    if getattr(args, "map", None) is not None:
        from .strategies._sdp import load_sdp_map

        load_sdp_map(args.map, params)  # verified before any work
    steps = sum(c.n_steps for c in cycles)
    run = list(names)
    if "thermal" not in run:
        run.append("thermal")  # the baseline of the gain
    log(f"hevjax: {len(cycles)} cycle(s), {steps} steps; strategies: {', '.join(names)}")
    results, controllers = {}, {}
    with _reporter(args).bar(f"{len(run)} strategies", total=len(run), unit="strategy", leave=True) as outer:
        for i, name in enumerate(run):
            _run_one(args, params, cycles, name, f"  [{i + 1}/{len(run)}] {name}", results, controllers)
            outer.update(i + 1)
    add_gains(results)
    _write_csv(args, [results[n] for n in names])
    if getattr(args, "plot", None):
        _plot_run(args, params, cycles, {n: controllers[n] for n in names})
    return params, cycles, {n: results[n] for n in names}


# what a strategy's off-line phase counts (its bar)
OFFLINE_WORK = {"pmp": "co-state bisection steps", "dp": "cycles solved", "dp-dwell": "cycles solved",
                "sdp": "policy iterations", "sdp-mlp": "map and network", "ecms": "s0 by PMP, bisection steps",
                "ecms-predictive": "s0 by PMP, bisection steps"}


def _run_one(args, params, cycles, name, tag, results, controllers) -> None:
    """One strategy of :func:`_run_strategies`: built (its off-line work under a bar), simulated."""
    import time

    from .study._runs import build_strategy, run_strategy

    from ._programs import program_counts

    log = _log(args)
    t0 = time.perf_counter()
    before = program_counts()
    if name in OFFLINE_START:
        log(f"{tag}: {OFFLINE_START[name]} ...")
    work = _reporter(args).bar(f"{name}: {OFFLINE_WORK[name]}") if name in OFFLINE_WORK else None
    try:
        ctrl, per_cycle, info = build_strategy(name, params, cycles, args.strategy_config,
                                               sdp_map=getattr(args, "map", None),
                                               progress=None if work is None else work.feed)
    finally:
        if work is not None:
            work.close()
    done = _offline_done(name, info, time.perf_counter() - t0)
    log(f"{tag}: {done + '; ' if done else ''}simulating ...")
    controllers[name] = (ctrl, per_cycle)
    results[name] = run_strategy(params, ctrl, cycles, name=name, per_cycle=per_cycle,
                                 info=info).annotate(wall_s=time.perf_counter() - t0)
    r = results[name]
    log(f"{tag}: {_num(r['fuel_l_per_100km_corrected'], 0, 3)} l/100 km (corrected) in {r['wall_s']:.1f} s"
        + _programs_text(before, program_counts())
        + ("" if r["feasible"] else f"; INFEASIBLE on {len(r['infeasible_cycles'])} cycle(s)")
        + (f"; {len(r['trace_miss_cycles'])} cycle(s) with a trace miss within tolerance"
           if r["trace_miss_cycles"] else ""))


# what a strategy's off-line phase starts with (the line before its bar)
OFFLINE_START = {"pmp": "co-states by bisection on the cycles (or from the cache)",
                 "dp": "DP on the cycles", "dp-dwell": "DP under the dwell time on the cycles",
                 "ecms": "s0 (the mean PMP factor on the reference cycles, or from the cache)",
                 "ecms-predictive": "s0 and the look-ahead table (or from the cache)",
                 "sdp": "the SDP map (from the cache, or solved by policy iteration)",
                 "sdp-mlp": "the MLP policy (from the cache, or the map solved and the network fitted)"}


def _offline_done(name: str, info: dict, seconds: float) -> str:
    """What the off-line phase did, from the strategy's ``info``: from the cache, or computed in how long."""
    def said(cached, what):
        return f"{what} from the cache" if cached else f"{what} computed in {seconds:.1f} s and cached"

    if name == "sdp":
        return (f"the SDP map from {info['map']}" if info.get("map_source") == "file"
                else said(info.get("map_cached"), "the SDP map"))
    if name == "sdp-mlp":
        return said(info.get("policy_cached"), "the MLP policy")
    if name == "pmp":
        return said(info.get("costates_cached"), "the co-states")
    if name in ("ecms", "ecms-predictive"):
        if info.get("s0_source") == "config":
            return "s0 from the strategy config"
        return said(info.get("s0_cached"), "s0")
    if name in ("dp", "dp-dwell"):
        return f"solved in {seconds:.1f} s"
    return ""


def _programs_text(before: dict, after: dict) -> str:
    """``; programs: N loaded, M compiled`` for what the phase did with kept programs (empty if none)."""
    loaded, compiled = after["loaded"] - before["loaded"], after["compiled"] - before["compiled"]
    if not loaded and not compiled:
        return ""
    parts = ([f"{loaded} loaded from the cache"] if loaded else []) + ([f"{compiled} compiled"] if compiled else [])
    return "; programs: " + ", ".join(parts)


def _write_csv(args, summaries) -> None:
    """``--csv``: one row per (strategy or setting, cycle) of the :class:`hevjax.StrategySummary`
    objects ``summaries`` (:meth:`~hevjax.StrategySummary.to_records`)."""
    if getattr(args, "csv", None):
        from ._io import write_csv

        write_csv(args.csv, [r for s in summaries for r in s.to_records()])
        _log(args)(f"hevjax: {sum(len(s.per_cycle) for s in summaries)} row(s) written to {args.csv}")


def _points_path(path: str) -> str:
    """The operating-point figure beside ``--plot FILE.png``: ``FILE_points.png``."""
    stem, ext = os.path.splitext(path)
    return f"{stem}_points{ext or '.png'}"


def _plot_run(args, params, cycles, controllers: dict) -> None:
    """``--plot``: the strategies on one cycle (``--plot-cycle``, default the first), simulated
    again with their trajectories: :func:`hevjax.plot.trajectory` to ``--plot`` and
    :func:`hevjax.plot.operating_points` beside it."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from . import plot
    from ._io import save_figure
    from ._simulate import simulate, simulate_per_cycle
    from .cycles._cycles import batch_cycles

    names = [c.name for c in cycles]
    i = 0 if args.plot_cycle is None else names.index(args.plot_cycle)
    batch = batch_cycles([cycles[i]])
    trajectories = {}
    for name, (ctrl, per_cycle) in controllers.items():
        if per_cycle:  # every array leaf carries the cycle axis: cycle i's
            one = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[[i]]), ctrl)
            trajectories[name] = simulate_per_cycle(params, one, batch, trajectory=True).trajectory
        else:
            trajectories[name] = simulate(params, ctrl, batch, trajectory=True).trajectory
    save_figure(plot.trajectory(trajectories, cycles[i]), args.plot)
    save_figure(plot.operating_points(trajectories, params, cycle=cycles[i]), _points_path(args.plot))
    _log(args)(f"hevjax: plots of {cycles[i].name} written to {args.plot} and {_points_path(args.plot)}")


# the per-cycle rows of simulate
CYCLE_COLUMNS = (("cycle", "name", 28, "<"), ("l/100km", "fuel_l_per_100km", 8, ".3f"),
                 ("corrected", "fuel_l_per_100km_corrected", 9, ".3f"), ("km", "distance_km", 8, ".3f"),
                 ("s", "duration_s", 6, ".0f"), ("events/min", "engine_events_per_min", 10, ".2f"),
                 ("final SOC", "soc_final", 9, ".3f"), ("unmet s", "unmet_s", 7, ".0f"))


def _simulate(args) -> int:
    from .study._runs import table

    _, cycles, results = _run_strategies(args, [args.strategy], "wltc_class3b")
    result = dict(vehicle=str(args.config or "scenic (shipped)"), **results[args.strategy])
    rows = [dict(r, name=name) for name, r in result["per_cycle"].items()]
    _emit(args, result, (CYCLE_COLUMNS, rows, lambda r: "" if r["feasible"] else "  INFEASIBLE"), "", table(results))
    return _verdict(args, results)


def _compare(args) -> int:
    from .study._runs import strategy_names, table

    from .study._runs import DEFAULT_COMPARE

    names = [n.strip() for n in (args.strategies or ",".join(DEFAULT_COMPARE)).split(",") if n.strip()]
    if not names:
        raise ValueError(f"--strategies {args.strategies!r}; allowed: a comma list of {', '.join(strategy_names())}")
    _, cycles, results = _run_strategies(args, names, "random100")
    _emit(args, dict(vehicle=str(args.config or "scenic (shipped)"), cycles=len(cycles), strategies=results),
          table(results))
    return _verdict(args, results)


def _num(x, width, digits):
    """A figure for a table: ``-`` for an undefined one (``None``), never a number that looks valid."""
    return "-".rjust(width) if x is None else f"{x:{width}.{digits}f}"


def _where_reasons(args) -> str:
    """Where the reasons of every infeasible cycle are written: the JSON or CSV the command writes, if any."""
    if getattr(args, "json", None):
        return f", see infeasible_reasons in {'the JSON on standard output' if args.json == '-' else args.json}"
    if getattr(args, "csv", None):
        return f", see infeasible_reasons in {args.csv}"
    return "; --json FILE writes every cycle's infeasible_reasons"


def _verdict(args, results: dict) -> int:
    """Warn on stderr about infeasible cycles; the exit code (see the module docstring)."""
    bad = {n: r for n, r in results.items() if not r.get("feasible", True)}
    if not bad:
        return 0
    for name, r in bad.items():
        rows = [(c, row) for c, row in r["per_cycle"].items() if not row["feasible"]]
        first_cycle, first = rows[0]
        print(f"hevjax: warning: {name} is infeasible on {len(rows)} of {len(r['per_cycle'])} cycle(s); "
              f"{first_cycle}: {'; '.join(first['infeasible_reasons'])}"
              + ("" if len(rows) == 1 else f" (and {len(rows) - 1} more{_where_reasons(args)})"),
              file=sys.stderr)
    if getattr(args, "allow_infeasible", False):
        return 0
    print(f"hevjax: exit code {EXIT_INFEASIBLE}: infeasible results (pass --allow-infeasible to accept them)",
          file=sys.stderr)
    return EXIT_INFEASIBLE


def _check_outputs(args, cache: bool = False) -> None:
    """Every output target of the command is checked before any work (``ValueError``)."""
    from ._io import check_writable

    check_writable(getattr(args, "json", None), "--json")
    check_writable(getattr(args, "csv", None), "--csv")
    check_writable(getattr(args, "plot", None), "--plot")
    if getattr(args, "plot", None) and hasattr(args, "plot_cycle"):
        check_writable(_points_path(args.plot), "--plot (its operating-point figure)")
    if cache:
        from ._cache import cache_dir

        check_writable(cache_dir(), "the cache folder (HEVJAX_CACHE_DIR)", folder=True)


def _load_cycles(args, params, default):
    """The cycles of ``--cycles`` (``default`` when the option is not given), checked against the
    vehicle's time step (``--resample``: resampled to it)."""
    from .cycles._cycles import check_time_step, load_cycles, resample_cycle

    spec = default if args.cycles is None else args.cycles
    if not spec.strip():
        raise ValueError(f"--cycles {args.cycles!r}; allowed: a shipped cycle name, 'random100', a comma list or "
                         "CSV paths")
    cycles = load_cycles(spec)
    step = float(params.time_step)
    if getattr(args, "resample", False):
        cycles = [c if math.isclose(c.time_step, step) else resample_cycle(c, step) for c in cycles]
    check_time_step(cycles, step)
    return cycles


def _floats(text, flag):
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"{flag} {text!r}; allowed: a comma list of numbers") from None
    if not values or any(not math.isfinite(v) or v < 0 for v in values):
        raise ValueError(f"{flag} {text!r}; allowed: a comma list of finite numbers >= 0")
    return values


def _positive(value, flag):
    if value is not None and not (math.isfinite(value) and value > 0):
        raise ValueError(f"{flag} {value!r}; allowed: a finite number > 0")
    return value


def _emit(args, payload: dict, *blocks) -> None:
    """The commands' one output path: ``payload`` as JSON to ``--json`` (``-``: standard output, and
    nothing else), then each block on standard output: a text, or ``(columns, rows)`` or
    ``(columns, rows, suffix)`` for a table of dict rows. A column is ``(heading, key, width, spec)``:
    ``spec`` a format spec (``None`` values print as ``-``), ``"<"`` for left-aligned text, or
    ``"yes"`` for a yes/no flag; ``suffix(row)`` is appended to each row's line. The JSON begins
    with ``provenance`` (:func:`_provenance`)."""
    from ._io import write_json

    if args.json:
        write_json(args.json, {"provenance": _provenance(args), **payload})
    if args.json == "-":
        return
    for block in blocks:
        if isinstance(block, str):
            print(block)
            continue
        columns, rows, suffix = (*block, None)[:3]
        print(" ".join(f"{heading:{'<' if spec == '<' else '>'}{width}s}" for heading, _, width, spec in columns))
        for row in rows:
            print(" ".join(_cell(row[key], width, spec) for _, key, width, spec in columns)
                  + (suffix(row) if suffix else ""))


def _key_lines(values: dict, float_line: str, other_line: str) -> list[str]:
    """``key value`` lines: ``float_line`` for floats, ``other_line`` for the rest (format strings
    of ``key`` and ``value``)."""
    return [(float_line if isinstance(v, float) else other_line).format(key=k, value=v) for k, v in values.items()]


def _cell(value, width: int, spec: str) -> str:
    if spec == "yes":
        return f"{'yes' if value else 'no':>{width}s}"
    if spec == "<":
        return f"{value:<{width}s}"
    return "-".rjust(width) if value is None else format(value, f"{width}{spec}")


# the figures of a calibration sweep's row (hevjax.sweep), shared by the calibrate commands
FUEL_COLUMNS = (("l/100km", "fuel_l_per_100km", 8, ".3f"), ("corrected", "fuel_l_per_100km_corrected", 9, ".3f"),
                ("events/min", "engine_events_per_min", 10, ".2f"))
SOC_COLUMNS = (("final SOC", "final_soc_mean", 9, ".3f"), ("min final", "final_soc_min", 9, ".3f"),
               ("SOC min", "soc_min", 7, ".3f"), ("SOC max", "soc_max", 7, ".3f"))
CONSTRAINT_COLUMNS = (("window", "soc_window_ok", 6, "yes"), ("final>=0.4", "final_soc_ok", 10, "yes"))
GRADIENT_COLUMNS = (("evals", "strategy_evaluations", 5, "d"), ("wall s", "wall_s", 6, ".1f"))


def _calibrate(args) -> int:
    from .study._runs import calibrate_ecms

    log = _log(args)
    _positive(args.s0, "--s0")
    gradient = args.method == "gradient"
    from .study import BETAS, ECMS_KPS

    args.kp = args.kp if args.kp is not None else ("1" if gradient else _grid_text(ECMS_KPS))
    args.psi = args.psi if args.psi is not None else ("5e-4" if gradient else _grid_text(BETAS))
    if gradient:
        return _calibrate_gradient(args, log)
    kps, psis = _floats(args.kp, "--kp"), _floats(args.psi, "--psi")
    _check_outputs(args)
    params = _vehicle(args)
    cycles = _load_cycles(args, params, "random100")
    log(f"hevjax calibrate ecms: {len(kps)} x {len(psis)} settings on {len(cycles)} cycle(s); "
        "s0 from PMP on the reference cycles unless --s0 ...")
    with _reporter(args).bar(f"{len(kps) * len(psis)} settings: runs from each initial SOC", unit="run") as bar:
        results = calibrate_ecms(params, cycles, kps, psis, s0=args.s0, progress=bar.feed)
    _write_csv(args, results)
    _emit(args, dict(vehicle=str(args.config or "scenic (shipped)"), cycles=len(cycles), settings=results),
          ((("kp", "kp", 6, ".3g"), ("psi", "psi_kg_per_event", 8, ".2g")) + FUEL_COLUMNS + SOC_COLUMNS
           + CONSTRAINT_COLUMNS, results))
    return 0


def _calibrate_gradient(args, log) -> int:
    from .strategies._calibrate import calibrate_ecms_gradient

    kps, psis = _floats(args.kp, "--kp"), _floats(args.psi, "--psi")
    if len(kps) != 1 or len(psis) != 1:
        raise ValueError(f"--method gradient takes one starting --kp and one --psi, got --kp {args.kp!r} --psi "
                         f"{args.psi!r}; allowed: single numbers (default: the study's k_p 1, psi 5e-4)")
    _check_outputs(args)
    params = _vehicle(args)
    cycles = _load_cycles(args, params, "random100")
    log(f"hevjax calibrate ecms --method gradient: relaxed ECMS on {len(cycles)} cycle(s), start k_p {kps[0]:g}, "
        f"psi {psis[0]:g}; {args.outer_iterations} x {args.inner_steps} Adam steps")
    with _reporter(args).bar("gradient steps", total=args.outer_iterations * args.inner_steps) as bar:
        r = calibrate_ecms_gradient(params, cycles, s0=args.s0, s0_reference=args.s0, kp=kps[0], psi=psis[0],
                                    outer_iterations=args.outer_iterations, inner_steps=args.inner_steps,
                                    learning_rate=args.learning_rate, progress=_gradient_feed(bar))
    e = r.exact
    _write_csv(args, [e])
    out = dict(method="gradient", vehicle=str(args.config or "scenic (shipped)"), cycles=len(cycles),
               s0=r.s0, kp=r.kp, psi_kg_per_event=r.psi, gradient_evaluations=r.gradient_evaluations,
               exact_evaluations=r.exact_evaluations,
               strategy_evaluations=r.strategy_evaluations, restorations=r.restorations,
               wall_s=r.wall_s, compile_s=r.compile_s, history=r.history, exact=e)
    row = dict(e, s0=r.s0, kp=r.kp, psi=r.psi, strategy_evaluations=r.strategy_evaluations, wall_s=r.wall_s)
    _emit(args, out, ((("s0", "s0", 7, ".4f"), ("kp", "kp", 6, ".3f"), ("psi", "psi", 8, ".2g")) + FUEL_COLUMNS
                      + SOC_COLUMNS[1:] + CONSTRAINT_COLUMNS + GRADIENT_COLUMNS, [row]))
    return 0


def _gradient_feed(bar):
    """A gradient calibration's messages on its bar: a step moves it, the others are its detail
    (the total grows where a restoration adds steps)."""
    def feed(msg: str):
        if msg.startswith("step "):
            bar.update(int(msg.split()[1].rstrip(":")), detail=msg)
        else:
            bar.note(msg)

    return feed


def _calibrate_heuristic(args) -> int:
    from .strategies._calibrate import calibrate_heuristic_gradient
    from .strategies._control import Heuristic

    log = _log(args)
    _positive(args.s0, "--s0")
    _check_outputs(args)
    params = _vehicle(args)
    cycles = _load_cycles(args, params, "random100")
    start = Heuristic.from_config(args.strategy_config)
    log(f"hevjax calibrate heuristic: relaxed rule-based strategy on {len(cycles)} cycle(s), start soc_low "
        f"{float(start.soc_low):g}, soc_high {float(start.soc_high):g}, engine_min_power "
        f"{float(start.engine_min_power):g} W, acceleration_max {float(start.acceleration_max):g} m/s2; "
        f"{args.outer_iterations} x {args.inner_steps} Adam steps")
    with _reporter(args).bar("gradient steps", total=args.outer_iterations * args.inner_steps) as bar:
        r = calibrate_heuristic_gradient(params, cycles, start=start, s0_reference=args.s0,
                                         outer_iterations=args.outer_iterations, inner_steps=args.inner_steps,
                                         learning_rate=args.learning_rate, progress=_gradient_feed(bar))
    e = r.exact
    _write_csv(args, [e])
    out = dict(method="gradient", strategy="heuristic", vehicle=str(args.config or "scenic (shipped)"),
               cycles=len(cycles), parameters=r.parameters, gradient_evaluations=r.gradient_evaluations,
               runs_per_gradient=r.runs_per_gradient, exact_evaluations=r.exact_evaluations,
               strategy_evaluations=r.strategy_evaluations, restorations=r.restorations, wall_s=r.wall_s,
               compile_s=r.compile_s, history=r.history, exact=e)
    row = dict(e, **r.parameters, engine_min_power_kw=r.parameters["engine_min_power"] / 1e3,
               strategy_evaluations=r.strategy_evaluations, wall_s=r.wall_s)
    _emit(args, out, ((("soc_low", "soc_low", 7, ".4f"), ("soc_high", "soc_high", 8, ".4f"),
                       ("P_min kW", "engine_min_power_kw", 8, ".3f"), ("a_max", "acceleration_max", 5, ".2f"))
                      + FUEL_COLUMNS + CONSTRAINT_COLUMNS + GRADIENT_COLUMNS, [row]))
    return 0


def _calibrate_sdp(args) -> int:
    from .model._config import load_strategy_config
    from .study._runs import calibrate_sdp

    log = _log(args)
    alphas, betas = _floats(args.alpha, "--alpha"), _floats(args.beta, "--beta")
    _check_outputs(args)
    params = _vehicle(args)
    cycles = _load_cycles(args, params, "random100")
    spec = load_strategy_config(args.strategy_config).sdp
    log(f"hevjax calibrate sdp: {len(alphas)} x {len(betas)} maps (about 15 s each after the first), "
        f"then one sweep on {len(cycles)} cycle(s) ...")
    with _reporter(args).bar("maps, then sweep runs") as bar:
        results = calibrate_sdp(params, cycles, alphas, betas, spec=spec, progress=bar.feed)
    _write_csv(args, results)
    _emit(args, dict(vehicle=str(args.config or "scenic (shipped)"), cycles=len(cycles), settings=results),
          ((("alpha", "alpha", 6, ".3g"), ("beta", "beta_kg_per_event", 8, ".2g")) + FUEL_COLUMNS + SOC_COLUMNS
           + CONSTRAINT_COLUMNS, results))
    return 0


def _reproduce(args) -> int:
    from .study import reproduce

    log = _log(args)
    from ._io import check_writable

    check_writable(args.out, "--out", folder=True)
    _check_outputs(args, cache=True)
    log(f"hevjax reproduce: the study on random100 -> {args.out} (about 9 minutes on 2 cores"
        + ("; the regret table about 45 more)" if args.regret else ")"))
    out = reproduce(args.out, progress=log, regret=args.regret, counter=_reporter(args).count)
    _reporter(args).close()
    def row(r):  # a strategy's two averages ("-": undefined, e.g. an optimum with an infeasible cycle)
        name = f"{r['rules']}: {r['strategy']}" if "rules" in r else r["strategy"]
        return f"{name} {_num(r['fuel_l_per_100km'], 0, 3)} ({_num(r['fuel_l_per_100km_cycle_mean'], 0, 3)})"

    lines = [f"table {key.replace('_', '.')}: " + "; ".join(row(r) for r in fuel)
             for key, fuel in ((k, [r for r in rows if "strategy" in r and "fuel_l_per_100km_cycle_mean" in r])
                               for k, rows in out["tables"].items()) if fuel]
    _emit(args, out, "SOC-corrected l/100 km, total fuel / total distance (mean of per-cycle figures)", *lines)
    return 0


_INTERRUPT = {"seen": False}  # a Ctrl-C reached this process (see main)


def _on_interrupt(signum, frame):
    _INTERRUPT["seen"] = True
    raise KeyboardInterrupt


def check_interrupt() -> None:
    """Raise ``KeyboardInterrupt`` if a Ctrl-C reached the process since :func:`main` began: the
    exception raised by the signal can be lost on the way (raised inside a finalizer or a
    callback, Python prints and drops it), so the progress log and the end of every command
    check again."""
    if _INTERRUPT["seen"]:
        raise KeyboardInterrupt


def _reporter(args):
    """The command's :class:`hevjax._progress.Reporter` (bars on a terminal; ``--quiet``: nothing)."""
    if getattr(args, "_reporter", None) is None:
        from ._progress import Reporter

        args._reporter = Reporter(quiet=getattr(args, "quiet", False), check=check_interrupt)
    return args._reporter


def _log(args):
    """A phase line on stderr (checks for an interrupt first; nothing with ``--quiet``)."""
    return _reporter(args).line


def _cycles_list(args) -> int:
    from .cycles._cycles import load_random100, reference_cycles

    cycles = reference_cycles() + (load_random100() if args.all else [])
    return _print_stats(args, cycles)


STATS_COLUMNS = (("name", "name", 28, "<"), ("s", "duration_s", 6, ".0f"), ("km", "distance_km", 8, ".3f"),
                 ("mean km/h", "mean_speed_kmh", 9, ".1f"), ("max km/h", "max_speed_kmh", 8, ".1f"),
                 ("stop share", "stop_share", 10, ".3f"))


def _print_stats(args, cycles) -> int:
    from .cycles._cycles import cycle_statistics

    rows = {c.name: cycle_statistics(c) for c in cycles}
    _emit(args, {"cycles": rows}, (STATS_COLUMNS, [dict(r, name=name) for name, r in rows.items()]))
    return 0


def _cycles_show(args) -> int:
    from .cycles._cycles import cycle_statistics, load_cycles
    from ._io import write_atomic_bytes

    _check_outputs(args)
    cycles = load_cycles(args.name)
    if len(cycles) != 1:
        return _print_stats(args, cycles)
    cycle = cycles[0]
    stats = cycle_statistics(cycle)
    _emit(args, {"cycles": {cycle.name: stats}}, cycle.name, *_key_lines(stats, "  {key:24s} {value:.4g}", "  {key:24s} {value}"))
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
    from .cycles._generate import generate_cycles, random100_criteria, reference_driver_model, write_cycle_set
    from .cycles._markov import load_driver_model

    log = _log(args)
    if args.n < 1:
        raise ValueError(f"--n {args.n}; allowed: >= 1")
    from ._io import check_writable

    check_writable(args.out, "--out", folder=True)
    _check_outputs(args)
    model = load_driver_model(args.model) if args.model else reference_driver_model()
    mix = {args.kind: args.n} if args.kind != "all" else None
    log(f"hevjax cycles generate: {args.n} cycles, seed {args.seed}, kinds {args.kind}")
    with _reporter(args).bar("cycles accepted", total=args.n, unit="cycle") as bar:
        cycles, kinds = generate_cycles(model, args.n, seed=args.seed, mix=mix, criteria=random100_criteria(),
                                        progress=lambda r, got, total: bar.update(got, total, detail=f"round {r}"))
    write_cycle_set(args.out, cycles, kinds, seed=args.seed)
    log(f"hevjax cycles generate: wrote {len(cycles)} cycles and index.csv to {args.out}")
    _emit(args, {"kinds": {c.name: k for c, k in zip(cycles, kinds)}})
    return 0


def _cycles_model(args) -> int:
    from .cycles._cycles import load_cycles
    from .cycles._generate import reference_driver_model
    from .cycles._markov import describe, fit_driver_model, save_driver_model

    from ._io import check_writable

    check_writable(args.out, "--out")
    _check_outputs(args)
    model = fit_driver_model(load_cycles(args.cycles)) if args.cycles is not None else reference_driver_model()
    save_driver_model(model, args.out)
    summary = describe(model)
    _emit(args, summary, *_key_lines(summary, "{key:24s} {value}", "{key:24s} {value}"))
    _log(args)(f"hevjax cycles model: written to {args.out}")
    return 0


def _sdp_solve(args) -> int:
    import time

    from .model._config import load_strategy_config
    from .cycles._markov import load_driver_model
    from .solvers._policy_iteration import PIResult, result_code
    from .strategies._sdp import save_sdp_map, sdp_grid, sdp_solve

    log = _log(args)
    from ._io import check_writable

    check_writable(args.out, "--out")
    _check_outputs(args)
    spec = load_strategy_config(args.strategy_config).sdp
    alpha = spec.alpha if args.alpha is None else args.alpha
    beta = spec.beta if args.beta is None else args.beta
    if args.soc_points is not None and args.soc_points < 3:
        raise ValueError(f"--soc-points {args.soc_points}; allowed: an integer >= 3")
    params = _vehicle(args)
    model = load_driver_model(args.model) if args.model else None
    grid = sdp_grid(params, n_soc=spec.soc_points if args.soc_points is None else args.soc_points,
                    speed_step=spec.speed_step,
                    acceleration_step=spec.acceleration_step, acceleration_limit=spec.acceleration_limit)
    log(f"hevjax sdp solve: grid {' x '.join(str(n) for n in grid.shape)} states, {spec.torques + 1} controls, "
        f"alpha {alpha:g}, beta {beta:g} (compiling, then policy iteration) ...")
    t0 = time.perf_counter()

    with _reporter(args).bar("policy iterations", unit="iteration") as bar:
        m, info = sdp_solve(params, model, grid, alpha=alpha, beta=beta, n_torques=spec.torques,
                            progress=lambda it, imp: bar.update(int(it), detail=f"cost improvement {float(imp):.2e} kg"))
    save_sdp_map(m, args.out)
    summary = dict(out=str(args.out), result=PIResult[m.result], iterations=int(m.iterations),
                   improvement_history=[float(x) for x in m.improvement_history[: int(m.iterations)]],
                   alpha=float(alpha), beta_kg_per_event=float(beta), grid=list(grid.shape),
                   wall_s=time.perf_counter() - t0, **info,
                   vehicle_fingerprint=m.vehicle_fingerprint, model_fingerprint=m.model_fingerprint)
    shown = {k: summary[k] for k in ("result", "iterations", "states", "controls", "fallback_states", "build_s",
                                      "solve_s", "out")}
    _emit(args, summary, *_key_lines(shown, "{key:18s} {value:.2f}", "{key:18s} {value}"))
    return 0 if result_code(m.result) == 0 else 1  # 0: converged


def _grid_text(values) -> str:
    """A grid as the comma list the options take (``(0.3, 1.0)`` -> ``"0.3,1"``)."""
    return ",".join(f"{v:g}" for v in values)


def _shared_options() -> dict:
    """The options several commands take, defined once: name -> (flags, argparse keywords)."""
    return {
        "cycles": (("--cycles",), dict(default=None, help="shipped cycle name, 'random100', a comma list, or CSV "
                                                          "paths (default: {default})")),
        "config": (("--config",), dict(default=None, help="vehicle YAML (default: the study's vehicle, "
                                                          "configs/scenic.yaml)")),
        "strategy_config": (("--strategy-config",), dict(default=None, help="strategy calibration YAML (default: "
                                                                            "configs/strategies.yaml, shipped)")),
        "json": (("--json",), dict(default=None, metavar="FILE", help="write results as JSON to FILE ('-': stdout)")),
        "quiet": (("--quiet",), dict(action="store_true", help="no progress output")),
        "map": (("--map",), dict(default=None, metavar="MAP", help="SDP map (from 'hevjax sdp solve') for the "
                                 "sdp strategy (default: the cached map of the strategy config, solved on first use)")),
        "resample": (("--resample",), dict(action="store_true", help="resample cycles to the vehicle's time step "
                                                                     "(default: a mismatch is an error)")),
        "strict": (("--strict",), dict(action="store_true", help="implausible values (mass, power, capacity, slope) "
                                                                 "are errors, not warnings")),
        "allow_infeasible": (("--allow-infeasible",), dict(action="store_true", help="exit 0 even when a cycle is "
                                                           f"infeasible (default: exit {EXIT_INFEASIBLE}, flagged)")),
        "s0": (("--s0",), dict(type=float, default=None, help="equivalence factor (default: from PMP, reference "
                                                              "cycles)")),
        "outer_iterations": (("--outer-iterations",), dict(type=int, default=5, help="gradient: augmented-Lagrangian "
                                                                                     "updates")),
        "inner_steps": (("--inner-steps",), dict(type=int, default=8, help="gradient: Adam steps per update")),
        "learning_rate": (("--learning-rate",), dict(type=float, default=0.25, help="gradient: Adam step (scaled "
                                                                                    "coordinates)")),
        "model": (("--model",), dict(default=None, help="driver model file (from 'hevjax cycles model'; default: fitted on the shipped cycles)")),
        "out": (("--out",), dict(required=True, help="output path")),
        "csv": (("--csv",), dict(default=None, metavar="FILE", help="write one row per (strategy or setting, cycle) "
                                 "with every per-cycle figure as CSV to FILE")),
        "plot": (("--plot",), dict(default=None, metavar="FILE.png", help="a PNG of one cycle (speed, SOC, engine "
                                   "state, torques; a row per strategy) and FILE_points.png (engine points on the "
                                   "BSFC map)")),
        "plot_cycle": (("--plot-cycle",), dict(default=None, metavar="NAME", help="the cycle of --plot (default: "
                                               "the first)")),
    }


COLUMNS_LEGEND = """columns of the summary table (JSON and CSV names in brackets):
  l/100km      fuel over the set, total fuel / total distance (fuel_l_per_100km)
  corrected    the same, SOC-corrected to zero SOC deviation (fuel_l_per_100km_corrected)
  mean         mean of the per-cycle corrected figures (fuel_l_per_100km_corrected_cycle_mean)
  events/min   engine starts and stops per minute (engine_events_per_min)
  final SOC %  mean final SOC (final_soc_mean)
  gain %       corrected fuel saved against pure thermal, total and mean of cycles
               (gain_vs_thermal_pct, gain_vs_thermal_pct_cycle_mean)
  eta_pt %     average powertrain efficiency, fuel and battery to wheels (eta_powertrain)
  Z_dir %      share of the fuel energy through the direct pathway (z_direct)
  dwell<20s %  share of engine dwell times below 20 s (short_dwell_share)
  unmet s      seconds of unmet wheel demand, judged by the trace-miss tolerance (unmet_s)"""

RUN = ("cycles", "config", "strategy_config", "json", "csv", "plot", "plot_cycle", "quiet", "map", "resample", "strict",
       "allow_infeasible")
SWEEP = ("cycles", "config", "json", "csv", "quiet", "resample", "strict")


def _commands() -> tuple:
    """Every command: (path, help, handler, shared options (name or (name, keyword overrides)), own options)."""
    from .study._runs import DEFAULT_COMPARE, strategy_names
    from .study import BETAS, ECMS_KPS

    names = strategy_names()
    random100 = {"default": "random100"}
    return (
        (("simulate",), "simulate one strategy on driving cycles", _simulate,
         (("cycles", {"format": "wltc_class3b"}), *RUN[1:]),
         [(("--strategy",), dict(default="thermal", choices=names, help="energy-management strategy"))]),
        (("compare",), "the study's comparison: every strategy on random100 (Table 3.1)", _compare,
         (("cycles", {"format": "random100"}), *RUN[1:]),
         [(("--strategies",), dict(default=None, help="comma list of " + ", ".join(names)
                                   + f" (default: {','.join(DEFAULT_COMPARE)})"))]),
        (("calibrate", "ecms"), "a k_p x psi grid of adaptive ECMS, one compiled sweep", _calibrate,
         (("cycles", random100), *SWEEP[1:], "outer_iterations", "inner_steps", "learning_rate", "s0"),
         [(("--method",), dict(default="grid", choices=("grid", "gradient"), help="grid: every k_p x psi setting; "
                               "gradient: optax on the relaxed strategy (docs/calibration.md)")),
          (("--kp",), dict(default=None, help="comma list of k_p (per unit SOC); with --method gradient the start "
                           f"(default {_grid_text(ECMS_KPS)}; gradient: 1)")),
          (("--psi",), dict(default=None, help="comma list of psi (kg per event); with --method gradient the start "
                            f"(default {_grid_text(BETAS)}; gradient: 5e-4)"))]),
        (("calibrate", "heuristic"), "the rule-based strategy's thresholds by gradient (optax, relaxed)",
         _calibrate_heuristic,
         (("cycles", random100), *SWEEP[1:], "outer_iterations", "inner_steps", "learning_rate",
          ("strategy_config", {"help": "strategy YAML: the starting thresholds"}),
          ("s0", {"help": "PMP-equivalent factor pricing stored charge (default: from PMP, reference cycles)"})), []),
        (("calibrate", "sdp"), "an alpha x beta grid of SDP maps, solved and swept on the cycles", _calibrate_sdp,
         (("cycles", random100), *SWEEP[1:], ("strategy_config", {"help": "strategy YAML (the sdp grid and torques)"})),
         [(("--alpha",), dict(default="10", help="comma list of alpha (kg)")),
          (("--beta",), dict(default=_grid_text(BETAS), help="comma list of beta (kg per event)"))]),
        (("sdp", "solve"), "policy iteration on the (x, v, a, e) grid; writes the map (a verified artefact file)", _sdp_solve,
         ("config", "strategy_config", "model", ("out", {"metavar": "MAP", "help": "output map file (e.g. map.eqx)"}),
          ("json", {"help": "write a summary as JSON to FILE ('-': stdout)"}), "quiet"),
         [(("--alpha",), dict(type=float, default=None, help="terminal SOC weight, kg (default: strategy config)")),
          (("--beta",), dict(type=float, default=None, help="engine-event cost, kg per event (default: config)")),
          (("--soc-points",), dict(type=int, default=None, help="SOC grid points (default: config, 41)"))]),
        (("reproduce",), "the whole study on random100: every table and figure", _reproduce,
         (("out", {"metavar": "DIR", "help": "output folder (tables as JSON and Markdown, PNGs)"}),
          ("json", {"help": "also write every table as one JSON"}), "quiet"),
         [(("--regret",), dict(action="store_true", help="also the regret table beyond the study: the DP under the "
                                                        "driveability rules against SDP, ECMS and ecms-predictive "
                                                        "(about 45 more minutes on 2 cores)"))]),
        (("cycles", "list"), "statistics of the shipped cycles", _cycles_list, ("json",),
         [(("--all",), dict(action="store_true", help="also the 100 cycles of random100"))]),
        (("cycles", "show"), "statistics (and a plot) of one cycle", _cycles_show, ("json", "quiet"),
         [(("name",), dict(help="shipped cycle name, random100 member, or CSV path")),
          (("--plot",), dict(default=None, metavar="FILE", help="write a PNG of the speed trace"))]),
        (("cycles", "generate"), "random cycles from the driver's Markov chain", _cycles_generate,
         ("model", ("out", {"help": "output folder: one CSV per cycle and index.csv"}),
          ("json", {"help": "write the name -> kind map as JSON"}), "quiet"),
         [(("--n",), dict(type=int, default=100, help="number of cycles (default 100)")),
          (("--seed",), dict(type=int, default=0)),
          (("--kind",), dict(default="all", choices=("all", "urban", "suburban", "mixed"),
                             help="one kind, or 'all': the random100 mix"))]),
        (("cycles", "model"), "fit the driver's Markov model and save it (a verified artefact file)", _cycles_model,
         (("cycles", {"help": "reference cycles (default: every shipped cycle)"}), ("out", {"help": "output file (e.g. driver.eqx)"}),
          "json", "quiet"), []),
        (("cache", "info"), "where the cache is and what it holds", _cache_info, ("json",), []),
        (("cache", "clear"), "delete cached compiled programs and/or derived artefacts", _cache_clear, ("json",),
         [(("--what",), dict(default="all", choices=("all", "compiled", "artefacts"),
                             help="compiled: JAX's compiled programs; artefacts: SDP maps, policies, ECMS factors, "
                                  "driver models (default: all)"))]),
    )


GROUPS = {"calibrate": "calibration sweeps of a strategy's parameters",
          "sdp": "stochastic dynamic programming: solve the SDP map",
          "cycles": "driving cycles: list, show, generate, fit the driver model",
          "cache": "the cache folder: compiled programs, SDP maps, policies, factors"}


def _add_option(parser, shared: dict, entry) -> None:
    name, overrides = (entry, {}) if isinstance(entry, str) else entry
    flags, kwargs = shared[name]
    kwargs = dict(kwargs, **{k: v for k, v in overrides.items() if k != "format"})
    if "format" in overrides:
        kwargs["help"] = kwargs["help"].format(default=overrides["format"])
    elif "{default}" in kwargs.get("help", ""):
        kwargs["help"] = kwargs["help"].format(default=kwargs.get("default"))
    parser.add_argument(*flags, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    """The ``hevjax`` parser, built from :func:`_commands` and :func:`_shared_options` (the help cannot
    drift from what the commands do: the defaults are read from the package)."""
    from . import __version__

    parser = argparse.ArgumentParser(prog="hevjax", description="Energy management of parallel hybrids, in JAX.")
    parser.add_argument("--version", action="version", version=f"hevjax {__version__}")
    parser.add_argument("--no-compilation-cache", action="store_true",
                        help="compile without JAX's persistent compilation cache (default: on, in the hevjax cache "
                             "folder; also HEVJAX_COMPILATION_CACHE=0)")
    top = parser.add_subparsers(dest="command", required=True)
    groups = {}
    shared = _shared_options()
    for path, help_text, handler, options, own in _commands():
        if len(path) == 1:
            p = top.add_parser(path[0], help=help_text, epilog=COLUMNS_LEGEND if path[0] in ("compare", "simulate")
                               else None, formatter_class=argparse.RawDescriptionHelpFormatter)
        else:
            if path[0] not in groups:
                g = top.add_parser(path[0], help=GROUPS[path[0]])
                groups[path[0]] = g.add_subparsers(dest=f"{path[0]}_command", required=True)
            p = groups[path[0]].add_parser(path[1], help=help_text)
        for flags, kwargs in own:
            p.add_argument(*flags, **kwargs)
        for entry in options:
            _add_option(p, shared, entry)
        p.set_defaults(func=handler)
    return parser


def _cache_report(args, payload: dict, lines: list[str]) -> int:
    _emit(args, payload, *lines)
    return 0


def _mb(n: int) -> str:
    return f"{n / 2**20:.1f} MB"


def _cache_info(args) -> int:
    from ._cache import cache_info, compilation_cache_wanted

    i = cache_info()
    i["compilation_cache"] = "on" if compilation_cache_wanted() else "off (HEVJAX_COMPILATION_CACHE)"
    return _cache_report(args, i, [
        f"folder              {i['folder']}",
        f"compilation cache   {i['compilation_cache']}",
        f"compiled programs   {i['compiled']['files']} files, {_mb(i['compiled']['bytes'])}",
        f"derived artefacts   {i['artefacts']['files']} files, {_mb(i['artefacts']['bytes'])}"])


def _cache_clear(args) -> int:
    from ._cache import clear_cache

    r = clear_cache(args.what)
    lines = [f"removed from {r['folder']}:"] + [f"  {k:10s} {v['files']} files, {_mb(v['bytes'])}"
                                                 for k, v in r["removed"].items()]
    return _cache_report(args, r, lines)


def main(argv: list[str] | None = None) -> int:
    import signal
    import threading
    import warnings

    _INTERRUPT["seen"] = False
    previous = signal.getsignal(signal.SIGINT)
    # Python's own Ctrl-C handler only (an ignored SIGINT, e.g. of a background job, stays ignored)
    own = previous is signal.default_int_handler and threading.current_thread() is threading.main_thread()
    if own:
        signal.signal(signal.SIGINT, _on_interrupt)
    try:
        args = build_parser().parse_args(argv)
        _enable_x64()
        with warnings.catch_warnings():
            warnings.showwarning = lambda message, category, *rest, **kw: print(
                f"hevjax: warning: {message}", file=sys.stderr)
            if args.command != "cache" and not args.no_compilation_cache:
                from ._cache import default_compilation_cache

                default_compilation_cache()
            if getattr(args, "strict", False):
                from .model._config import PlausibilityWarning

                warnings.simplefilter("error", PlausibilityWarning)
            code = args.func(args)
            check_interrupt()
            return code
    except (ValueError, Warning) as err:  # a Warning here is a --strict plausibility check
        print(f"hevjax: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("hevjax: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # e.g. piped into head
        sys.stderr.close()
        return 0
    finally:
        if own:
            signal.signal(signal.SIGINT, previous)


def run() -> None:
    """The console entry point: :func:`main`, and its code as the exit status. After an interrupt
    the process ends at once (``os._exit``): XLA's threads may be mid-computation, and the normal
    interpreter shutdown could crash on them instead of exiting with 130."""
    code = main()
    if code == EXIT_INTERRUPTED:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    run()
