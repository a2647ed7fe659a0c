"""Typed results: what the solvers and searches return, in the style of optimistix's ``Solution``
(and :class:`hevjax.GradientCalibration`, :class:`hevjax.study.StudyCalibration` alike).

Each is a frozen dataclass whose fields are the result's keys, defined once here: the CLI, the
study and the experiments read the same names. ``to_json()`` is the JSON form (strict: no NaN);
``result["key"]`` (and ``keys()``, ``items()``, ``get``) still reads a field, so that code written
against the dicts these functions used to return keeps working.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from ._io import strict_json


class Result:
    """Base of the typed results: fields in declaration order, ``to_json``, read access by key."""

    def to_json(self) -> dict:
        """The fields as strict JSON (arrays as lists, non-finite floats as ``None``)."""
        return strict_json({k: self[k] for k in self.keys()})

    def keys(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self))

    def items(self):
        return tuple((k, self[k]) for k in self.keys())

    def get(self, key: str, default=None):
        return self[key] if key in self.keys() else default

    def __getitem__(self, key: str):
        if key not in self.keys():
            raise KeyError(f"{type(self).__name__} has no field {key!r}; fields: {list(self.keys())}")
        return getattr(self, key)

    def __contains__(self, key) -> bool:
        return key in self.keys()


@dataclasses.dataclass(frozen=True, eq=False)
class PMPSolution(Result):
    """:func:`hevjax.pmp_solve`'s co-states, one entry per cycle (arrays of shape ``(n_cycles,)``).

    ``costate`` (kg per unit SOC, < 0), ``equivalence_factor`` (ECMS's s,
    dimensionless), ``soc_final``; ``reachable``: the target lies between the final SOCs at the two
    ends of the co-state range; ``converged``: the final SOC is within the tolerance."""

    costate: np.ndarray
    equivalence_factor: np.ndarray
    soc_final: np.ndarray
    reachable: np.ndarray
    converged: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class DPSolution(Result):
    """:func:`hevjax.dp_solve_cycles`'s optimum per cycle (the vehicle DP; the generic solver's
    result is :class:`hevjax.dp.DPSolution`).

    ``choice``: per cycle, the candidate index per step (``(n_steps,)`` int arrays); ``fuel``
    (kg; with an event cost, fuel plus events), ``feasible``, ``soc_final``, ``soc_points``
    (the SOC grid each cycle was solved on): arrays of shape ``(n_cycles,)``."""

    choice: list
    fuel: np.ndarray
    feasible: np.ndarray
    soc_final: np.ndarray
    soc_points: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class PsiMatch(Result):
    """:func:`hevjax.match_psi`'s event cost per cycle (arrays of shape ``(n_cycles,)``).

    ``psi`` (kg/event) and ``events``: the chosen value and its event count; ``in_range``: the
    target lies between the counts at psi = 0 and at the top of the range; ``jump``: in range,
    but the count jumps across the target inside a bracket narrower than the tolerance
    (``jump_psi`` that psi, ``jump_events`` ``(n_cycles, 2)`` the counts either side, NaN
    elsewhere); ``reachable = in_range & ~jump``; ``matched``: within one event of the target."""

    psi: np.ndarray
    events: np.ndarray
    in_range: np.ndarray
    jump: np.ndarray
    jump_psi: np.ndarray
    jump_events: np.ndarray
    reachable: np.ndarray
    matched: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class SDPSolveInfo(Result):
    """How :func:`hevjax.sdp_solve` went: ``build_s`` (the stage tables and the driver chain, s),
    ``solve_s`` (policy iteration, compilation included, s), ``states`` and ``controls`` of the
    grid, ``fallback_states`` (states without an admissible control), ``evaluation`` (the policy
    evaluation method) and ``products`` (sweeps under a policy, per map; -1 where not counted)."""

    build_s: float
    solve_s: float
    states: int
    controls: int
    fallback_states: int
    evaluation: str
    products: list


_UNSET_WHEN_NONE = ("soc_window_ok", "final_soc_ok", "wall_s")  # left out of the JSON until set
GAIN_KEYS = ("gain_vs_thermal_pct", "gain_vs_thermal_pct_cycle_mean")


@dataclasses.dataclass(frozen=True, eq=False)
class StrategySummary(Result):
    """The study's figures of one strategy on a set of cycles (:func:`hevjax.run_strategy`,
    :func:`hevjax.sweep`).

    Fuel: ``fuel_l_per_100km`` (total fuel / total distance), ``..._cycle_mean`` (mean of the
    per-cycle figures), ``..._corrected[_cycle_mean]`` (SOC-corrected), ``None`` where undefined
    with the reason in ``undefined``; ``fuel_g`` in g. ``by_kind``: the same fuel figures per
    cycle kind; ``per_cycle``: one row per cycle (name -> dict). Events per minute, SOC figures
    (fraction), dwell times (s), ``unmet_s`` (s; ``trace_miss_cycles``: the cycles whose unmet demand
    is within the vehicle's trace-miss tolerance, feasible with a note in their row), the pathway efficiencies (thesis 3.14-3.17;
    ``None`` where undefined). ``settings``: the strategy's own figures (``kp``, ``alpha``, ...),
    spliced into the JSON before ``per_cycle``. Set later: ``soc_window_ok`` and ``final_soc_ok``
    (:func:`hevjax.sweep`), ``wall_s``, ``notes`` (anything else, via :meth:`annotate`) and
    ``gains`` (:func:`hevjax.add_gains`: ``gain_vs_thermal_pct`` and ``..._cycle_mean``, %)."""

    strategy: str
    feasible: bool
    infeasible_cycles: list
    n_cycles: int
    distance_km: float
    zero_distance_cycles: int
    fuel_l_per_100km: float | None
    fuel_l_per_100km_cycle_mean: float | None
    fuel_l_per_100km_corrected: float | None
    fuel_l_per_100km_corrected_cycle_mean: float | None
    undefined: dict
    fuel_g: float | None
    by_kind: dict
    duration_s: float
    engine_events_per_min: float
    final_soc_mean: float
    final_soc_min: float
    soc_min: float
    soc_max: float
    dwell_times: int
    short_dwell_share: float
    short_dwell_threshold_s: float
    dwell_histogram: list
    unmet_s: float
    trace_miss_cycles: list
    short_dwell_times: int
    rule_counts: dict
    eta_direct: float | None
    eta_indirect: float | None
    eta_recharge: float | None
    eta_discharge: float | None
    z_direct: float | None
    eta_powertrain: float | None
    soc_correction_initial_socs: list
    settings: dict
    per_cycle: dict
    soc_window_ok: bool | None = None
    final_soc_ok: bool | None = None
    wall_s: float | None = None
    notes: dict = dataclasses.field(default_factory=dict)
    gains: tuple | None = None

    def __post_init__(self):
        names = {f.name for f in dataclasses.fields(self)} | set(GAIN_KEYS)
        for group in ("settings", "notes"):
            clash = sorted(set(getattr(self, group)) & names)
            if clash:
                raise ValueError(f"StrategySummary {group} keys {clash}; allowed: names that are not fields")

    @functools.cached_property
    def _view(self) -> dict:
        """The flat record of the JSON form, in its order (before strict JSON)."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in ("settings", "notes"):
                out.update(value)
            elif f.name == "gains":
                if value is not None:
                    out.update(zip(GAIN_KEYS, value))
            elif not (f.name in _UNSET_WHEN_NONE and value is None):
                out[f.name] = value
        return out

    def to_json(self) -> dict:
        return strict_json(self._view)

    def keys(self) -> tuple[str, ...]:
        return tuple(self._view)

    def __getitem__(self, key: str):
        try:
            return self._view[key]
        except KeyError:
            raise KeyError(f"StrategySummary has no figure {key!r}; figures: {list(self._view)}") from None

    def to_records(self) -> list[dict]:
        """One flat dict per cycle, for a CSV, pandas or R (no pandas needed): ``strategy``,
        ``cycle``, the scalar settings (``kp``, ``alpha``, ...; a setting with one value per cycle
        gives the cycle's), then every figure of the cycle's ``per_cycle`` row (units in the
        names, as in the JSON); nested figures as ``group.key``, lists joined by ``"; "``."""
        n = len(self.per_cycle)
        settings = {}
        for k, v in {**self.settings, **self.notes}.items():
            if v is None or isinstance(v, (bool, int, float, str)):
                settings[k] = lambda i, v=v: v
            elif isinstance(v, (list, tuple)) and len(v) == n and all(
                    x is None or isinstance(x, (bool, int, float, str)) for x in v):
                settings[k] = lambda i, v=v: v[i]
        return [{"strategy": self.strategy, "cycle": name, **{k: f(i) for k, f in settings.items()},
                 **_flat(row)} for i, (name, row) in enumerate(self.per_cycle.items())]

    def annotate(self, **values) -> "StrategySummary":
        """A copy with ``soc_window_ok``, ``final_soc_ok`` or ``wall_s`` set, and any other
        figure added to ``notes``."""
        fields = {k: v for k, v in values.items() if k in _UNSET_WHEN_NONE}
        notes = {k: v for k, v in values.items() if k not in _UNSET_WHEN_NONE}
        return dataclasses.replace(self, **fields, notes={**self.notes, **notes} if notes else self.notes)


