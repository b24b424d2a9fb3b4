"""Foxglove visualization messages (JSON objects of `foxglove_schemas`) made from scenes and wire messages.

Everything is in the world frame `world` (z up, metres). Entities carry a zero lifetime: each stays until an
entity with the same id on the same topic replaces it. Coordinates are rounded to `VizConfig.decimals` places
(0.1 mm by default) to keep the JSON small; the raw channels keep the exact values.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hfmpc.common import trajectory
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Goal, Pose, Trajectory
from hfmpc.common.scene import Scene
from hfmpc.common.foxglove_schemas import LINE_LIST, LINE_STRIP

FRAME_ID = "world"
IDENTITY_XYZW = (0.0, 0.0, 0.0, 1.0)

OBSTACLE_RGBA = (0.55, 0.55, 0.6, 0.8)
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
    decimals: int = 4                   # coordinate rounding in the JSON

    def __post_init__(self) -> None:
        for name in ("executed_period_s", "executed_window_s", "executed_spacing_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                    and value > 0):
                raise InputError(f"VizConfig.{name}", value, "must be a finite number > 0")
        for name, lo, hi in (("planned_samples_per_stage", 1, 100), ("decimals", 1, 12)):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi):
                raise InputError(f"VizConfig.{name}", value, f"must be an integer in [{lo}, {hi}]")


# ------------------------------------------------------------------------------------------------------ pieces

def timestamp(stamp_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _xyz(values: Sequence[float], decimals: int) -> dict[str, float]:
    return {"x": round(float(values[0]), decimals), "y": round(float(values[1]), decimals),
            "z": round(float(values[2]), decimals)}


def _rgba(rgba: tuple[float, float, float, float]) -> dict[str, float]:
    return dict(zip("rgba", rgba))


def _pose(position: Sequence[float], orientation_xyzw: Sequence[float], decimals: int) -> dict[str, Any]:
    return {"position": _xyz(position, decimals),
            "orientation": {axis: float(value) for axis, value in zip("xyzw", orientation_xyzw)}}


def _line(kind: int, points: np.ndarray, rgba: tuple[float, float, float, float], thickness_m: float,
          decimals: int) -> dict[str, Any]:
    return {"type": kind, "pose": _pose((0.0, 0.0, 0.0), IDENTITY_XYZW, decimals), "thickness": thickness_m,
            "scale_invariant": False, "points": [_xyz(p, decimals) for p in points], "color": _rgba(rgba),
            "colors": [], "indices": []}


def entity(entity_id: str, stamp_ns: int, *, cubes: Iterable[dict] = (), spheres: Iterable[dict] = (),
           lines: Iterable[dict] = (), metadata: dict[str, str] | None = None) -> dict[str, Any]:
    """A foxglove.SceneEntity in the world frame with every list the schema requires."""
    return {"timestamp": timestamp(stamp_ns), "frame_id": FRAME_ID, "id": entity_id,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
            "metadata": [{"key": k, "value": v} for k, v in (metadata or {}).items()],
            "arrows": [], "cubes": list(cubes), "spheres": list(spheres), "cylinders": [], "lines": list(lines),
            "triangles": [], "texts": [], "models": []}


def scene_update(entities: Iterable[dict]) -> dict[str, Any]:
    return {"deletions": [], "entities": list(entities)}


# ---------------------------------------------------------------------------------------------------- messages

def pose_in_frame(pose: Pose, decimals: int = VizConfig.decimals) -> dict[str, Any]:
    """foxglove.PoseInFrame of the vehicle, stamped with the capture time."""
    return {"timestamp": timestamp(pose.capture_ns), "frame_id": FRAME_ID,
            "pose": _pose(pose.position_m, pose.orientation_xyzw, decimals)}


def _box_edges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The 12 edges of an axis-aligned box as 24 points (LINE_LIST)."""
    corners = np.array([[(hi if (k >> axis) & 1 else lo)[axis] for axis in range(3)] for k in range(8)])
    pairs = [(a, a | (1 << axis)) for a in range(8) for axis in range(3) if not (a >> axis) & 1]
    return np.array([corners[i] for pair in pairs for i in pair])


