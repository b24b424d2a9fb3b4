"""Foxglove visualization messages (foxglove-sdk's `foxglove.messages`, protobuf) made from scenes and wire messages.

Everything is in the world frame `world` (z up, metres). Entities carry a zero lifetime: each stays until an
entity with the same id on the same topic replaces it. The SDK's message classes are write-only (no getters):
what a message holds is read back by decoding `msg.encode()` with its `get_schema()` (as any log reader does).
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from foxglove.messages import (ArrowPrimitive, Color, CubePrimitive, Duration, KeyValuePair, LinePrimitive,
                               LinePrimitiveLineType, Point3, Pose as FoxglovePose, PoseInFrame, Quaternion,
                               SceneEntity, SceneUpdate, SpherePrimitive, Timestamp, Vector3)

from hfmpc.common import trajectory
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Goal, MapUpdate, Pose, Trajectory
from hfmpc.common.scene import Scene

FRAME_ID = "world"
IDENTITY_XYZW = (0.0, 0.0, 0.0, 1.0)
_MAX_TIMESTAMP_S = 2 ** 32     # foxglove Timestamp seconds are uint32

OBSTACLE_RGBA = (0.55, 0.55, 0.6, 0.8)
ADDED_RGBA = (0.69, 0.36, 0.84, 0.7)        # boxes that appeared while flying (hfmpc map)
WORKSPACE_RGBA = (0.2, 0.2, 0.2, 1.0)
GOAL_RGBA = (0.1, 0.8, 0.2, 0.5)
PLANNED_RGBA = (0.1, 0.4, 1.0, 1.0)
EXECUTED_RGBA = (1.0, 0.45, 0.0, 1.0)
PATH_THICKNESS_M = 0.02
WORKSPACE_THICKNESS_M = 0.01


@dataclass(frozen=True)
class VizConfig:
    executed_period_s: float = 0.5      # the executed path is re-sent at most this often (a few Hz)
    executed_window_s: float = 30.0     # ... showing the poses of this recent past
    executed_spacing_s: float = 0.1     # ... at least this far apart in receive time
    planned_samples_per_stage: int = 4  # line-strip points per planned stage (plus the start point)

    def __post_init__(self) -> None:
        for name in ("executed_period_s", "executed_window_s", "executed_spacing_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                    and value > 0):
                raise InputError(f"VizConfig.{name}", value, "must be a finite number > 0")
        value = self.planned_samples_per_stage
        if not (isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= 100):
            raise InputError("VizConfig.planned_samples_per_stage", value, "must be an integer in [1, 100]")


# ------------------------------------------------------------------------------------------------------ pieces

def timestamp(stamp_ns: int) -> Timestamp:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    if not 0 <= sec < _MAX_TIMESTAMP_S:
        raise InputError("stamp_ns", stamp_ns, "outside the Foxglove timestamp range [0, 2^32) s")
    return Timestamp(sec=sec, nsec=nsec)


def point3(values: Sequence[float]) -> Point3:
    return Point3(x=float(values[0]), y=float(values[1]), z=float(values[2]))


def vector3(values: Sequence[float]) -> Vector3:
    return Vector3(x=float(values[0]), y=float(values[1]), z=float(values[2]))


def color(rgba: Sequence[float]) -> Color:
    return Color(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3]))


def pose(position: Sequence[float], orientation_xyzw: Sequence[float] = IDENTITY_XYZW) -> FoxglovePose:
    x, y, z, w = (float(v) for v in orientation_xyzw)
    return FoxglovePose(position=vector3(position), orientation=Quaternion(x=x, y=y, z=z, w=w))


def line(kind: LinePrimitiveLineType, points: np.ndarray, rgba: Sequence[float], thickness_m: float
         ) -> LinePrimitive:
    return LinePrimitive(type=kind, pose=pose((0.0, 0.0, 0.0)), thickness=thickness_m, scale_invariant=False,
                         points=[point3(p) for p in points], color=color(rgba))


def entity(entity_id: str, stamp_ns: int, *, cubes: Iterable[CubePrimitive] = (),
           spheres: Iterable[SpherePrimitive] = (), lines: Iterable[LinePrimitive] = (),
           arrows: Iterable[ArrowPrimitive] = (), metadata: dict[str, str] | None = None) -> SceneEntity:
    """A foxglove.SceneEntity in the world frame that stays until replaced (zero lifetime)."""
    return SceneEntity(timestamp=timestamp(stamp_ns), frame_id=FRAME_ID, id=entity_id,
                       lifetime=Duration(sec=0, nsec=0), frame_locked=False,
                       metadata=[KeyValuePair(key=k, value=v) for k, v in (metadata or {}).items()],
                       arrows=list(arrows), cubes=list(cubes), spheres=list(spheres), lines=list(lines))


def scene_update(entities: Iterable[SceneEntity]) -> SceneUpdate:
    return SceneUpdate(deletions=[], entities=list(entities))


# ---------------------------------------------------------------------------------------------------- messages

def pose_in_frame(vehicle_pose: Pose) -> PoseInFrame:
    """foxglove.PoseInFrame of the vehicle, stamped with the capture time."""
    return PoseInFrame(timestamp=timestamp(vehicle_pose.capture_ns), frame_id=FRAME_ID,
                       pose=pose(vehicle_pose.position_m, vehicle_pose.orientation_xyzw))


def _box_edges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The 12 edges of an axis-aligned box as 24 points (LINE_LIST)."""
    corners = np.array([[(hi if (k >> axis) & 1 else lo)[axis] for axis in range(3)] for k in range(8)])
    pairs = [(a, a | (1 << axis)) for a in range(8) for axis in range(3) if not (a >> axis) & 1]
    return np.array([corners[i] for pair in pairs for i in pair])


