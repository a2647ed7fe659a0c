"""Typed results: what the solvers and searches return, in the style of optimistix's ``Solution``.

Each is a frozen dataclass whose fields are the result's keys, defined once here: the CLI, the
study and the experiments read the same names. ``to_json()`` is the JSON form (strict: no NaN);
``result["key"]`` (and ``keys()``, ``items()``, ``get``) still reads a field, so that code written
against the dicts these functions used to return keeps working.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._io import strict_json


class Result:
    """Base of the typed results: fields in declaration order, ``to_json``, read access by key."""

    def to_json(self) -> dict:
        """The fields as strict JSON (arrays as lists, non-finite floats as ``None``)."""
        return strict_json({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})

    def keys(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self))

    def items(self):
        return tuple((k, getattr(self, k)) for k in self.keys())

    def get(self, key: str, default=None):
        return getattr(self, key) if key in self.keys() else default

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
