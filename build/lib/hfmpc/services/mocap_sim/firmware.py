"""What the Crazyflie firmware does with the packets it receives: the commander's setpoint priorities, the
high-level planner (takeoff / land), and the supervisor's setpoint watchdog.

- A low-level setpoint (full state, position, stop) takes priority over the high-level planner and disables it.
- Watchdog, on the age of the last low-level setpoint: older than `level_out_after_s` (0.5 s) the priority is
  relaxed and the vehicle levels out (roll = pitch = 0, the setpoint's height held, no horizontal control); older
  than `motors_off_after_s` (2 s) the motors stop. A vehicle whose motors the watchdog stopped in the air falls and,
  once on the floor, is locked; from the cut on it ignores every command until restarted (the supervisor's
  free-fall and Locked states).
- notify-setpoints-stop ages the last setpoint so that it expires (motors off) after `remain_valid` and relaxes
  the priority: a high-level command sent afterwards (land) takes over. Expiring after a hand-back stops the
  motors without the lock (the pilot asked for it).
- External pose (cflib's extpos): handed to the estimator, also after a cut (the supervisor stops the motors, not
  the localization service); it is no setpoint, so the watchdog does not see it. The simulated vehicle knows its
  state exactly: the pose is kept (`external_pose`, `external_pose_s`) for what watches the link.
- High-level takeoff / land: a rest-to-rest 7th-order polynomial (zero velocity, acceleration and jerk at both
  ends, as the firmware's planner) from the current position to (x, y, height) over the duration, then holding
  the end point. High-level stop: motors off.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.services.mocap_sim.crtp import (ExternalPose, FullStateSetpoint, HighLevelLand, HighLevelStop,
                                     HighLevelTakeoff, NotifySetpointStop, Packet, PositionSetpoint, StopSetpoint,
                                     UnsupportedPacket)

SUPERVISOR_STATES = ("idle", "high_level", "tracking", "level_out", "motors_off", "locked")
TARGET_KINDS = ("off", "level", "track")        # index = the kind code of ControlTarget.packed


@dataclass(frozen=True)
class FirmwareTimings:
    level_out_after_s: float = 0.5      # COMMANDER_WDT_TIMEOUT_STABILIZE
    motors_off_after_s: float = 2.0     # COMMANDER_WDT_TIMEOUT_SHUTDOWN

    def __post_init__(self) -> None:
        for name in ("level_out_after_s", "motors_off_after_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise InputError(name, value, "must be a finite number > 0")
        if self.motors_off_after_s <= self.level_out_after_s:
            raise InputError("motors_off_after_s", self.motors_off_after_s,
                             f"must exceed level_out_after_s = {self.level_out_after_s}")


@dataclass(frozen=True, eq=False)
class ControlTarget:
    """What the position controller is asked to do this instant.

    track: follow position/velocity/acceleration/yaw (+ body-rate feed-forward); level: roll = pitch = 0 and hold
    height `position_m[2]`; off: no thrust.
    """
    kind: str
    position_m: np.ndarray
    velocity_mps: np.ndarray
    acceleration_mps2: np.ndarray
    yaw_rad: float
    body_rate_radps: np.ndarray
    packed: np.ndarray = field(init=False)     # [kind code, p, v, a, yaw, rates] (14,) for the physics kernel

    def __post_init__(self) -> None:
        if self.kind not in TARGET_KINDS:
            raise InputError("kind", self.kind, f"must be one of {', '.join(TARGET_KINDS)}")
        packed = np.concatenate([[TARGET_KINDS.index(self.kind)], self.position_m, self.velocity_mps,
                                 self.acceleration_mps2, [self.yaw_rad], self.body_rate_radps]).astype(np.float64)
        if packed.shape != (14,) or not np.isfinite(packed).all():
            raise InputError("target", packed.tolist(), "needs finite 3-vectors and a finite yaw")
        object.__setattr__(self, "packed", packed)


_ZERO3 = np.zeros(3)
_OFF = ControlTarget("off", _ZERO3, _ZERO3, _ZERO3, 0.0, _ZERO3)


def smooth_step7(tau: float) -> tuple[float, float, float]:
    """s(tau), s'(tau), s''(tau) of the rest-to-rest polynomial 35τ⁴ − 84τ⁵ + 70τ⁶ − 20τ⁷ on [0, 1] (clamped)."""
    t = min(max(tau, 0.0), 1.0)
    s = t ** 4 * (35.0 + t * (-84.0 + t * (70.0 - 20.0 * t)))
    ds = t ** 3 * (140.0 + t * (-420.0 + t * (420.0 - 140.0 * t)))
    dds = t ** 2 * (420.0 + t * (-1680.0 + t * (2100.0 - 840.0 * t)))
    return s, ds, dds


@dataclass(frozen=True, eq=False)
class HighLevelPlan:
    start_m: np.ndarray
    end_m: np.ndarray
    start_yaw_rad: float
    end_yaw_rad: float
    t_start_s: float
    duration_s: float

    def at(self, t_s: float) -> ControlTarget:
        s, ds, dds = smooth_step7((t_s - self.t_start_s) / self.duration_s)
        delta = self.end_m - self.start_m
        yaw_delta = math.remainder(self.end_yaw_rad - self.start_yaw_rad, 2.0 * math.pi)
        return ControlTarget("track", self.start_m + s * delta, delta * (ds / self.duration_s),
                             delta * (dds / self.duration_s ** 2), self.start_yaw_rad + s * yaw_delta, _ZERO3)


