"""Goal and map changes inside an in-process episode (`hfmpc sim --events`, docs/reference.md): the same rules as
the distributed stack (docs/architecture.md, "New goals" and "Map changes"), on the episode's clock, so that
experiments with changes stay deterministic.

- A goal event is checked on the newest map (a goal no plan may end in is refused, with the reason); its field is
  built at once and is in use `field_delay_s` later (the field service's build, online).
- A map event makes the next map version (`hfmpc.common.map_state.edited`; a name already there, or not there to
  remove, is refused). From the next cycle the planner's half-spaces and the validator avoid the union of the
  boxes of the field's version and of the newest; the executing reference is rechecked at once against the newest
  boxes (`hfmpc.common.map_brake.earliest_brake`) and, if unsafe, replaced by the earliest certified braking (or
  the earliest, reported uncertified). The field of the goal on the new map is in use `field_delay_s` later.
- A field of an older map version than the one in use is refused when its time comes (`stale`).
Each event's outcome is recorded (`log`): taken or refused with the reason, the braking it caused, and when its
field came into use.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hfmpc.common.braking import braking_tail
from hfmpc.common.errors import InputError
from hfmpc.common.map_brake import BRAKE_STAGE_S, earliest_brake
from hfmpc.common.map_state import MapState, edited
from hfmpc.common.reference import ExecutingReference, at_rest
from hfmpc.common.trajectory import Segments
from hfmpc.common.scene import GoalRegion, Scene, reachable_goal
from hfmpc.common.validate import ValidatorConfig, ValidatorGeometry
from hfmpc.services.planner.events import Events

DirectionsFn = Callable[[np.ndarray], np.ndarray]
FieldBuilder = Callable[[Scene], DirectionsFn]     # the field of a scene's goal over its boxes, as directions


@dataclass(frozen=True)
class _Pending:
    t_s: float
    directions: DirectionsFn
    goal: GoalRegion
    version: int
    entry: dict


class EpisodeUpdates:
    """The goal, the map versions and the field in use of an episode, as the events change them."""

    def __init__(self, scene: Scene, events: Events, build: FieldBuilder, directions: DirectionsFn, dt_s: float,
                 validator: ValidatorConfig):
        self._scene, self._events, self._build, self._dt_s, self._validator = scene, events, build, dt_s, validator
        self.map = MapState(scene)
        self.goal: GoalRegion = scene.goal
        self.directions = directions
        self.field_version = 0
        self._wanted_goal = scene.goal         # the newest goal taken (its field may still be building)
        self._pending: list[_Pending] = []
        self._next = 0
        self.log: list[dict] = []
        self.braking_from_s = -np.inf      # the start of the last braking a map change made

    @property
    def goal_scene(self) -> Scene:
        """The scene with the goal in use (its own boxes: what the episode's metrics are about)."""
        return dataclasses.replace(self._scene, goal=self.goal)

    @property
    def planning_scene(self) -> Scene:
        return dataclasses.replace(self.map.scene_at(self.field_version, self.map.version), goal=self.goal)

    @property
    def geometry(self) -> ValidatorGeometry:
        return ValidatorGeometry.from_scene(self.planning_scene)

    @property
    def present_scene(self) -> Scene:
        """The boxes standing now (the newest map's): what a collision is judged against."""
        return dataclasses.replace(self.map.scene_at(self.map.version), goal=self.goal)

    def advance(self, t_s: float, reference: ExecutingReference) -> bool:
        """Take the events due at `t_s` and the fields whose time has come; True when what plans are checked
        against changed (the planner and the validator must be made again)."""
        changed = False
        while self._next < len(self._events.events) and self._events.events[self._next].t_s <= t_s + 1e-9:
            event = self._events.events[self._next]
            self._next += 1
            entry = {**event.describe(), "outcome": "taken"}
            self.log.append(entry)
            try:
                if event.kind == "goal":
                    self._take_goal(event, t_s, entry)
                else:
                    changed |= self._take_map(event, t_s, reference, entry)
            except InputError as exc:
                entry["outcome"] = f"refused: {exc}"
        for pending in [p for p in self._pending if p.t_s <= t_s + 1e-9]:
            self._pending.remove(pending)
            if pending.version < self.field_version:
                pending.entry["field"] = {"outcome": "stale", "map_version": pending.version}
                continue
            self.directions, self.goal, self.field_version = pending.directions, pending.goal, pending.version
            pending.entry["field"] = {"in_use_s": t_s, "map_version": pending.version}
            changed = True
        return changed

    def _take_goal(self, event, t_s: float, entry: dict) -> None:
        goal = reachable_goal(self.map.scene_at(self.map.version), event.center_m, event.radius_m, "goal")
        self._wanted_goal = goal
        self._schedule(goal, t_s, entry)

    def _take_map(self, event, t_s: float, reference: ExecutingReference, entry: dict) -> bool:
        if event.kind == "add_box":
            update = edited(self.map.latest_update, add=(event.name, event.box_min_m, event.box_max_m))
        else:
            update = edited(self.map.latest_update, remove=event.name)
        self.map.apply(update)
        entry["map_version"] = update.map_version
        if reference.has_plan:
            newest = self.map.union_geometry(self.map.version)
            choice = earliest_brake(reference, t_s, 0.0, self._dt_s, newest, self._validator)
            if not choice.safe:
                entry["brake"] = {"t_s": choice.t_s, "certified": choice.certified,
                                  "clearance_m": float(choice.margin_m)}
                if choice.t_s is not None:
                    reference.follow(_brake(choice.t_s, choice.state, reference), -1)
                    self.braking_from_s = choice.t_s
        try:
            goal = reachable_goal(self.map.scene_at(self.map.version), self._wanted_goal.center,
                                  self._wanted_goal.radius, "goal")
        except InputError as exc:       # the new boxes cover the goal: the field of the old map stays
            entry["field"] = {"outcome": f"refused: {exc}"}
            return True
        self._schedule(goal, t_s, entry)
        return True

    def _schedule(self, goal: GoalRegion, t_s: float, entry: dict) -> None:
        version = self.map.version
        scene = dataclasses.replace(self.map.scene_at(version), goal=goal)
        self._pending.append(_Pending(t_s + self._events.field_delay_s, self._build(scene), goal, version, entry))


def _brake(t_s: float, state: np.ndarray, reference: ExecutingReference) -> Segments:
    """The braking tail of `state` from `t_s` as segments (a state at rest: one stage held)."""
    tail = braking_tail(state, reference.braking)
    if tail.empty:
        return Segments(np.array([t_s]), np.array([BRAKE_STAGE_S]), at_rest(state[0:3])[None, :], np.zeros((1, 3)))
    return tail.trajectory(t_s)
