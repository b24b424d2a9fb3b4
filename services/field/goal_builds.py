"""Fields for new goals, built on demand (docs/architecture.md, "New goals"), without Zenoh: a FieldBuild asks,
for a served field, for the field of the same kind and grid that leads to another goal, on a map version
(docs/architecture.md, "Map changes"). It is built once from the loaded field the served one descends from and
served as `<base>-g<k>` (`<base>-g<k>-m<v>` on map version v > 0); asking again for the same goal and map answers
with that id. A map version older than the newest held is refused (stale), as is one not held yet. The field's
metadata gains `map_version` and `base_field`. Whatever a request holds, the answer is a FieldBuilt (with the
reason when refused), never an exception.

The build is cold: a warm start of the log-space solver from the loaded field was measured slower (1.5x for a
wall-like box on structured3d, docs/architecture.md "Map changes").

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
from hfmpc.common.map_state import MapState
from hfmpc.common.messages import LATEST_MAP, FieldBuild, FieldBuilt, decode, encode, wall_clock_ns
from hfmpc.common.scene import Scene, reachable_goal
from hfmpc.services.field.build import build_field
from hfmpc.services.field.fieldfile import Field

MAX_BUILT_FIELDS = 32       # each is a few MB; a flood of goals must not exhaust the memory
_SAME_GOAL_TOL_M = 1e-9


class GoalFieldBuilder:
    """Builds fields for new goals over `scene`, of the kind and grid of the base fields in `served` (id → Field),
    with `build` (`build_field`'s signature; the service's runs in a child process, `build_process.py`), and hands
    each new one to `serve(field_id, field)` before it answers."""

    def __init__(self, scene: Scene | None, served: Callable[[], dict[str, Field]],
                 serve: Callable[[str, Field], None], counters: EventCounter, map_state: MapState | None = None,
                 build: Callable[..., Field] = build_field):
        self._scene, self._served, self._serve, self._counters = scene, served, serve, counters
        self._build_field = build
        self.map = map_state if map_state is not None or scene is None else MapState(scene)
        # new id → (base id, goal center, radius, map version)
        self._built: dict[str, tuple[str, np.ndarray, float, int]] = {}
        self._seq = 0

    def warm_up(self) -> None:
        """Build each served kind once on a grid twice as coarse and throw it away: the build kernels are
        compiled (or loaded from the cache) before the first request, not during a flight."""
        if self._scene is None:
            return
        for method, h in {(f.method, f.h) for f in self._served().values()}:
            self._build_field(self._scene, method, resolution=2.0 * h)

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

    def _build(self, request: FieldBuild, served_id: str) -> tuple[str, bool]:
        if self._scene is None:
            raise InputError("field service", served_id, "was started without --scene: it cannot build fields")
        base_id = self._built[served_id][0] if served_id in self._built else served_id
        base = self._served().get(base_id)
        if base is None:
            raise InputError("field", served_id, "is not a field this service serves")
        if base.meta.get("scene_hash") != self._scene.content_hash:
            raise InputError("field", base_id, f"was built from another scene than {self._scene.name}'s")
        version = self._map_version(request.map_version)
        scene = self.map.scene_at(version)
        goal = reachable_goal(scene, request.center_m, request.radius_m, "FieldBuild.center_m")
        for field_id, (built_from, center, radius, built_version) in self._built.items():
            if built_from == base_id and built_version == version \
                    and np.allclose(center, goal.center, rtol=0.0, atol=_SAME_GOAL_TOL_M) \
                    and abs(radius - goal.radius) <= _SAME_GOAL_TOL_M:
                return field_id, True
        if len(self._built) >= MAX_BUILT_FIELDS:
            raise InputError("field service", len(self._built), f"serves {MAX_BUILT_FIELDS} built fields already")
        field = self._build_field(dataclasses.replace(scene, goal=goal), base.method, resolution=base.h)
        field = dataclasses.replace(field, meta={**field.meta, "map_version": version, "base_field": base_id})
        field_id = f"{base_id}-g{len(self._built) + 1}" + (f"-m{version}" if version else "")
        self._serve(field_id, field)
        self._built[field_id] = (base_id, goal.center, goal.radius, version)
        return field_id, False

    def _map_version(self, asked: int) -> int:
        held = self.map.version
        if asked == LATEST_MAP:
            return held
        if asked < held:
            raise InputError("FieldBuild.map_version", asked, f"stale: the map is at version {held}")
        if asked > held:
            raise InputError("FieldBuild.map_version", asked, f"not held yet: the map here is at version {held}")
        return asked

    def _reply(self, request_seq: int, *, field_id: str = "", error: str = "", build_ms: float = 0.0) -> bytes:
        self._seq += 1
        return encode(FieldBuilt(stamp_ns=wall_clock_ns(), seq=self._seq, request_seq=max(request_seq, 0),
                                 field_id=field_id, error=error[:2000], build_ms=build_ms))
