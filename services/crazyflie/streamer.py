"""The streamer's flight sequence and 100 Hz work, without Zenoh: plans into the buffer, poses to the backend,
one full-state setpoint per tick, and the health its Status reports.

Phases: wait_pose → [wait_estimator] → takeoff → streaming → landing → done.
- wait_pose: the first motion-capture pose decides. On the floor below the start (within `start_xy_tolerance_m`):
  take off. Already flying (higher than `airborne_above_m`): a restarted streamer; hold the measured position and
  stream at once (the firmware's watchdog gives 0.5 s before it levels out).
- wait_estimator: until the backend's estimator has settled (radio: Kalman variances; sim: at once).
- takeoff: high-level takeoff to the start height; when it is done the reference holds the start.
- streaming: the reference (buffer) sampled at wall-clock now, sent and returned; plans are accepted only here.
- landing (on `request_stop`): hand control back (notify-setpoint-stop), high-level land, then stop the motors.
Times: `now_s` is time.monotonic (deadlines, pose age), `now_wall_ns` the wall clock of the plans' time base.
Threads: `on_pose` may run on another thread than the tick (the process forwards poses on arrival); it replaces
the latest pose in one assignment and the backend serialises its sends.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.errors import InputError
from common.messages import Pose, Setpoint, Trajectory
from services.crazyflie.backends import Backend
from services.crazyflie.buffer import BufferConfig, Decision, TrajectoryBuffer
from services.crazyflie.setpoints import make_setpoint

PHASES = ("wait_pose", "wait_estimator", "takeoff", "streaming", "landing", "done")
NOT_STREAMING = "not_streaming"     # the streamer's own reason to refuse a plan (the buffer has the others)
_LOG_FIRST, _LOG_EVERY = 5, 100     # rejected plans: log the first few, then every n-th


@dataclass(frozen=True)
class FlightConfig:
    start_m: tuple[float, float, float]
    yaw_rad: float = 0.0
    takeoff_duration_s: float = 2.0
    land_duration_s: float = 2.0
    floor_z_m: float = 0.0
    start_xy_tolerance_m: float = 0.3       # how far from below the start the vehicle may stand to take off
    airborne_above_m: float = 0.10          # a first pose this far above the floor: already flying
    pose_timeout_s: float = 0.25            # mocap older than this is stale (SPEC §8.4)
    buffer: BufferConfig = field(default_factory=BufferConfig)

    def __post_init__(self) -> None:
        start = np.asarray(self.start_m, dtype=float) if _numeric_sequence(self.start_m) else None
        if start is None or start.shape != (3,) or not np.isfinite(start).all():
            raise InputError("start_m", self.start_m, "must be 3 finite numbers")
        object.__setattr__(self, "start_m", tuple(float(v) for v in start))
        for name in ("yaw_rad", "floor_z_m"):
            _finite(name, getattr(self, name))
        for name in ("takeoff_duration_s", "land_duration_s", "start_xy_tolerance_m", "airborne_above_m",
                     "pose_timeout_s"):
            if _finite(name, getattr(self, name)) <= 0.0:
                raise InputError(name, getattr(self, name), "must be > 0")
        if self.start_m[2] <= self.floor_z_m + self.airborne_above_m:
            raise InputError("start_m", self.start_m, f"z must be above floor + {self.airborne_above_m} m")
        if not isinstance(self.buffer, BufferConfig):
            raise InputError("buffer", self.buffer, "must be a BufferConfig")


def _numeric_sequence(value: object) -> bool:
    return isinstance(value, (tuple, list, np.ndarray)) and all(
        isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool) for v in value)


def _finite(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(name, value, "must be a finite number")
    return float(value)


class Streamer:
    def __init__(self, config: FlightConfig, backend: Backend, counters: Any, epoch_ns: int,
                 log: logging.Logger | None = None):
        if not isinstance(config, FlightConfig):
            raise InputError("config", config, "must be a FlightConfig")
        self.config = config
        self.backend = backend
        self.buffer = TrajectoryBuffer(epoch_ns, np.array(config.start_m), config.buffer)
        self._counters = counters
        self._log = log or logging.getLogger("hfmpc.crazyflie")
        self._phase = "wait_pose"
        self._phase_end_s = math.inf        # when takeoff / landing is over
        self._latest_pose: tuple[Pose | None, float] = (None, -math.inf)    # (pose, arrival now_s), set at once
        self._seq = 0
        self._last_plan_id: int | None = None  # the last plan the buffer took
        self._start_fault = ""

    @property
    def phase(self) -> str:
        return self._phase

    @property
    def done(self) -> bool:
        return self._phase == "done"

    # --- input --------------------------------------------------------------------------------------------------
    @property
    def _pose(self) -> Pose | None:
        return self._latest_pose[0]

    @property
    def _pose_s(self) -> float:
        return self._latest_pose[1]

    def on_pose(self, pose: Pose, now_s: float) -> None:
        """Keep the pose as the latest and forward it to the vehicle (its estimator) at once."""
        self._latest_pose = (pose, now_s)
        self._counters.increment("poses")
        if self._phase != "done":
            self.backend.forward_pose(pose)

    def on_plan(self, plan: Trajectory, now_wall_ns: int) -> Decision:
        if plan.plan_id == self._last_plan_id:
            # the validator said again which plan it holds (it does after a continuity refusal): nothing new
            self._counters.increment("repeated_plans")
            return Decision(True, "", f"plan {plan.plan_id} is the one held already")
        if self._phase != "streaming":
            decision = Decision(False, NOT_STREAMING, f"plan {plan.plan_id} arrived in phase {self._phase}")
        else:
            decision = self.buffer.offer(plan, self.buffer.seconds(now_wall_ns))
        if decision.accepted:
            self._last_plan_id = plan.plan_id
            self._counters.increment("plans_accepted")
        else:
            count = self._counters.increment(f"plans_rejected_{decision.reason}")
            if count <= _LOG_FIRST or count % _LOG_EVERY == 0:
                self._log.warning("rejected (%s #%d): %s", decision.reason, count, decision.detail)
        return decision

    def request_stop(self, now_s: float) -> None:
        """Land (if flying) and finish."""
        if self._phase in ("wait_pose", "wait_estimator"):
            self._phase = "done"
        elif self._phase in ("takeoff", "streaming"):
            if self._phase == "streaming":
                self.backend.hand_back()
            self.backend.land(self.config.floor_z_m, self.config.land_duration_s)
            self._enter("landing", now_s + self.config.land_duration_s)

    # --- the tick -----------------------------------------------------------------------------------------------
    def tick(self, now_s: float, now_wall_ns: int) -> Setpoint | None:
        """Advance the flight sequence; in the streaming phase send and return this tick's setpoint."""
        if self._phase == "wait_pose":
            self._leave_ground(now_s)
        elif self._phase == "wait_estimator" and self.backend.estimator_ready():
            self._take_off(now_s)
        elif self._phase == "takeoff" and now_s >= self._phase_end_s:
            self.buffer.reset_hold(np.array(self.config.start_m))
            self._enter("streaming")
        elif self._phase == "landing" and now_s >= self._phase_end_s:
            self.backend.stop_motors()
            self._enter("done")
        if self._phase != "streaming":
            return None
        now_b = self.buffer.seconds(now_wall_ns)
        kept_from = self.buffer.start_s
        if kept_from is not None and now_b < kept_from:     # the wall clock stepped back behind the kept past
            self._counters.increment("wall_clock_behind")
            now_b = kept_from
        self.buffer.prune(now_b)
        try:
            setpoint = make_setpoint(self.buffer.sample(now_b), now_wall_ns, self._seq, self.config.yaw_rad)
            self.backend.send(setpoint)
        except InputError as exc:       # validated plans never get here; say so loudly if one does
            count = self._counters.increment("unsendable_setpoints")
            if count <= _LOG_FIRST or count % _LOG_EVERY == 0:
                self._log.error("setpoint not sent (#%d): %s", count, exc)
            return None
        self._seq += 1
        self._counters.increment("setpoints")
        return setpoint

    def _enter(self, phase: str, end_s: float = math.inf) -> None:
        self._phase, self._phase_end_s = phase, end_s
        self._log.info("phase %s", phase)

    def _leave_ground(self, now_s: float) -> None:
        pose = self._pose
        if pose is None:
            return
        position = pose.position_m
        if position[2] > self.config.floor_z_m + self.config.airborne_above_m:
            self.buffer.reset_hold(position)
            self._counters.increment("resumed_in_flight")
            self._log.warning("vehicle already flying at %s: holding there", np.round(position, 3).tolist())
            self._start_fault = ""
            self._enter("streaming")
            return
        offset = float(np.hypot(*(position[:2] - np.array(self.config.start_m[:2]))))
        if offset > self.config.start_xy_tolerance_m:
            self._start_fault = (f"vehicle at {np.round(position, 2).tolist()} is not below the start "
                                 f"{list(self.config.start_m)} (tolerance {self.config.start_xy_tolerance_m} m)")
            return
        self._start_fault = ""
        if self.backend.estimator_ready():
            self._take_off(now_s)
        else:
            self._enter("wait_estimator")

    def _take_off(self, now_s: float) -> None:
        self.backend.takeoff(self.config.start_m[2], self.config.takeoff_duration_s)
        self._enter("takeoff", now_s + self.config.takeoff_duration_s)

    # --- health -------------------------------------------------------------------------------------------------
    def health(self, now_s: float, now_wall_ns: int) -> tuple[str, str]:
        """(Status.state, Status.fault); fault texts stay the same while the condition lasts."""
        link = self.backend.link_fault
        if link:
            return "fault", f"link: {link}"
        if self._phase in ("landing", "done"):
            return "stopping", ""
        if self._phase == "wait_pose":
            return "starting", self._start_fault or ("" if self._pose is not None else "waiting for mocap poses")
        if self._phase != "streaming":
            return "starting", ""
        if now_s - self._pose_s > self.config.pose_timeout_s:
            return "degraded", f"mocap stale: no pose for more than {self.config.pose_timeout_s} s"
        if self.buffer.exhausted(self.buffer.seconds(now_wall_ns)):
            # The text names the hold where the braking tail ends, not the moving reference: Status goes out on
            # every change of the text, and a moving position would make that 100 Hz.
            sample = self.buffer.sample(self.buffer.seconds(now_wall_ns))
            hold = self.buffer.sample(self.buffer.rest_s).position_m
            return "degraded", (f"no validated plan: the horizon of plan {sample.plan_id} ran out; braking to a hold "
                                f"at {np.round(hold, 3).tolist()}")
        return "ok", ""
