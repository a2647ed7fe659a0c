"""The study's tables (thesis Tables 3.1, 3.2, 4.1-4.6) from strategy results.

A result is the dict of :func:`hevjax.run_strategy` or a sweep row (SOC-corrected fuel in
l/100 km, engine events per minute, final SOC and dwell figures). Each builder returns a
:class:`Table`; :func:`write_tables` writes ``table_<key>.json`` and ``table_<key>.md``.
"""

from __future__ import annotations

import dataclasses
import os

from ..cycles._generate import KINDS
from .._io import write_atomic, write_json
from ._runs import gain_pct

CORRECTED = "fuel_l_per_100km_corrected"
CORRECTED_MEAN = "fuel_l_per_100km_corrected_cycle_mean"

MAIN_COLUMNS = (("strategy", "strategy"), ("fuel l/100km (SOC-corrected, total/total)", "fuel_l_per_100km"),
                ("fuel l/100km (SOC-corrected, mean of cycles)", "fuel_l_per_100km_cycle_mean"),
                ("fuel l/100km (raw, total/total)", "fuel_l_per_100km_raw"),
                ("engine events/min", "engine_events_per_min"), ("final SOC %", "final_soc_pct"),
                ("gain vs thermal % (total/total)", "gain_vs_thermal_pct"),
                ("gain vs thermal % (mean of cycles)", "gain_vs_thermal_pct_cycle_mean"))
DWELL_COLUMNS = (("strategy", "strategy"), ("beta or psi", "beta"), ("engine events/min", "engine_events_per_min"),
                 ("dwell times < 20 s", "short_dwell_times"),
                 ("share of dwell times < 20 s %", "short_dwell_share_pct"))
PATHWAY_COLUMNS = (("strategy", "strategy"), ("eta_direct %", "eta_direct_pct"),
                   ("eta_indirect %", "eta_indirect_pct"), ("Z_direct %", "z_direct_pct"),
                   ("eta_powertrain %", "eta_powertrain_pct"))
RULE_COLUMNS = MAIN_COLUMNS + (("dwell times < 20 s %", "short_dwell_share_pct"),)
SWEEP_COLUMNS = (("l/100km", "fuel_l_per_100km"), ("corrected", CORRECTED),
                 ("events/min", "engine_events_per_min"), ("final SOC mean", "final_soc_mean"),
                 ("final SOC min", "final_soc_min"), ("SOC min", "soc_min"), ("SOC max", "soc_max"),
                 ("window ok", "soc_window_ok"), ("final >= 0.40", "final_soc_ok"))


@dataclasses.dataclass(frozen=True)
class Table:
    """One table: ``key`` (file name ``table_<key>``), ``title``, ``rows`` (dicts) and the Markdown
    ``columns`` ((heading, row key) pairs)."""

    key: str
    title: str
    rows: list
    columns: tuple

    def to_json(self) -> dict:
        return dict(title=self.title, rows=self.rows)

    def to_markdown(self) -> str:
        head = "| " + " | ".join(c for c, _ in self.columns) + " |"
        lines = [f"# {self.title}", "", head, "|" + "---|" * len(self.columns)]
        for r in self.rows:
            cells = ["-" if r.get(k) is None else (f"{r[k]:.3f}" if isinstance(r[k], float) else str(r[k]))
                     for _, k in self.columns]
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"


def strategy_row(name: str, r: dict, thermal: dict | None = None) -> dict:
    """A table row of result ``r``; ``thermal``: the pure-thermal result the gains are taken against."""
    gain = None if thermal is None else gain_pct(r[CORRECTED], thermal[CORRECTED])
    gain_mean = None if thermal is None else gain_pct(r[CORRECTED_MEAN], thermal[CORRECTED_MEAN])
    return dict(strategy=name, fuel_l_per_100km=r[CORRECTED], fuel_l_per_100km_cycle_mean=r[CORRECTED_MEAN],
                fuel_l_per_100km_raw=r["fuel_l_per_100km"], engine_events_per_min=r["engine_events_per_min"],
                final_soc_pct=100 * r["final_soc_mean"], final_soc_min_pct=100 * r["final_soc_min"],
                soc_min_pct=100 * r["soc_min"], soc_max_pct=100 * r["soc_max"], gain_vs_thermal_pct=gain,
                gain_vs_thermal_pct_cycle_mean=gain_mean,
                short_dwell_share_pct=100 * r["short_dwell_share"], rule_counts=r.get("rule_counts", {}))


