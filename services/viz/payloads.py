"""Foxglove channel payloads of the live view (foxglove-sdk messages; the status stream a JSON object): the
recorder's visualization pieces (`hfmpc.common.viz_scene`) for what the log shows too, plus what only the live
view shows — the current candidate coloured by its verdict, the setpoint, field directions on a horizontal slice
(arrows), service status.

World frame `world` (z up, m). Channel names follow the log (`viz/scene`, `viz/<v>/<stream>`), so that one
Foxglove layout serves a live flight and its MCAP.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove.messages import ArrowPrimitive, PoseInFrame, SceneEntity, SceneUpdate

from hfmpc.common.errors import InputError
from hfmpc.common.mcap_log import VIZ_SCENE_TOPIC, VIZ_STREAMS, viz_topic
from hfmpc.common.messages import MAX_QUERY_POINTS, Setpoint, Status, Trajectory, Verdict
from hfmpc.common.topics import validate_vehicle
from hfmpc.common import viz_scene as viz

STATUS_SCHEMA_NAME = "hfmpc.ServiceStatus"
STATUS_SCHEMA: dict[str, Any] = {
    "title": STATUS_SCHEMA_NAME, "description": "The latest Status of one hfmpc service", "type": "object",
    "properties": {"timestamp": {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                                  "nsec": {"type": "integer", "minimum": 0}}},
                   "service": {"type": "string"}, "state": {"type": "string"}, "fault": {"type": "string"},
                   "seq": {"type": "integer", "minimum": 0},
                   "counters": {"type": "object", "additionalProperties": {"type": "integer"}}},
    "required": ["timestamp", "service", "state", "fault", "seq", "counters"],
}

# stream -> its foxglove-sdk message class (protobuf), None for the JSON status; the first four are the
# recorder's per-vehicle streams (same topics, same content).
STREAM_MESSAGES: dict[str, type | None] = {
    "vehicle": PoseInFrame, "goal": SceneUpdate, "planned_path": SceneUpdate, "executed_path": SceneUpdate,
    "scene": SceneUpdate, "candidate": SceneUpdate, "setpoint": PoseInFrame, "field_slice": SceneUpdate,
    "status": None,
}
STREAMS = tuple(STREAM_MESSAGES)

PENDING_RGBA = (0.9, 0.8, 0.1, 1.0)      # a candidate the validator has not judged yet
ACCEPTED_RGBA = (0.1, 0.8, 0.3, 1.0)
REJECTED_RGBA = (0.9, 0.1, 0.1, 1.0)
DOWN_RGBA = (0.1, 0.3, 1.0, 0.9)         # slice arrows: colour runs from descending ...
LEVEL_RGBA = (0.2, 0.75, 0.3, 0.9)       # ... through level ...
UP_RGBA = (1.0, 0.2, 0.1, 0.9)           # ... to climbing guidance
ARROW_HEAD_FRACTION = 0.3                # of the arrow's length
ARROW_SHAFT_DIAMETER_FRACTION = 0.08
ARROW_HEAD_DIAMETER_FRACTION = 0.2


def schema_name(stream: str) -> str:
    """The schema name a stream's channel carries, e.g. `foxglove.SceneUpdate`."""
    if stream not in STREAM_MESSAGES:
        raise InputError("stream", stream, f"must be one of {', '.join(STREAMS)}")
    message = STREAM_MESSAGES[stream]
    return STATUS_SCHEMA_NAME if message is None else message.get_schema().name


def topic(vehicle: str, stream: str) -> str:
    """Foxglove topic of `stream`: the log's name where the recorder writes the same stream."""
    if stream not in STREAM_MESSAGES:
        raise InputError("stream", stream, f"must be one of {', '.join(STREAMS)}")
    if stream == "scene":
        return VIZ_SCENE_TOPIC
    if stream in VIZ_STREAMS:
        return viz_topic(vehicle, stream)
    return f"viz/{validate_vehicle(vehicle)}/{stream}"


# ------------------------------------------------------------------------------------------------ plans

