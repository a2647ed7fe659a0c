"""Running strategies over cycle sets and reducing them to the study's figures (thesis Table 3.1).

Host-side orchestration on top of :mod:`hevjax._simulate`: which strategies
exist, the extra runs behind the SOC-corrected fuel, and the per-cycle and
aggregate figures that ``hevjax simulate`` and ``hevjax compare`` print and
write as JSON.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

import jax.numpy as jnp

from ..strategies._control import AbstractController, Heuristic, Thermal
from ..cycles._generate import KINDS, classify
from .._derived import cached_ecms_factor, cached_pmp_solve
from ..strategies._ecms import ECMS
from ..strategies._pmp import PMP
from ..strategies._vehicle_dp import Replay, choices_array, dp_solve_cycles
from ..model._metrics import SHORT_DWELL_S, pathway_efficiencies, soc_corrected_fuel, trace_miss, trace_miss_text
from ..model._powertrain import Status
from .._results import GAIN_KEYS, StrategySummary
from .._sharding import leading_size
from ..solvers._policy_iteration import result_code
from .._simulate import (
    fuel_l_per_100km,
    simulate_cycles,
    simulate_initial_soc,
    simulate_sweep,
    stack_controllers,
    to_numpy,
)

SOC_CORRECTION_OFFSETS = (-0.05, 0.05)  # initial-SOC offsets of the extra runs of the SOC correction
SOC_BOUND_MARGIN = 1e-3  # a run that comes this close to a SOC bound counts as hitting it


DEFAULT_COMPARE = ("thermal", "heuristic", "ecms", "sdp", "pmp")  # DP on request (--strategies ...,dp)


def strategy_names() -> tuple[str, ...]:
    return tuple(_BUILDERS)


def _pmp(params, cycles, strategy_config, progress):
    r, _, cached = cached_pmp_solve(params, cycles, progress=progress)  # co-states are a derived artefact
    info = dict(costates_cached=cached, costate=r.costate.tolist(), equivalence_factor=r.equivalence_factor.tolist(),
                reachable=r.reachable.tolist(), converged=r.converged.tolist(),
                unreachable_cycles=[c.name for c, ok in zip(cycles, r.reachable) if not ok],
                optimum_feasible=r.reachable.tolist(),
                optimum_reason=[None if ok else "PMP: the target SOC is not reachable by any co-state in the "
                                "bisection range (final SOCs at its ends do not bracket it)" for ok in r.reachable])
    return PMP(costate=jnp.asarray(r.costate)), True, info


def _dp(params, cycles, strategy_config, progress):
    r = dp_solve_cycles(params, cycles, progress=progress)
    choice = choices_array(r)
    info = dict(dp_fuel_g=[float(f * 1e3) if ok else None for f, ok in zip(r.fuel, r.feasible)],
                dp_feasible=r.feasible.tolist(), soc_points=r.soc_points.tolist(),
                optimum_feasible=r.feasible.tolist(),
                optimum_reason=[None if ok else f"DP: no admissible path reaches the final SOC window on the "
                                f"{n}-point SOC grid" for ok, n in zip(r.feasible, r.soc_points)])
    return Replay(choice=jnp.asarray(choice)), True, info


def _dp_dwell(params, cycles, strategy_config, progress):
    """The optimum under the config's driveability rules, the minimum dwell time on whether or not
    the config switches it on, replayed through the rules."""
    import dataclasses

    from ..model._config import load_strategy_config
    from ..strategies._dwell_dp import dp_solve_cycles_dwell, replay_under_rules

    rules = dataclasses.replace(load_strategy_config(strategy_config).driveability, minimum_dwell=True)
    r = dp_solve_cycles_dwell(params, cycles, rules, progress=progress)
    info = dict(dwell_optimum_info(r, "DP under the dwell time"), dp_feasible=r.feasible.tolist(),
                minimum_dwell_s=rules.minimum_dwell_s,
                driveability=[k for k in ("minimum_dwell", "noise", "high_speed", "deceleration") if getattr(rules, k)])
    return replay_under_rules(r, rules), True, info


def dwell_optimum_info(r, what: str) -> dict:
    """The settings a result of the DP under the rules carries (``r``: its :class:`hevjax.DPSolution`):
    the fuel per cycle (g, None where infeasible), the SOC grids, and why a cycle has no optimum."""
    return dict(dp_fuel_g=[float(f * 1e3) if ok else None for f, ok in zip(r.fuel, r.feasible)],
                soc_points=r.soc_points.tolist(), optimum_feasible=r.feasible.tolist(),
                optimum_reason=[None if ok else f"{what}: no admissible path reaches the final SOC window on the "
                                f"{n}-point SOC grid" for ok, n in zip(r.feasible, r.soc_points)])


def _ecms(params, cycles, strategy_config, progress):
    from ..model._config import load_strategy_config

    e = load_strategy_config(strategy_config).ecms
    s0, s0_cached = _ecms_s0(params, e, progress)
    ctrl = ECMS(s0=jnp.asarray(s0), kp=jnp.asarray(e.kp), psi=jnp.asarray(e.psi), n_torques=e.torques)
    return ctrl, False, dict(s0=s0, s0_source="auto: mean PMP factor, reference cycles" if e.s0 is None else "config",
                             s0_cached=s0_cached, kp=e.kp, psi_kg_per_event=e.psi)


def _ecms_s0(params, spec, progress):
    """``(s0, came from the cache)``: the config's s0, or the cached mean PMP factor (``None`` for a config value)."""
    if spec.s0 is not None:
        return spec.s0, None
    s0, _, cached = cached_ecms_factor(params, progress=progress)
    return s0, cached


