"""Small host-side file helpers."""

from __future__ import annotations

import io
import json
import math
import os
import tempfile


def write_atomic(path: "str | os.PathLike", text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename: never a half-written file."""
    write_atomic_bytes(path, text.encode())


def write_atomic_bytes(path: "str | os.PathLike", data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes the file private; give it the usual mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def strict_json(data):
    """``data`` with every non-finite float (NaN, +-inf) replaced by ``None``: strict JSON (RFC 8259).

    Where hevjax knows why a figure is undefined it says so next to it (``undefined`` dicts);
    this is the last guard, so that no ``NaN``/``Infinity`` token ever reaches a file."""
    if hasattr(data, "to_json") and not isinstance(data, type):  # a typed result (hevjax.Result)
        return strict_json(data.to_json())
    if isinstance(data, dict):
        return {k: strict_json(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [strict_json(v) for v in data]
    if isinstance(data, float) and not math.isfinite(data):
        return None
    if hasattr(data, "dtype") and hasattr(data, "tolist"):  # NumPy scalars and arrays
        return strict_json(data.tolist())
    return data


def check_writable(path: "str | os.PathLike | None", what: str, folder: bool = False) -> None:
    """Raise ``ValueError`` before any work when ``path`` cannot be written: a file target that
    is a folder (or a folder target that is a file), or a location without write permission.
    ``None`` and ``-`` (standard output) pass. Missing parent folders are fine if they can be made."""
    if path is None or os.fspath(path) == "-":
        return
    p = os.path.abspath(os.fspath(path))
    if not folder and os.path.isdir(p):
        raise ValueError(f"{what} {os.fspath(path)!r} is a folder; allowed: a file path")
    if folder and os.path.exists(p) and not os.path.isdir(p):
        raise ValueError(f"{what} {os.fspath(path)!r} is a file; allowed: a folder path")
    probe = p if folder else os.path.dirname(p)  # files are written through a temporary file beside them
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise ValueError(f"{what} {os.fspath(path)!r}: {probe!r} is a file, so the folder cannot be made")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {os.fspath(path)!r} is not writable (no write permission on {probe!r})")


def write_json(path: "str | os.PathLike", data) -> None:
    """Strict JSON (:func:`strict_json`) to ``path`` atomically; ``-`` prints to standard output."""
    text = json.dumps(strict_json(data), indent=2, sort_keys=False, allow_nan=False) + "\n"
    if os.fspath(path) == "-":
        print(text, end="")
    else:
        write_atomic(path, text)


def write_csv(path: "str | os.PathLike", records: list) -> None:
    """``records`` (dicts) as CSV to ``path``, atomically: a header of every key in first-seen
    order, one line per record (a key a record lacks: empty). Floats as Python prints them
    (``repr``: read back exactly), ``None`` as empty, booleans as ``True``/``False``."""
    import csv

    columns = list(dict.fromkeys(k for r in records for k in r))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in records:
        w.writerow(["" if r.get(k) is None else (repr(r[k]) if isinstance(r[k], float) else r[k]) for k in columns])
    write_atomic(path, buf.getvalue())


def save_figure(fig, path: "str | os.PathLike", dpi: int = 150) -> None:
    """A matplotlib figure as PNG, written atomically, then closed."""
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    write_atomic_bytes(path, buf.getvalue())
