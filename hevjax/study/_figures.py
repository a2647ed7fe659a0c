"""The study's figures, plotted from results (nothing here simulates).

Rows are sweep rows (:func:`hevjax.calibrate_sdp` / :func:`hevjax.calibrate_ecms`); trajectories
are :class:`hevjax.StepResult` trajectories with a leading cycle axis (``simulate(...,
trajectory=True).trajectory``), simulated by the caller. Every function writes one PNG.
"""

from __future__ import annotations

import numpy as np

from .._io import save_figure
from ..plot import RPM_PER_RAD_S
from ..model._metrics import DWELL_BIN_EDGES_S
from ._calibration import DWELL_BETAS, DWELL_TIMES

FUEL_LABEL = "fuel, l/100 km (SOC-corrected)"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def sweep_panels(rows, xkey, xlabel, title, path, logx=False) -> None:
    """A sweep's three panels (thesis Figs. 3.3, 3.8, 3.13): SOC-corrected fuel, engine events per
    minute and final SOC (mean, min) against ``row[xkey]``; PNG to ``path``."""
    plt = _pyplot()
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.4))
    x = [r[xkey] for r in rows]
    ax[0].plot(x, [r["fuel_l_per_100km_corrected"] for r in rows], "o-")
    ax[0].set(xlabel=xlabel, ylabel=FUEL_LABEL)
    ax[1].plot(x, [r["engine_events_per_min"] for r in rows], "o-")
    ax[1].set(xlabel=xlabel, ylabel="engine events per minute")
    ax[2].plot(x, [100 * r["final_soc_mean"] for r in rows], "o-", label="mean")
    ax[2].plot(x, [100 * r["final_soc_min"] for r in rows], "s--", label="min")
    ax[2].set(xlabel=xlabel, ylabel="final SOC, %")
    ax[2].legend()
    for a in ax:
        a.grid(alpha=0.3)
        if logx:
            a.set_xscale("symlog", linthresh=5e-5)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)


def _finish(fig, path) -> None:
    fig.tight_layout()
    save_figure(fig, path)


def events_against_fuel(rows, title, path) -> None:
    """Fig. 3.9: SOC-corrected fuel against engine events per minute along a sweep."""
    fig, ax = _pyplot().subplots(figsize=(5, 3.6))
    ax.plot([r["engine_events_per_min"] for r in rows], [r["fuel_l_per_100km_corrected"] for r in rows], "o-")
    ax.set(xlabel="engine events per minute", ylabel=FUEL_LABEL, title=title)
    ax.grid(alpha=0.3)
    _finish(fig, path)


def matched_kp(rows, path) -> None:
    """Fig. 3.14: fuel and mean final SOC against k_p, psi matched per cycle (rows: kp, fuel, final_soc)."""
    fig, ax = _pyplot().subplots(1, 2, figsize=(8.5, 3.4))
    ax[0].plot([r["kp"] for r in rows], [r["fuel"] for r in rows], "o-")
    ax[0].set(xlabel="k_p", ylabel=FUEL_LABEL)
    ax[1].plot([r["kp"] for r in rows], [100 * r["final_soc"] for r in rows], "o-")
    ax[1].set(xlabel="k_p", ylabel="mean final SOC, %")
    fig.suptitle("ECMS, psi matched per cycle to 2 events/min (Fig. 3.14)")
    _finish(fig, path)


def _engine_points(ax, traj, **kwargs) -> None:
    on = np.asarray(traj.engine_on[0]) & (np.asarray(traj.engine_torque[0]) > 0)
    ax.scatter(np.asarray(traj.engine_speed[0])[on] * RPM_PER_RAD_S, np.asarray(traj.engine_torque[0])[on], s=4,
               **kwargs)


def operating_points(trajectories: dict, names, cycle_name, path) -> None:
    """Fig. 3.18: the running engine's operating points of each of ``names`` on one cycle."""
    fig, ax = _pyplot().subplots(1, len(names), figsize=(13, 3.6), sharey=True)
    for a, name in zip(ax, names):
        _engine_points(a, trajectories[name])
        a.set(title=name, xlabel="engine speed, rpm")
        a.grid(alpha=0.3)
    ax[0].set_ylabel("engine torque, N m")
    fig.suptitle(f"Engine operating points on {cycle_name} (Fig. 3.18)")
    _finish(fig, path)