def _ecms_predictive(params, cycles, strategy_config, progress):
    from .._derived import cached_lookahead_table
    from ..model._config import load_strategy_config
    from ..strategies._ecms_predictive import PredictiveECMS

    e = load_strategy_config(strategy_config).ecms_predictive
    s0, s0_cached = _ecms_s0(params, e, progress)
    table, path, cached = cached_lookahead_table(params, horizon_s=e.horizon_s)
    f = jnp.asarray
    ctrl = PredictiveECMS(s0=f(s0), kp=f(e.kp), psi=f(e.psi), lookahead_weight=f(e.lookahead_weight), table=table,
                          n_torques=e.torques)
    return ctrl, False, dict(s0=s0, s0_source="auto: mean PMP factor, reference cycles" if e.s0 is None else "config",
                             s0_cached=s0_cached and cached, kp=e.kp, psi_kg_per_event=e.psi, lookahead_weight=e.lookahead_weight,
                             horizon_s=e.horizon_s, lookahead_table=path, lookahead_cached=cached)


def _sdp(params, cycles, strategy_config, progress, sdp_map=None):
    from ..model._config import load_strategy_config
    from ..strategies._sdp import SDP, cached_sdp_map, load_sdp_map

    spec = load_strategy_config(strategy_config).sdp
    if sdp_map is not None:  # a map file given by the user: verified, never re-solved
        m = load_sdp_map(sdp_map, params)
        return SDP(map=m), False, dict(alpha=float(m.alpha), beta_kg_per_event=float(m.beta), map=str(sdp_map),
                                       map_cached=False, map_source="file", map_iterations=int(m.iterations), map_result=result_code(m.result))
    report = None if progress is None else (
        lambda it, imp: progress(f"policy iteration {int(it)}, cost improvement {float(imp):.2e} kg"))
    m, path, was_cached = cached_sdp_map(params, spec, progress=report)
    return SDP(map=m), False, dict(alpha=spec.alpha, beta_kg_per_event=spec.beta, map=path, map_cached=was_cached,
                                   map_iterations=int(m.iterations), map_result=result_code(m.result))


