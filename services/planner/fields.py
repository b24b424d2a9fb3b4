"""The planner's side of the field service: its own field checked before the first cycle, the field of each new
goal asked once, the field of its goal on a newer map version built on request (off the cycle's thread), and the
directions a cycle (or its preparation) asks for."""
from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from hfmpc.common.counters import EventCounter
from hfmpc.common.errors import InputError
from hfmpc.common.field_client import FieldClient, FieldQueryError
from hfmpc.common.map_client import fetch_map
from hfmpc.common.messages import FieldBuild, FieldBuilt, FieldInfo, Goal, decode, encode
from hfmpc.common.topics import field_build_key
from hfmpc.services.planner.goals import field_map_version
from hfmpc.services.planner.node import PlannerNode

if TYPE_CHECKING:
    import zenoh

FIELD_TIMEOUT_S = 0.05      # a direction query slower than this costs the cycle, not the schedule
GOAL_INFO_TIMEOUT_S = 0.2   # checking a new goal's field: rare, so it may take a little longer
FIELD_CHECK_TIMEOUT_S = 1.0     # the start-up check of the planner's own field (start-up may take a little)
FIELD_BUILD_TIMEOUT_S = 15.0    # a field for a new map version: a cold build takes about a second, others may queue
FIELD_BUILD_RETRY_S = 2.0       # after a refused or unanswered build, wait this long before asking again


class PlannerFields:
    """One FieldClient per field the node has been guided by, on the service's session."""

    def __init__(self, session: zenoh.Session, node: PlannerNode, counters: EventCounter, log: logging.Logger):
        self._session, self._node, self._counters, self._log = session, node, counters, log
        self._clients: dict[str, FieldClient] = {}
        self._building: threading.Thread | None = None
        self._built: list[tuple[str, FieldInfo]] = []
        self._lock = threading.Lock()
        self._retry_at = 0.0        # time.monotonic() before which no build is asked again
        self._maps: list = []       # map versions fetched off the cycle's thread, for the node

    def _client(self, field_id: str) -> FieldClient:
        if field_id not in self._clients:
            self._clients[field_id] = FieldClient(self._session, field_id)
        return self._clients[field_id]

    def directions(self, points: np.ndarray) -> np.ndarray:
        """The node's current field at `points` (the node's DirectionsFn)."""
        return self._client(self._node.field_id).directions(points, timeout_s=FIELD_TIMEOUT_S)

    def check_own_field(self) -> None:
        """Before the first cycle, ask the field service about the planner's field: one of the other method or
        leading to another goal is refused (InputError, exit 2), as a goal naming it would be; one that does not
        answer yet is only logged (the cycles count its failures until it does). A directions query follows, so
        that the first cycle's is not the session's first (measured: ~10 ms instead of ~2)."""
        node, client = self._node, self._client(self._node.field_id)
        try:
            info = client.info(timeout_s=FIELD_CHECK_TIMEOUT_S)
        except FieldQueryError as exc:
            self._log.warning("field %r not confirmed before the first cycle: %s", node.field_id, exc)
            return
        node.check_field(info)
        try:
            client.directions(np.tile(node.goal.center, (node.config.planner.horizon_stages, 1)),
                              timeout_s=FIELD_CHECK_TIMEOUT_S)
        except FieldQueryError as exc:
            self._log.warning("field %r: %s", node.field_id, exc)

    def take_goals(self, waiting: list[Goal]) -> None:
        """The newest of the goals that came since the last cycle (each asks the field service once: a flood of
        goals must cost one query per cycle, and an older goal is overridden by a newer one anyway)."""
        if waiting:
            self._counters.increment("goals_superseded", len(waiting) - 1)
        for goal in waiting[-1:]:
            try:
                info = FieldClient(self._session, goal.field_id).info(timeout_s=GOAL_INFO_TIMEOUT_S)
            except (FieldQueryError, InputError) as exc:    # no answer, or an id that is no key: the node refuses it
                self._log.warning("goal field %r: %s", goal.field_id, exc)
                info = None
            if info is not None:
                self._catch_up_map(info)
            try:
                self._node.on_goal(goal, info)
            except InputError as exc:
                self._log.warning("goal refused: %s", exc)
                continue
            self._log.info("new goal %s r=%.2f guided by field %r", goal.center_m.tolist(), goal.radius_m,
                           goal.field_id)

    def _catch_up_map(self, info: FieldInfo) -> None:
        """A goal's field built on a map version this planner has not received yet (the update is on its way, or
        was lost): ask the field service for its map before judging the goal."""
        try:
            version = field_map_version(info)
        except InputError:
            return      # the node refuses the field
        if version <= self._node.map.version:
            return
        update = fetch_map(self._session, GOAL_INFO_TIMEOUT_S)
        if update is not None and self._node.on_map(update):
            self._log.info("map version %d from the field service, for a goal's field", update.map_version)

    def ask_field_version(self) -> None:
        """While the node wants the field of its goal on a newer map, ask the field service to build it, one
        request at a time on a thread of its own: the answer is handed over by `take_field_versions`."""
        wanted = self._node.wanted_field()
        if wanted is None or (self._building is not None and self._building.is_alive()) \
                or time.monotonic() < self._retry_at:
            return
        base_id, request = wanted
        self._building = threading.Thread(target=self._build, args=(base_id, request), name="field-version",
                                          daemon=True)
        self._building.start()

    def _build(self, base_id: str, request: FieldBuild) -> None:
        try:
            built = None
            for reply in self._session.get(field_build_key(base_id), payload=encode(request),
                                           timeout=FIELD_BUILD_TIMEOUT_S):
                if reply.ok is not None:
                    built = decode(reply.ok.payload.to_bytes(), FieldBuilt)
                    break
            if built is None or built.error:
                self._failed()
                self._log.warning("field for map version %d: %s", request.map_version,
                                  "no field service answered" if built is None else built.error)
                if built is not None and "stale" in built.error:     # a map update this planner missed
                    update = fetch_map(self._session, GOAL_INFO_TIMEOUT_S)
                    with self._lock:
                        self._maps += [update] if update is not None else []
                return
            info = FieldClient(self._session, built.field_id).info(timeout_s=FIELD_CHECK_TIMEOUT_S)
        except (FieldQueryError, InputError) as exc:
            self._failed()
            self._log.warning("field for map version %d: %s", request.map_version, exc)
            return
        except Exception:       # a closing session: the next cycle asks again
            self._failed()
            self._log.debug("asking for a field failed", exc_info=True)
            return
        with self._lock:
            self._built.append((built.field_id, info))

    def _failed(self) -> None:
        self._counters.increment("field_builds_failed")
        self._retry_at = time.monotonic() + FIELD_BUILD_RETRY_S

    def take_field_versions(self) -> None:
        """Hand the fields built for newer map versions to the node (one of an older version is refused there)."""
        with self._lock:
            built, self._built = self._built, []
            maps, self._maps = self._maps, []
        for update in maps:
            if self._node.on_map(update):
                self._log.info("map version %d from the fleet (an update missed)", update.map_version)
        for field_id, info in built:
            try:
                self._node.on_field_version(field_id, info)
            except InputError as exc:
                self._log.warning("field %r refused: %s", field_id, exc)
                continue
            self._log.info("now guided by field %r (map version %d)", field_id, self._node.map_version)
