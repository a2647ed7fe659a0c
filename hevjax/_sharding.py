"""Sweeps and batches across devices: a 1-D device mesh, padding and placement of a leading axis.

The simulators (:mod:`hevjax._simulate`) are jitted functions of batched arrays;
placing their batched inputs with a :class:`~jax.sharding.NamedSharding` over a
1-D mesh lets ``jit`` partition the whole program along that axis (GSPMD): every
device scans its own cycles (or sweep settings), nothing else changes. This
module holds the pieces:

* :func:`resolve_devices` / :func:`device_mesh`: which devices, as a 1-D mesh;
* :func:`padded_size`, :func:`pad_leading`, :func:`pad_cycles`: a leading axis
  padded to a multiple of the device count (dummy cycles with ``n_steps = 0``,
  repeated sweep settings);
* :func:`shard_leading`, :func:`replicate`: placement of a pytree's array leaves;
* :func:`unpad`: the padding removed from results, on the host;
* :func:`per_shard`: a function run on every device's shard (``shard_map``), for
  what is a reduction over the batch (the gradient calibration's sum over cycles).

No sharded program holds a cross-device collective (all-gather, all-reduce,
collective-permute): every cycle and setting is independent, the padding is cut
on the host and reductions over the batch are summed on the host from per-device
partial results. XLA:CPU aborts a process whose collective waits longer than its
terminate timeout (40 s) for a starved device thread, so a collective would make
a long sweep on a busy machine fail; ``tests/test_sharding.py`` checks the
compiled programs (docs/performance.md, "No collective in a sharded program").

With one device nothing is padded or placed: the callers run exactly as without
this module (same arrays, same compilations).
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .cycles._cycles import CycleBatch

BATCH_AXIS = "batch"  # the name of the mesh axis the simulators shard over


def resolve_devices(devices=None) -> list:
    """The devices to shard over.

    ``devices``: ``None`` — all of ``jax.devices()``; an int ``n`` — the first ``n``
    of them (``1``: no sharding); a sequence of :class:`jax.Device`.
    Returns a non-empty list.
    """
    if devices is None:
        return list(jax.devices())
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        available = jax.devices()
        if not 1 <= int(devices) <= len(available):
            raise ValueError(f"devices = {devices}; allowed: 1 .. {len(available)} (jax.device_count()), "
                             "None (all) or a list of devices")
        return list(available[: int(devices)])
    if isinstance(devices, Sequence) and devices and all(isinstance(d, jax.Device) for d in devices):
        if len(set(devices)) != len(devices):
            raise ValueError(f"devices {list(devices)}: a device appears twice; allowed: distinct devices")
        return list(devices)
    raise ValueError(f"devices {devices!r}; allowed: None (all of jax.devices()), a count >= 1, "
                     "or a non-empty list of jax devices")


def device_mesh(devices=None, axis: str = BATCH_AXIS) -> Mesh:
    """A 1-D :class:`~jax.sharding.Mesh` named ``axis`` over ``devices`` (see :func:`resolve_devices`)."""
    return Mesh(np.asarray(resolve_devices(devices), dtype=object), (axis,))


def padded_size(n: int, n_devices: int) -> int:
    """``n`` rounded up to a multiple of ``n_devices`` (``n >= 1``)."""
    if n < 1 or n_devices < 1:
        raise ValueError(f"padded_size({n}, {n_devices}); allowed: both >= 1")
    return -(-n // n_devices) * n_devices


def _is_batched(x) -> bool:
    return eqx.is_array(x) and np.ndim(x) >= 1


def leading_size(tree) -> int:
    """The length of the leading axis of ``tree``'s array leaves (``ndim >= 1``), which must agree."""
    sizes = {x.shape[0] for x in jax.tree_util.tree_leaves(tree) if _is_batched(x)}
    if len(sizes) != 1:
        raise ValueError(f"leading_size: leading axes {sorted(sizes)}; allowed: one common length "
                         "(every array leaf carries the sweep axis, see hevjax.stack_controllers)")
    return sizes.pop()


def pad_leading(tree, size: int):
    """Pad the leading axis of every array leaf of ``tree`` (``ndim >= 1``) to ``size`` by repeating
    its last entry (e.g. the last setting of a sweep built by :func:`hevjax.stack_controllers`).

    ``tree``: leaves of shape ``(n, ...)`` with a common ``n <= size``; scalars and non-array
    leaves are left as they are. Returns leaves of shape ``(size, ...)``.
    """
    def pad(x):
        if not _is_batched(x):
            return x
        n = x.shape[0]
        if n > size:
            raise ValueError(f"pad_leading: leading axis {n} is longer than size {size}")
        if n == size:
            return x
        x = jnp.asarray(x)
        return jnp.concatenate([x, jnp.repeat(x[-1:], size - n, axis=0)])

    return jax.tree_util.tree_map(pad, tree)