def candidate_entity(plan: Trajectory, verdict: Verdict | None, config: viz.VizConfig) -> SceneEntity:
    """The candidate's sampled positions (as the recorder draws accepted plans), coloured by its verdict."""
    if verdict is not None and verdict.plan_id != plan.plan_id:
        raise InputError("verdict.plan_id", verdict.plan_id, f"judges another plan than {plan.plan_id}")
    rgba = PENDING_RGBA if verdict is None else ACCEPTED_RGBA if verdict.accepted else REJECTED_RGBA
    judged = "pending" if verdict is None else "accepted" if verdict.accepted else "rejected"
    metadata = {"x0_source": plan.x0_source, "solve_ms": f"{plan.solve_ms:.3f}", "verdict": judged}
    if verdict is not None and verdict.failed:
        metadata["failed"] = ",".join(verdict.failed)
    return viz.planned_path_entity(plan, config, entity_id="candidate", rgba=rgba, metadata=metadata)


# ----------------------------------------------------------------------------------------------- setpoint

def yaw_xyzw(yaw_rad: float) -> tuple[float, float, float, float]:
    """Unit quaternion of a rotation by `yaw_rad` about z."""
    return (0.0, 0.0, math.sin(0.5 * yaw_rad), math.cos(0.5 * yaw_rad))


def setpoint_pose(setpoint: Setpoint) -> PoseInFrame:
    """foxglove.PoseInFrame of the commanded position and yaw, stamped with its reference time."""
    return PoseInFrame(timestamp=viz.timestamp(setpoint.t_ns), frame_id=viz.FRAME_ID,
                       pose=viz.pose(setpoint.position_m, yaw_xyzw(setpoint.yaw_rad)))


# ------------------------------------------------------------------------------------------ field slice

@dataclass(frozen=True)
class SliceConfig:
    spacing_m: float = 0.25          # arrow grid spacing on the slice ...
    max_points: int = 1024           # ... coarsened until the slice has at most this many points
    arrow_fraction: float = 0.8      # arrow length as a fraction of the spacing

    def __post_init__(self) -> None:
        if not (_is_number(self.spacing_m) and math.isfinite(self.spacing_m) and self.spacing_m > 0):
            raise InputError("SliceConfig.spacing_m", self.spacing_m, "must be a finite number > 0")
        if not (isinstance(self.max_points, int) and not isinstance(self.max_points, bool)
                and 1 <= self.max_points <= MAX_QUERY_POINTS):
            raise InputError("SliceConfig.max_points", self.max_points,
                             f"must be an integer in [1, {MAX_QUERY_POINTS}] (one direction query)")
        if not (_is_number(self.arrow_fraction) and 0 < self.arrow_fraction <= 1):
            raise InputError("SliceConfig.arrow_fraction", self.arrow_fraction, "must lie in (0, 1]")


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _checked_vector(name: str, value: object) -> np.ndarray:
    try:
        vector = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(name, value, "expected 3 numbers") from None
    if vector.shape != (3,) or not np.isfinite(vector).all():
        raise InputError(name, value, "expected 3 finite numbers")
    return vector


@dataclass(frozen=True, eq=False)
class SliceGrid:
    points_m: np.ndarray     # (K, 3) query points, all at one height
    spacing_m: tuple[float, float]   # actual x and y spacing (the domain's extent divided evenly)