def _sdp_mlp(params, cycles, strategy_config, progress):
    from ..model._config import load_strategy_config
    from ..strategies._sdp_mlp import SDPMLP, cached_sdp_policy, read_policy_info

    spec = load_strategy_config(strategy_config).sdp
    policy, path, was_cached = cached_sdp_policy(params, spec, progress=progress)
    sizes = read_policy_info(path).get("sizes", {})
    return SDPMLP(policy=policy), False, dict(alpha=spec.alpha, beta_kg_per_event=spec.beta, policy=path,
                                              policy_cached=was_cached, policy_bytes=sizes.get("policy_bytes"),
                                              policy_share_of_map=sizes.get("share_of_map"))


_BUILDERS = {
    "thermal": lambda params, cycles, cfg, progress: (Thermal(), False, {}),
    "ecms": _ecms,
    "ecms-predictive": _ecms_predictive,
    "heuristic": lambda params, cycles, cfg, progress: (Heuristic.from_config(cfg), False, {}),
    "pmp": _pmp,
    "dp": _dp,
    "dp-dwell": _dp_dwell,
    "sdp": _sdp,
    "sdp-mlp": _sdp_mlp,
}


def build_strategy(name: str, params, cycles, strategy_config=None, progress=None, sdp_map=None):
    """``(controller, per_cycle, info)`` for the strategy ``name`` on ``cycles``.

    On-line strategies are calibrated from the strategy config (default: shipped);
    the off-line ones (``pmp``, ``dp``) are solved on the cycles first and come
    back as per-cycle controllers. The driveability rules switched on in the config
    wrap the on-line strategies of the study (``ONLINE``); ``info["driveability"]``
    lists them. ``sdp_map``: a map file for ``sdp`` (:func:`hevjax.load_sdp_map`: verified, a
    ``ValueError`` naming it if it is not valid) instead of the cached default map.
    """
    if name not in _BUILDERS:
        raise ValueError(f"strategy {name!r}; allowed: {', '.join(_BUILDERS)}")
    if name == "sdp":
        ctrl, per_cycle, info = _sdp(params, cycles, strategy_config, progress, sdp_map)
    else:
        ctrl, per_cycle, info = _BUILDERS[name](params, cycles, strategy_config, progress)
    if name in ONLINE:
        from ..model._config import load_strategy_config
        from ..strategies._driveability import with_driveability

        rules = load_strategy_config(strategy_config).driveability
        ctrl = with_driveability(ctrl, rules)
        info = dict(info, driveability=[k for k in ("minimum_dwell", "noise", "high_speed", "deceleration")
                                        if getattr(rules, k)])
    return ctrl, per_cycle, info


ONLINE = ("heuristic", "ecms", "ecms-predictive", "sdp", "sdp-mlp")  # the strategies the driveability rules apply to


def _nan_to_none(x):
    x = float(x)
    return None if not np.isfinite(x) else x


def run_strategy(params, controller: AbstractController, cycles: list, *, name: str = "",
                 soc_offsets=SOC_CORRECTION_OFFSETS, bucket_steps: int = 1200, per_cycle: bool = False,
                 info: dict | None = None, devices=None) -> StrategySummary:
    """Simulate ``controller`` on ``cycles`` and reduce to the study's figures (a
    :class:`hevjax.StrategySummary`; ``info``: its ``settings``).

    Runs the nominal simulation from ``params.soc_initial`` and, for the
    SOC-corrected fuel, one run per initial-SOC offset (see hevjax._metrics).
    ``devices``: the devices to shard the cycles over (``None``: all; ``1``: none; see
    :func:`hevjax.simulate`).
    """
    t0 = time.perf_counter()
    x0 = float(params.soc_initial)
    socs = np.asarray([x0, *(x0 + o for o in soc_offsets)], float)
    runs = to_numpy(simulate_cycles(params, controller, cycles, bucket_steps=bucket_steps,
                                    runner=simulate_initial_soc, initial_socs=socs, per_cycle=per_cycle,
                                    devices=devices))
    out = summarize_runs(params, cycles, runs, name=name or type(controller).__name__.lower(), info=info)
    return out.annotate(wall_s=time.perf_counter() - t0)


