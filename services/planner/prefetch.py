"""Directions fetched ahead of the cycle that needs them: the field query taken off the cycle's critical path.

The next cycle's nominal, and so its query points, is known as soon as the answer to this cycle's candidate has
arrived: its x0 is the reference at the next plan's start, its nominal the executing plan's shifted jerks
(`PlannerNode.next_query_points`). The planner process asks the field for those points while it would otherwise
idle until the next deadline. A cycle uses the stored answer only when it asks the same field for exactly the
same points; a field is static, so that answer is the one a query would return now. Any other cycle (a measured
replan, a new goal, a plan that came late) queries the field itself.
"""
from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

DirectionsFn = Callable[[np.ndarray], np.ndarray]


class EventCounter(Protocol):
    def increment(self, name: str, n: int = 1) -> int: ...


class PrefetchedDirections:
    """One stored answer (field id, points, directions), used at most once; counts `prefetch_hits`/`_misses`."""

    def __init__(self, counters: EventCounter):
        self._counters = counters
        self._stored: tuple[str, np.ndarray, np.ndarray] | None = None

    def store(self, field_id: str, points: np.ndarray, directions: np.ndarray) -> None:
        self._stored = (field_id, np.array(points, dtype=np.float64), np.array(directions, dtype=np.float64))

    def provider(self, field_id: str, fetch: DirectionsFn) -> DirectionsFn:
        """A direction provider for one cycle on `field_id`: the stored answer if it is for these points, else
        `fetch(points)`."""
        def directions(points: np.ndarray) -> np.ndarray:
            stored, self._stored = self._stored, None
            if stored is not None and stored[0] == field_id and np.array_equal(stored[1], points):
                self._counters.increment("prefetch_hits")
                return stored[2]
            self._counters.increment("prefetch_misses")
            return fetch(points)
        return directions
