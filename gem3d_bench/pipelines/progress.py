"""Progress for long runs: a live bar on a terminal, periodic plain lines elsewhere (logs, CI)."""
from __future__ import annotations

import sys
import time


class Progress:
    """Counts done/failed with rate and ETA. Writes to stderr so ``--json`` stdout stays clean."""

    def __init__(self, total: int, *, already: int = 0, enabled: bool = True, label: str = "shapes"):
        self.total = total
        self.done = already
        self.failed = 0
        self.start_done = already
        self.t0 = time.monotonic()
        self.enabled = enabled
        self.label = label
        self._last_line = 0.0
        self._bar = None
        if enabled and sys.stderr.isatty():
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)

            self._bar = RichProgress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("failed {task.fields[failed]}"),
                                     TextColumn("{task.fields[rate]}"), TimeElapsedColumn(),
                                     TextColumn("ETA"), TimeRemainingColumn(), transient=False)
            self._bar.start()
            self._task = self._bar.add_task(label, total=total, completed=already, failed=0, rate="")

    def rate(self) -> float:
        dt = time.monotonic() - self.t0
        return (self.done - self.start_done) / dt if dt > 0 else 0.0

    def eta(self) -> float:
        r = self.rate()
        return (self.total - self.done) / r if r > 0 else float("inf")

    def update(self, ok: bool) -> None:
        self.done += 1
        self.failed += 0 if ok else 1
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done, failed=self.failed, rate=f"{self.rate():.2f}/s")
            return
        now = time.monotonic()
        if now - self._last_line >= 5.0 or self.done == self.total:
            self._last_line = now
            eta = self.eta()
            eta_s = f"{eta:.0f}s" if eta != float("inf") else "?"
            print(f"[{self.label}] {self.done}/{self.total} done, {self.failed} failed, "
                  f"{self.rate():.2f}/s, ETA {eta_s}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
