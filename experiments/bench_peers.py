"""Benchmark: hevjax against a peer tool, FASTSim 3 (NREL; Rust core, Python API), on this machine.

A speed benchmark on the same speed traces, not a fuel comparison: FASTSim simulates its own
2016 Toyota Prius Two (an HEV resource shipped with it, with FASTSim's own rule-based controller),
hevjax its own vehicle; both tools' fuel is printed for the record only.

What runs
---------
* FASTSim 3: ``fastsim.Vehicle.from_resource("2016_TOYOTA_Prius_Two.yaml")``, history off
  (``veh.set_save_interval(None)``: totals only, as hevjax's summaries; ``--fastsim-history`` keeps the
  resource's ``save_interval = 1``), one ``fastsim.SimDrive(veh, cyc).run()`` per cycle in a Python loop,
  the totals read back with ``sd.to_dict()``; ``SimParams`` with ``trace_miss_opts = "AllowChecked"``
  (FASTSim's default, ``"Error"``, stops on US06: the Prius cannot follow its 3.75 m/s^2 launch; this
  allows a miss within FASTSim's default tolerances, 0.1 % of the distance on US06). The cycle is built from hevjax's 1 s trace with
  ``fastsim.Cycle.from_dict({"time_seconds", "speed_meters_per_second", "grade"})``. This vehicle
  has ``sim_params.balance_soc = true``: FASTSim re-runs the cycle from the final SOC until the SOC
  balances (``soc_bal_iters`` passes; two on UDDS), and those passes are part of its time. The
  same vehicle with ``balance_soc = false`` (one pass, not SOC-balanced) is timed too, for reference.
* hevjax: ``Heuristic.from_config()`` and ``ECMS(s0, kp, psi, n_torques)`` with the shipped
  ``configs/strategies.yaml`` values (k_p 3, psi 0, 41 torques) and ``s0 = 2.9731``, the value
  ``hevjax.default_ecms_factor(params)`` returns (docs/ecms.md; ``--s0 auto`` recomputes it, ~12 s,
  untimed). float64, as the ``hevjax`` command runs. One cycle: ``hevjax.simulate`` on
  ``batch_cycles([udds])``; the mix: one ``hevjax.simulate_cycles`` call (cycles packed in lanes,
  as ``hevjax compare``), and for reference one padded ``simulate`` on ``batch_cycles(mix)``.
  Each timed call ends with the per-cycle fuel on the host (``block_until_ready`` + NumPy).

Jobs
----
1. one UDDS, warm (compiled / loaded; the first call is reported apart);
2. the 100-cycle mix, warm: UDDS, HWFET, US06 in turn (34 UDDS, 33 HWFET, 33 US06; 91 591 steps);
3. the same job as a fresh process, wall-clock from outside (``subprocess``: interpreter start,
   imports, model set-up, compilation or cache load, the run, exit). hevjax runs with JAX's persistent
   compilation cache in a temporary folder: one cold run fills it, then ``--fresh-repeat`` warm-cache
   runs (the ``simulate_cycles`` job and, for reference, the padded ``simulate`` one, which traces one
   program instead of three). The FASTSim child reads the traces from a JSON file (it imports no JAX).
   This script does not switch the persistent cache on in its own process: the warm jobs' "first"
   column is the in-process compilation. Both tools start from cached bytecode: pip byte-compiles
   FASTSim's and JAX's modules when it installs them, but an editable install of hevjax has none
   until Python writes it, which ``PYTHONDONTWRITEBYTECODE`` prevents (then every child compiles
   hevjax's sources again, about 0.3 s). So the script byte-compiles the hevjax package first
   (``compileall``, as ``pip install .`` does); ``--no-bytecode`` leaves it as it is, and the JSON
   says which (``hevjax_bytecode``).

The tools alternate inside each repeat (FASTSim, heuristic, ECMS, ...); each figure is the best of
``--repeat`` runs (``--repeat-one``, default 50, for the one-UDDS job: a call takes a few ms, and the
best of 5 such calls on a shared machine is mostly noise), with the median beside it. Throughput is real cycle steps (trace samples - 1, one pass, padding and
SOC-balance passes not counted) per second; ratios are hevjax's throughput over FASTSim's (> 1:
hevjax faster). ``RUST_BACKTRACE`` is removed from the environment (it slows FASTSim ~9x).
Without ``fastsim`` installed (``pip install '.[bench]'``) the script says so and exits 0.

    python experiments/bench_peers.py [--repeat 5] [--fresh-repeat 2] [--json out.json]
"""

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

