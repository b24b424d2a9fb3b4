"""The live view's state (no Zenoh, no server): decoded messages in, Foxglove payloads out.

`LiveView.on_message` turns one message into the outputs it changes; outputs marked `latched` are the current
picture (scene, goal, plans, executed path, slice, statuses) that a client subscribing later must still get, the
others are a stream (pose, setpoint). The field slice is asked for by the caller (it owns the Zenoh session):
`slice_request()` says where to query, `on_slice()` turns the answer into arrows.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.messages import (FieldInfo, Goal, MapUpdate, Message, Pose, Setpoint, Status, Trajectory,
                                   Verdict)
from hfmpc.common.scene import Scene
from hfmpc.common.topics import validate_id, validate_vehicle
from hfmpc.common import viz_scene as viz
from hfmpc.services.viz import payloads

PROBLEM_STATES = {"fault": "error", "degraded": "warning"}    # service state -> Foxglove problem level


class Output(NamedTuple):
    stream: str
    key: str                # what a latched output replaces: its entity id, or the service of a status
    payload: Any            # a foxglove-sdk message, or the JSON object of a status
    log_time_ns: int
    latched: bool


class Problem(NamedTuple):
    """A service's fault shown in Foxglove's problems list (`level` None: cleared)."""
    service: str
    level: str | None       # "error" | "warning" | None
    message: str


@dataclass(frozen=True, eq=False)
class SliceRequest:
    field_id: str
    points_m: np.ndarray
    arrow_length_m: float


class LiveView:
    """What the viz shows of vehicle `vehicle`; `field_id` guides the slice until a Goal names another field."""

    def __init__(self, vehicle: str, field_id: str, scene: Scene | None = None, *,
                 viz_config: viz.VizConfig = viz.VizConfig(), slice_config: payloads.SliceConfig =
                 payloads.SliceConfig()):
        if scene is not None and not isinstance(scene, Scene):
            raise InputError("scene", type(scene).__name__, "expected a Scene or None")
        if not isinstance(viz_config, viz.VizConfig):
            raise InputError("viz_config", type(viz_config).__name__, "expected a VizConfig")
        if not isinstance(slice_config, payloads.SliceConfig):
            raise InputError("slice_config", type(slice_config).__name__, "expected a SliceConfig")
        self.vehicle = validate_vehicle(vehicle)
        self.field_id = validate_id("field_id", field_id)
        self._scene = scene
        self._map_version = 0
        self._viz = viz_config
        self._slice = slice_config
        self._executed = viz.ExecutedPath(viz_config)
        self._candidate: Trajectory | None = None
        self._verdicts: dict[int, Verdict] = {}     # recent verdicts by plan id (one may overtake its candidate)
        self._last_pose: Pose | None = None
        self._domain: tuple[np.ndarray, np.ndarray] | None = None    # the field's box, from its FieldInfo
        self._own_seq = itertools.count()

    # --- messages ---------------------------------------------------------------------------------------------
    def scene_outputs(self, stamp_ns: int) -> list[Output]:
        """The scene's obstacles, workspace and goal (none without a scene)."""
        if self._scene is None:
            return []
        entities = viz.scene_entities(self._scene, stamp_ns)
        return [Output("scene", "scene", viz.scene_update(entities), stamp_ns, True)]

    def on_message(self, topic_name: str, service: str | None, msg: Message, receive_ns: int
                   ) -> list[Output | Problem]:
        """Outputs for one decoded message of topic `topic_name` (see hfmpc.common.topics.TOPICS); `service` is the
        key's service id for `status`."""
        handler = {"pose": self._pose, "candidate": self._candidate_plan, "verdict": self._verdict,
                   "accepted": self._accepted, "setpoint": self._setpoint, "goal": self._goal,
                   "map_update": self._map,
                   "status": lambda m, t: self._status(m, t, service)}.get(topic_name)
        if handler is None:
            raise InputError("topic_name", topic_name, "not a topic the viz shows")
        return handler(msg, receive_ns)

    def _pose(self, pose: Pose, receive_ns: int) -> list[Output]:
        self._last_pose = pose
        out = [Output("vehicle", "vehicle", viz.pose_in_frame(pose), receive_ns, False)]
        path = self._executed.update(pose, receive_ns)
        if path is not None:
            out.append(Output("executed_path", "executed", viz.scene_update([path]), receive_ns, True))
        return out

    def _candidate_plan(self, plan: Trajectory, receive_ns: int) -> list[Output]:
        self._candidate = plan
        return [self._candidate_output(receive_ns)]

    def _verdict(self, verdict: Verdict, receive_ns: int) -> list[Output]:
        self._verdicts[verdict.plan_id] = verdict
        while len(self._verdicts) > 8:
            del self._verdicts[min(self._verdicts)]
        if self._candidate is None or self._candidate.plan_id != verdict.plan_id:
            return []
        return [self._candidate_output(receive_ns)]

    def _candidate_output(self, receive_ns: int) -> Output:
        plan = self._candidate
        entity = payloads.candidate_entity(plan, self._verdicts.get(plan.plan_id), self._viz)
        return Output("candidate", "candidate", viz.scene_update([entity]), receive_ns, True)

    def _accepted(self, plan: Trajectory, receive_ns: int) -> list[Output]:
        entity = viz.planned_path_entity(plan, self._viz)
        return [Output("planned_path", "planned", viz.scene_update([entity]), receive_ns, True)]

    def _setpoint(self, setpoint: Setpoint, receive_ns: int) -> list[Output]:
        return [Output("setpoint", "setpoint", payloads.setpoint_pose(setpoint), receive_ns, False)]

    def _goal(self, goal: Goal, receive_ns: int) -> list[Output]:
        """The goal ball; the slice follows the goal's field when its id can name a key (a goal with an id
        like `a/b` cannot be planned for either, so the slice stays on the current field)."""
        try:
            field_id = validate_id("field_id", goal.field_id)
        except InputError:
            field_id = self.field_id
        if field_id != self.field_id:
            self.field_id = field_id
            self._domain = None         # another field: its extent is asked for again
        entity = viz.goal_entity(goal)
        return [Output("goal", "goal", viz.scene_update([entity]), receive_ns, True)]

    def _map(self, update: MapUpdate, receive_ns: int) -> list[Output]:
        """The boxes added while flying, as of the newest map version (an older one changes nothing)."""
        if update.map_version <= self._map_version:
            return []
        self._map_version = update.map_version
        entity = viz.added_boxes_entity(update, receive_ns)
        return [Output("scene", "added_boxes", viz.scene_update([entity]), receive_ns, True)]

    def _status(self, status: Status, receive_ns: int, service: str | None) -> list[Output | Problem]:
        if service is None:
            raise InputError("service", service, "a status output needs the key's service id")
        level = PROBLEM_STATES.get(status.state)
        problem = Problem(service, level, f"{service}: {status.state}" + (f": {status.fault}" if status.fault else ""))
        return [Output("status", service, payloads.status_json(status, service), receive_ns, True), problem]

    def own_status(self, state: str, counters: dict[str, int], stamp_ns: int) -> Output:
        """The viz's own Status (it publishes nothing on Zenoh, so it shows its counters here)."""
        status = Status(stamp_ns=stamp_ns, seq=next(self._own_seq), service="viz", state=state,
                        counters=counters, fault="")
        return Output("status", "viz", payloads.status_json(status, "viz"), stamp_ns, True)

    # --- field slice ------------------------------------------------------------------------------------------
    @property
    def needs_field_info(self) -> bool:
        return self._domain is None

    def set_field_info(self, info: FieldInfo) -> None:
        """The domain of the served field `info` describes (the slice's xy extent)."""
        if not isinstance(info, FieldInfo):
            raise InputError("info", type(info).__name__, "expected a FieldInfo")
        if info.field_id != self.field_id:
            raise InputError("info.field_id", info.field_id, f"the slice follows field {self.field_id!r}")
        lo = np.array(info.origin_m)
        self._domain = (lo, lo + info.resolution_m * np.array(info.shape, dtype=np.float64))

    def slice_request(self) -> SliceRequest | None:
        """Where to query directions now: a horizontal slice through the last pose (None before a pose or
        before the field's extent is known)."""
        if self._domain is None or self._last_pose is None:
            return None
        grid = payloads.slice_grid(*self._domain, float(self._last_pose.position_m[2]), self._slice)
        return SliceRequest(self.field_id, grid.points_m, self._slice.arrow_fraction * min(grid.spacing_m))

    def on_slice(self, request: SliceRequest, directions: np.ndarray, stamp_ns: int) -> Output:
        entity = payloads.field_slice_entity(request.points_m, directions, request.arrow_length_m, stamp_ns,
                                             request.field_id)
        return Output("field_slice", "field_slice", viz.scene_update([entity]), stamp_ns, True)