def goal_sphere(center_m: Sequence[float], radius_m: float, decimals: int = VizConfig.decimals) -> dict[str, Any]:
    diameter = round(2.0 * float(radius_m), decimals)
    return {"pose": _pose(center_m, IDENTITY_XYZW, decimals), "size": {"x": diameter, "y": diameter, "z": diameter},
            "color": _rgba(GOAL_RGBA)}


def scene_entities(scene: Scene, stamp_ns: int, decimals: int = VizConfig.decimals) -> list[dict[str, Any]]:
    """The scene as three entities: `obstacles` (a cube per raw box), `workspace` (its edges), `goal` (the ball)."""
    cubes = [{"pose": _pose((lo + hi) / 2.0, IDENTITY_XYZW, decimals), "size": _xyz(hi - lo, decimals),
              "color": _rgba(OBSTACLE_RGBA)} for lo, hi in zip(scene.obstacles_lo, scene.obstacles_hi)]
    edges = _line(LINE_LIST, _box_edges(scene.workspace_min, scene.workspace_max), WORKSPACE_RGBA,
                  WORKSPACE_THICKNESS_M, decimals)
    return [
        entity("obstacles", stamp_ns, cubes=cubes, metadata={"scene": scene.name, "boxes": str(len(cubes))}),
        entity("workspace", stamp_ns, lines=[edges]),
        entity("goal", stamp_ns, spheres=[goal_sphere(scene.goal.center, scene.goal.radius, decimals)]),
    ]


def goal_entity(goal: Goal, decimals: int = VizConfig.decimals) -> dict[str, Any]:
    """The commanded goal ball of a Goal message."""
    return entity("goal", goal.stamp_ns, spheres=[goal_sphere(goal.center_m, goal.radius_m, decimals)],
                  metadata={"field_id": goal.field_id})


def planned_positions(plan: Trajectory, samples_per_stage: int) -> np.ndarray:
    """Positions along the plan, exactly sampled (the plan's own jerk rollout) at `samples_per_stage` per stage."""
    rollout = trajectory.Segments.from_plan(plan.x0, 0.0, plan.dt_s, plan.jerk_mps3)
    times = np.linspace(0.0, rollout.end_s, plan.stages * samples_per_stage + 1)
    positions, _velocity, _acceleration, _jerk = rollout.sample(times)
    return positions


def planned_path_entity(plan: Trajectory, config: VizConfig) -> dict[str, Any]:
    line = _line(LINE_STRIP, planned_positions(plan, config.planned_samples_per_stage), PLANNED_RGBA,
                 PATH_THICKNESS_M, config.decimals)
    return entity("planned", plan.stamp_ns, lines=[line],
                  metadata={"plan_id": str(plan.plan_id), "method": plan.method,
                            "committed_stages": str(plan.committed_stages)})


class ExecutedPath:
    """Recent vehicle positions, thinned in receive time; `update` returns a line-strip entity when one is due."""

    def __init__(self, config: VizConfig):
        self._config = config
        self._points: deque[tuple[int, np.ndarray]] = deque()   # (receive ns, position)
        self._last_sent_ns: int | None = None

    def update(self, pose: Pose, log_time_ns: int) -> dict[str, Any] | None:
        cfg = self._config
        if not self._points or log_time_ns - self._points[-1][0] >= cfg.executed_spacing_s * 1e9:
            self._points.append((log_time_ns, pose.position_m))
        while log_time_ns - self._points[0][0] > cfg.executed_window_s * 1e9:
            self._points.popleft()
        if self._last_sent_ns is not None and log_time_ns - self._last_sent_ns < cfg.executed_period_s * 1e9:
            return None
        self._last_sent_ns = log_time_ns
        points = [p for _t, p in self._points]
        if self._points[-1][0] != log_time_ns:      # the newest pose, even when thinning skipped it
            points.append(pose.position_m)
        points = np.array(points)
        line = _line(LINE_STRIP, points, EXECUTED_RGBA, PATH_THICKNESS_M, cfg.decimals)
        return entity("executed", pose.capture_ns, lines=[line])
