"""The motion-capture gate every consumer of poses runs (docs/architecture.md, "Poses"): a pose is taken only when
its capture time is after the last one taken, it lies inside the workspace (with a small tolerance for markers on
the floor), and it is within `max_jump_m` of where the last pose taken predicts the vehicle (its position carried
forward at its velocity). A teleport or a replay is refused and counted, the stream it interrupts is not: the next
real pose is judged against the last pose taken, not against the refused one.

No latch: once no pose has been taken for `reacquire_s` (tracking lost, the vehicle carried by hand), the next pose
inside the workspace starts the prediction afresh (counted as `poses_reacquired`).

Also here: `predicted_position` (a pose carried forward to a later instant) and `measured_start_problem`, the
bound the validator and the streamer put on a plan replanned from the measured state.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import checked_workspace
from hfmpc.common.messages import Pose, Trajectory

POSE_REFUSALS = ("non_monotone", "outside_workspace", "teleport")


@dataclass(frozen=True)
class PoseGateConfig:
    workspace_min_m: tuple[float, float, float]
    workspace_max_m: tuple[float, float, float]
    workspace_tolerance_m: float = 0.1      # markers on the floor read a few mm below z = 0
    max_jump_m: float = 0.3
    reacquire_s: float = 1.0

    def __post_init__(self) -> None:
        lo, hi = checked_workspace(self.workspace_min_m, self.workspace_max_m)
        object.__setattr__(self, "workspace_min_m", tuple(float(v) for v in lo))
        object.__setattr__(self, "workspace_max_m", tuple(float(v) for v in hi))
        for name in ("workspace_tolerance_m", "max_jump_m", "reacquire_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
                    or value < 0.0:
                raise InputError(name, value, "must be a finite number >= 0")
            object.__setattr__(self, name, float(value))

    @classmethod
    def for_scene(cls, scene, **changes) -> PoseGateConfig:
        return cls(tuple(scene.workspace_min), tuple(scene.workspace_max), **changes)


def predicted_position(pose: Pose, t_ns: int) -> np.ndarray:
    """Where `pose` puts the vehicle at wall time `t_ns`: its position carried forward at its velocity."""
    return pose.position_m + (int(t_ns) - pose.capture_ns) * 1e-9 * pose.velocity_mps


class PoseGate:
    """Judges each pose against the last one it took; `last` is that pose (None before the first)."""

    def __init__(self, config: PoseGateConfig):
        if not isinstance(config, PoseGateConfig):
            raise InputError("config", config, "must be a PoseGateConfig")
        self.config = config
        self._lo = np.asarray(config.workspace_min_m) - config.workspace_tolerance_m
        self._hi = np.asarray(config.workspace_max_m) + config.workspace_tolerance_m
        self.last: Pose | None = None
        self.reacquired = 0

    def judge(self, pose: Pose) -> str:
        """'' and take `pose`, or the reason it is refused (one of POSE_REFUSALS)."""
        if not isinstance(pose, Pose):
            raise InputError("pose", type(pose).__name__, "must be a hfmpc.common.messages.Pose")
        p = pose.position_m
        if (p < self._lo).any() or (p > self._hi).any():
            return "outside_workspace"
        last = self.last
        if last is not None:
            if pose.capture_ns <= last.capture_ns:
                return "non_monotone"
            if (pose.capture_ns - last.capture_ns) * 1e-9 > self.config.reacquire_s:
                self.reacquired += 1
            elif float(np.linalg.norm(p - predicted_position(last, pose.capture_ns))) > self.config.max_jump_m:
                return "teleport"
        self.last = pose
        return ""


def measured_start_problem(plan: Trajectory, pose: Pose | None, now_ns: int, *, tolerance_m: float,
                           max_pose_age_s: float) -> tuple[str, float]:
    """('' or why not, distance m) for a plan replanned from the measured state: its start must lie within
    `tolerance_m` of the latest pose carried forward to the plan's t0, and that pose must be recent."""
    if pose is None:
        return "no pose to compare the measured start with", math.inf
    age_s = (int(now_ns) - pose.capture_ns) * 1e-9
    if age_s > max_pose_age_s:
        return f"the latest pose is {age_s:.3f} s old (max {max_pose_age_s} s)", math.inf
    distance = float(np.linalg.norm(plan.x0[0:3] - predicted_position(pose, plan.t0_ns)))
    if distance > tolerance_m:
        return f"measured start {distance:.3f} m from the latest pose (max {tolerance_m} m)", distance
    return "", distance