@dataclass(frozen=True, eq=False)
class _LowLevel:
    target: ControlTarget           # "track" for full-state/position setpoints, "off" for a stop setpoint
    stamp_s: float                  # arrival time, aged back by notify-setpoints-stop
    handed_back: bool = False       # notify-setpoints-stop: expiring is expected, not a watchdog fault


class Firmware:
    """Setpoint handling of one simulated Crazyflie. Times are seconds on the simulator's clock."""

    def __init__(self, timings: FirmwareTimings = FirmwareTimings()):
        if not isinstance(timings, FirmwareTimings):
            raise InputError("timings", timings, "must be a FirmwareTimings")
        self.timings = timings
        self._low: _LowLevel | None = None
        self._low_has_priority = False
        self._high: HighLevelPlan | None = None
        self._cut_in_air = False        # the watchdog stopped the motors while flying: lock on touching the floor
        self._locked = False
        self.ignored_after_cut = 0      # packets dropped since a watchdog cut in the air
        self.external_pose: ExternalPose | None = None
        self.external_pose_s = -math.inf

    @property
    def locked(self) -> bool:
        return self._locked

    def hover_at(self, position_m: np.ndarray, yaw_rad: float, t_s: float) -> None:
        """Start as after a completed high-level takeoff: holding `position_m`."""
        p = np.array(position_m, dtype=float)
        self._high = HighLevelPlan(p, p, yaw_rad, yaw_rad, t_s, 1.0)

    def receive(self, packet: Packet, t_s: float, position_m: np.ndarray, yaw_rad: float) -> None:
        """Apply one decoded packet arriving at t_s; the vehicle is at `position_m` with heading `yaw_rad`."""
        if isinstance(packet, ExternalPose):
            self.external_pose, self.external_pose_s = packet, t_s
            return
        if self._locked or self._cut_in_air:     # the supervisor keeps the motors off until restarted
            self.ignored_after_cut += 1
            return
        if isinstance(packet, FullStateSetpoint):
            self._take_low_level(ControlTarget("track", packet.position_m, packet.velocity_mps,
                                               packet.acceleration_mps2, _yaw_of(packet.orientation_xyzw),
                                               packet.body_rate_radps), t_s)
        elif isinstance(packet, PositionSetpoint):
            self._take_low_level(ControlTarget("track", packet.position_m, _ZERO3, _ZERO3, packet.yaw_rad, _ZERO3),
                                 t_s)
        elif isinstance(packet, StopSetpoint):
            self._take_low_level(_OFF, t_s)
        elif isinstance(packet, NotifySetpointStop):
            if self._low is not None:
                age = max(self.timings.motors_off_after_s - packet.remain_valid_s, 0.0)
                self._low = _LowLevel(self._low.target, min(self._low.stamp_s, t_s - age), handed_back=True)
            self._low_has_priority = False
        elif isinstance(packet, (HighLevelTakeoff, HighLevelLand)):
            start = np.array(position_m, dtype=float)
            end = np.array([start[0], start[1], packet.height_m])
            end_yaw = yaw_rad if packet.use_current_yaw else packet.yaw_rad
            self._high = HighLevelPlan(start, end, yaw_rad, end_yaw, t_s, packet.duration_s)
        elif isinstance(packet, HighLevelStop):
            self._high = None
        elif not isinstance(packet, UnsupportedPacket):
            raise InputError("packet", type(packet).__name__, "not a decoded CRTP packet")

    def _take_low_level(self, target: ControlTarget, t_s: float) -> None:
        self._low = _LowLevel(target, t_s)
        self._low_has_priority = True
        self._high = None               # a low-level setpoint disables the high-level planner

    def target(self, t_s: float, airborne: bool) -> ControlTarget:
        """The controller's target at t_s. `airborne`: the vehicle is off the floor (decides the watchdog lock)."""
        target, _state = self._decide(t_s, airborne)
        return target

    def state(self, t_s: float) -> str:
        """One of SUPERVISOR_STATES at t_s (what the Status of mocap_sim reports)."""
        if self._locked:
            return "locked"
        _target, state = self._decide(t_s, airborne=False, observe_only=True)
        return state

    def _decide(self, t_s: float, airborne: bool, observe_only: bool = False) -> tuple[ControlTarget, str]:
        if self._locked:
            return _OFF, "locked"
        low = self._low
        age = math.inf if low is None else t_s - low.stamp_s
        if low is not None and self._low_has_priority and age <= self.timings.level_out_after_s:
            return low.target, "tracking" if low.target.kind == "track" else "idle"
        if self._high is not None:
            return self._high.at(t_s), "high_level"
        if low is None:
            return _OFF, "idle"
        if age <= self.timings.level_out_after_s:      # notified with time left: still valid, priority relaxed
            return low.target, "tracking" if low.target.kind == "track" else "idle"
        if age <= self.timings.motors_off_after_s and low.target.kind == "track":
            level = ControlTarget("level", low.target.position_m, _ZERO3, _ZERO3, low.target.yaw_rad, _ZERO3)
            return level, "level_out"
        watchdog_cut = low.target.kind == "track" and not low.handed_back
        if not observe_only:
            if watchdog_cut and airborne:
                self._cut_in_air = True
            if self._cut_in_air and not airborne:
                self._locked = True
                return _OFF, "locked"
        return _OFF, "motors_off" if watchdog_cut else "idle"


def _yaw_of(q_xyzw: np.ndarray) -> float:
    x, y, z, w = q_xyzw
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