def pad_cycles(cycles: CycleBatch, size: int) -> CycleBatch:
    """``cycles`` (leading axis ``batch``) padded to ``size`` cycles with dummy cycles: copies of the
    last cycle with ``n_steps = 0``, so that every step is masked and they count for nothing
    (zero fuel, distance and events); :func:`unpad` drops them from the results."""
    n = cycles.n_steps.shape[0]
    if n > size:
        raise ValueError(f"pad_cycles: {n} cycles is more than size {size}")
    if n == size:
        return cycles
    extra = size - n
    return CycleBatch(speed=jnp.concatenate([cycles.speed, jnp.repeat(cycles.speed[-1:], extra, axis=0)]),
                      slope=jnp.concatenate([cycles.slope, jnp.repeat(cycles.slope[-1:], extra, axis=0)]),
                      n_steps=jnp.concatenate([cycles.n_steps, jnp.zeros(extra, cycles.n_steps.dtype)]))


def shard_leading(tree, mesh: Mesh, axis: str | None = None):
    """Place ``tree``'s array leaves on ``mesh``: leaves with a leading axis split along it over the
    mesh axis ``axis`` (default: the mesh's only axis), ``NamedSharding(mesh, PartitionSpec(axis))``;
    scalars replicated. Every leading axis must be a multiple of the device count
    (:func:`pad_leading`, :func:`pad_cycles`)."""
    axis = mesh.axis_names[0] if axis is None else axis
    split = NamedSharding(mesh, PartitionSpec(axis))
    whole = NamedSharding(mesh, PartitionSpec())

    def place(x):
        if not eqx.is_array(x):
            return x
        if np.ndim(x) == 0:
            return jax.device_put(x, whole)
        if x.shape[0] % mesh.shape[axis]:
            raise ValueError(f"shard_leading: leading axis {x.shape[0]} is not a multiple of "
                             f"{mesh.shape[axis]} devices; pad it first (pad_leading, pad_cycles)")
        return jax.device_put(x, split)

    return jax.tree_util.tree_map(place, tree)


def replicate(tree, mesh: Mesh):
    """Place every array leaf of ``tree`` whole on every device of ``mesh``."""
    whole = NamedSharding(mesh, PartitionSpec())
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, whole) if eqx.is_array(x) else x, tree)


def unpad(tree, n: int, axis: int = 0):
    """Keep the first ``n`` entries along ``axis`` of every array leaf that has that axis: the padding
    of :func:`pad_leading` / :func:`pad_cycles` dropped, in the original order. Leaves already of
    length ``n`` are returned as they are (keeping their sharding). A leaf on several devices is
    cut on the host, shard by shard (on the devices, slicing a split axis to a length that is not
    a multiple of the device count is an all-gather), and comes back on the default device."""
    def cut(x):
        if not eqx.is_array(x) or np.ndim(x) <= axis or x.shape[axis] == n:
            return x
        if isinstance(x, jax.Array) and len(x.sharding.device_set) > 1:
            return jnp.asarray(np.take(np.asarray(x), np.arange(n), axis=axis))
        return jax.lax.slice_in_dim(x, 0, n, axis=axis)

    return jax.tree_util.tree_map(cut, tree)


def per_shard(fn, mesh: Mesh, split, *args):
    """``fn(*args)`` on every device of ``mesh`` with its own shard (``jax.shard_map``, jitted; one
    compilation per ``fn``, ``mesh``, ``split`` and argument structure).

    ``split``: one bool per argument, ``True`` for an argument whose array leaves are split along
    their leading axis (a multiple of the device count: :func:`pad_cycles`, :func:`pad_leading`),
    ``False`` for one whole on every device. Non-array leaves are static. Every array leaf of
    ``fn``'s output must carry a leading axis per shard (a partial sum as shape ``(1,)``); they are
    concatenated along it over the devices, in mesh order, and stay on them. There is no
    communication between devices: reduce the partial results on the host.
    """
    if len(split) != len(args):
        raise ValueError(f"per_shard: {len(split)} split flags for {len(args)} arguments; allowed: one per argument")
    return _per_shard(fn, mesh, tuple(bool(s) for s in split), args)


@eqx.filter_jit
def _per_shard(fn, mesh, split, args):
    axis = mesh.axis_names[0]
    dynamic, static = eqx.partition(args, eqx.is_array)
    out_static = []

    def body(dyn):
        out_dynamic, out_rest = eqx.partition(fn(*eqx.combine(dyn, static)), eqx.is_array)
        out_static.append(out_rest)
        return out_dynamic

    in_specs = tuple(PartitionSpec(axis) if s else PartitionSpec() for s in split)
    out = jax.shard_map(body, mesh=mesh, in_specs=(in_specs,), out_specs=PartitionSpec(axis),
                        check_vma=False)(dynamic)
    return eqx.combine(out, out_static[0])


def sharding_mesh(devices, *trees) -> Mesh | None:
    """The mesh to shard a call over, or ``None`` to run it unsharded: one device, or inputs that are
    being traced (a call inside ``jit``/``vmap``, where placement is the outer program's business)."""
    devs = resolve_devices(devices)
    if len(devs) < 2:
        return None
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees)):
        return None
    return device_mesh(devs)


def describe(x) -> dict:
    """Where an array lives: ``{"devices": count, "spec": str(PartitionSpec) or None}``."""
    s = x.sharding
    return dict(devices=len(s.device_set), spec=str(s.spec) if isinstance(s, NamedSharding) else None)