os.environ.pop("RUST_BACKTRACE", None)  # before fastsim is imported: it makes FASTSim ~9x slower

MIX_KINDS = ("udds", "hwfet", "us06")
N_MIX = 100
PRIUS = "2016_TOYOTA_Prius_Two.yaml"
S0_DOC = 2.9731  # hevjax.default_ecms_factor(load_vehicle()), docs/ecms.md
FRESH_TOOLS = ("fastsim", "heuristic", "ecms", "heuristic_padded", "ecms_padded")
GASOLINE_MJ_PER_L = 33.7 * 3.6 / 3.785411784  # FASTSim's 33.7 kWh per US gallon


def mix_names(n=N_MIX):
    """UDDS, HWFET, US06, UDDS, ...: ``n`` cycles (100: 34 UDDS, 33 HWFET, 33 US06)."""
    return [MIX_KINDS[i % len(MIX_KINDS)] for i in range(n)]


# ---------------------------------------------------------------- FASTSim


def fastsim_model(history=False, balance_soc=True):
    """The Prius resource (history off unless ``history``) and ``SimParams`` with
    ``trace_miss_opts = "AllowChecked"``: the default, ``"Error"``, stops on US06, whose 3.75 m/s^2
    launch the Prius cannot follow; a miss within FASTSim's default tolerances is allowed."""
    import fastsim

    veh = fastsim.Vehicle.from_resource(PRIUS)
    if not balance_soc:
        d = veh.to_dict()
        d["pt_type"]["HEV"]["sim_params"]["balance_soc"] = False
        veh = fastsim.Vehicle.from_dict(d)
    veh.set_save_interval(1 if history else None)
    sp = fastsim.SimParams.default().to_dict()
    sp["trace_miss_opts"] = "AllowChecked"
    return veh, fastsim.SimParams.from_dict(sp)


def fastsim_cycle(speed, slope, time_step=1.0):
    import math

    import fastsim

    n = len(speed)
    return fastsim.Cycle.from_dict({"time_seconds": [i * time_step for i in range(n)],
                                    "speed_meters_per_second": [float(v) for v in speed],
                                    "grade": [math.tan(float(a)) for a in slope]})


def fastsim_run(model, cycles):
    """One ``SimDrive(veh, cyc, sim_params).run()`` per cycle; totals over the cycles."""
    import fastsim

    veh, sim_params = model
    fuel = dist = 0.0
    socs, iters, missed = [], [], 0
    for cyc in cycles:
        sd = fastsim.SimDrive(veh, cyc, sim_params)
        sd.run()
        d = sd.to_dict()
        hev = d["veh"]["pt_type"]["HEV"]
        fuel += hev["fc"]["state"]["energy_fuel_joules"]
        dist += d["veh"]["state"]["dist_meters"]
        socs.append(hev["res"]["state"]["soc"])
        iters.append(hev["soc_bal_iters"])
        missed += not d["veh"]["state"]["cyc_met_overall"]
    return dict(fuel_mj=fuel / 1e6, distance_km=dist / 1e3,
                fuel_l_per_100km=fuel / 1e6 / GASOLINE_MJ_PER_L / (dist / 1e5),
                soc_final_mean=sum(socs) / len(socs), soc_balance_passes_mean=sum(iters) / len(iters),
                cycles_trace_missed=missed)  # cyc_met_overall false: the speed trace was missed somewhere


# ---------------------------------------------------------------- hevjax