def _judge_trace_miss(params, s: dict, i: int):
    """``(figures, note or None, reasons)`` of cycle ``i``'s trace miss (:func:`hevjax.trace_miss`):
    within the vehicle's tolerance a note, beyond it an infeasibility reason."""
    dt = float(params.time_step)
    miss = trace_miss(params, float(s["unmet_steps"][i] * dt), float(s["distance"][i]), float(s["duration"][i]),
                      float(s["unmet_distance"][i]), float(s["unmet_delay"][i]), float(s["speed_deficit_max"][i]))
    if miss["unmet_s"] == 0:
        return miss, None, []
    text = trace_miss_text(params, miss)
    if miss["within_tolerance"]:
        return miss, f"{text}: within the trace-miss tolerance, the cycle counts as driven", []
    return miss, None, [f"{text}: beyond the trace-miss tolerance; engine and motor at their limits "
                        "(SOC window included) could not drive the cycle"]


def summarize_runs(params, cycles: list, runs: dict, *, name: str, info: dict | None = None) -> StrategySummary:
    """The study's figures from summaries of runs from several initial SOCs (leading axis:
    run; run 0 is the nominal one), as a :class:`hevjax.StrategySummary` (see :func:`run_strategy`)."""
    socs = runs["soc_initial"][:, 0]
    s = {k: v[0] for k, v in runs.items() if k not in ("pathway", "rules")}
    s["pathway"] = {k: v[0] for k, v in runs["pathway"].items()}
    rules = {k: v[0] for k, v in runs.get("rules", {}).items()}
    fuel_runs = runs["fuel"]
    dsoc_runs = runs["soc_final"] - runs["soc_initial"]
    corrected = soc_corrected_fuel(fuel_runs, dsoc_runs)

    l100 = lambda f, d: float(fuel_l_per_100km(params, f, d))  # noqa: E731
    minutes = s["duration"] / 60.0
    dwells = s["dwell_histogram"].sum(-1)
    eff = pathway_efficiencies(s["pathway"])
    kinds = {c.name: classify(c) for c in cycles}
    info = dict(info or {})
    optimum_ok = info.pop("optimum_feasible", None)
    optimum_why = info.pop("optimum_reason", None)
    rows = {}
    for i, c in enumerate(cycles):
        undefined = {}
        miss, miss_note, reasons = _judge_trace_miss(params, s, i)
        optimum_failed = optimum_ok is not None and not optimum_ok[i]
        if optimum_failed:
            reasons.append(optimum_why[i])
        rows[c.name] = dict(kind=kinds[c.name],
            fuel_g=float(s["fuel"][i] * 1e3), fuel_l_per_100km=l100(s["fuel"][i], s["distance"][i]),
            fuel_l_per_100km_corrected=l100(corrected[i], s["distance"][i]),
            distance_km=float(s["distance"][i] / 1e3), duration_s=float(s["duration"][i]),
            engine_events=int(s["engine_events"][i]),
            engine_events_per_min=float(s["engine_events"][i] / minutes[i]) if minutes[i] > 0 else 0.0,
            soc_final=float(s["soc_final"][i]), soc_min=float(s["soc_min"][i]), soc_max=float(s["soc_max"][i]),
            dwell_times=int(dwells[i]), short_dwell_times=int(s["short_dwells"][i]),
            unmet_s=float(s["unmet_steps"][i] * float(params.time_step)),
            unmet_energy_kj=float(s["unmet_energy"][i] / 1e3),
            **{f"trace_miss_{k}": miss[k] for k in ("distance_m", "distance_fraction", "delay_s", "time_fraction",
                                                    "speed_mps", "within_tolerance")},
            trace_miss_note=miss_note, clutch_slip_kj=float(s["slip_energy"][i] / 1e3),
            infeasible_steps=int(s["infeasible_steps"][i]), saturated_steps=int(s["saturated_steps"][i]),
            status=Status.describe(int(s["status"][i])),
            rule_counts={k: int(v[i]) for k, v in rules.items()},
            **{k: _nan_to_none(v[i]) for k, v in eff.items()})
        row = rows[c.name]
        if not s["distance"][i] > 0:
            for key in ("fuel_l_per_100km", "fuel_l_per_100km_corrected"):
                row[key] = None
                undefined[key] = "zero distance: l/100 km is undefined"
        if optimum_failed:
            for key in ("fuel_g", "fuel_l_per_100km", "fuel_l_per_100km_corrected"):
                row[key] = None
                undefined[key] = f"infeasible optimum: {optimum_why[i]}"
        row.update(feasible=not reasons, infeasible_reasons=reasons, undefined=undefined)
    total = {k: v.sum() for k, v in s["pathway"].items()}
    agg = pathway_efficiencies(total)
    infeasible = [n for n, r in rows.items() if not r["feasible"]]
    undefined_fuel = [n for n, r in rows.items() if r["fuel_g"] is None]
    return StrategySummary(
        strategy=name, feasible=not infeasible, infeasible_cycles=infeasible,
        **fuel_averages(rows), fuel_g=None if undefined_fuel else float(s["fuel"].sum()) * 1e3,
        by_kind={k: fuel_averages({n: r for n, r in rows.items() if kinds[n] == k}) for k in KINDS
                 if k in kinds.values()},
        duration_s=float(s["duration"].sum()),
        engine_events_per_min=float(s["engine_events"].sum() / minutes.sum()),
        final_soc_mean=float(s["soc_final"].mean()), final_soc_min=float(s["soc_final"].min()),
        soc_min=float(s["soc_min"].min()), soc_max=float(s["soc_max"].max()),
        dwell_times=int(dwells.sum()), short_dwell_share=float(s["short_dwells"].sum() / max(dwells.sum(), 1)),
        short_dwell_threshold_s=SHORT_DWELL_S,
        dwell_histogram=s["dwell_histogram"].sum(0).tolist(),
        unmet_s=float(s["unmet_steps"].sum() * float(params.time_step)),
        trace_miss_cycles=[n for n, r in rows.items() if r["trace_miss_note"] is not None],
        short_dwell_times=int(s["short_dwells"].sum()),
        rule_counts={k: int(v.sum()) for k, v in rules.items()},
        **{k: _nan_to_none(v) for k, v in agg.items()},
        soc_correction_initial_socs=socs.tolist(),
        settings=info, per_cycle=rows)


