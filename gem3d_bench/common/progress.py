"""Progress of long work, one printer for every command: counts, rate and ETA.

A live bar on a terminal, a plain line every ``every`` seconds elsewhere (logs, CI); always on stderr, so
``--json`` stdout stays clean. ``update(ok, extra=...)`` counts one item (``n`` items) and may carry a short
status text (a loss, a learning rate) that the line shows after the counts.
"""
from __future__ import annotations

import sys
import time


def format_seconds(s: float | None) -> str:
    if s is None or s != s or s == float("inf"):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{(s % 3600) // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s" if s >= 60 \
        else f"{s}s"


class Progress:
    """Counts done/failed items of ``total`` with rate and ETA (see the module docstring).

    already : items done before this run (a resumed run): not counted in the rate
    label : the unit, e.g. ``shapes``, ``steps``, ``skeletons``
    """

    def __init__(self, total: int, *, already: int = 0, enabled: bool = True, label: str = "shapes",
                 every: float = 5.0, stream=None):
        self.total = total
        self.done = already
        self.failed = 0
        self.start_done = already
        self.t0 = time.monotonic()
        self.enabled = enabled
        self.label = label
        self.every = every
        self.stream = stream
        self.extra = ""
        self._last_line = 0.0
        self._bar = None
        if enabled and stream is None and sys.stderr.isatty():
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)

            self._bar = RichProgress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("failed {task.fields[failed]}"),
                                     TextColumn("{task.fields[rate]}"), TimeElapsedColumn(),
                                     TextColumn("ETA"), TimeRemainingColumn(), TextColumn("{task.fields[extra]}"),
                                     transient=False)
            self._bar.start()
            self._task = self._bar.add_task(label, total=total, completed=already, failed=0, rate="", extra="")

    def rate(self) -> float:
        dt = time.monotonic() - self.t0
        return (self.done - self.start_done) / dt if dt > 0 else 0.0

    def eta(self) -> float:
        r = self.rate()
        return (self.total - self.done) / r if r > 0 else float("inf")

    def line(self) -> str:
        """The plain progress line, e.g. ``[steps] 40/300 done, 0 failed, 3.10/s, ETA 1m24s, loss 0.1``."""
        text = (f"[{self.label}] {self.done}/{self.total} done, {self.failed} failed, {self.rate():.2f}/s, "
                f"ETA {format_seconds(self.eta())}")
        return text + (f", {self.extra}" if self.extra else "")

    def update(self, ok: bool = True, *, n: int = 1, extra: str | None = None, force: bool = False) -> None:
        self.done += n
        self.failed += 0 if ok else n
        if extra is not None:
            self.extra = extra
        if not self.enabled:
            return
        if self._bar is not None:
            from rich.markup import escape

            self._bar.update(self._task, completed=self.done, failed=self.failed, rate=f"{self.rate():.2f}/s",
                             extra=escape(self.extra))
            return
        now = time.monotonic()
        if force or now - self._last_line >= self.every or self.done >= self.total:
            self._last_line = now
            print(self.line(), file=self.stream or sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
