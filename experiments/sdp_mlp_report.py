"""The compact SDP policy (thesis 5.3): an MLP fitted to the default SDP map, against the map.

Fits the default policy (:class:`hevjax.PolicyTraining`) to the default map
(alpha = 10, beta = 0.0005; solved and cached on first use), then simulates the map
controller (SDP) and the MLP controller (SDP-MLP) on random100 (the test set; the
training weights come from cycles generated with another seed) and prints and writes
(JSON, atomically) the sizes in bytes, the training time, the agreement with the map on
its grid states, and per strategy the raw and SOC-corrected fuel, events/min, the final
SOC, the SOC range and the fuel difference.

    PYTHONPATH=. python experiments/sdp_mlp_report.py --out sdp_mlp_report.json

The fit is not taken from the cache (``--cached`` allows it); the map is.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import hevjax  # noqa: E402
hevjax.default_compilation_cache()  # on unless HEVJAX_COMPILATION_CACHE=0 (hevjax cache clear empties it)
from hevjax import write_json  # noqa: E402
from hevjax import SDP, cached_sdp_map  # noqa: E402
from hevjax import SOC_BOUND_MARGIN, run_strategy  # noqa: E402

KEYS = ("fuel_l_per_100km", "fuel_l_per_100km_corrected", "engine_events_per_min", "final_soc_mean",
        "final_soc_min", "soc_min", "soc_max", "wall_s")


def _figures(r, params):
    b = params.battery
    out = {k: r[k] for k in KEYS}
    out["soc_within_1e-3_of_a_bound"] = bool(r["soc_min"] <= float(b.soc_min) + SOC_BOUND_MARGIN
                                             or r["soc_max"] >= float(b.soc_max) - SOC_BOUND_MARGIN)
    out["soc_inside_window"] = bool(r["soc_min"] >= float(b.soc_min) and r["soc_max"] <= float(b.soc_max))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="sdp_mlp_report.json", help="JSON report path ('-': stdout)")
    ap.add_argument("--cycles", default="random100")
    ap.add_argument("--hidden", default=None, help="comma list of hidden widths (default: PolicyTraining's)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--dtype", default=None, choices=("float32", "float16"))
    ap.add_argument("--cached", action="store_true", help="take the fitted policy from the cache when there")
    ap.add_argument("--smoke", action="store_true", help="the cheapest path: a tiny map, a 4-wide net fitted in 20 "
                                                         "steps on uniform weights, NEDC (tests)")
    args = ap.parse_args(argv)
    spec = None
    if args.smoke:
        spec = dataclasses.replace(hevjax.load_strategy_config().sdp, soc_points=5, speed_step=8.0,
                                   acceleration_step=1.0, acceleration_limit=2.0, torques=3)
        args.cycles, args.hidden, args.steps = "nedc", args.hidden or "4", args.steps or 20
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731

    params = hevjax.load_vehicle()
    training = hevjax.PolicyTraining()
    changes = {}
    if args.hidden:
        changes["hidden"] = tuple(int(h) for h in args.hidden.split(","))
    if args.steps:
        changes["steps"] = args.steps
    if args.dtype:
        changes["dtype"] = args.dtype
    if args.smoke:
        changes.update(batch=64, visit_cycles=0)
    training = dataclasses.replace(training, **changes)

    t0 = time.perf_counter()
    m, map_path, map_cached = cached_sdp_map(params, spec)
    map_s = time.perf_counter() - t0
    log(f"map {map_path} ({'cached' if map_cached else 'solved'}, {map_s:.1f} s)")

    t1 = time.perf_counter()
    if args.cached:
        policy, path, was_cached = hevjax.cached_sdp_policy(params, spec, training=training, progress=log)
        info = hevjax.read_policy_info(path)
        weights_s = None
    else:
        cyc = (hevjax.sdp_policy_training_cycles(training.visit_cycles, training.visit_seed)
               if training.visit_cycles else [])
        weights = hevjax.visit_weights(params, m, cyc) if cyc else None
        weights_s = time.perf_counter() - t1
        log(f"visited-state weights: {len(cyc)} cycles (seed {training.visit_seed}), {weights_s:.1f} s")
        fields = {k: v for k, v in dataclasses.asdict(training).items() if k not in ("visit_cycles", "visit_seed")}
        policy, info = hevjax.fit_sdp_policy(m, params, weights=weights,
                                          progress=lambda s, loss: log(f"  step {s}: loss {loss:.4f}"), **fields)
        was_cached, path = False, None
    sizes = hevjax.size_report(policy, m)
    log(f"fit: {info['train_s']:.1f} s; agreement {info['agreement']}")

    cycles = hevjax.load_cycles(args.cycles)
    res = {}
    for name, ctrl in (("sdp", SDP(map=m)), ("sdp-mlp", hevjax.SDPMLP(policy=policy))):
        log(f"simulating {name} on {args.cycles} ({len(cycles)} cycles)")
        res[name] = _figures(run_strategy(params, ctrl, cycles, name=name), params)
    a, b = res["sdp"], res["sdp-mlp"]
    diff = dict(fuel_corrected_pct=100 * (b["fuel_l_per_100km_corrected"] / a["fuel_l_per_100km_corrected"] - 1),
                fuel_raw_pct=100 * (b["fuel_l_per_100km"] / a["fuel_l_per_100km"] - 1))
    acceptance = dict(size_at_most_5pct_of_map=sizes["share_of_map"] <= 0.05,
                      fuel_corrected_at_most_1pct_more=diff["fuel_corrected_pct"] <= 1.0,
                      soc_inside_window=b["soc_inside_window"])
    acceptance["all"] = all(acceptance.values())
    report = dict(machine=dict(platform=platform.machine(), backend=jax.default_backend(),
                               devices=[str(d) for d in jax.devices()], jax=jax.__version__),
                  cycles=args.cycles, n_cycles=len(cycles), map=dict(path=map_path, cached=map_cached, seconds=map_s),
                  training=dataclasses.asdict(training), policy_cached=was_cached, policy_path=path,
                  visit_weights_s=weights_s, train_s=info["train_s"], loss=dict(
                      grid_initial=info["loss_grid_initial"], grid_final=info["loss_grid_final"],
                      minibatch_initial=info["loss_initial"], minibatch_final=info["loss_final"]),
                  agreement=info["agreement"], sizes=sizes, strategies=res, difference=diff, acceptance=acceptance)

    print(f"sizes: policy {sizes['policy_bytes']} B ({sizes['policy_parameters']} numbers, {sizes['policy_dtype']}, "
          f"hidden {sizes['hidden']}); map arrays {sizes['map_bytes']} B ({sizes['map_dtypes']}): "
          f"{100 * sizes['share_of_map']:.2f} %; 1-byte map {sizes['map_one_byte_bytes']} B: "
          f"{100 * sizes['share_of_one_byte_map']:.1f} %")
    ag = info["agreement"]
    print(f"training: {info['train_s']:.1f} s ({training.steps} steps), visited-state weights "
          f"{'-' if weights_s is None else f'{weights_s:.1f} s'}; grid loss {info['loss_grid_initial']:.4f} -> "
          f"{info['loss_grid_final']:.4f}")
    print(f"agreement on {ag['states']} grid states: engine state {100 * ag['on_agreement']:.2f} % "
          f"(visit-weighted {100 * ag.get('on_agreement_weighted', np.nan):.2f} %), torque MAE "
          f"{ag['torque_mae_nm']:.2f} N m (visit-weighted {ag.get('torque_mae_nm_weighted', np.nan):.2f})")
    print(f"{'strategy':8s} {'l/100km':>8s} {'corrected':>9s} {'events/min':>10s} {'final SOC':>9s} "
          f"{'SOC min':>8s} {'SOC max':>8s} {'near bound':>10s} {'wall s':>7s}")
    for name, r in res.items():
        print(f"{name:8s} {r['fuel_l_per_100km']:8.3f} {r['fuel_l_per_100km_corrected']:9.3f} "
              f"{r['engine_events_per_min']:10.2f} {r['final_soc_mean']:9.3f} {r['soc_min']:8.4f} "
              f"{r['soc_max']:8.4f} {str(r['soc_within_1e-3_of_a_bound']):>10s} {r['wall_s']:7.1f}")
    print(f"SDP-MLP vs SDP: corrected fuel {diff['fuel_corrected_pct']:+.3f} %, raw {diff['fuel_raw_pct']:+.3f} %; "
          f"acceptance {acceptance}")
    write_json(args.out, report)
    return 0 if acceptance["all"] or args.smoke else 1  # a 20-step smoke fit is not meant to pass


if __name__ == "__main__":
    raise SystemExit(main())
