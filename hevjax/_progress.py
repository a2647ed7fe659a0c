"""The ``hevjax`` command's progress on stderr: tqdm bars on a terminal, the phase lines
elsewhere, nothing with ``--quiet``.

A :class:`Reporter` prints *phase lines* (what starts, what it gave) and opens *bars* for the
work inside a phase (bisection steps over the cycles, policy iterations with their residual, DP
chunks, sweep runs). A bar names its work, shows its total where one is known, and the elapsed
and remaining time. Off a terminal (a file, a pipe, CI logs) the bars print nothing, so the
phase lines are the whole log; ``HEVJAX_PROGRESS=bars`` (or ``lines``) forces either.
"""

from __future__ import annotations

import os
import sys
import threading

PROGRESS_ENV = "HEVJAX_PROGRESS"  # "auto" (default: bars on a terminal), "bars", "lines"


def bars_wanted(stream) -> bool:
    """Bars on ``stream``: ``HEVJAX_PROGRESS`` if set to ``bars`` or ``lines``, else whether it is a
    terminal."""
    mode = os.environ.get(PROGRESS_ENV, "auto").strip().lower()
    if mode not in ("auto", "bars", "lines"):
        raise ValueError(f"{PROGRESS_ENV}={mode!r}; allowed: auto, bars, lines")
    if mode != "auto":
        return mode == "bars"
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class Bar:
    """One bar (no-op when the reporter draws none). :meth:`feed` takes what the library's
    progress callbacks pass: ``(done, total)`` counts, or a message (one more step, shown beside
    the bar)."""

    def __init__(self, reporter: "Reporter", desc: str, total, unit: str, leave: bool):
        self._bar = None
        if reporter.bars:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, file=reporter.stream, leave=leave,
                             dynamic_ncols=True, mininterval=reporter.interval, smoothing=0.1)
        self._lock = threading.Lock()
        self._desc, self._what = desc, None

    def update(self, done=None, total=None, detail: str | None = None) -> None:
        """Move to ``done`` (default: one more), with a new ``total`` and a ``detail`` if given (a
        ``done`` past the total raises the total)."""
        if self._bar is None:
            return
        with self._lock:
            target = self._bar.n + 1 if done is None else done
            total = total if total is not None else self._bar.total
            if total is not None and target > total:
                total = target
            if total != self._bar.total:
                self._bar.total = total
            self._bar.update(target - self._bar.n)
            if detail:
                self._bar.set_postfix_str(detail, refresh=False)

    def note(self, detail: str) -> None:
        """Show ``detail`` beside the bar without moving it."""
        if self._bar is not None:
            with self._lock:
                self._bar.set_postfix_str(detail)

    def stage(self, what: str, total=None) -> None:
        """A new stage of the same work (``what``): the bar starts again from 0 of ``total``."""
        if self._bar is not None and what != self._what:
            with self._lock:
                self._what = what
                self._bar.reset(total=total)
                self._bar.set_description_str(f"{self._desc}: {what}")

    def feed(self, *args) -> None:
        """A library callback's arguments: ``(done, total)`` integers, ``(message,)``, or
        ``(what, done, total)`` (:func:`hevjax.calibrate_sdp`)."""
        if len(args) == 1 and isinstance(args[0], str):
            self.update(detail=args[0])
        elif len(args) == 3 and isinstance(args[0], str):
            self.stage(args[0], int(args[2]))
            self.update(int(args[1]), int(args[2]))
        elif len(args) == 2 and all(isinstance(a, (int,)) or hasattr(a, "__index__") for a in args):
            self.update(int(args[0]), int(args[1]))
        else:
            self.update(detail=" ".join(str(a) for a in args))

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class Reporter:
    """Phase lines and bars on ``stream`` (default stderr); ``quiet``: nothing at all; ``check``:
    called before each line (the command's interrupt check); ``interval``: the bars' shortest
    redraw interval, s."""

    def __init__(self, quiet: bool = False, stream=None, bars: bool | None = None, check=None,
                 interval: float = 0.2):
        self.interval = interval
        self.stream = sys.stderr if stream is None else stream
        self.quiet = quiet
        self.bars = (not quiet) and (bars_wanted(self.stream) if bars is None else bars)
        self._check = check
        self._tasks: dict = {}

    def line(self, msg: str) -> None:
        if self._check is not None:
            self._check()
        if self.quiet:
            return
        if self.bars:
            from tqdm import tqdm

            tqdm.write(msg, file=self.stream)
        else:
            print(msg, file=self.stream, flush=True)

    def bar(self, desc: str, total=None, unit: str = "step", leave: bool = False) -> Bar:
        return Bar(self, desc, total, unit, leave)

    def count(self, task: str, done: int, total: int | None = None) -> None:
        """A named counter (e.g. the study's "alpha sweep: map" 3 of 8): its own bar, opened on
        first use and closed when ``done`` reaches ``total``."""
        if self._check is not None:
            self._check()
        if not self.bars:
            return
        b = self._tasks.get(task)
        if b is None:
            b = self._tasks[task] = self.bar(task, total, unit="step")
        b.update(done, total)
        if total is not None and done >= total:
            b.close()
            self._tasks.pop(task, None)

    def close(self) -> None:
        for b in self._tasks.values():
            b.close()
        self._tasks.clear()
