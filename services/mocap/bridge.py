"""The bridge's work without a network: the vehicles it serves, each a rigid body with its tracker, and what one
frame of the motion-capture system makes of them (docs/hardware.md, "The bridge")."""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from hfmpc.common.errors import InputError
from hfmpc.common.messages import Pose
from hfmpc.common.pose_gate import PoseGateConfig
from hfmpc.common.scene import Scene
from hfmpc.common.vehicles import VehicleSpec
from hfmpc.services.mocap.source import Frame
from hfmpc.services.mocap.tracking import BodyTracker, TrackingConfig


@dataclass(frozen=True)
class Outcome:
    vehicle: str
    pose: Pose | None       # what to publish on the vehicle's pose key
    refusal: str            # '' when published, else why not (hfmpc.services.mocap.tracking.TRACKING_OUTCOMES)


class Bridge:
    """One tracker per vehicle, keyed by its rigid body's name in the system."""

    def __init__(self, vehicles: Mapping[str, VehicleSpec], scene: Scene, tracking: TrackingConfig):
        if not vehicles:
            raise InputError("vehicles", {}, "the bridge needs at least one vehicle")
        gate = PoseGateConfig.for_scene(scene)
        self.vehicles = dict(vehicles)
        self._trackers = {v.rigid_body: (v.vehicle, BodyTracker(v.mocap_to_scene, gate, tracking))
                          for v in vehicles.values()}

    def process(self, arrival_ns: int, frame: Frame) -> list[Outcome]:
        """Every vehicle's outcome of one frame (a body missing from it: `tracking_lost`)."""
        outcomes = []
        for body, (vehicle, tracker) in self._trackers.items():
            position, orientation = frame.get(body, (None, None))
            pose, refusal = tracker.frame(arrival_ns, position, orientation)
            outcomes.append(Outcome(vehicle, pose, refusal))
        return outcomes


def start_pose_in_mocap(spec: VehicleSpec, scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Where the motion-capture system sees the vehicle at its start: (position m, orientation w, x, y, z)."""
    start = spec.start_m if spec.start_m is not None else np.asarray(scene.starts[0], dtype=np.float64)
    transform = spec.mocap_to_scene
    heading = Rotation.from_euler("z", spec.yaw_deg, degrees=True)
    x, y, z, w = (Rotation.from_quat(transform.rotation_xyzw).inv() * heading).as_quat()
    return transform.position_in_mocap(start), np.array([w, x, y, z])


def mock_rigid_bodies(vehicles: Mapping[str, VehicleSpec], scene: Scene) -> str:
    """libmotioncapture's `mock` option placing each vehicle's body at its start: "name(x,y,z,qw,qx,qy,qz);..."."""
    parts = []
    for spec in vehicles.values():
        p, q = start_pose_in_mocap(spec, scene)
        parts.append(f"{spec.rigid_body}({','.join(f'{v:.6f}' for v in (*p, *q))})")
    return ";".join(parts)