def fuel_averages(rows: dict) -> dict:
    """Both averages of l/100 km over per-cycle rows (name -> row of :func:`summarize_runs`):
    ``fuel_l_per_100km`` (total fuel / total distance, the distance-weighted mean) and
    ``fuel_l_per_100km_cycle_mean`` (the mean of per-cycle figures, every cycle weighs the
    same), and the SOC-corrected ``fuel_l_per_100km_corrected[_cycle_mean]``; with
    ``n_cycles`` and ``distance_km``. A figure is ``None``, with its reason in ``undefined``,
    when a cycle's fuel is undefined (an infeasible optimum) or there is no distance; cycles of
    zero distance have no l/100 km and are left out of the cycle mean (counted in
    ``zero_distance_cycles``)."""
    if not rows:
        return dict(n_cycles=0)
    dist = np.array([r["distance_km"] for r in rows.values()])
    moving = dist > 0
    out = dict(n_cycles=len(rows), distance_km=float(dist.sum()), zero_distance_cycles=int((~moving).sum()))
    undefined = {}
    for key in ("fuel_l_per_100km", "fuel_l_per_100km_corrected"):
        per = [r[key] for r, m in zip(rows.values(), moving) if m]
        missing = [n for (n, r), m in zip(rows.items(), moving) if m and r[key] is None]
        if missing:
            out[key] = out[key + "_cycle_mean"] = None
            why = f"undefined on {len(missing)} cycle(s) ({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''})"
            undefined[key] = undefined[key + "_cycle_mean"] = why
        elif not per:
            out[key] = out[key + "_cycle_mean"] = None
            undefined[key] = undefined[key + "_cycle_mean"] = "zero distance: l/100 km is undefined"
        else:
            per = np.array(per)
            out[key] = float((per * dist[moving]).sum() / dist[moving].sum())  # = total fuel / total distance
            out[key + "_cycle_mean"] = float(per.mean())
    out["undefined"] = undefined
    return out