def goal_sphere(center_m: Sequence[float], radius_m: float) -> SpherePrimitive:
    diameter = 2.0 * float(radius_m)
    return SpherePrimitive(pose=pose(center_m), size=vector3((diameter, diameter, diameter)), color=color(GOAL_RGBA))


def scene_entities(scene: Scene, stamp_ns: int) -> list[SceneEntity]:
    """The scene as three entities: `obstacles` (a cube per raw box), `workspace` (its edges), `goal` (the ball)."""
    cubes = [CubePrimitive(pose=pose((lo + hi) / 2.0), size=vector3(hi - lo), color=color(OBSTACLE_RGBA))
             for lo, hi in zip(scene.obstacles_lo, scene.obstacles_hi)]
    edges = line(LinePrimitiveLineType.LineList, _box_edges(scene.workspace_min, scene.workspace_max),
                 WORKSPACE_RGBA, WORKSPACE_THICKNESS_M)
    return [
        entity("obstacles", stamp_ns, cubes=cubes, metadata={"scene": scene.name, "boxes": str(len(cubes))}),
        entity("workspace", stamp_ns, lines=[edges]),
        entity("goal", stamp_ns, spheres=[goal_sphere(scene.goal.center, scene.goal.radius)]),
    ]


def added_boxes_entity(update: MapUpdate, stamp_ns: int) -> SceneEntity:
    """`added_boxes`: a cube per box the map version `update` holds beyond the scene's."""
    cubes = [CubePrimitive(pose=pose((lo + hi) / 2.0), size=vector3(hi - lo), color=color(ADDED_RGBA))
             for lo, hi in zip(update.min_m, update.max_m)]
    return entity("added_boxes", stamp_ns, cubes=cubes,
                  metadata={"map_version": str(update.map_version), "boxes": ", ".join(update.names)})


def goal_entity(goal: Goal) -> SceneEntity:
    """The commanded goal ball of a Goal message."""
    return entity("goal", goal.stamp_ns, spheres=[goal_sphere(goal.center_m, goal.radius_m)],
                  metadata={"field_id": goal.field_id})


def planned_positions(plan: Trajectory, samples_per_stage: int) -> np.ndarray:
    """Positions along the plan, exactly sampled (the plan's own jerk rollout) at `samples_per_stage` per stage."""
    rollout = trajectory.Segments.from_plan(plan.x0, 0.0, plan.dt_s, plan.jerk_mps3)
    times = np.linspace(0.0, rollout.end_s, plan.stages * samples_per_stage + 1)
    positions, _velocity, _acceleration, _jerk = rollout.sample(times)
    return positions


def planned_path_entity(plan: Trajectory, config: VizConfig, *, entity_id: str = "planned",
                        rgba: Sequence[float] = PLANNED_RGBA, metadata: dict[str, str] | None = None) -> SceneEntity:
    """The plan's sampled positions as a line strip; `metadata` adds to the plan's id, method and commitment."""
    strip = line(LinePrimitiveLineType.LineStrip, planned_positions(plan, config.planned_samples_per_stage), rgba,
                 PATH_THICKNESS_M)
    return entity(entity_id, plan.stamp_ns, lines=[strip],
                  metadata={"plan_id": str(plan.plan_id), "method": plan.method,
                            "committed_stages": str(plan.committed_stages), **(metadata or {})})


class ExecutedPath:
    """Recent vehicle positions, thinned in receive time; `update` returns a line-strip entity when one is due."""

    def __init__(self, config: VizConfig):
        self._config = config
        self._points: deque[tuple[int, np.ndarray]] = deque()   # (receive ns, position)
        self._last_sent_ns: int | None = None

    def update(self, vehicle_pose: Pose, log_time_ns: int) -> SceneEntity | None:
        cfg = self._config
        if not self._points or log_time_ns - self._points[-1][0] >= cfg.executed_spacing_s * 1e9:
            self._points.append((log_time_ns, vehicle_pose.position_m))
        while log_time_ns - self._points[0][0] > cfg.executed_window_s * 1e9:
            self._points.popleft()
        if self._last_sent_ns is not None and log_time_ns - self._last_sent_ns < cfg.executed_period_s * 1e9:
            return None
        self._last_sent_ns = log_time_ns
        points = [p for _t, p in self._points]
        if self._points[-1][0] != log_time_ns:      # the newest pose, even when thinning skipped it
            points.append(vehicle_pose.position_m)
        strip = line(LinePrimitiveLineType.LineStrip, np.array(points), EXECUTED_RGBA, PATH_THICKNESS_M)
        return entity("executed", vehicle_pose.capture_ns, lines=[strip])
