"""A one-line progress bar on stderr: done/total, elapsed, ETA (from the mean time per finished item)."""
from __future__ import annotations

import sys
import time
from typing import TextIO

BAR_WIDTH = 24


def format_duration(seconds: float) -> str:
    seconds = int(round(seconds))
    minutes, s = divmod(seconds, 60)
    hours, m = divmod(minutes, 60)
    return f"{hours}:{m:02d}:{s:02d}" if hours else f"{m:02d}:{s:02d}"


def progress_line(label: str, done: int, total: int, elapsed_s: float) -> str:
    filled = BAR_WIDTH if total == 0 else BAR_WIDTH * done // total
    eta = "--:--" if done == 0 else format_duration(elapsed_s / done * (total - done))
    return (f"{label} [{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {done}/{total} "
            f"elapsed {format_duration(elapsed_s)} ETA {eta}")


class ProgressBar:
    def __init__(self, label: str, total: int, stream: TextIO = sys.stderr):
        self.label, self.total, self.done, self.stream = label, total, 0, stream
        self._start = time.monotonic()
        self._draw()

    def advance(self, note: str = "") -> None:
        self.done += 1
        self._draw(note)

    def close(self) -> None:
        print(file=self.stream, flush=True)

    def _draw(self, note: str = "") -> None:
        line = progress_line(self.label, self.done, self.total, time.monotonic() - self._start)
        print(f"\r{line} {note}"[:160].ljust(160), end="", file=self.stream, flush=True)