def main_table(key: str, title: str, named: list, thermal: dict, columns=MAIN_COLUMNS) -> Table:
    """Rows of ``(name, result)`` pairs, gains against ``thermal`` (Tables 3.1, 4.3-4.6)."""
    return Table(key, title, [strategy_row(name, r, thermal) for name, r in named], columns)


def kinds_table(named: list, thermal: dict) -> Table:
    """Table 3.1 by cycle kind: each strategy's gain over pure thermal on each kind of cycle."""
    columns = [("strategy", "strategy")]
    for kind in KINDS:
        columns += [(f"{kind}: cycles", f"{kind}_n"), (f"{kind}: gain % (total/total)", f"{kind}_gain"),
                    (f"{kind}: gain % (mean of cycles)", f"{kind}_gain_mean")]
    rows = []
    for name, r in named:
        row = dict(strategy=name)
        for kind in KINDS:
            k, b = r["by_kind"].get(kind), thermal["by_kind"].get(kind)
            if k and b:
                row.update({f"{kind}_n": k["n_cycles"], f"{kind}_gain": gain_pct(k[CORRECTED], b[CORRECTED]),
                            f"{kind}_gain_mean": gain_pct(k[CORRECTED_MEAN], b[CORRECTED_MEAN])})
        rows.append(row)
    return Table("3_1_kinds", "Table 3.1 by cycle kind: gain vs pure thermal (SOC-corrected)", rows, tuple(columns))


def pathway_table(named: list) -> Table:
    """Table 3.2: the pathway efficiencies of each strategy, per cent."""
    pct = lambda x: None if x is None else 100 * x  # noqa: E731
    rows = [dict(strategy=name, eta_direct_pct=pct(r.get("eta_direct")), eta_indirect_pct=pct(r.get("eta_indirect")),
                 z_direct_pct=pct(r.get("z_direct")), eta_powertrain_pct=pct(r.get("eta_powertrain")))
            for name, r in named]
    return Table("3_2", "Table 3.2: pathway efficiencies (%)", rows, PATHWAY_COLUMNS)


def dwell_table(key: str, title: str, strategy: str, by_value: dict, values) -> Table:
    """Tables 4.1, 4.2: events per minute and short dwell times at each of ``values`` (``by_value``:
    beta or psi -> result)."""
    rows = [dict(strategy=strategy, beta=v, engine_events_per_min=by_value[v]["engine_events_per_min"],
                 short_dwell_times=by_value[v]["short_dwell_times"],
                 short_dwell_share_pct=100 * by_value[v]["short_dwell_share"]) for v in values]
    return Table(key, title, rows, DWELL_COLUMNS)


def sweep_table(key: str, title: str, rows: list, settings=()) -> Table:
    """A calibration sweep (:func:`hevjax.sweep` rows, or any summaries): the ``settings``
    columns ((heading, key) pairs, e.g. ``(("alpha", "alpha"),)``) then :data:`SWEEP_COLUMNS`."""
    columns = tuple(settings) + SWEEP_COLUMNS
    setting = lambda v: f"{v:g}" if isinstance(v, float) else v  # noqa: E731 -- 5e-4, not 0.001
    return Table(key, title, [{**{k: setting(r[k]) for _, k in settings}, **{k: r[k] for _, k in SWEEP_COLUMNS}}
                              for r in rows], columns)


def write_tables(out_dir, tables: dict) -> None:
    """``table_<key>.json`` and ``table_<key>.md`` for each :class:`Table` of ``tables`` (key -> Table)."""
    for key, t in tables.items():
        write_json(os.path.join(out_dir, f"table_{key}.json"), t.to_json())
        write_atomic(os.path.join(out_dir, f"table_{key}.md"), t.to_markdown())