def _flat(row: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in row.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        elif isinstance(v, (list, tuple)):
            out[prefix + k] = "; ".join(str(x) for x in v)
        else:
            out[prefix + k] = v
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyAgreement(Result):
    """:func:`hevjax.grid_agreement`: an MLP policy against its SDP map on the grid states with an
    admissible control. ``states``; ``on_agreement`` (share with the map's engine state);
    ``torque_mae_nm`` / ``torque_rmse_nm`` (N m, where both run the engine); the ``*_weighted``
    figures (by visit weights) only when weights were given (absent from the keys otherwise)."""

    states: int
    on_agreement: float
    torque_mae_nm: float
    torque_rmse_nm: float
    on_agreement_weighted: float | None = None
    torque_mae_nm_weighted: float | None = None

    def keys(self) -> tuple[str, ...]:
        return tuple(k for k in super().keys() if not (k.endswith("_weighted") and getattr(self, k) is None))


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyFit(Result):
    """How :func:`hevjax.fit_sdp_policy` went: ``train_s`` (s), ``steps``, ``batch``;
    ``loss_initial`` / ``loss_final`` (minibatch losses, mean of the first and last 100 steps),
    ``loss_grid_initial`` / ``loss_grid_final`` (sampling-weighted loss over all grid states);
    ``finite`` (every loss finite); ``agreement`` (:class:`PolicyAgreement`)."""

    train_s: float
    steps: int
    batch: int
    loss_initial: float
    loss_final: float
    loss_grid_initial: float
    loss_grid_final: float
    finite: bool
    agreement: PolicyAgreement


@dataclasses.dataclass(frozen=True, eq=False)
class PolicySizes(Result):
    """:func:`hevjax.size_report`: bytes of an MLP policy and of its map. ``policy_parameters``
    (numbers stored), ``policy_dtype``, ``policy_bytes``, ``hidden``; ``map_states``,
    ``map_bytes`` (``engine_on`` + ``engine_torque`` as stored, and each apart), ``map_dtypes``,
    ``map_one_byte_bytes`` (one byte per state); ``share_of_map`` and ``share_of_one_byte_map``:
    the policy's bytes over each."""

    policy_parameters: int
    policy_dtype: str
    policy_bytes: int
    hidden: list
    map_states: int
    map_bytes: int
    map_engine_on_bytes: int
    map_engine_torque_bytes: int
    map_dtypes: str
    map_one_byte_bytes: int
    share_of_map: float
    share_of_one_byte_map: float
