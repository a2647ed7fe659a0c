"""The study's calibration grids and selection rules (thesis 3.2 and 4.1), defined once.

The grids are the values the study sweeps; the rules pick from a sweep's rows (the dicts of
:func:`hevjax.calibrate_sdp` / :func:`hevjax.calibrate_ecms`: ``soc_window_ok``,
``final_soc_ok``, ``engine_events_per_min``, ``fuel_l_per_100km_corrected``).
:class:`StudyCalibration` is what ``hevjax reproduce`` chose, frozen.
"""

from __future__ import annotations

import dataclasses

import numpy as np

SDP_ALPHAS = (1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 40.0, 50.0)  # kg per unit SOC^2 (Fig. 3.3)
SDP_ALPHA_BETA = 0.001  # kg per event: beta of the alpha sweep
BETAS = (0.0, 5e-5, 1e-4, 2.5e-4, 5e-4, 7.5e-4, 1e-3)  # kg per event: SDP's beta, ECMS's psi (Figs. 3.8, 3.16)
ECMS_KPS = (0.3, 1.0, 2.0, 3.0, 4.0, 5.0)  # per unit SOC (Fig. 3.13)
ECMS_KPS_FINE = (5.5, 6.0, 7.0, 8.0, 10.0, 15.0)  # beyond ECMS_KPS, when none of it meets the SOC constraints
ECMS_PSI_CAL = 5e-4  # kg per event: psi while k_p is calibrated
ECMS_KPS_DWELL_EXTRA = (20.0, 30.0)  # k_p re-checked under the 20 s dwell: ECMS_KPS_FINE, then these
DWELL_BETAS = (0.0, 1e-4, 5e-4, 1e-3, 1e-2)  # kg per event, with a minimum dwell (Figs. 4.9-4.14)
DWELL_TIMES = (10.0, 20.0)  # s
LOOKAHEAD_WEIGHTS = (0.125, 0.25, 0.5, 1.0)  # ecms-predictive's lambda under the 20 s dwell (0 is ECMS)
PREDICTIVE_PSIS = (0.0, 1e-4, 5e-4, 1e-3)  # kg per event: ecms-predictive's psi under the 20 s dwell
EVENT_LIMIT = 2.0  # engine events per minute (the study's driveability limit)
MATCH_EVENTS_PER_MIN = 2.0  # Fig. 3.14: psi matched per cycle to this many events per minute

RULE_STEPS = (("4_3", "minimum dwell time of 20 s", dict(minimum_dwell=True)),
              ("4_4", "+ noise rules", dict(minimum_dwell=True, noise=True)),
              ("4_5", "+ high-speed rule", dict(minimum_dwell=True, noise=True, high_speed=True)),
              ("4_6", "+ deceleration rule", dict(minimum_dwell=True, noise=True, high_speed=True, deceleration=True)))
"""Tables 4.3-4.6: ``(table key, title, the rule switches)``, the rules added one by one (20 s dwell)."""


def meets_soc_constraints(row: dict) -> bool:
    """The study's SOC constraints: the SOC window held and the final SOC high enough."""
    return bool(row["soc_window_ok"] and row["final_soc_ok"])


def smallest_meeting_soc(rows: list, key: str, fallback):
    """Smallest ``row[key]`` among the rows meeting :func:`meets_soc_constraints`; ``fallback`` if none."""
    ok = [r[key] for r in rows if meets_soc_constraints(r)]
    return min(ok) if ok else fallback


def smallest_within_events(rows: list, key: str, limit: float = EVENT_LIMIT, fallback=None):
    """Smallest ``row[key]`` among the rows with at most ``limit`` engine events per minute."""
    ok = [r[key] for r in rows if r["engine_events_per_min"] <= limit]
    return min(ok) if ok else fallback


def lowest_fuel_meeting_soc(rows: list, key: str = "fuel_l_per_100km_corrected"):
    """The row of lowest ``row[key]`` among those meeting :func:`meets_soc_constraints`; of all
    the rows when none meets them (the first on a tie)."""
    return min([r for r in rows if meets_soc_constraints(r)] or rows, key=lambda r: r[key])


def lowest_fuel(values, fuel) -> float:
    """The value of ``values`` with the lowest ``fuel`` (the first on a tie)."""
    return values[int(np.argmin(fuel))]


def events_target(cycles: list, events_per_min: float = MATCH_EVENTS_PER_MIN) -> np.ndarray:
    """Engine events per cycle at ``events_per_min`` over each cycle's duration, rounded (Fig. 3.14)."""
    return np.round(events_per_min * np.array([c.duration for c in cycles]) / 60.0)


@dataclasses.dataclass(frozen=True)
class StudyCalibration:
    """The parameters ``hevjax reproduce`` chose by the rules above, and the sweeps behind them.

    ``sdp_alpha`` kg per unit SOC^2, ``sdp_beta`` / ``ecms_psi_*`` / ``dwell_*_beta|psi`` kg per
    event, ``ecms_kp`` per unit SOC, ``ecms_s0`` dimensionless. ``ecms_psi_matched``: per cycle
    of random100. ``dwell_fuel``: strategy -> dwell time (s) -> fuel per value of DWELL_BETAS.
    """

    sdp_alpha: float
    sdp_beta: float
    ecms_s0: float
    ecms_kp: float
    ecms_psi_matched: tuple
    ecms_psi_jumps: int
    ecms_psi_matched_within_one: int
    dwell_sdp_beta: float
    dwell_ecms_kp: float
    dwell_ecms_psi: float
    sdp_alpha_sweep: tuple
    sdp_beta_sweep: tuple
    ecms_matched_by_kp: tuple
    dwell_fuel: dict

    def to_json(self) -> dict:
        """The ``calibration.json`` document (keys in field order; dwell times as strings)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["ecms_psi_matched"] = list(self.ecms_psi_matched)
        for key in ("sdp_alpha_sweep", "sdp_beta_sweep", "ecms_matched_by_kp"):
            out[key] = [dict(r) for r in out[key]]
        out["dwell_fuel"] = {s: {str(d): list(v) for d, v in f.items()} for s, f in self.dwell_fuel.items()}
        return out


ALPHA_SWEEP_KEYS = ("alpha", "beta", "fuel_l_per_100km_corrected", "engine_events_per_min", "final_soc_mean",
                    "final_soc_min", "soc_min", "soc_max")
BETA_SWEEP_KEYS = ALPHA_SWEEP_KEYS[:6]


def sweep_record(rows: list, keys: tuple) -> tuple:
    """The rows of a sweep cut to ``keys`` (for :class:`StudyCalibration`)."""
    return tuple({k: r[k] for k in keys} for r in rows)
