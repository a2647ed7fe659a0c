"""Verified ``.npz`` artefacts: what hevjax writes, it checks when it reads it back.

An artefact (an SDP map, an SDP policy, a driver model) is one ``.npz`` archive holding
its arrays, a format version ``__format__`` and a content checksum ``__checksum__``
(SHA-256 over the sorted keys and each array's dtype, shape and bytes). It is written
through a uniquely named temporary file and a rename (:func:`save_npz`), so a reader
never sees a half-written file, and two writers of the same path both succeed (the
last rename wins).

Reading (:func:`load_npz` = :func:`read_npz` then :func:`check_arrays`) raises
:class:`ArtefactError` (a ``ValueError``) naming the file and what is wrong with it:

* it cannot be read (missing, empty, truncated, damaged: any error of the zip or
  ``.npy`` layers, never a bare ``BadZipFile``/``EOFError``/``KeyError``);
* its format version is missing or another one than expected (found and expected named);
* its checksum is missing or does not match (the contents changed since it was saved);
* against a schema (``{name: Field}``): an array is missing, has another dtype kind, another
  number of dimensions or a shape that disagrees with the other arrays (symbolic dims such as
  ``("nx", "nv", "na", 2)`` are bound across the arrays of one file), holds non-finite values
  where finite ones are required, or fails its own check (:func:`increasing`, :func:`within`,
  :func:`one_of`, ... or any callable).

The checksum detects accidental damage and edits; it is not a signature.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import warnings
from typing import Callable, Mapping

import numpy as np

from ._io import write_atomic_bytes

FORMAT_KEY = "__format__"
CHECKSUM_KEY = "__checksum__"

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


# ---------------------------------------------------------------------------------------------
# writing


def checksum(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 (hex) over the sorted keys (``__checksum__`` excluded) and each array's dtype,
    shape and bytes."""
    h = hashlib.sha256()
    for key in sorted(k for k in arrays if k != CHECKSUM_KEY):
        a = np.ascontiguousarray(arrays[key])
        h.update(f"{key}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_npz(path: "str | os.PathLike", format: str, arrays: Mapping) -> None:
    """Write ``arrays`` (names not starting with ``__``) with ``__format__ = format`` and
    ``__checksum__`` to ``path``: an uncompressed ``.npz``, written atomically (a uniquely
    named temporary file in the same folder, then a rename)."""
    reserved = [k for k in arrays if k.startswith("__")]
    if reserved:
        raise ValueError(f"array names {reserved}; allowed: names not starting with '__'")
    data = {k: np.asarray(v) for k, v in arrays.items()}
    data[FORMAT_KEY] = np.asarray(format)
    data[CHECKSUM_KEY] = np.asarray(checksum(data))
    buf = io.BytesIO()
    np.savez(buf, **data)
    write_atomic_bytes(path, buf.getvalue())


# ---------------------------------------------------------------------------------------------
# reading


def read_npz(path: "str | os.PathLike", what: str, format: str, remedy: str = "") -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` at ``path``, after checking that it can be read (all of it),
    that its format version is ``format`` and that its checksum matches its contents.
    ``what`` names the artefact in errors; ``remedy`` says what to do about a file of
    another format version. Raises :class:`ArtefactError`."""
    p = os.fspath(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(2)
        if head != b"PK":  # np.load would try a .npy or a pickle
            raise ValueError("an empty file" if not head else "not an .npz (zip) archive")
        with np.load(p, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}  # reads (and CRC-checks) every member
    except Exception as err:  # noqa: BLE001 -- OSError, BadZipFile, EOFError, ValueError, zlib.error, ...
        raise ArtefactError(what, p, f"cannot be read ({type(err).__name__}: {err}): missing, empty, truncated "
                                     f"or damaged") from None
    _check_format(arrays, p, what, format, remedy)
    _check_checksum(arrays, p, what)
    return arrays


def _text(a) -> str | None:
    a = np.asarray(a)
    return str(a) if a.dtype.kind == "U" and a.ndim == 0 else None


def _check_format(arrays, path, what, format, remedy):
    noun = what.replace(" ", "-")  # "driver model" -> "a hevjax driver-model file"
    if FORMAT_KEY not in arrays:
        raise ArtefactError(what, path, f"is not a hevjax {noun} file: no format version (expected {format!r})")
    found = _text(arrays[FORMAT_KEY])
    if found != format:
        problem = f"has format version {found!r}, expected {format!r}"
        if found is not None and found.split("/")[0] == format.split("/")[0]:
            problem += " (written by another version of hevjax)" + (f": {remedy}" if remedy else "")
        else:
            problem += f": not a hevjax {noun} file"
        raise ArtefactError(what, path, problem)


def _check_checksum(arrays, path, what):
    if CHECKSUM_KEY not in arrays:
        raise ArtefactError(what, path, "has no checksum")
    if _text(arrays[CHECKSUM_KEY]) != checksum(arrays):
        raise ArtefactError(what, path, "fails its checksum: the contents changed since it was saved")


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


def load_npz(path: "str | os.PathLike", what: str, format: str, schema: Mapping[str, Field],
             remedy: str = "") -> dict[str, np.ndarray]:
    """:func:`read_npz` then :func:`check_arrays`: the file's arrays, every check passed."""
    arrays = read_npz(path, what, format, remedy)
    check_arrays(arrays, schema, path, what)
    return arrays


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
        value = a.item()
        if value not in allowed:
            return f"{value!r}, expected one of {list(allowed)!r}"
        return None

    return check
