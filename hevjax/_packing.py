"""Cycles packed end to end into lanes: one program for a list of cycles, little padding.

A :class:`CycleBatch` pads every cycle to the longest; length buckets
(:func:`hevjax.length_buckets`) pad each to a multiple of ``bucket_steps`` and compile one
program per bucket length. :func:`pack_cycles` instead lays the cycles one after the other in
*lanes* of ``lane_steps`` steps (first fit, longest first): the simulator scans each lane once,
starting every cycle from its own initial state (the powertrain, the controller and the totals
reset at the cycle's first step) and recording its totals at its last step. Each cycle is
computed by the same operations as in a :class:`CycleBatch`, so its summary is the same;
the steps computed are those of the cycles plus the lanes' unused tails (a few per cent on
random100, against about 29 % for 600-step buckets).

``parts`` splits the lanes into groups of equal shape (the same program), for
:func:`hevjax.map_buckets` to run side by side on the CPU's cores.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

LANE_QUANTUM = 100  # lane lengths are multiples of this many steps (shapes recur across cycle sets)
CYCLE_QUANTUM = 4  # the cycle axis (per part) is a multiple of this many cycles, for the same reason


class PackedBatch(eqx.Module):
    """Cycles laid end to end in lanes (see the module docstring).

    Per cycle (leading axis ``cycle``, padded with unused copies to a common count across
    parts): ``speed``/``slope`` samples as in :class:`~hevjax.CycleBatch` and ``n_steps``.
    Per lane step (``lanes x lane_steps``): ``cycle`` (its cycle, -1 in a lane's unused tail),
    ``step`` (the step of that cycle) and ``slot`` (the cycle's place in its lane). Per cycle:
    ``lane``/``slot_of`` (where its totals are recorded). ``slots`` (static): cycles per lane, at most.
    The cycle count is a multiple of ``CYCLE_QUANTUM`` and ``n_samples`` is ``lane_steps + 1``, so
    that cycle sets of one lane layout share one program.
    """

    speed: Float[Array, "cycle n_samples"]
    slope: Float[Array, "cycle n_samples"]
    n_steps: Int[Array, " cycle"]
    cycle: Int[Array, "lanes lane_steps"]
    step: Int[Array, "lanes lane_steps"]
    slot: Int[Array, "lanes lane_steps"]
    lane: Int[Array, " cycle"]
    slot_of: Int[Array, " cycle"]
    slots: int = eqx.field(static=True)


def lane_layout(n_steps, lane_steps: int | None = None, quantum: int = LANE_QUANTUM) -> list[list[int]]:
    """First-fit-decreasing packing of cycles of ``n_steps`` steps into lanes of ``lane_steps``
    (default: the longest cycle, rounded up to a multiple of ``quantum``). Returns the cycles
    (indices) of each lane, in lane order."""
    n = np.asarray(n_steps, int)
    length = _lane_length(n, lane_steps, quantum)
    free = np.zeros(0, int)
    lanes: list[list[int]] = []
    for i in np.argsort(-n, kind="stable"):
        fits = np.flatnonzero(free >= n[i])
        if fits.size:
            j = int(fits[0])
        else:
            j = len(lanes)
            lanes.append([])
            free = np.append(free, length)
        lanes[j].append(int(i))
        free[j] -= n[i]
    return lanes


def _lane_length(n: np.ndarray, lane_steps: int | None, quantum: int) -> int:
    """The lanes' length in steps (see :func:`lane_layout`), the cycles' lengths ``n`` checked."""
    if n.size == 0:
        raise ValueError("pack_cycles: no cycles; allowed: at least one")
    if np.any(n < 1):
        raise ValueError(f"pack_cycles: a cycle of {int(n.min())} steps; allowed: at least 1 step")
    length = int(-(-int(n.max()) // quantum) * quantum) if lane_steps is None else int(lane_steps)
    if length < n.max():
        raise ValueError(f"pack_cycles: lane_steps = {length}; allowed: >= the longest cycle ({int(n.max())} steps)")
    return length


def pack_cycles(cycles: list, *, lane_steps: int | None = None, parts: int = 1,
                quantum: int = LANE_QUANTUM) -> list[tuple[np.ndarray, PackedBatch]]:
    """``cycles`` (host :class:`~hevjax.Cycle` list, one time step) packed into lanes of
    ``lane_steps`` steps (see :func:`lane_layout`), split into ``parts`` groups of lanes of one
    shape. Returns ``[(indices into cycles, PackedBatch), ...]`` like
    :func:`hevjax.length_buckets`; a part's summaries hold its cycles first, in the order of its
    indices, then unused padding cycles."""
    from .cycles._cycles import batch_cycles

    if int(parts) < 1:
        raise ValueError(f"pack_cycles: parts = {parts}; allowed: an integer >= 1")
    n = np.array([c.n_steps for c in cycles])
    lanes = lane_layout(n, lane_steps, quantum)
    length = _lane_length(n, lane_steps, quantum)
    parts = max(1, min(int(parts), len(lanes)))
    groups = [lanes[p::parts] for p in range(parts)]  # round robin: the parts' loads stay close
    per_part = max(len(g) for g in groups)
    n_cycles = max(sum(len(lane) for lane in g) for g in groups)
    n_cycles = -(-n_cycles // CYCLE_QUANTUM) * CYCLE_QUANTUM
    slots = max(len(lane) for lane in lanes)
    samples = length + 1  # every lane length has one sample count (the samples after a cycle's end repeat its last)
    out = []
    for g in groups:
        idx = np.array([i for lane in g for i in lane], int)
        local = {int(i): j for j, i in enumerate(idx)}
        cyc = np.full((per_part, length), -1, np.int32)
        stp = np.zeros((per_part, length), np.int32)
        slt = np.zeros((per_part, length), np.int32)
        lane_of = np.zeros(n_cycles, np.int32)
        slot_of = np.zeros(n_cycles, np.int32)
        for li, lane in enumerate(g):
            at = 0
            for s, i in enumerate(lane):
                k = int(n[i])
                cyc[li, at:at + k] = local[i]
                stp[li, at:at + k] = np.arange(k)
                slt[li, at:at + k] = s
                lane_of[local[i]], slot_of[local[i]] = li, s
                at += k
        members = [cycles[i] for i in idx] + [cycles[int(idx[0])]] * (n_cycles - len(idx))
        if len(members) > len(idx):  # unused padding cycles: recorded nowhere, in an unused slot of lane 0
            lane_of[len(idx):], slot_of[len(idx):] = 0, slots
        b = batch_cycles(members, length=samples)
        out.append((idx, PackedBatch(speed=b.speed, slope=b.slope, n_steps=b.n_steps, cycle=jnp.asarray(cyc),
                                     step=jnp.asarray(stp), slot=jnp.asarray(slt), lane=jnp.asarray(lane_of),
                                     slot_of=jnp.asarray(slot_of), slots=slots + 1)))
    return out


def packed_steps(parts: list) -> int:
    """Lane steps computed for ``pack_cycles``'s parts (used and unused)."""
    return sum(int(np.prod(b.cycle.shape)) for _, b in parts)


def gather_steps(tree, packed: PackedBatch):
    """Per-cycle-step arrays (leading axes ``cycle, step``) at each lane step: leading ``lanes, lane_steps``
    (an unused step takes cycle 0's step 0)."""
    c = jnp.maximum(packed.cycle, 0)
    return jax.tree_util.tree_map(lambda a: a[c, packed.step], tree)