def gain_pct(fuel, base):
    """Gain of ``fuel`` against ``base`` in % (``None`` when either is undefined)."""
    return None if fuel is None or not base else 100.0 * (1.0 - fuel / base)


def add_gains(results: dict, baseline: str = "thermal") -> None:
    """Gains against ``baseline`` on every strategy (from the SOC-corrected fuel): each summary of
    ``results`` (name -> :class:`hevjax.StrategySummary`) is replaced by one with ``gains``
    (``gain_vs_thermal_pct`` total/total, ``gain_vs_thermal_pct_cycle_mean`` from the means of
    per-cycle figures), the same in ``by_kind``, and per cycle."""
    base = results.get(baseline)
    corr, mean = "fuel_l_per_100km_corrected", "fuel_l_per_100km_corrected_cycle_mean"

    def gains(k, b):
        return dict(zip(GAIN_KEYS, (None, None) if b is None else (gain_pct(k.get(corr), b.get(corr)),
                                                                    gain_pct(k.get(mean), b.get(mean)))))

    for key, r in results.items():
        by_kind = {kind: {**k, **gains(k, None if base is None else base.get("by_kind", {}).get(kind))}
                   for kind, k in r.get("by_kind", {}).items()}
        per_cycle = {}
        for name, c in r["per_cycle"].items():
            b = None if base is None else base["per_cycle"].get(name)
            per_cycle[name] = {**c, GAIN_KEYS[0]: None if b is None else gain_pct(c[corr], b[corr])}
        total = tuple(gains(r, base).values())
        results[key] = dataclasses.replace(r, by_kind=by_kind, per_cycle=per_cycle, gains=total)


def table(results: dict) -> str:
    """The study's Table 3.1 columns (and the pathway figures of Table 3.2) as text."""
    def pct(x):
        return "     -" if x is None else f"{100 * x:6.1f}"

    def num(x, width, digits):
        return "-".rjust(width) if x is None else f"{x:{width}.{digits}f}"

    lines = ["l/100km and corrected: total fuel / total distance; 'mean': the mean of per-cycle figures "
             "(SOC-corrected); gains from the corrected fuel",
             f"{'strategy':12s} {'l/100km':>8s} {'corrected':>9s} {'mean':>7s} {'events/min':>10s} "
             f"{'final SOC %':>11s} {'gain %':>7s} {'gain mean %':>11s} {'eta_pt %':>8s} {'Z_dir %':>7s} "
             f"{'dwell<20s %':>11s} {'unmet s':>7s}"]
    for name, r in results.items():
        label = name if r.get("feasible", True) else name + " !"
        lines.append(f"{label:12s} {num(r['fuel_l_per_100km'], 8, 3)} {num(r['fuel_l_per_100km_corrected'], 9, 3)} "
                     f"{num(r.get('fuel_l_per_100km_corrected_cycle_mean'), 7, 3)} "
                     f"{r['engine_events_per_min']:10.2f} {100 * r['final_soc_mean']:11.2f} "
                     f"{num(r.get('gain_vs_thermal_pct'), 7, 1)} {num(r.get('gain_vs_thermal_pct_cycle_mean'), 11, 1)} "
                     f"{pct(r['eta_powertrain'])}  "
                     f"{pct(r['z_direct'])} {100 * r['short_dwell_share']:11.1f} {r['unmet_s']:7.0f}")
    flagged = {n: r for n, r in results.items() if not r.get("feasible", True)}
    for n, r in flagged.items():
        lines.append(f"! {n}: infeasible on {len(r['infeasible_cycles'])} of {len(r['per_cycle'])} cycle(s) "
                     f"({', '.join(r['infeasible_cycles'][:5])}{', ...' if len(r['infeasible_cycles']) > 5 else ''});"
                     " '-': undefined (infeasible optimum or zero distance)")
    kinds = [k for k in KINDS if any(k in r.get("by_kind", {}) for r in results.values())]
    if len(kinds) > 1:
        lines.append("")
        lines.append("gain % by cycle kind (total/total | mean of cycles), SOC-corrected")
        lines.append(f"{'strategy':12s} " + " ".join(f"{k + ' (' + str(_kind_count(results, k)) + ')':>19s}"
                                                      for k in kinds))
        for name, r in results.items():
            cells = []
            for k in kinds:
                g = r.get("by_kind", {}).get(k, {})
                cells.append(f"{num(g.get('gain_vs_thermal_pct'), 8, 1)} | {num(g.get('gain_vs_thermal_pct_cycle_mean'), 8, 1)}")
            lines.append(f"{name:12s} " + " ".join(f"{c:>19s}" for c in cells))
    return "\n".join(lines)


