"""The forward simulator: ``lax.scan`` over time, ``vmap`` over cycles and sweeps.

Batching is decided here and only here:

* :func:`simulate` maps over the leading (cycle) axis of a
  :class:`~hevjax.CycleBatch`; the vehicle and the controller are shared
  (``in_axes=None``); ``initial_soc`` may be a scalar or one value per cycle.
* :func:`simulate_sweep` adds a leading sweep axis: every array leaf of the
  controller carries it (see :func:`stack_controllers`), and the result has
  shape ``(sweep, cycle)``. One call, one compilation for the whole sweep.
* :func:`simulate_initial_soc` sweeps the initial SOC instead (the runs the
  SOC-corrected fuel needs).

With more than one JAX device each of them shards its batch over the devices
(``devices=None``: all; see :mod:`hevjax._sharding`): the cycle axis, padded with
dummy cycles, or for a sweep with at least as many settings as devices the
sweep axis; the padding is dropped from the result. With one device they are
plain jitted calls.

Step tables (issue 17): what a controller evaluates at a step that depends on neither
the powertrain state nor its own (:meth:`~hevjax.AbstractController.step_table`: the
drive stage of its candidates) is evaluated for a block of steps at once, vectorised
over steps and candidates, then the loop over the block's steps reads it from
``demand.candidates``. Blocks hold about :data:`BLOCK_BYTES` of tables over the cycles
of a call; the tables depend on the cycle alone, so sweeps over settings or initial
SOCs evaluate them once. A controller that returns a :class:`~hevjax._control.Decision`
hands over the chosen control's step with it, and the simulator does not evaluate it
again. ``precompute=False`` turns both off (the behaviour before issue 17, for
benchmarks); the results agree to rounding.
"""

from __future__ import annotations

import dataclasses
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .strategies._control import AbstractController, Decision
from .cycles._cycles import CycleBatch
from ._packing import PackedBatch, gather_steps, pack_cycles
from .model._metrics import DWELL_BIN_EDGES_S, PATHWAY_KEYS, SHORT_DWELL_S, pathway_energies
from .model._params import VehicleParams
from ._programs import cached_program
from .model._powertrain import (Demand, PowertrainState, Status, StepResult, cycle_demand, mean_speed, step,
                                trace_miss_step)
from ._sharding import (
    leading_size,
    pad_cycles,
    pad_leading,
    padded_size,
    replicate,
    resolve_devices,
    shard_leading,
    sharding_mesh,
    unpad,
)


class Summary(eqx.Module):
    """Per-cycle totals (leading axes: sweep and/or cycle). Masked (padding) steps count for nothing."""

    fuel: Float[Array, "..."]  # kg
    distance: Float[Array, "..."]  # m
    duration: Float[Array, "..."]  # s
    soc_initial: Float[Array, "..."]
    soc_final: Float[Array, "..."]
    soc_min: Float[Array, "..."]
    soc_max: Float[Array, "..."]
    engine_events: Int[Array, "..."]  # engine state changes (the engine starts off)
    dwell_histogram: Int[Array, "... n_bins"]  # dwell times per bin of DWELL_BIN_EDGES_S
    short_dwells: Int[Array, "..."]  # dwell times below SHORT_DWELL_S
    engine_on_time: Float[Array, "..."]  # s
    unmet_steps: Int[Array, "..."]  # steps whose wheel demand was not met
    infeasible_steps: Int[Array, "..."]  # steps whose applied control had any Status bit
    saturated_steps: Int[Array, "..."]  # steps with engine torque saturated
    status: Int[Array, "..."]  # OR of every step's Status bits
    slip_energy: Float[Array, "..."]  # J dissipated in the slipping clutch
    unmet_energy: Float[Array, "..."]  # J of wheel demand not delivered (unmet torque x wheel speed x dt)
    unmet_distance: Float[Array, "..."]  # m behind the trace, summed over the unmet steps (trace_miss_step)
    unmet_delay: Float[Array, "..."]  # s behind the trace, summed over the unmet steps
    speed_deficit_max: Float[Array, "..."]  # m/s, the largest speed shortfall of a step
    pathway: dict  # PATHWAY_KEYS -> summed energies, J (see hevjax._metrics)
    rules: dict  # driveability-rule counters (name -> count), empty without rules (hevjax._driveability)

    @property
    def dwells(self):
        return self.dwell_histogram.sum(axis=-1)

    @property
    def events_per_minute(self):
        return self.engine_events / (self.duration / 60.0)