def import_hevjax():
    """``hevjax`` with float64 switched on first (as the ``hevjax`` command runs)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import hevjax

    return hevjax


def hevjax_setup(s0=S0_DOC):
    import jax.numpy as jnp

    import hevjax
    from hevjax import load_strategy_config

    params = hevjax.load_vehicle()
    e = load_strategy_config().ecms
    if s0 == "auto":
        s0 = hevjax.default_ecms_factor(params) if e.s0 is None else e.s0
    ecms = hevjax.ECMS(s0=jnp.asarray(float(s0)), kp=jnp.asarray(float(e.kp)), psi=jnp.asarray(float(e.psi)),
                       n_torques=int(e.torques))
    return params, dict(heuristic=hevjax.Heuristic.from_config(), ecms=ecms), float(s0)


def hevjax_totals(params, summary):
    import numpy as np

    import hevjax

    fuel = np.asarray(summary.fuel)  # blocks until the run is done
    dist = np.asarray(summary.distance)
    return dict(fuel_kg=float(fuel.sum()), fuel_mj=float(fuel.sum()) * float(params.fuel_lhv) / 1e6,
                distance_km=float(dist.sum()) / 1e3,
                fuel_l_per_100km=float(hevjax.fuel_l_per_100km(params, fuel.sum(), dist.sum())),
                soc_final_mean=float(np.asarray(summary.soc_final).mean()),
                cycles_trace_missed=int((np.asarray(summary.unmet_steps) > 0).sum()))  # some step's demand unmet


def hevjax_mix(params, ctrl, cycles):
    import hevjax

    return hevjax_totals(params, hevjax.simulate_cycles(params, ctrl, cycles))


def hevjax_batch(params, ctrl, batch):
    import hevjax

    return hevjax_totals(params, hevjax.simulate(params, ctrl, batch).summary)


def enable_cache(folder):
    import jax

    import hevjax

    if hasattr(hevjax, "enable_compilation_cache"):
        hevjax.enable_compilation_cache(folder)
        return "hevjax.enable_compilation_cache"
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return "jax.config (jax_compilation_cache_dir)"


# ---------------------------------------------------------------- fresh-process children


def child(args):
    """One fresh-process job; prints one JSON line: phase times (s) and totals."""
    t0 = time.perf_counter()
    if args.child == "fastsim":
        import fastsim  # noqa: F401

        t_import = time.perf_counter()
        with open(args.traces) as fh:
            traces = json.load(fh)
        model = fastsim_model(history=args.fastsim_history)
        cycles = [fastsim_cycle(traces[n]["speed"], traces[n]["slope"]) for n in mix_names()]
        t_setup = time.perf_counter()
        out = fastsim_run(model, cycles)
    else:
        hevjax = import_hevjax()
        t_import = time.perf_counter()
        out = dict(cache_api=enable_cache(args.cache))
        params, ctrls, _ = hevjax_setup(args.s0 if args.s0 == "auto" else float(args.s0))
        kinds = {k: hevjax.load_cycle(k) for k in MIX_KINDS}
        cycles = [kinds[n] for n in mix_names()]
        t_setup = time.perf_counter()
        ctrl = ctrls[args.child.removesuffix("_padded")]
        if args.child.endswith("_padded"):
            out.update(hevjax_batch(params, ctrl, hevjax.batch_cycles(cycles)))
        else:
            out.update(hevjax_mix(params, ctrl, cycles))
    t_run = time.perf_counter()
    out.update(import_s=t_import - t0, setup_s=t_setup - t_import, run_s=t_run - t_setup)
    print(json.dumps(out))


def fresh(args, tool, traces_path, cache):
    cmd = [sys.executable, os.path.abspath(__file__), "--child", tool, "--traces", traces_path, "--cache", cache,
           "--s0", str(args.s0)] + (["--fastsim-history"] if args.fastsim_history else [])
    env = {k: v for k, v in os.environ.items() if k != "RUST_BACKTRACE"}
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"fresh-process {tool} failed ({p.returncode}):\n{p.stderr[-3000:]}")
    out = json.loads(p.stdout.strip().splitlines()[-1])
    out["wall_s"] = wall
    return out


def byte_compile_hevjax() -> str:
    """Byte-compile the installed hevjax package, as ``pip install .`` does (see the docstring)."""
    import compileall

    import hevjax

    folder = os.path.dirname(os.path.abspath(hevjax.__file__))
    ok = compileall.compile_dir(folder, quiet=1)
    return f"compiled by the benchmark (compileall {folder}: {'ok' if ok else 'failed'})"


def cache_files(folder):
    return sum(len(names) for _, _, names in os.walk(folder))


# ---------------------------------------------------------------- main


def interleaved(tasks, repeat):
    """``tasks``: name -> callable. One first call each, then ``repeat`` rounds in turn; best of the rounds."""
    first, runs, results = {}, {k: [] for k in tasks}, {}
    for name, fn in tasks.items():
        t0 = time.perf_counter()
        results[name] = fn()
        first[name] = time.perf_counter() - t0
    for _ in range(repeat):
        for name, fn in tasks.items():
            t0 = time.perf_counter()
            fn()
            runs[name].append(time.perf_counter() - t0)
    return {k: dict(first_s=first[k], best_s=min(runs[k]), median_s=sorted(runs[k])[len(runs[k]) // 2],
                    runs_s=runs[k], **results[k]) for k in tasks}


def report_job(title, res, steps, reference="fastsim"):
    print(f"\n== {title}: {steps} cycle steps")
    ref = res[reference]["best_s"]
    for name, r in res.items():
        t = r["best_s"]
        ratio = "" if name == reference else f"  x{ref / t:6.2f} FASTSim throughput"
        fuel = (f"fuel {r['fuel_mj']:.2f} MJ, {r['fuel_l_per_100km']:.2f} l/100 km, final SOC {r['soc_final_mean']:.3f}"
                f", {r['cycles_trace_missed']} cycles missing the trace")
        print(f"  {name:24s} best {t:9.4f} s  median {r['median_s']:9.4f} s  first {r['first_s']:8.3f} s  "
              f"{steps / t:12.4g} steps/s{ratio}")
        print(f"  {'':24s} {fuel}")
        r["cycle_steps_per_s"] = steps / t
        if name != reference:
            r["throughput_ratio_vs_fastsim"] = ref / t


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5, help="timed rounds per warm job (best reported)")
    ap.add_argument("--fresh-repeat", type=int, default=2, help="warm-cache fresh processes per tool (best)")
    ap.add_argument("--repeat-one", type=int, default=50,
                    help="timed rounds of the one-UDDS job (a few ms per call: more rounds than --repeat)")
    ap.add_argument("--s0", default=str(S0_DOC), help="ECMS s0, or 'auto' (hevjax.default_ecms_factor)")
    ap.add_argument("--fastsim-history", action="store_true", help="FASTSim records every step (save_interval 1)")
    ap.add_argument("--no-fresh", action="store_true", help="skip the fresh-process job")
    ap.add_argument("--no-bytecode", action="store_true",
                    help="do not byte-compile hevjax before the fresh-process job (see the docstring)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--child", choices=FRESH_TOOLS, help=argparse.SUPPRESS)
    ap.add_argument("--traces", help=argparse.SUPPRESS)
    ap.add_argument("--cache", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)

    try:
        import fastsim
    except ImportError as err:
        print(f"bench_peers: skipped, FASTSim 3 is not installed ({err}); pip install '.[bench]'")
        return 0

    from importlib.metadata import version

    import numpy as np

    hevjax = import_hevjax()
    import jax

    load_start = os.getloadavg()
    params, ctrls, s0 = hevjax_setup(args.s0 if args.s0 == "auto" else float(args.s0))
    kinds = {k: hevjax.load_cycle(k) for k in MIX_KINDS}
    names = mix_names()
    mix = [kinds[n] for n in names]
    udds = kinds["udds"]
    fs_veh = fastsim_model(history=args.fastsim_history)
    fs_single = fastsim_model(history=args.fastsim_history, balance_soc=False)
    fs_kinds = {k: fastsim_cycle(c.speed, c.slope, c.time_step) for k, c in kinds.items()}
    fs_mix = [fs_kinds[n] for n in names]

    result = dict(
        machine=dict(platform=platform.platform(), processor=platform.processor() or platform.machine(),
                     cpu_count=os.cpu_count(), python=platform.python_version(), backend=jax.default_backend(),
                     loadavg_start=load_start),
        versions=dict(hevjax=hevjax.__version__, jax=jax.__version__, jaxlib=version("jaxlib"), numpy=np.__version__, fastsim=fastsim.__version__),
        setup=dict(fastsim_vehicle=PRIUS, fastsim_save_interval=1 if args.fastsim_history else None,
                   fastsim_balance_soc=True, fastsim_trace_miss_opts="AllowChecked", hevjax_dtype="float64", ecms_s0=s0,
                   ecms=dict(kp=float(ctrls["ecms"].kp), psi=float(ctrls["ecms"].psi),
                             n_torques=ctrls["ecms"].n_torques),
                   mix={k: names.count(k) for k in MIX_KINDS}, repeat=args.repeat, repeat_one=args.repeat_one))
    print(f"machine   {result['machine']['platform']}, {os.cpu_count()} cores, {jax.default_backend()}, "
          f"load average {load_start[0]:.2f} (shared machine: figures are noisy)")
    print(f"versions  hevjax {hevjax.__version__}, jax {jax.__version__}, fastsim {fastsim.__version__}, "
          f"python {platform.python_version()}")
    print(f"setup     FASTSim {PRIUS} (SOC-balanced, save_interval {result['setup']['fastsim_save_interval']}); "
          f"hevjax float64, ECMS s0 {s0:.4f} kp {float(ctrls['ecms'].kp)} psi {float(ctrls['ecms'].psi)} "
          f"{ctrls['ecms'].n_torques} torques; mix {result['setup']['mix']}; best of {args.repeat} "
          f"({args.repeat_one} for one UDDS)")

    # 1. one UDDS, warm
    udds_batch = hevjax.batch_cycles([udds])
    res = interleaved({
        "fastsim": lambda: fastsim_run(fs_veh, [fs_kinds["udds"]]),
        "hevjax_heuristic": lambda: hevjax_batch(params, ctrls["heuristic"], udds_batch),
        "hevjax_ecms": lambda: hevjax_batch(params, ctrls["ecms"], udds_batch),
        "fastsim_single_pass": lambda: fastsim_run(fs_single, [fs_kinds["udds"]]),
    }, args.repeat_one)
    report_job("one UDDS, warm", res, udds.n_steps)
    result["udds_warm"] = dict(cycle_steps=udds.n_steps, **res)

    # 2. the 100-cycle mix, warm
    steps = sum(c.n_steps for c in mix)
    mix_batch = hevjax.batch_cycles(mix)
    res = interleaved({
        "fastsim": lambda: fastsim_run(fs_veh, fs_mix),
        "hevjax_heuristic": lambda: hevjax_mix(params, ctrls["heuristic"], mix),
        "hevjax_ecms": lambda: hevjax_mix(params, ctrls["ecms"], mix),
        "fastsim_single_pass": lambda: fastsim_run(fs_single, fs_mix),
        "hevjax_heuristic_padded": lambda: hevjax_batch(params, ctrls["heuristic"], mix_batch),
        "hevjax_ecms_padded": lambda: hevjax_batch(params, ctrls["ecms"], mix_batch),
    }, args.repeat)
    report_job("100-cycle mix, warm (FASTSim: Python loop; hevjax: one simulate_cycles call)", res, steps)
    result["mix_warm"] = dict(cycle_steps=steps, **res)

    # 3. the 100-cycle mix, fresh processes
    if not args.no_fresh:
        result["hevjax_bytecode"] = "as found" if args.no_bytecode else byte_compile_hevjax()
        tmp = tempfile.mkdtemp(prefix="bench-peers-")
        try:
            traces = os.path.join(tmp, "traces.json")
            with open(traces, "w") as fh:
                json.dump({k: dict(speed=c.speed.tolist(), slope=c.slope.tolist()) for k, c in kinds.items()}, fh)
            cache = os.path.join(tmp, "xla")
            os.makedirs(cache)
            fresh_res = {}
            for tool in FRESH_TOOLS[1:]:  # fills the cache
                r = fresh(args, tool, traces, cache)
                r["cache_files_after"] = cache_files(cache)
                fresh_res[f"hevjax_{tool}_cold_cache"] = r
            runs = {tool: [] for tool in FRESH_TOOLS}
            for _ in range(max(1, args.fresh_repeat)):
                for tool in FRESH_TOOLS:
                    r = fresh(args, tool, traces, cache)
                    r["cache_files_after"] = cache_files(cache) if tool != "fastsim" else None
                    runs[tool].append(r)
            for tool, rs in runs.items():
                best = min(rs, key=lambda r: r["wall_s"])
                name = "fastsim" if tool == "fastsim" else f"hevjax_{tool}_warm_cache"
                fresh_res[name] = dict(best, walls_s=[r["wall_s"] for r in rs])
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        order = sorted(fresh_res, key=lambda k: (k != "fastsim", k.endswith("_cold_cache"), "ecms" in k, "padded" in k))
        fresh_res = {k: fresh_res[k] for k in order}
        ref = fresh_res["fastsim"]["wall_s"]
        print(f"\n== 100-cycle mix, fresh process each (wall-clock from outside): {steps} cycle steps")
        for name, r in fresh_res.items():
            r["cycle_steps_per_s"] = steps / r["wall_s"]
            ratio = ""
            if name != "fastsim":
                r["throughput_ratio_vs_fastsim"] = ref / r["wall_s"]
                r["wall_ratio_vs_fastsim"] = r["wall_s"] / ref
                ratio = f"  x{ref / r['wall_s']:5.2f} FASTSim throughput ({r['wall_s'] / ref:.2f}x its time)"
            cache_note = "" if r.get("cache_files_after") is None else f", {r['cache_files_after']} cache files"
            print(f"  {name:36s} wall {r['wall_s']:7.2f} s (import {r['import_s']:.2f}, setup {r['setup_s']:.2f}, "
                  f"run {r['run_s']:.2f}{cache_note}){ratio}")
            print(f"  {'':36s} fuel {r['fuel_mj']:.2f} MJ, {r['fuel_l_per_100km']:.2f} l/100 km")
        result["mix_fresh_process"] = dict(cycle_steps=steps, **fresh_res)

    targets = [("warm 100-cycle mix, heuristic throughput / FASTSim's", result["mix_warm"]["hevjax_heuristic"]
                ["throughput_ratio_vs_fastsim"], ">=", 3.0),
               ("warm one UDDS, heuristic throughput / FASTSim's", result["udds_warm"]["hevjax_heuristic"]
                ["throughput_ratio_vs_fastsim"], ">=", 1.0)]
    if "mix_fresh_process" in result:
        targets.append(("fresh process, warm cache, heuristic wall / FASTSim's", result["mix_fresh_process"]
                        ["hevjax_heuristic_warm_cache"]["wall_ratio_vs_fastsim"], "<=", 1.5))
    print("\n== issue 17 targets (as measured here, no tuning)")
    result["targets"] = []
    for what, value, op, bound in targets:
        met = value >= bound if op == ">=" else value <= bound
        result["targets"].append(dict(what=what, value=value, target=f"{op} {bound}", met=met))
        print(f"  {what:56s} {value:7.2f}  (target {op} {bound}: {'met' if met else 'not met'})")
    result["machine"]["loadavg_end"] = os.getloadavg()
    print(f"\nload average at the end {result['machine']['loadavg_end'][0]:.2f}")
    if args.json:
        if hasattr(hevjax, "write_json"):  # older revisions (bench_previous) had it private
            hevjax.write_json(args.json, result)
        else:
            with open(args.json, "w") as fh:
                json.dump(result, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