def slice_grid(domain_min_m: object, domain_max_m: object, z_m: float, config: SliceConfig) -> SliceGrid:
    """Cell centres of an even grid over the domain's xy extent at height `z_m` (clamped half a cell inside the
    domain's z range): about `config.spacing_m` apart, coarser when the slice would exceed `config.max_points`."""
    lo, hi = _checked_vector("domain_min_m", domain_min_m), _checked_vector("domain_max_m", domain_max_m)
    if not (hi > lo).all():
        raise InputError("domain_max_m", hi.tolist(), f"must exceed domain_min_m={lo.tolist()} on every axis")
    if not (_is_number(z_m) and math.isfinite(z_m)):
        raise InputError("z_m", z_m, "must be a finite number")
    extent = hi - lo
    spacing = config.spacing_m
    while True:
        counts = np.maximum(1, np.floor(extent[:2] / spacing + 1e-9)).astype(int)
        if counts[0] * counts[1] <= config.max_points:
            break
        spacing *= 1.1
    step = extent[:2] / counts
    xs = lo[0] + step[0] * (np.arange(counts[0]) + 0.5)
    ys = lo[1] + step[1] * (np.arange(counts[1]) + 0.5)
    margin = min(0.5 * float(step.min()), 0.5 * float(extent[2]))
    z = min(max(float(z_m), lo[2] + margin), hi[2] - margin)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    points = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])
    return SliceGrid(points, (float(step[0]), float(step[1])))


def x_axis_to_xyzw(directions: np.ndarray) -> np.ndarray:
    """(K, 4) unit quaternions rotating +x onto each unit direction (K, 3) (an arrow primitive points along its
    pose's +x). The half-way quaternion [x × d, 1 + x·d]; for d = −x, a half turn about z."""
    d = np.asarray(directions, dtype=np.float64)
    q = np.column_stack([np.zeros(len(d)), -d[:, 2], d[:, 1], 1.0 + d[:, 0]])
    opposite = q[:, 3] < 1e-9
    q[opposite] = (0.0, 0.0, 1.0, 0.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def climb_rgba(dz: np.ndarray) -> np.ndarray:
    """(K, 4) colours from the vertical component of unit directions: −1 DOWN, 0 LEVEL, +1 UP, linear between."""
    dz = np.clip(np.asarray(dz, dtype=np.float64), -1.0, 1.0)[:, None]
    down, level, up = (np.array(c) for c in (DOWN_RGBA, LEVEL_RGBA, UP_RGBA))
    return np.where(dz < 0, level + (down - level) * -dz, level + (up - level) * dz)


def field_slice_entity(points_m: np.ndarray, directions: np.ndarray, arrow_length_m: float, stamp_ns: int,
                       field_id: str) -> SceneEntity:
    """An arrow per point with guidance (zero directions are left out), tail at the point, along the direction."""
    points = np.asarray(points_m, dtype=np.float64)
    dirs = np.asarray(directions, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or dirs.shape != points.shape:
        raise InputError("directions", dirs.shape, f"must match the points' shape {points.shape} (K, 3)")
    if not (_is_number(arrow_length_m) and math.isfinite(arrow_length_m) and arrow_length_m > 0):
        raise InputError("arrow_length_m", arrow_length_m, "must be a finite number > 0")
    guided = np.linalg.norm(dirs, axis=1) > 0.0
    quats = x_axis_to_xyzw(dirs[guided])
    colours = climb_rgba(dirs[guided, 2])
    head = ARROW_HEAD_FRACTION * arrow_length_m
    arrows = [ArrowPrimitive(pose=viz.pose(p, q), shaft_length=arrow_length_m - head,
                             shaft_diameter=ARROW_SHAFT_DIAMETER_FRACTION * arrow_length_m, head_length=head,
                             head_diameter=ARROW_HEAD_DIAMETER_FRACTION * arrow_length_m, color=viz.color(rgba))
              for p, q, rgba in zip(points[guided], quats, colours)]
    z = float(points[0, 2]) if len(points) else float("nan")
    return viz.entity("field_slice", stamp_ns, arrows=arrows, metadata={
        "field_id": field_id, "z_m": f"{z:.3f}", "points": str(len(points)), "unguided": str(int((~guided).sum()))})


# ------------------------------------------------------------------------------------------------- status

def status_json(status: Status, service: str) -> dict[str, Any]:
    """hfmpc.ServiceStatus of one Status message; `service` is the key's service id (what published it)."""
    sec, nsec = divmod(status.stamp_ns, 1_000_000_000)
    return {"timestamp": {"sec": sec, "nsec": nsec}, "service": service, "state": status.state,
            "fault": status.fault, "seq": status.seq, "counters": dict(status.counters)}