class Solution(eqx.Module):
    summary: Summary
    trajectory: StepResult | None  # per step (leading axes: cycle, step) when asked for
    mask: Bool[Array, "batch n_steps"]


def _table_bytes(params, controller, demand) -> int:
    """Bytes of the controller's :meth:`~hevjax.AbstractController.step_table` for one step (0: none)."""
    one = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype), demand)
    table = jax.eval_shape(lambda d: controller.step_table(params, d), one)
    return sum(a.size * a.dtype.itemsize for a in jax.tree_util.tree_leaves(table))


def _block_steps(n: int, table_bytes: int, lanes: int) -> int:
    """Steps per block of precomputed step tables: about :data:`BLOCK_BYTES` of tables over the ``lanes``
    cycles of a call (a block's tables stay in cache), between :data:`BLOCK_STEPS` and ``n``."""
    lo, hi = BLOCK_STEPS
    return int(min(n, max(lo, min(hi, BLOCK_BYTES // max(1, table_bytes * lanes)))))


BLOCK_BYTES = 2 * 2**20
BLOCK_STEPS = (4, 256)
# the float totals, then the pathway energies
_SUMS = ("fuel", "distance", "on_time", "slip", "unmet_energy", "unmet_distance", "unmet_delay")
_COUNTS = ("events", "short", "unmet", "infeasible", "saturated")  # the counts, then the dwell histogram


def _simulate_one(params, controller, speed, slope, n_steps, soc0, trajectory, precompute=True, lanes=1):
    demand = cycle_demand(params, speed, slope)
    n = speed.shape[0] - 1
    valid = jnp.arange(n) < n_steps
    summary, traj, _ = _scan_lane(params, controller, demand, valid, soc0, trajectory, precompute, lanes)
    summary = _summary(params, summary, n_steps)
    return summary, traj, valid


def _record_names(controller, cstate) -> tuple:
    return tuple(sorted(controller.rule_counts(cstate)))


def _scan_lane(params, controller, demand, valid, soc0, trajectory, precompute, lanes, packed=None):
    """The loop over one lane's steps: a cycle (``packed=None``), or cycles laid end to end
    (``packed``: per step ``first``, ``last``, ``slot``, ``soc0`` and, for one controller per
    cycle, ``controller``; and the static ``slots``; see :mod:`hevjax._packing`). Returns the
    totals (a dict; for ``packed`` a ``(slots, fields)`` record per cycle, see :func:`_record`),
    the trajectory and, for ``packed``, the names of the records' rule counters (else ``None``)."""
    n = valid.shape[0]
    zero = jnp.zeros_like(params.soc_initial)
    per_step = packed is not None and packed.get("controller") is not None
    one_ctrl = jax.tree_util.tree_map(lambda a: a[0], packed["controller"]) if per_step else controller
    edges = jnp.asarray(DWELL_BIN_EDGES_S[1:-1], zero.dtype)
    start = lambda soc, ctrl: _lane_start(params, soc, ctrl)  # noqa: E731

    if packed is None:
        carry0 = start(soc0, controller)
    else:
        state0, cstate0, acc0 = start(packed["soc0"][0], one_ctrl)
        names = _record_names(one_ctrl, cstate0)
        width = len(_record(acc0, state0, one_ctrl.rule_counts(cstate0), names))
        carry0 = (state0, cstate0, acc0, jnp.zeros((packed["slots"], width), zero.dtype))

    def body(carry, x):
        if packed is None:
            (state, cstate, acc), (d, ok, k) = carry, x
            ctrl = controller
        else:
            (state, cstate, acc, records), (d, ok, k, first, last, slot, soc_k, ctrl_k) = carry, x
            ctrl = ctrl_k if per_step else controller
            fresh = start(soc_k, ctrl) if per_step else (PowertrainState(soc=soc_k, engine_on=state0.engine_on),
                                                          cstate0, dict(acc0, soc_min=soc_k, soc_max=soc_k))
            state, cstate, acc = jax.tree_util.tree_map(lambda a, b: jnp.where(first, a, b), fresh,
                                                        (state, cstate, acc))
        control, cstate_new = ctrl.step(params, state, cstate, d)
        # a Decision carries its step, evaluated while the controller chose it (hevjax._control.Decision)
        r = control.result if precompute and isinstance(control, Decision) else step(params, state, control, d)
        new = PowertrainState(soc=r.soc, engine_on=r.engine_on)
        keep = lambda a, b: jnp.where(ok, a, b)  # noqa: E731
        state_next = jax.tree_util.tree_map(keep, new, state)
        cstate_next = jax.tree_util.tree_map(keep, cstate_new, cstate)
        acc = _accumulate(params, acc, state, state_next, r, d, ok, k, edges)
        out = r if trajectory else None
        if packed is None:
            return (state_next, cstate_next, acc), out
        rec = _record(acc, state_next, ctrl.rule_counts(cstate_next), names)
        # a select, not a scatter (a vmapped ``.at[slot].set``): XLA:CPU emits a loop without scatters
        # as one function (hevjax._runtime)
        write = (jnp.arange(records.shape[0]) == slot) & last & ok
        records = jnp.where(write[:, None], rec[None, :], records)
        return (state_next, cstate_next, acc, records), out

    k_all = jnp.arange(n, dtype=jnp.int32)
    extra_xs = () if packed is None else (packed["first"], packed["last"], packed["slot"], packed["soc0"],
                                          packed["controller"] if per_step else None)
    table_bytes = _table_bytes(params, one_ctrl, demand) if precompute else 0
    if table_bytes == 0:  # nothing precomputed: each step builds what it needs
        carry, traj = jax.lax.scan(body, carry0, (demand, valid, k_all) + extra_xs)
    else:
        # blocks of steps: the step tables of a block at once (vectorised over steps and candidates),
        # then the loop over the block's steps reads them (they cross the inner loop's boundary, so
        # they are evaluated once; see hevjax.battery_stage)
        tables = ((lambda d, rest: jax.vmap(lambda c, dd: c.step_table(params, dd))(rest[-1], d)) if per_step else
                  (lambda d, rest: jax.vmap(controller.step_table, in_axes=(None, 0))(params, d)))
        carry, traj = _scan_blocks(body, carry0, demand, valid, extra_xs, tables,
                                   _block_steps(n, table_bytes, lanes))
    if packed is not None:
        return carry[3], traj, names
    state, cstate, acc = carry
    totals = dict(acc, soc_initial=jnp.asarray(soc0, zero.dtype), soc_final=state.soc,
                  rules=controller.rule_counts(cstate))
    return totals, traj, None


def _lane_start(params, soc, ctrl):
    """The state, the controller state and the running totals at a cycle's start, packed so that a
    step updates each kind in one operation (bit for bit the sums of before): floats added, counts
    added, the SOC range, the OR of the Status bits."""
    dtype = params.soc_initial.dtype
    zero_i = jnp.zeros((), jnp.int32)
    soc = jnp.asarray(soc, dtype)
    acc = dict(sums=jnp.zeros(len(_SUMS) + len(PATHWAY_KEYS), dtype),
               counts=jnp.zeros(len(_COUNTS) + len(DWELL_BIN_EDGES_S) - 1, jnp.int32), soc_min=soc, soc_max=soc,
               deficit_max=jnp.zeros((), dtype), last_event=zero_i - 1, status=zero_i)
    return PowertrainState(soc=soc, engine_on=jnp.zeros((), bool)), ctrl.init(params), acc


def _accumulate(params, acc: dict, state, state_next, r: StepResult, d: Demand, ok, k, edges) -> dict:
    """The running totals of :func:`_scan_lane` after step ``k`` (``ok``: a step of the cycle) with
    result ``r`` from ``state`` to ``state_next``: floats added, counts added, the SOC range, the OR of
    the Status bits (bit for bit the sums of before)."""
    dt = params.time_step
    n_bins = len(DWELL_BIN_EDGES_S) - 1
    oki = ok.astype(jnp.int32)
    event = ok & (r.engine_on != state.engine_on)
    dwell_s = (k - acc["last_event"]).astype(params.soc_initial.dtype) * dt
    counted = event & (acc["last_event"] >= 0)
    energies = pathway_energies(params, d, r)
    miss = trace_miss_step(params, d, r)
    step_sums = jnp.stack([r.fuel, mean_speed(params, d) * dt, jnp.where(r.engine_on, dt, 0.0),
                           r.slip_power * dt, miss["energy"], miss["distance"], miss["delay"]]
                          + [energies[key] for key in PATHWAY_KEYS])
    dwell_bin = jnp.sum(dwell_s >= edges)  # = hevjax._metrics.dwell_bin, without a loop
    step_counts = jnp.concatenate([
        jnp.stack([event.astype(jnp.int32), (counted & (dwell_s < SHORT_DWELL_S)).astype(jnp.int32),
                   oki * ((r.status & Status.DEMAND_UNMET) != 0), oki * (r.status != 0),
                   oki * r.engine_saturated]),
        counted.astype(jnp.int32) * (jnp.arange(n_bins) == dwell_bin)])
    return dict(sums=acc["sums"] + jnp.where(ok, step_sums, 0.0), counts=acc["counts"] + step_counts,
                soc_min=jnp.minimum(acc["soc_min"], state_next.soc),
                soc_max=jnp.maximum(acc["soc_max"], state_next.soc),
                deficit_max=jnp.maximum(acc["deficit_max"], jnp.where(ok, miss["speed"], 0.0)),
                last_event=jnp.where(event, k, acc["last_event"]),
                status=acc["status"] | jnp.where(ok, r.status, 0))


def _scan_blocks(body, carry0, demand: Demand, valid, extra_xs, tables, steps: int):
    """``lax.scan(body)`` over the steps in blocks of about ``steps``: ``tables(d, rest)`` gives a block's
    step tables at once (handed to ``body`` in ``demand.candidates``). Padding steps are masked."""
    n = valid.shape[0]
    n_blocks = -(-n // steps)
    steps = -(-n // n_blocks)  # the same number of blocks, the least padding
    extra = n_blocks * steps - n

    def blocked(a):
        a = jnp.concatenate([a, jnp.repeat(a[-1:], extra, axis=0)]) if extra else a
        return a.reshape((n_blocks, steps) + a.shape[1:])

    # padding: masked steps (k >= n), which record nothing
    padded_k = jnp.arange(n_blocks * steps, dtype=jnp.int32)
    valid_b = jnp.concatenate([valid, jnp.zeros(extra, bool)]) if extra else valid

    def outer(carry, x):
        d, k, ok, rest = x
        d = dataclasses.replace(d, candidates=tables(d, rest))  # every other field as it came
        return jax.lax.scan(body, carry, (d, ok, k) + rest)

    xs = (jax.tree_util.tree_map(blocked, demand), padded_k.reshape(n_blocks, steps),
          valid_b.reshape(n_blocks, steps), jax.tree_util.tree_map(blocked, extra_xs))
    carry, traj = jax.lax.scan(outer, carry0, xs)
    return carry, jax.tree_util.tree_map(lambda a: a.reshape((n_blocks * steps,) + a.shape[2:])[:n], traj)


def _record(acc, state, rules: dict, names) -> jax.Array:
    """A cycle's totals as one vector (counts exact in floating point): sums, counts, SOC min, max,
    final, the Status bits, the rule counters (in the order of ``names``)."""
    dtype = acc["sums"].dtype
    scalars = [acc["soc_min"], acc["soc_max"], state.soc, acc["status"].astype(dtype), acc["deficit_max"]]
    return jnp.concatenate([acc["sums"], acc["counts"].astype(dtype), jnp.stack(scalars).astype(dtype),
                            jnp.stack([rules[k] for k in names]).astype(dtype) if names else jnp.zeros(0, dtype)])


def _unrecord(rec, names) -> dict:
    """:func:`_record`'s vectors (leading axes kept) back to the totals of :func:`_scan_lane`."""
    s, c = len(_SUMS) + len(PATHWAY_KEYS), len(_COUNTS) + len(DWELL_BIN_EDGES_S) - 1
    i = jnp.int32
    return dict(sums=rec[..., :s], counts=rec[..., s:s + c].astype(i), soc_min=rec[..., s + c],
                soc_max=rec[..., s + c + 1], soc_final=rec[..., s + c + 2], status=rec[..., s + c + 3].astype(i),
                deficit_max=rec[..., s + c + 4],
                rules={k: rec[..., s + c + 5 + j].astype(i) for j, k in enumerate(names)})


def _summary(params, totals: dict, n_steps) -> Summary:
    sums = dict(zip(_SUMS + PATHWAY_KEYS, jnp.moveaxis(totals["sums"], -1, 0)))
    counts = totals["counts"]
    c = dict(zip(_COUNTS, jnp.moveaxis(counts[..., :len(_COUNTS)], -1, 0)))
    return Summary(fuel=sums["fuel"], distance=sums["distance"], duration=n_steps * params.time_step,
                   soc_initial=totals["soc_initial"], soc_final=totals["soc_final"], soc_min=totals["soc_min"],
                   soc_max=totals["soc_max"], engine_events=c["events"], dwell_histogram=counts[..., len(_COUNTS):],
                   short_dwells=c["short"], engine_on_time=sums["on_time"], unmet_steps=c["unmet"],
                   infeasible_steps=c["infeasible"], saturated_steps=c["saturated"], status=totals["status"],
                   slip_energy=sums["slip"], unmet_energy=sums["unmet_energy"],
                   unmet_distance=sums["unmet_distance"], unmet_delay=sums["unmet_delay"],
                   speed_deficit_max=totals["deficit_max"],
                   pathway={key: sums[key] for key in PATHWAY_KEYS}, rules=totals["rules"])


def _run_packed(params, controller, cycles: PackedBatch, trajectory, soc0, per_cycle, precompute):
    if trajectory:
        raise ValueError("trajectory = True with a PackedBatch; allowed: summaries only (use a CycleBatch "
                         "for trajectories)")
    demand = jax.vmap(cycle_demand, in_axes=(None, 0, 0))(params, cycles.speed, cycles.slope)
    lane_demand = gather_steps(demand, cycles)
    c = jnp.maximum(cycles.cycle, 0)
    valid = cycles.cycle >= 0
    first = valid & (cycles.step == 0)
    last = valid & (cycles.step == cycles.n_steps[c] - 1)
    per_step = jax.tree_util.tree_map(lambda a: a[c], controller) if per_cycle else None
    lanes = cycles.cycle.shape[0]

    names = []  # the records' rule counters, known once the lane is traced

    def lane(d, ok, f, la, sl, s0, ctrl):
        packed = dict(first=f, last=la, slot=sl, soc0=s0, controller=ctrl, slots=cycles.slots)
        records, _, lane_names = _scan_lane(params, controller, d, ok, None, False, precompute, lanes, packed)
        names[:] = lane_names
        return records

    records = jax.vmap(lane)(lane_demand, valid, first, last, cycles.slot, soc0[c], per_step)
    totals = _unrecord(records[cycles.lane, cycles.slot_of], tuple(names))
    totals["soc_initial"] = soc0
    return Solution(summary=_summary(params, totals, cycles.n_steps), trajectory=None, mask=valid)


def _run(params, controller, cycles, trajectory, initial_soc, per_cycle=False, precompute=True):
    params = controller.prepare(params)
    soc0 = params.soc_initial if initial_soc is None else initial_soc
    soc0 = jnp.broadcast_to(jnp.asarray(soc0, params.soc_initial.dtype), cycles.n_steps.shape)
    if isinstance(cycles, PackedBatch):
        return _run_packed(params, controller, cycles, trajectory, soc0, per_cycle, precompute)
    one = lambda *a: _simulate_one(*a, trajectory, precompute, cycles.n_steps.shape[0])  # noqa: E731
    summary, traj, mask = jax.vmap(one, in_axes=(None, 0 if per_cycle else None, 0, 0, 0, 0))(
        params, controller, cycles.speed, cycles.slope, cycles.n_steps, soc0)
    return Solution(summary=summary, trajectory=traj, mask=mask)


@cached_program
def _simulate(params, controller, cycles, trajectory=False, initial_soc=None, precompute=True):
    return _run(params, controller, cycles, trajectory, initial_soc, precompute=precompute)


@cached_program
def _simulate_per_cycle(params, controllers, cycles, trajectory=False, initial_soc=None, precompute=True):
    return _run(params, controllers, cycles, trajectory, initial_soc, per_cycle=True, precompute=precompute)


@cached_program
def _simulate_sweep(params, controllers, cycles, initial_soc=None, precompute=True):
    return jax.vmap(lambda c: _run(params, c, cycles, False, initial_soc, precompute=precompute))(controllers)


@cached_program
def _simulate_initial_soc(params, controller, cycles, initial_socs, per_cycle=False, precompute=True):
    return jax.vmap(lambda s: _run(params, controller, cycles, False, s, per_cycle, precompute))(
        jnp.asarray(initial_socs))


def _on_cycle_axis(mesh, cycles, controller, per_cycle, initial_soc):
    """Pad and place a call's inputs for sharding over the cycle axis: ``(n, cycles, controller, soc)``."""
    n = cycles.n_steps.shape[0]
    size = padded_size(n, mesh.size)
    cycles = shard_leading(pad_cycles(cycles, size), mesh)
    controller = shard_leading(pad_leading(controller, size), mesh) if per_cycle else replicate(controller, mesh)
    if initial_soc is not None and np.ndim(initial_soc) >= 1:  # one initial SOC per cycle
        initial_soc = shard_leading(pad_leading(jnp.asarray(initial_soc), size), mesh)
    else:
        initial_soc = replicate(initial_soc, mesh)
    return n, cycles, controller, initial_soc


def _mesh(devices, cycles, *trees):
    """:func:`hevjax._sharding.sharding_mesh`; a :class:`~hevjax.PackedBatch` runs unsharded (its lanes
    are not split over devices: :func:`simulate_cycles` uses length buckets with several devices)."""
    if isinstance(cycles, PackedBatch):
        return None
    return sharding_mesh(devices, *trees, cycles)


def _check_initial_soc(params, initial_soc) -> None:
    """``ValueError`` for a (concrete) initial SOC outside the SOC window: the step keeps the SOC in
    the window from any state inside it, and only from there."""
    values = [initial_soc, params.soc_initial, params.battery.soc_min, params.battery.soc_max]
    if any(isinstance(v, jax.core.Tracer) for v in values):
        return
    soc = np.asarray(params.soc_initial if initial_soc is None else initial_soc, float)
    lo, hi = float(params.battery.soc_min), float(params.battery.soc_max)
    bad = ~((soc >= lo - 1e-12) & (soc <= hi + 1e-12))
    if np.any(bad):
        raise ValueError(f"initial SOC {np.atleast_1d(soc)[np.atleast_1d(bad)][:5].tolist()}; allowed: within the SOC "
                         f"window [{lo:g}, {hi:g}] (battery soc_min, soc_max), finite")


def simulate(params: VehicleParams, controller: AbstractController, cycles: CycleBatch,
             trajectory: bool = False, initial_soc=None, *, devices=None, precompute: bool = True) -> Solution:
    """Run ``controller`` on every cycle of ``cycles``; one compilation per shape.

    ``trajectory`` (static) also returns every step's :class:`StepResult`, shape
    ``(batch, n_steps)``; by default only the :class:`Summary` is kept.
    ``initial_soc``: scalar or ``(batch,)``; default ``params.soc_initial``.
    ``devices``: the devices to shard the cycle axis over (``None``: all of ``jax.devices()``;
    ``1``: none; see :func:`hevjax._sharding.resolve_devices`). With several devices the batch
    is padded with dummy cycles to a multiple of their count and the padding is dropped from
    the result; with one device the call is a plain jitted call.
    ``precompute`` (static): evaluate the controller's step tables
    (:meth:`~hevjax.AbstractController.step_table`: the drive stage of its candidates) for blocks
    of steps before the loop over time (the default), or, with ``False``, inside the loop, one
    step at a time, as before they existed: the same results, for benchmarks.
    """
    _check_initial_soc(params, initial_soc)
    mesh = _mesh(devices, cycles, params, controller, initial_soc)
    if mesh is None:
        return _simulate(params, controller, cycles, trajectory, initial_soc, precompute)
    n, cycles, controller, initial_soc = _on_cycle_axis(mesh, cycles, controller, False, initial_soc)
    return unpad(_simulate(replicate(params, mesh), controller, cycles, trajectory, initial_soc, precompute), n,
                 axis=0)


def simulate_per_cycle(params: VehicleParams, controllers: AbstractController, cycles: CycleBatch,
                       trajectory: bool = False, initial_soc=None, *, devices=None,
                       precompute: bool = True) -> Solution:
    """Like :func:`simulate`, with one controller per cycle: every array leaf of ``controllers``
    carries the cycle axis (a co-state per cycle, a replayed control sequence per cycle).
    ``devices``, ``precompute``: as :func:`simulate` (padding repeats the last cycle's controller)."""
    _check_initial_soc(params, initial_soc)
    mesh = _mesh(devices, cycles, params, controllers, initial_soc)
    if mesh is None:
        return _simulate_per_cycle(params, controllers, cycles, trajectory, initial_soc, precompute)
    n, cycles, controllers, initial_soc = _on_cycle_axis(mesh, cycles, controllers, True, initial_soc)
    sol = _simulate_per_cycle(replicate(params, mesh), controllers, cycles, trajectory, initial_soc, precompute)
    return unpad(sol, n, axis=0)


def simulate_sweep(params: VehicleParams, controllers: AbstractController, cycles: CycleBatch,
                   initial_soc=None, *, devices=None, precompute: bool = True) -> Solution:
    """Run a batch of controllers (every array leaf with a leading sweep axis) on every cycle.

    Summary leaves get shape ``(sweep, batch)``. Build the batch with :func:`stack_controllers`.
    ``devices``: as :func:`simulate`; with at least as many settings as devices the sweep axis
    is sharded (padded by repeating the last setting), otherwise the cycle axis.
    ``precompute``: as :func:`simulate` (the step tables do not depend on the settings' arrays and
    are not batched over them).
    """
    _check_initial_soc(params, initial_soc)
    mesh = _mesh(devices, cycles, params, controllers, initial_soc)
    if mesh is None:
        return _simulate_sweep(params, controllers, cycles, initial_soc, precompute)
    m = leading_size(controllers)
    if m >= mesh.size:
        size = padded_size(m, mesh.size)
        sol = _simulate_sweep(replicate(params, mesh), shard_leading(pad_leading(controllers, size), mesh),
                              replicate(cycles, mesh), replicate(initial_soc, mesh), precompute)
        return unpad(sol, m, axis=0)
    n, cycles, controllers, initial_soc = _on_cycle_axis(mesh, cycles, controllers, False, initial_soc)
    return unpad(_simulate_sweep(replicate(params, mesh), controllers, cycles, initial_soc, precompute), n, axis=1)


def simulate_initial_soc(params: VehicleParams, controller: AbstractController, cycles: CycleBatch,
                         initial_socs, per_cycle: bool = False, *, devices=None,
                         precompute: bool = True) -> Solution:
    """Run ``controller`` from each initial SOC of ``initial_socs`` (shape ``(runs,)``); summaries ``(runs, batch)``.

    ``per_cycle`` (static): the controller carries one set of parameters per cycle (leading axis).
    ``devices``: as :func:`simulate` (the cycle axis is sharded). ``precompute``: as :func:`simulate`
    (the step tables do not depend on the SOC and are evaluated once for every run)."""
    _check_initial_soc(params, initial_socs)
    mesh = _mesh(devices, cycles, params, controller, initial_socs)
    if mesh is None:
        return _simulate_initial_soc(params, controller, cycles, initial_socs, per_cycle, precompute)
    n, cycles, controller, _ = _on_cycle_axis(mesh, cycles, controller, per_cycle, None)
    sol = _simulate_initial_soc(replicate(params, mesh), controller, cycles, replicate(initial_socs, mesh), per_cycle,
                                precompute)
    return unpad(sol, n, axis=1)


def stack_controllers(controllers: list) -> AbstractController:
    """One controller whose array leaves stack those of ``controllers`` (same class and structure)."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *controllers)


def fuel_l_per_100km(params: VehicleParams, fuel_kg, distance_m):
    """Fuel consumption in l/100 km from fuel mass (kg) and distance (m)."""
    litres = fuel_kg / params.fuel_density * 1e3
    return litres / (distance_m / 1e5)


def to_numpy(summary: Summary) -> dict:
    """Summary leaves as NumPy arrays (host side), ``pathway`` as a dict."""
    out = {k: np.asarray(v) for k, v in vars(summary).items() if k not in ("pathway", "rules")}
    out["pathway"] = {k: np.asarray(v) for k, v in summary.pathway.items()}
    out["rules"] = {k: np.asarray(v) for k, v in summary.rules.items()}
    return out


def length_buckets(cycles: list, bucket_steps: int = 600) -> list[tuple[np.ndarray, CycleBatch]]:
    """Group ``cycles`` by length: each group padded to the next multiple of ``bucket_steps`` steps.

    Returns ``[(indices into cycles, CycleBatch), ...]``. Fewer padded steps than one
    common batch, at the price of one compilation per bucket length (lengths are
    multiples of ``bucket_steps``, so they recur across cycle sets).
    """
    from .cycles._cycles import batch_cycles

    if bucket_steps < 1:
        raise ValueError(f"bucket_steps = {bucket_steps}; allowed: >= 1")
    sizes = np.array([c.n_steps for c in cycles])
    padded = -(-sizes // bucket_steps) * bucket_steps
    out = []
    for length in np.unique(padded):
        idx = np.flatnonzero(padded == length)
        out.append((idx, batch_cycles([cycles[i] for i in idx], length=int(length) + 1)))
    return out


def bucket_threads(n_buckets: int, threads: int | None = None) -> int:
    """Threads over which :func:`map_buckets` runs ``n_buckets`` calls: ``threads`` when given (>= 1),
    else one per CPU core (at most one per bucket), and 1 with several JAX devices (the runners
    shard a call over them instead)."""
    if threads is not None:
        if int(threads) < 1:
            raise ValueError(f"threads = {threads}; allowed: an integer >= 1 (or None: one per CPU core)")
        return max(1, min(int(threads), n_buckets))
    if jax.device_count() > 1:
        return 1
    return max(1, min(os.cpu_count() or 1, n_buckets))


def map_buckets(fn, buckets: list, threads: int | None = None) -> list:
    """``[fn(idx, batch) for idx, batch in buckets]``, each call's arrays ready, the calls spread
    over :func:`bucket_threads` threads, the largest bucket (cycles x steps) first.

    A JAX program runs on the thread that calls it, so calls from one thread run one after the
    other; from several threads, the buckets' programs (and their compilations) run side by side
    on the CPU's cores. Every bucket is computed by the same program either way: the results do
    not depend on ``threads``."""
    n = bucket_threads(len(buckets), threads)
    if n == 1:
        return [jax.block_until_ready(fn(idx, batch)) for idx, batch in buckets]
    from concurrent.futures import ThreadPoolExecutor

    cost = [batch.speed.shape[0] * batch.speed.shape[1] for _, batch in buckets]
    order = sorted(range(len(buckets)), key=lambda i: -cost[i])
    with ThreadPoolExecutor(max_workers=n, thread_name_prefix="hevjax-bucket") as pool:
        futures = {i: pool.submit(lambda b: jax.block_until_ready(fn(*b)), buckets[i]) for i in order}
        return [futures[i].result() for i in range(len(buckets))]


def simulate_cycles(params: VehicleParams, controller: AbstractController, cycles: list, *,
                    bucket_steps: int = 600, runner=None, per_cycle: bool = False, devices=None,
                    threads: int | None = None, pack: bool | None = None, **kwargs) -> Summary:
    """:func:`simulate` (or ``runner``, e.g. :func:`simulate_initial_soc`) over a list of cycles in
    length buckets; the summaries are put back in the order of ``cycles`` (cycle axis last).

    ``per_cycle``: the controller's array leaves carry the cycle axis (in the order of ``cycles``);
    each bucket gets its slice. ``devices``: passed on to the runner when given (the runners of
    this module shard over all devices by default; see :func:`simulate`). ``threads``: the
    buckets run side by side on this many threads (default: one per CPU core; see
    :func:`map_buckets`; the results do not depend on it). The cycles must be sampled at the
    vehicle's time step (:func:`hevjax.check_time_step`).

    ``pack``: lay the cycles end to end in lanes (:func:`hevjax.pack_cycles`: one program, one
    part per thread, a few per cent of padding) instead of length buckets of ``bucket_steps``.
    Default (``None``): packed with one JAX device and this module's runners, else buckets. The
    summaries are the same either way (each cycle is computed by the same operations)."""
    from .cycles._cycles import check_time_step

    check_time_step(cycles, params)
    if devices is not None:
        kwargs["devices"] = devices
    if runner is None:
        runner = simulate_per_cycle if per_cycle else simulate
    elif per_cycle:
        kwargs["per_cycle"] = True

    if pack is None:
        pack = runner in _PACKABLE and len(resolve_devices(devices)) == 1
    if pack and runner not in _PACKABLE:
        raise ValueError(f"pack = True with runner {getattr(runner, '__name__', runner)!r}; allowed: one of "
                         f"{sorted(f.__name__ for f in _PACKABLE)} (or pack = False: length buckets)")

    def run(idx, batch):
        n = batch.n_steps.shape[0]  # a packed part may hold unused padding cycles after its own
        full = np.concatenate([idx, np.full(n - len(idx), idx[0])]) if n > len(idx) else idx
        # host-side slicing and merging (NumPy): no small programs to compile in a new process
        ctrl = (jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[full]), controller) if per_cycle
                else controller)
        summary = jax.tree_util.tree_map(np.asarray, runner(params, ctrl, batch, **kwargs).summary)
        lead = summary.fuel.ndim - 1
        return jax.tree_util.tree_map(lambda a: np.take(a, np.arange(len(idx)), axis=lead)
                                      if a.ndim > lead and a.shape[lead] == n else a, summary)

    if pack:
        buckets = pack_cycles(cycles, parts=bucket_threads(len(cycles), threads))
    else:
        buckets = length_buckets(cycles, bucket_steps)
    parts = map_buckets(run, buckets, threads)
    order = [idx for idx, _ in buckets]
    inverse = np.argsort(np.concatenate(order))
    lead = parts[0].fuel.ndim - 1  # sweep axes before the cycle axis

    def merge(*leaves):
        if leaves[0].ndim > lead and leaves[0].shape[lead] == len(order[0]):
            return jnp.asarray(np.take(np.concatenate(leaves, axis=lead), inverse, axis=lead))
        return jnp.asarray(leaves[0])

    return jax.tree_util.tree_map(merge, *parts)


_PACKABLE = (simulate, simulate_per_cycle, simulate_sweep, simulate_initial_soc)
