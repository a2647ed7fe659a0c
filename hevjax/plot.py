"""Pictures of a run, for research code and for ``hevjax simulate --plot`` (matplotlib, imported on
first use; the ``plot`` extra).

``trajectories`` map a strategy's name to its :class:`hevjax.StepResult` trajectory on one cycle:
``simulate(params, ctrl, batch_cycles([cycle]), trajectory=True).trajectory`` (fields of shape
``(1, n_steps)`` or ``(n_steps,)``; steps past ``cycle.n_steps`` are padding and are dropped).
Each function returns the matplotlib ``Figure``; :func:`hevjax.save_figure` writes it as PNG.
"""

from __future__ import annotations

import numpy as np

RPM_PER_RAD_S = 60 / (2 * np.pi)
TRAJECTORY_PANELS = ("speed, km/h", "SOC, %", "engine on", "torque, N m")


def _pyplot():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _field(traj, name: str, n_steps: int) -> np.ndarray:
    a = np.asarray(getattr(traj, name))
    return (a[0] if a.ndim == 2 else a)[:n_steps]


def trajectory(trajectories: dict, cycle, *, title: str | None = None):
    """One cycle, one row per strategy; the panels (columns) of ``TRAJECTORY_PANELS``: the speed
    trace (km/h), the SOC after each step (%), the engine state (on = 1) and the engine and motor
    torques (N m; the motor's < 0 when it generates). Returns the ``Figure``."""
    if not trajectories:
        raise ValueError("trajectories {}; allowed: at least one strategy name -> StepResult")
    plt = _pyplot()
    n = cycle.n_steps
    t = np.arange(1, n + 1) * cycle.time_step
    rows = len(trajectories)
    fig, axes = plt.subplots(rows, len(TRAJECTORY_PANELS), figsize=(15, 2.3 * rows + 0.6), sharex=True,
                             squeeze=False)
    for row, (name, traj) in zip(axes, trajectories.items()):
        speed, soc, on, panel_torque = row
        speed.plot(np.arange(n + 1) * cycle.time_step, np.asarray(cycle.speed)[: n + 1] * 3.6, lw=0.8, c="k")
        soc.plot(t, 100 * _field(traj, "soc", n), lw=0.9)
        on.fill_between(t, _field(traj, "engine_on", n).astype(float), step="pre", alpha=0.6, lw=0)
        on.set_ylim(-0.05, 1.05)
        on.set_yticks([0, 1], ["off", "on"])
        panel_torque.plot(t, _field(traj, "engine_torque", n), lw=0.8, label="engine")
        panel_torque.plot(t, _field(traj, "motor_torque", n), lw=0.8, label="motor")
        panel_torque.legend(fontsize=7, loc="upper right")
        for ax, label in zip(row, TRAJECTORY_PANELS):
            ax.set_title(f"{name}: {label}", fontsize=9)
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time, s")
    fig.suptitle(title or f"{cycle.name}: {n * cycle.time_step:.0f} s")
    fig.tight_layout()
    return fig


def operating_points(trajectories: dict, params, *, cycle=None, title: str | None = None):
    """The running engine's operating points (speed in rpm, torque in N m) of each strategy, one
    panel each, on the engine's BSFC map (contours, g/kWh) with its full-load curve. ``cycle``:
    drops the padding steps past ``cycle.n_steps``. Returns the ``Figure``."""
    if not trajectories:
        raise ValueError("trajectories {}; allowed: at least one strategy name -> StepResult")
    plt = _pyplot()
    e = params.engine
    speed, torque, rate = (np.asarray(x, float) for x in (e.speed, e.torque, e.fuel_rate))
    w, tq = np.meshgrid(speed, torque, indexing="ij")
    power = w * tq
    with np.errstate(divide="ignore", invalid="ignore"):
        bsfc = np.where(power > 1e3, rate * 3.6e9 / power, np.nan)  # g/kWh
    wot_w, wot_t = np.asarray(e.full_load_speed, float), np.minimum(np.asarray(e.full_load_torque, float),
                                                                    float(e.max_torque))
    wot_t = np.minimum(wot_t, float(e.max_power) / np.maximum(wot_w, 1e-9))
    levels = np.nanpercentile(bsfc[np.isfinite(bsfc)], [2, 5, 10, 20, 35, 50, 70, 90])
    fig, axes = plt.subplots(1, len(trajectories), figsize=(4.6 * len(trajectories) + 0.4, 3.8), sharey=True,
                             squeeze=False)
    for ax, (name, traj) in zip(axes[0], trajectories.items()):
        n = cycle.n_steps if cycle is not None else np.asarray(traj.engine_on).shape[-1]
        under = np.where(tq <= np.interp(w, wot_w, wot_t) + 1e-9, bsfc, np.nan)
        cs = ax.contour(w * RPM_PER_RAD_S, tq, under, levels=np.unique(np.round(levels)), colors="0.55",
                        linewidths=0.7)
        ax.clabel(cs, fontsize=6, fmt="%.0f")
        ax.plot(wot_w * RPM_PER_RAD_S, wot_t, "k-", lw=1.2, label="full load")
        running = _field(traj, "engine_on", n) & (_field(traj, "engine_torque", n) > 0)
        ax.scatter(_field(traj, "engine_speed", n)[running] * RPM_PER_RAD_S, _field(traj, "engine_torque", n)[running],
                   s=5, c="C3", alpha=0.6, label=f"running, {int(running.sum())} steps")
        ax.set(title=name, xlabel="engine speed, rpm")
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("engine torque, N m (BSFC contours, g/kWh)")
    fig.suptitle(title or ("Engine operating points" + (f" on {cycle.name}" if cycle is not None else "")))
    fig.tight_layout()
    return fig