def _kind_count(results, kind):
    return next((r["by_kind"][kind]["n_cycles"] for r in results.values() if kind in r.get("by_kind", {})), 0)


def calibrate_ecms(params, cycles: list, kps, psis, *, s0=None, n_torques: int = 41,
                   soc_offsets=SOC_CORRECTION_OFFSETS, bucket_steps: int = 1200, progress=None,
                   devices=None) -> list[dict]:
    """A (k_p, psi) grid of ECMS settings on ``cycles``: one compiled sweep per initial SOC and
    length bucket, sharded over ``devices`` (``None``: all; ``1``: none): over the settings when
    there are at least as many as devices, else over the cycles (see :func:`hevjax.simulate_sweep`).
    Returns one :func:`summarize_runs` dict per setting, with ``kp``, ``psi``,
    ``soc_window_ok`` (no cycle comes within ``SOC_BOUND_MARGIN`` of a bound of the SOC window:
    the step never lets the SOC leave it, so reaching a bound is what the thesis calls a
    violation) and ``final_soc_ok`` (every final SOC >= 0.40, thesis 3.2)."""
    s0 = cached_ecms_factor(params)[0] if s0 is None else float(s0)
    grid = [(float(k), float(q)) for k in kps for q in psis]
    if not grid:
        raise ValueError("calibrate_ecms: empty k_p x psi grid; allowed: at least one value each")
    controllers = stack_controllers([ECMS(s0=jnp.asarray(s0), kp=jnp.asarray(k), psi=jnp.asarray(q),
                                          n_torques=n_torques) for k, q in grid])
    infos = [dict(s0=s0, kp=k, psi_kg_per_event=q) for k, q in grid]
    return sweep(params, cycles, controllers, infos, name="ecms", soc_offsets=soc_offsets, bucket_steps=bucket_steps,
                 progress=progress, devices=devices)


