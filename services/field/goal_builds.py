"""Fields for new goals, built on demand (docs/architecture.md, "New goals"), without Zenoh: a FieldBuild asks,
for a served base field, for the field of the same kind and grid that leads to another goal. It is built once
and served as `<base>-g<k>`; asking again for the same goal answers with that id. Whatever a request holds, the
answer is a FieldBuilt (with the reason when refused), never an exception.

Counters: `builds` (fields built), `builds_reused` (a goal already served), `builds_refused` (no scene, an unknown
base field, a goal no plan may end in, too many fields), `malformed` (unreadable requests).
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from hfmpc.common.counters import EventCounter
from hfmpc.common.errors import InputError
from hfmpc.common.messages import FieldBuild, FieldBuilt, decode, encode, wall_clock_ns
from hfmpc.common.scene import Scene, reachable_goal
from hfmpc.services.field.build import build_field
from hfmpc.services.field.fieldfile import Field

MAX_BUILT_FIELDS = 16       # each is a few MB; a flood of goals must not exhaust the memory
_SAME_GOAL_TOL_M = 1e-9


class GoalFieldBuilder:
    """Builds fields for new goals over `scene`, of the kind and grid of the base fields in `served` (id → Field),
    and hands each new one to `serve(field_id, field)` before it answers."""

    def __init__(self, scene: Scene | None, served: Callable[[], dict[str, Field]],
                 serve: Callable[[str, Field], None], counters: EventCounter):
        self._scene, self._served, self._serve, self._counters = scene, served, serve, counters
        self._built: dict[str, tuple[str, np.ndarray, float]] = {}     # new id → (base id, goal center, radius)
        self._seq = 0

    def handle(self, payload: bytes, base_id: str) -> bytes:
        """FieldBuild bytes asking to build from `base_id` (the key's field) → FieldBuilt bytes."""
        try:
            request = decode(payload, FieldBuild)
        except InputError as exc:
            self._counters.malformed(f"build on {base_id}", exc)
            return self._reply(-1, error=f"unreadable request: {exc}")
        start = time.perf_counter()
        try:
            field_id, reused = self._build(request, base_id)
        except InputError as exc:
            self._counters.increment("builds_refused")
            return self._reply(request.seq, error=str(exc))
        self._counters.increment("builds_reused" if reused else "builds")
        return self._reply(request.seq, field_id=field_id, build_ms=(time.perf_counter() - start) * 1e3)

    def _build(self, request: FieldBuild, base_id: str) -> tuple[str, bool]:
        if self._scene is None:
            raise InputError("field service", base_id, "was started without --scene: it cannot build fields")
        base = self._served().get(base_id)
        if base is None or base_id in self._built:
            raise InputError("field", base_id, "is not a field this service loaded (only those are built from)")
        if base.meta.get("scene_hash") != self._scene.content_hash:
            raise InputError("field", base_id, f"was built from another scene than {self._scene.name}'s")
        goal = reachable_goal(self._scene, request.center_m, request.radius_m, "FieldBuild.center_m")
        for field_id, (built_from, center, radius) in self._built.items():
            if built_from == base_id and np.allclose(center, goal.center, rtol=0.0, atol=_SAME_GOAL_TOL_M) \
                    and abs(radius - goal.radius) <= _SAME_GOAL_TOL_M:
                return field_id, True
        if len(self._built) >= MAX_BUILT_FIELDS:
            raise InputError("field service", len(self._built), f"serves {MAX_BUILT_FIELDS} built fields already")
        field = build_field(dataclasses.replace(self._scene, goal=goal), base.method, resolution=base.h)
        field_id = f"{base_id}-g{len(self._built) + 1}"
        self._serve(field_id, field)
        self._built[field_id] = (base_id, goal.center, goal.radius)
        return field_id, False

    def _reply(self, request_seq: int, *, field_id: str = "", error: str = "", build_ms: float = 0.0) -> bytes:
        self._seq += 1
        return encode(FieldBuilt(stamp_ns=wall_clock_ns(), seq=self._seq, request_seq=max(request_seq, 0),
                                 field_id=field_id, error=error[:2000], build_ms=build_ms))
