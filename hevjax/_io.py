"""Small host-side file helpers."""

from __future__ import annotations

import json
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


def write_json(path: "str | os.PathLike", data) -> None:
    """JSON to ``path`` atomically; ``-`` prints to standard output."""
    text = json.dumps(data, indent=2, sort_keys=False) + "\n"
    if os.fspath(path) == "-":
        print(text, end="")
    else:
        write_atomic(path, text)


def save_figure(fig, path: "str | os.PathLike", dpi: int = 150) -> None:
    """A matplotlib figure as PNG, written atomically, then closed."""
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    write_atomic_bytes(path, buf.getvalue())
