"""The streamer's flight settings (`FlightConfig`): the start, the takeoff and landing, the pose timeouts, the buffer,
the pose gate and the landing certification the flight sequence of `hfmpc.services.crazyflie.streamer` uses."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hfmpc.common.envelope import PACKET_LIMIT_M
from hfmpc.common.errors import InputError
from hfmpc.common.landing import LandingConfig
from hfmpc.common.pose_gate import PoseGateConfig
from hfmpc.services.crazyflie.buffer import BufferConfig


@dataclass(frozen=True)
class FlightConfig:
    start_m: tuple[float, float, float]
    yaw_rad: float = 0.0
    takeoff_duration_s: float = 2.0
    land_duration_s: float = 2.0
    floor_z_m: float = 0.0
    start_xy_tolerance_m: float = 0.3       # how far from below the start the vehicle may stand to take off
    airborne_above_m: float = 0.10          # a first pose this far above the floor: already flying
    pose_timeout_s: float = 0.25            # mocap older than this is stale
    buffer: BufferConfig = field(default_factory=BufferConfig)
    pose_gate: PoseGateConfig = field(default_factory=lambda: PoseGateConfig((-PACKET_LIMIT_M,) * 3,
                                                                             (PACKET_LIMIT_M,) * 3))
    measured_start_tol_m: float = 0.15      # a replan from the measured state must start this close to the pose
    step_margin_m: float = 0.005            # setpoint steps: what v_max allows in the elapsed time, plus this
    clock_slew: float = 0.05                # the sample clock follows the wall clock at most this fast (s/s)
    mocap_loss_land_s: float = 1.0          # poses stale this long (beyond pose_timeout_s) while streaming: land
    landing: LandingConfig = field(default_factory=LandingConfig)

    def __post_init__(self) -> None:
        start = np.asarray(self.start_m, dtype=float) if _numeric_sequence(self.start_m) else None
        if start is None or start.shape != (3,) or not np.isfinite(start).all():
            raise InputError("start_m", self.start_m, "must be 3 finite numbers")
        object.__setattr__(self, "start_m", tuple(float(v) for v in start))
        for name in ("yaw_rad", "floor_z_m"):
            _finite(name, getattr(self, name))
        for name in ("takeoff_duration_s", "land_duration_s", "start_xy_tolerance_m", "airborne_above_m",
                     "pose_timeout_s", "measured_start_tol_m", "step_margin_m", "clock_slew", "mocap_loss_land_s"):
            if _finite(name, getattr(self, name)) <= 0.0:
                raise InputError(name, getattr(self, name), "must be > 0")
        if self.start_m[2] <= self.floor_z_m + self.airborne_above_m:
            raise InputError("start_m", self.start_m, f"z must be above floor + {self.airborne_above_m} m")
        if not isinstance(self.buffer, BufferConfig):
            raise InputError("buffer", self.buffer, "must be a BufferConfig")
        if not isinstance(self.pose_gate, PoseGateConfig):
            raise InputError("pose_gate", self.pose_gate, "must be a PoseGateConfig")
        if not isinstance(self.landing, LandingConfig):
            raise InputError("landing", self.landing, "must be a LandingConfig")


def _numeric_sequence(value: object) -> bool:
    return isinstance(value, (tuple, list, np.ndarray)) and all(
        isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool) for v in value)


def _finite(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(name, value, "must be a finite number")
    return float(value)