def sweep(params, cycles: list, controllers, infos: list | None = None, *, name: str = "",
          soc_offsets=SOC_CORRECTION_OFFSETS, bucket_steps: int = 600, progress=None, devices=None) -> list[dict]:
    """Summaries of many settings of one strategy on ``cycles`` (the sweeps of the study's calibrations).

    ``controllers``: a list of controllers of one kind (stacked here, see :func:`hevjax.stack_controllers`)
    or a stacked controller (leading sweep axis on every array leaf). One compiled sweep per initial
    SOC: the vehicle's, then each of ``soc_offsets`` added (the SOC-corrected fuel's runs); sharded
    over ``devices`` (see :func:`hevjax.simulate_sweep`). ``infos``: one dict per setting, merged into
    its summary (default: empty). ``progress(run, runs)`` after each initial SOC. Returns one
    :func:`summarize_runs` dict per setting with ``soc_window_ok`` (no cycle within
    ``SOC_BOUND_MARGIN`` of a bound of the SOC window) and ``final_soc_ok`` (every final SOC >= 0.40)."""
    if isinstance(controllers, (list, tuple)):
        if not controllers:
            raise ValueError("sweep: no controllers; allowed: a non-empty list or a stacked controller")
        controllers = stack_controllers(list(controllers))
    n = leading_size(controllers)
    infos = [{} for _ in range(n)] if infos is None else list(infos)
    if len(infos) != n:
        raise ValueError(f"sweep: {len(infos)} infos for {n} settings; allowed: one info dict per setting")
    x0 = float(params.soc_initial)
    runs = []
    for r, soc in enumerate([x0, *(x0 + o for o in soc_offsets)]):
        # the SOC as an array, not a Python float: one program for every initial SOC
        runs.append(to_numpy(simulate_cycles(params, controllers, cycles, bucket_steps=bucket_steps,
                                             runner=simulate_sweep, initial_soc=jnp.asarray(soc, float),
                                             devices=devices)))
        if progress is not None:
            progress(r + 1, 1 + len(soc_offsets))
    b = params.battery
    out = []
    for j, info in enumerate(infos):
        per = {key: np.stack([run[key][j] for run in runs]) for key in runs[0] if key not in ("pathway", "rules")}
        per["pathway"] = {key: np.stack([run["pathway"][key][j] for run in runs]) for key in runs[0]["pathway"]}
        per["rules"] = {key: np.stack([run["rules"][key][j] for run in runs]) for key in runs[0]["rules"]}
        res = summarize_runs(params, cycles, per, name=name, info=info)
        # the step never lets the SOC leave the window, so the constraint reads: never at its bounds
        out.append(res.annotate(soc_window_ok=bool(per["soc_min"][0].min() > float(b.soc_min) + SOC_BOUND_MARGIN
                                                   and per["soc_max"][0].max() < float(b.soc_max) - SOC_BOUND_MARGIN),
                                final_soc_ok=bool(per["soc_final"][0].min() >= 0.40)))
    return out


def calibrate_sdp(params, cycles: list, alphas, betas, *, spec=None, model=None, soc_offsets=SOC_CORRECTION_OFFSETS,
                  bucket_steps: int = 1200, progress=None, devices=None) -> list[dict]:
    """An (alpha, beta) grid of SDP maps (thesis 3.2.1), solved in one :func:`hevjax.sdp_solve`
    call (one compilation, warm-started in sequence) and simulated as one compiled sweep per
    initial SOC. ``spec``: the grid and torques (default: the shipped ``sdp`` section).
    Returns one summary per setting, as :func:`calibrate_ecms`, with ``alpha``, ``beta``
    and the map's ``map_iterations`` and ``map_result``. ``devices``: as :func:`calibrate_ecms`
    (the simulations only; the maps are solved as without it)."""
    from ..model._config import load_strategy_config
    from ..strategies._sdp import SDP, sdp_grid, sdp_solve

    spec = load_strategy_config().sdp if spec is None else spec
    grid = [(float(a), float(b)) for a in alphas for b in betas]
    if not grid:
        raise ValueError("calibrate_sdp: empty alpha x beta grid; allowed: at least one value each")
    g = sdp_grid(params, n_soc=spec.soc_points, speed_step=spec.speed_step, acceleration_step=spec.acceleration_step,
                 acceleration_limit=spec.acceleration_limit)
    maps, info = sdp_solve(params, model, g, alpha=[a for a, _ in grid], beta=[b for _, b in grid],
                           n_torques=spec.torques,
                           progress=None if progress is None else (lambda i, n: progress("map", i, n)))
    controllers = stack_controllers([SDP(map=m) for m in maps])
    infos = [dict(alpha=a, beta_kg_per_event=b, map_iterations=int(m.iterations), map_result=result_code(m.result),
                  map_solve_s=info["solve_s"] / len(maps)) for (a, b), m in zip(grid, maps)]
    return sweep(params, cycles, controllers, infos, name="sdp", soc_offsets=soc_offsets, bucket_steps=bucket_steps,
                 progress=None if progress is None else (lambda r, n: progress("simulation", r, n)), devices=devices)
