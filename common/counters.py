"""Event counters: what a service counts (published in its Status), and the one interface its plain code reports
to (`EventCounter`), so that library code takes any counter without importing the runtime."""
from __future__ import annotations

import logging
import threading
from typing import Protocol

from hfmpc.common.errors import InputError


class EventCounter(Protocol):
    """What library code reports to; `Counters` satisfies it, and so does a test's fake."""

    def increment(self, name: str, n: int = 1) -> int: ...

    def malformed(self, key: str, error: InputError) -> int: ...


class Counters:
    """Thread-safe event counters (published in Status); bad input is counted and logged, rate-limited."""

    LOG_FIRST = 5           # log the first few malformed messages in full ...
    LOG_EVERY = 1000        # ... then every n-th, so that a flood cannot flood the log

    def __init__(self, log: logging.Logger):
        self._log = log
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def increment(self, name: str, n: int = 1) -> int:
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + n
            return self._counts[name]

    def get(self, name: str) -> int:
        with self._lock:
            return self._counts.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def malformed(self, key: str, error: InputError) -> int:
        """Count one dropped malformed message received on `key`; returns the running total."""
        total = self.increment("malformed")
        if total <= self.LOG_FIRST or total % self.LOG_EVERY == 0:
            self._log.warning("dropped malformed message #%d on %s: %s", total, key, error)
        return total