def torque_traces(trajectories: dict, path, window=(200, 500)) -> None:
    """Fig. 3.20: SDP's, ECMS's and the thermal powertrain's engine torque over ``window`` (steps)."""
    fig, ax = _pyplot().subplots(figsize=(10, 3.6))
    k0, k1 = window
    ax.plot(np.asarray(trajectories["SDP"].engine_torque[0])[k0:k1], label="SDP engine torque")
    ax.plot(np.asarray(trajectories["ECMS"].engine_torque[0])[k0:k1], label="ECMS engine torque")
    ax.plot(np.asarray(trajectories["thermal"].engine_torque[0])[k0:k1], "k:",
            label="engine torque, thermal powertrain")
    ax.set(xlabel=f"time from {k0} s, s", ylabel="N m", title="Engine torque, SDP and ECMS (Fig. 3.20)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _finish(fig, path)


def hybrid_against_thermal(trajectories: dict, path) -> None:
    """Fig. 4.15: SDP's and ECMS's engine points beside the thermal powertrain's."""
    fig, ax = _pyplot().subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for a, name in zip(ax, ("SDP", "ECMS")):
        for who, colour in ((name, "C0"), ("thermal", "C3")):
            _engine_points(a, trajectories[who], c=colour, label="hybrid" if who == name else "thermal powertrain")
        a.set(title=name, xlabel="engine speed, rpm")
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    ax[0].set_ylabel("engine torque, N m")
    fig.suptitle("Engine points, hybrid and thermal (Fig. 4.15)")
    _finish(fig, path)


def dwell_distribution(rows_by_beta: dict, label, number, path, betas=(0.0, 1e-3)) -> None:
    """Figs. 4.3, 4.4: the share of dwell times per bin of DWELL_BIN_EDGES_S at each of ``betas``."""
    edges = np.asarray(DWELL_BIN_EDGES_S, float)
    fig, ax = _pyplot().subplots(figsize=(6, 3.6))
    for b in betas:
        h = np.asarray(rows_by_beta[b]["dwell_histogram"], float)
        ax.step(edges[:-1], h / max(h.sum(), 1), where="post", label=f"beta = {b:g}")
    ax.set(xlabel="dwell time, s (last bin: longer)", ylabel="share of dwell times",
           title=f"{label}: dwell-time distribution (Fig. {number})")
    ax.legend()
    ax.grid(alpha=0.3)
    _finish(fig, path)


def _beta_axis(ax):
    x = np.arange(len(DWELL_BETAS))
    ax.set_xticks(x, [f"{b:g}" for b in DWELL_BETAS])
    return x


def dwell_fuel_bars(fuel_by_dwell: dict, label, number, path) -> None:
    """Figs. 4.9, 4.10: fuel at each of DWELL_BETAS without and with each minimum dwell time
    (``fuel_by_dwell``: dwell time s, 0 for none -> fuel per beta)."""
    fig, ax = _pyplot().subplots(figsize=(6, 3.6))
    x = _beta_axis(ax)
    for j, d in enumerate((0.0, *DWELL_TIMES)):
        ax.bar(x + (j - 1) * 0.27, fuel_by_dwell[d], width=0.27,
               label="no minimum dwell" if d == 0 else f"minimum dwell {d:g} s")
    ax.set(xlabel="beta (psi), kg per event", ylabel=FUEL_LABEL, title=f"{label}: minimum dwell time (Fig. {number})")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    _finish(fig, path)


def dwell_cost(dwell_fuel: dict, path) -> None:
    """Fig. 4.11: the fuel increase of each minimum dwell time, SDP and ECMS (``dwell_fuel``:
    ``{"sdp"|"ecms": fuel_by_dwell}``)."""
    fig, ax = _pyplot().subplots(figsize=(6, 3.6))
    x = np.arange(len(DWELL_BETAS))
    for who, label, marker in (("sdp", "SDP", "o"), ("ecms", "ECMS", "s")):
        for d in DWELL_TIMES:
            diff = 100 * (np.asarray(dwell_fuel[who][d]) / np.asarray(dwell_fuel[who][0.0]) - 1)
            ax.plot(x, diff, marker + "-", label=f"{label}, {d:g} s")
    _beta_axis(ax)
    ax.set(xlabel="beta (psi), kg per event", ylabel="fuel increase, %", title="Cost of a minimum dwell (Fig. 4.11)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _finish(fig, path)


def dwell_recalibration(dwell_fuel: dict, path) -> None:
    """Fig. 4.14: fuel against beta (psi) without and with the 20 s minimum dwell, SDP and ECMS."""
    fig, ax = _pyplot().subplots(figsize=(6, 3.6))
    x = np.arange(len(DWELL_BETAS))
    for who, label in (("sdp", "SDP"), ("ecms", "ECMS")):
        ax.plot(x, dwell_fuel[who][0.0], "o--", label=f"{label}, no minimum dwell")
        ax.plot(x, dwell_fuel[who][20.0], "o-", label=f"{label}, minimum dwell 20 s")
    _beta_axis(ax)
    ax.set(xlabel="beta (psi), kg per event", ylabel=FUEL_LABEL,
           title="Recalibration with a 20 s minimum dwell (Fig. 4.14)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _finish(fig, path)


def engine_points_by_speed(traj, batch, title, path) -> None:
    """Figs. 4.17-4.20: engine torque against vehicle speed at every running step of ``batch``
    (a :class:`hevjax.CycleBatch`; padding masked)."""
    speed = np.asarray(batch.speed)
    mask = np.arange(speed.shape[1] - 1)[None, :] < np.asarray(batch.n_steps)[:, None]
    on = np.asarray(traj.engine_on) & mask & (np.asarray(traj.engine_torque) > 0)
    fig, ax = _pyplot().subplots(figsize=(6, 3.6))
    ax.scatter(speed[:, :-1][on] * 3.6, np.asarray(traj.engine_torque)[on], s=1, alpha=0.3)
    ax.axvline(20, color="k", lw=0.8)
    ax.axvline(50, color="k", lw=0.8, ls="--")
    ax.set(xlabel="vehicle speed, km/h", ylabel="engine torque, N m", title=title)
    ax.grid(alpha=0.3)
    _finish(fig, path)
