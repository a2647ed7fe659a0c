"""Verified artefacts: what hevjax writes, it checks when it reads it back.

An artefact (an SDP map, an SDP policy, a driver model, a cached derived result) is a pytree
written by :func:`save_tree`: ``MAGIC``, the length of a JSON header (8 bytes, little-endian),
the header, then the leaves as :func:`equinox.tree_serialise_leaves` writes them (``.npy``
records in flattening order). The header (JSON) holds the format version, the artefact's
metadata (fingerprints, static settings), each leaf's name (its path in the tree, ``grid.soc``,
``net.layers[0].weight``), dtype and shape, the leaves' length in bytes and a SHA-256
checksum over the rest of the header and the leaves.
It is written through a uniquely named temporary file and a rename, so a reader never sees a
half-written file, and two writers of the same path both succeed (the last rename wins).

Reading (:func:`load_tree`) raises :class:`ArtefactError` (a ``ValueError``) naming the file and
what is wrong with it:

* it cannot be read (missing, empty, truncated, damaged, not an artefact at all);
* its format version is missing or another one than expected (found and expected named);
* its checksum does not match (the contents changed since it was saved);
* against a schema (``{leaf name: Field}``): a leaf is missing or unexpected, has another dtype
  kind, another number of dimensions or a shape that disagrees with the other leaves (symbolic
  dims such as ``("nx", "nv", "na", 2)`` are bound across the leaves of one file), holds
  non-finite values where finite ones are required, or fails its own check (:func:`increasing`,
  :func:`within`, :func:`one_of`, ... or any callable); metadata against ``{key: check}`` alike.

The leaves are then read by :func:`equinox.tree_deserialise_leaves` into a skeleton of the
artefact's type (:func:`module_skeleton`), which checks every shape and dtype once more.
Artefacts written as ``.npz`` by hevjax before this format are reported as not being artefacts
of this kind: solve, fit or cache them again.
The checksum detects accidental damage and edits; it is not a signature.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import struct
import typing
import warnings
from typing import Callable, Mapping

import numpy as np

from ._io import write_atomic_bytes

MAGIC = b"HEVJAX-ARTEFACT\n"
_LENGTH = struct.Struct("<Q")

# dtype kinds (numpy ``dtype.kind``) a Field may ask for
BOOL, FLOAT, INT, STR = "b", "f", "iu", "U"
_KIND_NAMES = {BOOL: "bool", FLOAT: "float", INT: "integer", STR: "string"}


class ArtefactError(ValueError):
    """An artefact file that cannot be used: ``str(err)`` is ``"{what} {path!r} {problem}"``;
    ``problem`` alone (e.g. for a cache warning) is an attribute, with ``what`` and ``path``."""

    def __init__(self, what: str, path: str, problem: str):
        super().__init__(f"{what} {path!r} {problem}")
        self.what, self.path, self.problem = what, path, problem


class CacheWarning(UserWarning):
    """A cache entry was unreadable or invalid; it is rebuilt and replaced."""


def warn_invalid_cache(err: ArtefactError, action: str, stacklevel: int = 3) -> None:
    """``CacheWarning``: ``"{what} cache entry {path!r} is invalid ({problem}); {action}"``."""
    warnings.warn(f"{err.what} cache entry {err.path!r} is invalid ({err.problem}); {action}", CacheWarning,
                  stacklevel=stacklevel)


def read_cached(path: str, load: Callable, action: str, check: Callable | None = None):
    """A cache entry: ``load(path)``, then ``check(entry)`` (default: the entry); ``None`` when
    there is none. A missing file, or one ``check`` refuses with a ``ValueError`` (made for other
    inputs), is a quiet miss; one that cannot be read or fails its checks (:class:`ArtefactError`)
    a miss with a :class:`CacheWarning` saying what happens now (``action``)."""
    if not os.path.exists(path):
        return None
    try:
        entry = load(path)
    except ArtefactError as err:  # unreadable or invalid: warn, rebuild, replace it
        warn_invalid_cache(err, action, stacklevel=4)
        return None
    try:
        return entry if check is None else check(entry)
    except ValueError:
        return None  # valid but stale (other fingerprints): rebuild


def write_cached(path: str, what: str, save: Callable, used: str = "the result") -> None:
    """``save(path)``; an unwritable cache costs the next run the work, never this run's result: a
    :class:`CacheWarning` (``"...; {used} is used but not cached"``) instead of an ``OSError``."""
    try:
        save(path)  # atomic: a unique temporary file, then a rename
    except OSError as err:
        warnings.warn(f"{what} cache entry {path!r} cannot be written ({err.strerror or err}); {used} is used "
                      "but not cached", CacheWarning, stacklevel=3)


# ---------------------------------------------------------------------------------------------
# writing


def leaf_name(path) -> str:
    """A leaf's name from its pytree path: attributes and dict keys joined by ``.``, sequence
    indices as ``[i]`` (``grid.soc``, ``net.layers[0].weight``)."""
    import jax

    out = ""
    for key in path:
        if isinstance(key, jax.tree_util.SequenceKey):
            out += f"[{key.idx}]"
        else:
            name = key.name if isinstance(key, jax.tree_util.GetAttrKey) else getattr(key, "key", key)
            out += ("." if out else "") + str(name)
    return out


def _checksum(header: dict, leaves: bytes) -> str:
    body = json.dumps({k: v for k, v in header.items() if k != "checksum"}, sort_keys=True).encode()
    return hashlib.sha256(body + b"\0" + leaves).hexdigest()


def _write(path, format: str, metadata: Mapping, described: list, leaves: bytes) -> None:
    header = dict(format=format, metadata=dict(metadata), leaves=described, leaf_bytes=len(leaves))
    header["checksum"] = _checksum(header, leaves)
    text = json.dumps(header, sort_keys=True).encode()
    write_atomic_bytes(path, MAGIC + _LENGTH.pack(len(text)) + text + leaves)


def save_tree(path: "str | os.PathLike", format: str, tree, metadata: Mapping | None = None) -> None:
    """Write ``tree`` (array leaves: :func:`equinox.tree_serialise_leaves`) with ``format`` and
    ``metadata`` (JSON: fingerprints, static settings) to ``path``, atomically."""
    import equinox as eqx
    import jax

    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    described = [dict(name=leaf_name(p), dtype=np.asarray(x).dtype.str, shape=list(np.shape(x))) for p, x in flat]
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, tree)
    _write(path, format, metadata or {}, described, buf.getvalue())


def write_leaves(path: "str | os.PathLike", format: str, metadata: Mapping, leaves: Mapping) -> None:
    """Write named arrays as an artefact, in their order, without a tree (tools and tests: a file
    :func:`load_tree` reads exactly as one :func:`save_tree` wrote)."""
    buf = io.BytesIO()
    described = []
    for name, value in leaves.items():
        a = np.asarray(value)
        described.append(dict(name=name, dtype=a.dtype.str, shape=list(a.shape)))
        np.save(buf, a, allow_pickle=False)
    _write(path, format, metadata, described, buf.getvalue())


# ---------------------------------------------------------------------------------------------
# reading


@dataclasses.dataclass(frozen=True)
class RawArtefact:
    """A file's parts after the format and checksum checks: ``metadata``, the named ``leaves``
    (NumPy arrays, in the file's order) and the serialised ``payload``."""

    metadata: dict
    leaves: dict
    payload: bytes


def read_leaves(path: "str | os.PathLike", what: str, format: str, remedy: str = "") -> RawArtefact:
    """The artefact at ``path`` after checking that it can be read (all of it), that its format
    version is ``format`` and that its checksum matches its contents. ``what`` names the
    artefact in errors; ``remedy`` says what to do about a file of another format version.
    Raises :class:`ArtefactError`."""
    p = os.fspath(path)
    noun = what.replace(" ", "-")  # "driver model" -> "a hevjax driver-model file"
    try:
        with open(p, "rb") as fh:
            data = fh.read()
    except OSError as err:
        raise ArtefactError(what, p, f"cannot be read ({type(err).__name__}: {err}): missing or unreadable") from None
    if data.startswith(b"PK"):  # the .npz archives of hevjax before this format
        raise ArtefactError(what, p, f"is an .npz archive, not a hevjax {noun} file of this version (expected "
                                     f"{format!r}; earlier versions of hevjax wrote .npz"
                                     + (f": {remedy})" if remedy else ")"))
    if not data.startswith(MAGIC):
        problem = "an empty file" if not data else f"not a hevjax artefact (expected a hevjax {noun} file)"
        raise ArtefactError(what, p, f"cannot be read ({problem})")
    try:
        (n,) = _LENGTH.unpack_from(data, len(MAGIC))
        start = len(MAGIC) + _LENGTH.size
        header = json.loads(data[start: start + n].decode())
        payload = data[start + n:]
        if not isinstance(header, dict):
            raise ValueError("the header is not a JSON object")
    except Exception as err:  # noqa: BLE001 -- struct.error, UnicodeDecodeError, JSONDecodeError, ...
        raise ArtefactError(what, p, f"cannot be read ({type(err).__name__}: {err}): truncated or damaged") from None
    _check_format(header.get("format"), p, what, format, remedy)
    if header.get("leaf_bytes") != len(payload):
        raise ArtefactError(what, p, f"cannot be read (truncated: {len(payload)} bytes of leaves, the header says "
                                     f"{header.get('leaf_bytes')})")
    if "checksum" not in header:
        raise ArtefactError(what, p, "has no checksum")
    if header["checksum"] != _checksum(header, payload):
        raise ArtefactError(what, p, "fails its checksum: the contents changed since it was saved (edited or "
                                     "damaged)")
    try:
        f = io.BytesIO(payload)
        leaves = {d["name"]: np.load(f, allow_pickle=False) for d in header["leaves"]}
        if f.tell() != len(payload):
            raise ValueError(f"{len(payload) - f.tell()} bytes after the last leaf")
    except Exception as err:  # noqa: BLE001 -- a header that does not describe its leaves
        raise ArtefactError(what, p, f"cannot be read ({type(err).__name__}: {err}): damaged") from None
    return RawArtefact(metadata=dict(header.get("metadata", {})), leaves=leaves, payload=payload)


def _check_format(found, path, what, format, remedy):
    noun = what.replace(" ", "-")
    if found is None:
        raise ArtefactError(what, path, f"is not a hevjax {noun} file: no format version (expected {format!r})")
    if found != format:
        problem = f"has format version {found!r}, expected {format!r}"
        if isinstance(found, str) and found.split("/")[0] == format.split("/")[0]:
            problem += " (written by another version of hevjax)" + (f": {remedy}" if remedy else "")
        else:
            problem += f": not a hevjax {noun} file"
        raise ArtefactError(what, path, problem)


def load_tree(path: "str | os.PathLike", what: str, format: str, schema: "Mapping[str, Field] | Callable",
              skeleton: Callable[[dict, dict], object], *, metadata: Mapping[str, Callable] | None = None,
              remedy: str = ""):
    """The pytree of an artefact written by :func:`save_tree`, every check passed: the file
    (:func:`read_leaves`), ``metadata`` (``{key: check}``, :func:`check_metadata`), the leaves
    against ``schema`` (:func:`check_arrays`; no leaf outside it; a callable: ``schema(metadata)``,
    for leaves that follow from the checked metadata), then
    :func:`equinox.tree_deserialise_leaves` into ``skeleton(metadata, leaves)`` (a tree of
    placeholders, :func:`placeholder`; see :func:`module_skeleton`), its leaves then made JAX
    arrays (``jnp.asarray``, as the arrays hevjax computes). Returns ``(tree, metadata, leaves)``."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    p = os.fspath(path)
    raw = read_leaves(p, what, format, remedy)
    if metadata is not None:
        check_metadata(raw.metadata, metadata, p, what)
    if callable(schema):
        schema = schema(raw.metadata)
    check_arrays(raw.leaves, schema, p, what)
    extra = [n for n in raw.leaves if n not in schema]
    if extra:
        raise ArtefactError(what, p, f"has leaf {extra[0]!r}, expected only {list(schema)}")
    try:
        tree = eqx.tree_deserialise_leaves(io.BytesIO(raw.payload), skeleton(raw.metadata, raw.leaves))
    except Exception as err:  # noqa: BLE001 -- a leaf that does not fit the skeleton
        raise ArtefactError(what, p, f"does not fit its {what} skeleton ({type(err).__name__}: {err})") from None
    return jax.tree_util.tree_map(jnp.asarray, tree), raw.metadata, raw.leaves


def check_metadata(metadata: Mapping, spec: Mapping[str, Callable], path, what: str) -> None:
    """Every key of ``spec`` present in ``metadata`` and passing its check (``check(value) ->
    problem or None``, e.g. :func:`is_text`, :func:`within`, :func:`one_of`)."""
    for key, check in spec.items():
        if key not in metadata:
            raise ArtefactError(what, os.fspath(path), f"has no metadata {key!r}")
        problem = check(metadata[key])
        if problem:
            raise ArtefactError(what, os.fspath(path), f"has metadata {key!r} {problem}")


def placeholder(like) -> np.ndarray:
    """A NumPy array of ``like``'s shape and dtype that takes no memory (a zero-stride view): a
    skeleton leaf. (Not a ``jax.ShapeDtypeStruct``: JAX would load float64 leaves as float32
    when x64 is off, and the load would fail where hevjax's own arrays are converted.)"""
    a = np.asarray(like)
    return np.lib.stride_tricks.as_strided(np.zeros((), a.dtype), a.shape, (0,) * a.ndim)


def module_skeleton(cls, leaves: Mapping[str, np.ndarray], static: Mapping, prefix: str = ""):
    """An instance of the ``eqx.Module`` class ``cls`` whose array fields are placeholders
    (:func:`placeholder`) of the named ``leaves`` (``prefix + field``; fields typed as a Module
    are built the same way, ``field.subfield``) and whose static fields come from ``static``:
    the ``like`` of :func:`equinox.tree_deserialise_leaves`."""
    import equinox as eqx

    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        kind = hints.get(f.name)
        if f.metadata.get("static", False):
            kwargs[f.name] = static[f.name]
        elif isinstance(kind, type) and issubclass(kind, eqx.Module):
            kwargs[f.name] = module_skeleton(kind, leaves, static, f"{prefix}{f.name}.")
        else:
            kwargs[f.name] = placeholder(leaves[prefix + f.name])
    return cls(**kwargs)


def tree_skeleton(template, leaves: Mapping[str, np.ndarray]):
    """``template`` (any tree of the artefact's structure, e.g. a freshly built module) with each
    leaf replaced by a placeholder of the file's leaf of the same name."""
    import jax

    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    return jax.tree_util.tree_unflatten(treedef, [placeholder(leaves[leaf_name(path)]) for path, _ in flat])


def dict_skeleton(metadata: Mapping, leaves: Mapping[str, np.ndarray]) -> dict:
    """The skeleton of a flat ``{name: array}`` artefact (a dict pytree)."""
    return {name: placeholder(a) for name, a in leaves.items()}


def static_fields(module) -> dict:
    """The static fields of an ``eqx.Module`` (the metadata :func:`module_skeleton` needs)."""
    return {f.name: getattr(module, f.name) for f in dataclasses.fields(module) if f.metadata.get("static", False)}


@dataclasses.dataclass(frozen=True)
class Field:
    """What one array of an artefact must be.

    ``kind``: a dtype kind (:data:`BOOL`, :data:`FLOAT`, :data:`INT`, :data:`STR`);
    ``shape``: ``None`` (any) or a tuple of ints and symbolic names (each name takes one
    length across all arrays of the file); ``finite``: every value finite;
    ``check``: ``callable(array) -> problem or None`` (see :func:`increasing`, ...)."""

    kind: str
    shape: tuple | None = ()
    finite: bool = False
    check: Callable[[np.ndarray], "str | None"] | None = None


def check_arrays(arrays: Mapping[str, np.ndarray], schema: Mapping[str, Field], path, what: str) -> dict:
    """Check ``arrays`` against ``schema``, in its order: present, dtype kind, shape (symbolic
    dims bound consistently), finiteness, own check. Returns the bound dims
    (``{"nx": 41, ...}``). Raises :class:`ArtefactError` naming the array."""
    p = os.fspath(path)
    dims: dict[str, int] = {}
    for name, field in schema.items():
        problem = _array_problem(arrays, name, field, dims)
        if problem:
            raise ArtefactError(what, p, problem)
    return dims


def _array_problem(arrays, name, field: Field, dims) -> str | None:
    if name not in arrays:
        return f"has no array {name!r}"
    a = arrays[name]
    if a.dtype.kind not in field.kind:
        return f"has array {name!r} of dtype {a.dtype}, expected {_KIND_NAMES.get(field.kind, field.kind)}"
    if field.shape is not None:
        problem = _shape_problem(a.shape, field.shape, dims)
        if problem:
            return f"has array {name!r} of shape {a.shape}, expected {problem}"
    if field.finite:
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        if bad:
            return f"has {bad} non-finite value{'s' if bad > 1 else ''} in array {name!r}"
    if field.check is not None:
        problem = field.check(a)
        if problem:
            return f"has array {name!r} {problem}"
    return None


def _shape_problem(shape, expected, dims) -> str | None:
    want = "(" + ", ".join(str(d) for d in expected) + ("," if len(expected) == 1 else "") + ")"
    if len(shape) != len(expected):
        return f"{len(expected)} dimension{'s' if len(expected) != 1 else ''} {want}"
    bound = dict(dims)
    for n, d in zip(shape, expected):
        if isinstance(d, str):
            if bound.setdefault(d, n) != n:
                return f"{want} with {d} = {bound[d]} (from the arrays before)"
        elif n != d:
            return want
    dims.update(bound)
    return None


def check_fingerprint(subject: str, kind: str, recorded: str, actual: str, remedy: str, noun: str = "") -> None:
    """``ValueError`` ``"{subject} {kind} fingerprint {recorded}; this {noun}'s is {actual}: {remedy}"``
    unless ``actual == recorded`` (``noun`` defaults to ``kind``): an artefact made for something else."""
    if actual != recorded:
        raise ValueError(f"{subject} {kind} fingerprint {recorded}; this {noun or kind}'s is {actual}: {remedy}")


# ---------------------------------------------------------------------------------------------
# value checks for Field.check: each returns a problem ("... expected ...") or None


def increasing(a) -> str | None:
    """A strictly increasing 1-D grid of at least 2 values."""
    if a.size < 2 or not np.all(np.diff(a) > 0):
        return f"{a.tolist()!r}, expected a strictly increasing grid of at least 2 values"
    return None


def within(lo=-np.inf, hi=np.inf, *, open_lo: bool = False) -> Callable:
    """Every value in ``[lo, hi]`` (``(lo, hi]`` with ``open_lo``); NaN fails."""

    def check(a):
        ok = (a > lo) if open_lo else (a >= lo)
        if not np.all(ok & (a <= hi)):
            bad = int(np.size(a) - np.count_nonzero(ok & (a <= hi)))
            span = f"{'(' if open_lo else '['}{lo}, {hi}]"
            return f"with {bad} value{'s' if bad > 1 else ''} outside {span}"
        return None

    return check


def one_of(*allowed) -> Callable:
    """A scalar among ``allowed``."""

    def check(a):
        value = np.asarray(a).item()
        if value not in allowed:
            return f"{value!r}, expected one of {list(allowed)!r}"
        return None

    return check


def is_text(a) -> str | None:
    """A string (fingerprints, names)."""
    return None if isinstance(a, str) else f"{a!r}, expected a string"


def integer(lo=-np.inf, hi=np.inf) -> Callable:
    """An integer (not a bool) in ``[lo, hi]``."""

    def check(a):
        if isinstance(a, bool) or not isinstance(a, (int, np.integer)) or not lo <= a <= hi:
            return f"{a!r}, expected an integer in [{lo}, {hi}]"
        return None

    return check
