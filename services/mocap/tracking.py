"""One rigid body of a motion-capture system, frame by frame, into Pose messages (docs/hardware.md, "The bridge").

Per frame, in order:
1. Tracking: a body missing from the frame (occluded: the system leaves it out) or with a non-finite position or
   orientation is counted `tracking_lost` and not published; an orientation far from unit norm is
   `bad_orientation`.
2. Capture time: arrival (wall clock, as the frame is handed over) minus the configured latency of the system.
   libmotioncapture's Python binding exposes no latency or timestamp, so the latency is a configured figure
   (`latency_s`: measure it, or take the system's own report) and the bridge's own hand-over time is part of it.
3. Frame: into scene coordinates (hfmpc.common.vehicles.FrameTransform).
4. Velocity: a filtered derivative. The backward difference d_k = (p_k − p_{k−1}) / (t_k − t_{k−1}) over the
   capture times (a lost frame only widens the step) goes through a first-order low-pass
   v_k = v_{k−1} + a (d_k − v_{k−1}), a = 1 − exp(−Δt / τ). Its lag behind the true velocity (a ramp in position or
   velocity) is Δt/2 from the difference plus (1 − a)/a · Δt from the filter: at 120 Hz with τ = 20 ms, a = 0.341
   and the lag is 4.2 + 16.1 = 20.3 ms; a constant velocity is reproduced exactly. White position noise σ becomes
   velocity noise √2 σ/Δt · √(a/(2 − a)): 0.5 mm at 120 Hz gives 3.8 cm/s. The first frame of a track (and the
   first after a gap longer than `reacquire_s`) has no derivative: it starts the filter and is not published
   (`awaiting_velocity`); the second starts v at d, unless |d| > `max_speed_mps` (one of the two is a glitch:
   `teleport`, and the filter starts again from the second).
5. Gate (hfmpc.common.pose_gate): capture time after the last one published, inside the workspace, within
   `max_jump_m` of the prediction from the last pose published. A refused frame leaves the filter as it was.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.messages import Pose
from hfmpc.common.pose_gate import POSE_REFUSALS, PoseGate, PoseGateConfig
from hfmpc.common.vehicles import FrameTransform

TRACKING_OUTCOMES = ("tracking_lost", "bad_orientation", "awaiting_velocity", *POSE_REFUSALS)
_UNIT_TOLERANCE = 0.05


@dataclass(frozen=True)
class TrackingConfig:
    latency_s: float = 0.0          # subtracted from the arrival time (the system's capture-to-delivery latency)
    velocity_tau_s: float = 0.02    # the low-pass time constant of the velocity derivative
    max_speed_mps: float = 5.0      # a first derivative beyond this is a glitch, not a start (the filter restarts)

    def __post_init__(self) -> None:
        for name, hi in (("latency_s", 0.5), ("velocity_tau_s", 1.0), ("max_speed_mps", 100.0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or not 0.0 <= value <= hi:
                raise InputError(name, value, f"must be a number in [0, {hi}]")


def filter_gain(dt_s: float, tau_s: float) -> float:
    """The low-pass gain a of one step of `dt_s` (1 without filtering)."""
    return 1.0 if tau_s == 0.0 else 1.0 - math.exp(-dt_s / tau_s)


def velocity_lag_s(dt_s: float, tau_s: float) -> float:
    """How far the filtered derivative lags a ramp, at a steady frame period `dt_s`."""
    a = filter_gain(dt_s, tau_s)
    return dt_s / 2.0 + (1.0 - a) / a * dt_s


class BodyTracker:
    """Frames of one rigid body → Pose messages of its vehicle; `frame` says what became of each."""

    def __init__(self, transform: FrameTransform, gate: PoseGateConfig, config: TrackingConfig = TrackingConfig()):
        if not isinstance(transform, FrameTransform):
            raise InputError("transform", transform, "must be a FrameTransform")
        if not isinstance(config, TrackingConfig):
            raise InputError("config", config, "must be a TrackingConfig")
        self.transform = transform
        self.config = config
        self.gate = PoseGate(gate)
        self._latency_ns = round(config.latency_s * 1e9)
        self._last_ns: int | None = None        # the filter's last sample: capture time, scene position, velocity
        self._last_p: np.ndarray | None = None
        self._v: np.ndarray | None = None
        self._seq = itertools.count()

    def frame(self, arrival_ns: int, position: object | None, orientation_wxyz: object | None
              ) -> tuple[Pose | None, str]:
        """(the Pose to publish, '') or (None, the outcome: one of TRACKING_OUTCOMES). `position` (m) and
        `orientation_wxyz` are what the system reported in its own frame; None: the body is not in the frame."""
        if position is None or orientation_wxyz is None:
            return None, "tracking_lost"
        # Plain floats until the pose is built: a frame is 7 numbers, and numpy's per-call cost on them is most
        # of the bridge's latency (bench/mocap.py).
        p_mocap = np.asarray(position, dtype=np.float64).ravel().tolist()
        q_wxyz = np.asarray(orientation_wxyz, dtype=np.float64).ravel().tolist()
        if len(p_mocap) != 3 or len(q_wxyz) != 4 or not all(map(math.isfinite, p_mocap + q_wxyz)):
            return None, "tracking_lost"
        norm = math.hypot(*q_wxyz)
        if abs(norm - 1.0) > _UNIT_TOLERANCE:
            return None, "bad_orientation"
        capture_ns = int(arrival_ns) - self._latency_ns
        w, x, y, z = (c / norm for c in q_wxyz)
        p = self.transform.position(np.array(p_mocap))
        q = self.transform.orientation(np.array([x, y, z, w]))
        last_ns = self._last_ns
        if last_ns is not None and capture_ns <= last_ns:
            return None, "non_monotone"
        if last_ns is None or (capture_ns - last_ns) * 1e-9 > self.gate.config.reacquire_s:
            self._restart(capture_ns, p)
            return None, "awaiting_velocity"
        dt_s = (capture_ns - last_ns) * 1e-9
        d = (p - self._last_p) / dt_s
        if self._v is None and math.hypot(*d) > self.config.max_speed_mps:
            self._restart(capture_ns, p)        # one of the two frames is a glitch: start again from this one
            return None, "teleport"
        v = d if self._v is None else self._v + filter_gain(dt_s, self.config.velocity_tau_s) * (d - self._v)
        pose = Pose(stamp_ns=int(arrival_ns), seq=next(self._seq), capture_ns=capture_ns, position_m=p,
                    orientation_xyzw=q, velocity_mps=v)
        verdict = self.gate.judge(pose)
        if verdict:
            return None, verdict
        self._last_ns, self._last_p, self._v = capture_ns, p, v
        return pose, ""

    def _restart(self, capture_ns: int, p: np.ndarray) -> None:
        self._last_ns, self._last_p, self._v = capture_ns, p, None
