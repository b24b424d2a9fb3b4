"""The streamer's flight sequence and 100 Hz work, without Zenoh: plans into the buffer, poses to the backend,
one full-state setpoint per tick, and the health its Status reports.

Phases: wait_pose → [wait_estimator] → takeoff → streaming → settling → [landing_leg] → landing → done, or
settling → holding.
- wait_pose: the first motion-capture pose decides. On the floor below the start (within `start_xy_tolerance_m`):
  take off, if the column from the floor to the start is certified (hfmpc.common.landing). Already flying
  (higher than `airborne_above_m`): a restarted streamer; hold the measured position and stream at once (the
  firmware's watchdog gives 0.5 s before it levels out).
- wait_estimator: until the backend's estimator has settled (radio: Kalman variances; sim: at once).
- takeoff: high-level takeoff to the start height; when it is done the reference holds the start.
- streaming: the reference (buffer) sampled at wall-clock now, sent and returned; plans are accepted only here.
- settling (on `request_stop`, or once the poses have been stale, older than `pose_timeout_s`, for
  `mocap_loss_land_s` more): no plan is taken any more; the
  reference flies what was certified with the last plan, its horizon and braking tail, to rest at the hold. There
  the landing is certified (hfmpc.common.landing): straight down if the column below the hold is clear,
  else (only with fresh poses: a blind vehicle does not fly sideways) a certified leg to a clear column first.
- landing_leg: the leg streamed as setpoints (mode "land").
- landing: hand control back (notify-setpoint-stop), the high-level land straight down the certified column, then
  stop the motors. A stop during the takeoff lands down the takeoff column.
- holding: no certified landing: the hold is streamed and the health says why. After a mocap loss, poses that come
  back resume streaming (plans are taken again); a stop is then certified anew.
Without a scene (`geometry` None) nothing is certified and every landing is straight down: for tests of the
sequence alone.
Times: `now_s` is time.monotonic (deadlines, pose age), `now_wall_ns` the wall clock of the plans' time base.
Threads: `on_pose` may run on another thread than the tick (the process forwards poses on arrival); it replaces
the latest pose in one assignment and the backend serialises its sends.
"""
from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.landing import certify_landing, column_clearance
from hfmpc.common.messages import Pose, Setpoint, Trajectory
from hfmpc.common.pose_gate import PoseGate, measured_start_problem, predicted_position
from hfmpc.common.validate import ValidatorGeometry, validate
from hfmpc.services.crazyflie.backends import Backend
from hfmpc.services.crazyflie.buffer import Decision, TrajectoryBuffer
from hfmpc.services.crazyflie.flight_config import FlightConfig
from hfmpc.services.crazyflie.sample_clock import SampleClock
from hfmpc.services.crazyflie.setpoints import make_setpoint

PHASES = ("wait_pose", "wait_estimator", "takeoff", "streaming", "settling", "landing_leg", "landing", "holding",
          "done")
STREAMED_PHASES = ("streaming", "settling", "landing_leg", "holding")     # a setpoint every tick
STOP_CAUSES = ("stop", "mocap")     # why the vehicle settles: asked to stop / no pose for mocap_loss_land_s
NOT_STREAMING = "not_streaming"     # the streamer's own reasons to refuse a plan (the buffer has the others)
MEASURED_START = "measured_start"
UNCERTIFIED = "uncertified"
_LOG_FIRST, _LOG_EVERY = 5, 100     # rejected plans: log the first few, then every n-th


class Streamer:
    def __init__(self, config: FlightConfig, backend: Backend, counters: Any, epoch_ns: int,
                 log: logging.Logger | None = None, geometry: ValidatorGeometry | None = None):
        """`geometry`: the scene, against which the streamer certifies every plan itself before it flies it."""
        if not isinstance(config, FlightConfig):
            raise InputError("config", config, "must be a FlightConfig")
        if geometry is not None and not isinstance(geometry, ValidatorGeometry):
            raise InputError("geometry", type(geometry).__name__, "must be a ValidatorGeometry")
        self.config = config
        self._geometry = geometry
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
        self._pose_gate = PoseGate(config.pose_gate)
        self._clock = SampleClock(config.clock_slew)
        self._last_sample = None        # (t_s, ReferenceSample) of the last setpoint sent
        self._stop_cause = ""           # one of STOP_CAUSES while settling / landing / holding
        self._stop_requested = False
        self._hold_reason = ""          # why the vehicle holds instead of landing
        self._clock_note = ""           # a wall-clock step taken at once, until the next accepted plan
        self._takeoff_problem = self._takeoff_column_problem()
        self._mocap_lost_after_s = config.pose_timeout_s + config.mocap_loss_land_s

    @property
    def phase(self) -> str:
        return self._phase

    @property
    def done(self) -> bool:
        return self._phase == "done"

    @property
    def landed_on_its_own(self) -> bool:
        """Done after a landing nobody asked for (mocap lost): the mission is over, the vehicle is down."""
        return self._phase == "done" and self._stop_cause == "mocap" and not self._stop_requested

    # --- input --------------------------------------------------------------------------------------------------
    @property
    def _pose(self) -> Pose | None:
        return self._latest_pose[0]

    @property
    def _pose_s(self) -> float:
        return self._latest_pose[1]

    def on_pose(self, pose: Pose, now_s: float) -> None:
        """Keep the pose as the latest and forward it to the vehicle (its estimator) at once, if the pose gate
        takes it (hfmpc.common.pose_gate: a teleport, a replay or a pose outside the workspace is counted, not used)."""
        refusal = self._pose_gate.judge(pose)
        if refusal:
            self._counters.increment(f"poses_refused_{refusal}")
            return
        self._latest_pose = (pose, now_s)
        self._counters.increment("poses")
        if self._phase != "done":
            self.backend.forward_pose(pose)

    def on_plan(self, plan: Trajectory, now_wall_ns: int, now_s: float | None = None) -> Decision:
        """Offer `plan` to the buffer at the sample clock's instant of `now_s` (monotonic; without it, the instant
        of the last tick, or the wall clock before the first)."""
        now_ns = self._clock.at(now_s, now_wall_ns) if now_s is not None else self._clock.latest(now_wall_ns)
        if reanchored_ns := self._clock.take_reanchor():
            self._take_up_clock_step(self.buffer.seconds(now_ns), reanchored_ns)
        if plan.plan_id == self._last_plan_id:
            # the validator said again which plan it holds (it does after a continuity refusal): nothing new
            self._counters.increment("repeated_plans")
            return Decision(True, "", f"plan {plan.plan_id} is the one held already")
        if self._phase != "streaming":
            decision = Decision(False, NOT_STREAMING, f"plan {plan.plan_id} arrived in phase {self._phase}")
        elif plan.x0_source == "measured" and (problem := self._measured_start_problem(plan, now_ns)):
            decision = Decision(False, MEASURED_START, f"plan {plan.plan_id}: {problem}")
        elif problem := self._uncertified(plan):
            decision = Decision(False, UNCERTIFIED, f"plan {plan.plan_id}: {problem}")
        else:
            decision = self.buffer.offer(plan, self.buffer.seconds(now_ns))
        if decision.accepted:
            self._last_plan_id = plan.plan_id
            self._clock_note = ""
            self._counters.increment("plans_accepted")
        else:
            count = self._counters.increment(f"plans_rejected_{decision.reason}")
            if count <= _LOG_FIRST or count % _LOG_EVERY == 0:
                self._log.warning("rejected (%s #%d): %s", decision.reason, count, decision.detail)
        return decision

    def _uncertified(self, plan: Trajectory) -> str:
        """'' when the plan passes the validator's own certificates of limits, workspace, obstacles and braking tail
        (its time and continuity are the buffer's to judge), else the checks it fails: the validator is not the
        last line."""
        if self._geometry is None:
            return ""
        verdict = validate((plan.x0, plan.t0_s, plan.dt_s, plan.jerk_mps3), self._geometry,
                           reference_state_at_t0=None, now_s=plan.t0_s)
        return "" if verdict.accepted else "fails " + ", ".join(verdict.failed)

    def _measured_start_problem(self, plan: Trajectory, now_ns: int) -> str:
        problem, _distance = measured_start_problem(plan, self._pose, now_ns,
                                                    tolerance_m=self.config.measured_start_tol_m,
                                                    max_pose_age_s=2 * self.config.pose_timeout_s)
        return problem

    def request_stop(self, now_s: float) -> None:
        """Land (if flying, along a certified landing) and finish. Repeated requests change nothing, except that
        a vehicle holding after a mocap loss is certified again (a stop allows a leg if the poses are fresh)."""
        first = not self._stop_requested
        self._stop_requested = True
        if self._phase in ("wait_pose", "wait_estimator"):
            self._enter("done")
        elif self._phase == "takeoff":
            self._descend(now_s)        # down the takeoff column, certified before the takeoff
        elif self._phase == "streaming" or (self._phase == "holding" and self._stop_cause == "mocap" and first):
            self._settle("stop")
        elif self._phase == "settling":
            self._stop_cause = "stop"

    def _settle(self, cause: str) -> None:
        self._stop_cause = cause
        self._log.warning("settling to land (%s): no more plans; flying the last plan and its braking tail to rest",
                          "stop requested" if cause == "stop" else
                          f"no mocap pose for more than {self._mocap_lost_after_s:g} s")
        self._enter("settling")

    def _descend(self, now_s: float) -> None:
        """The high-level land straight down from where the vehicle is (a certified column)."""
        if self._phase in STREAMED_PHASES:
            self.backend.hand_back()
        self.backend.land(self.config.floor_z_m, self.config.land_duration_s)
        self._enter("landing", now_s + self.config.land_duration_s)

    def _land_from_hold(self, now_s: float, now_b: float) -> None:
        """At rest at the hold: certify the landing there and start it, or hold and say why."""
        position = self.buffer.hold_position_m
        if self._geometry is None:
            self._descend(now_s)
            return
        legs = now_s - self._pose_s <= self.config.pose_timeout_s
        landing, why = certify_landing(self._geometry, position, self.config.floor_z_m, legs=legs,
                                       config=self.config.landing)
        if landing is None:
            self._hold_reason = f"holding at {np.round(position, 3).tolist()}, no certified landing: {why}" + (
                "" if legs else " (mocap poses are stale: no sideways leg is flown blind)")
            self._counters.increment("landing_holds")
            self._log.error("%s", self._hold_reason)
            self._enter("holding")
            return
        self._counters.increment(f"landings_{landing.kind}")
        self._log.warning("certified landing: %s", landing.describe())
        if landing.leg is None:
            self._descend(now_s)
        else:
            self.buffer.fly_leg(now_b, landing.leg)
            self._enter("landing_leg")

    # --- the tick -----------------------------------------------------------------------------------------------
    def tick(self, now_s: float, now_wall_ns: int) -> Setpoint | None:
        """Advance the flight sequence; in the streamed phases send and return this tick's setpoint."""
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
        elif self._phase == "streaming" and now_s - self._pose_s > self._mocap_lost_after_s:
            self._counters.increment("mocap_losses")
            self._settle("mocap")
        elif self._phase == "holding" and self._stop_cause == "mocap" \
                and now_s - self._pose_s <= self.config.pose_timeout_s:
            self._counters.increment("mocap_recovered")
            self._log.warning("mocap poses are back: streaming plans again")
            self._stop_cause, self._hold_reason = "", ""
            self._enter("streaming")
        if self._phase not in STREAMED_PHASES:
            self._last_sample = None
            return None
        stepped = self._clock.stepped
        now_b = self.buffer.seconds(self._clock.at(now_s, now_wall_ns))
        if self._clock.stepped and not stepped:
            self._counters.increment("wall_clock_steps")
        if reanchored_ns := self._clock.take_reanchor():
            self._take_up_clock_step(now_b, reanchored_ns)
        if self._phase == "settling" and (not self.buffer.has_plan or now_b >= self.buffer.rest_s):
            self._land_from_hold(now_s, now_b)
        elif self._phase == "landing_leg" and now_b >= self.buffer.rest_s:
            self._descend(now_s)
        if self._phase not in STREAMED_PHASES:
            self._last_sample = None
            return None
        self.buffer.prune(now_b)
        sample = self.buffer.sample(now_b)
        if self._step_refused(sample):
            t_prev, last = self._last_sample
            self.buffer.brake_from(t_prev, np.concatenate([last.position_m, last.velocity_mps,
                                                           last.acceleration_mps2]), last.plan_id)
            sample = self.buffer.sample(now_b)
        try:
            setpoint = make_setpoint(sample, now_wall_ns, self._seq, self.config.yaw_rad)
            self.backend.send(setpoint)
        except InputError as exc:       # validated plans never get here; say so loudly if one does
            count = self._counters.increment("unsendable_setpoints")
            if count <= _LOG_FIRST or count % _LOG_EVERY == 0:
                self._log.error("setpoint not sent (#%d): %s", count, exc)
            return None
        self._seq += 1
        self._last_sample = (sample.t_s, sample)
        self._counters.increment("setpoints")
        return setpoint

    def _take_up_clock_step(self, now_b: float, step_ns: int) -> None:
        """The sample clock took a large wall-clock step at once: the buffered reference is in the old time base.
        Brake from the last setpoint sent, in the new one, and forget the order of the plans before the step."""
        self._counters.increment("wall_clock_steps")
        self._clock_note = (f"the wall clock stepped by {step_ns * 1e-9:+.3f} s: braking from the last setpoint to a "
                            f"hold until a plan stamped by the new clock")
        self._log.error("%s", self._clock_note)
        if self._last_sample is None:
            return
        _t_prev, last = self._last_sample
        self.buffer.restart_from(now_b, np.concatenate([last.position_m, last.velocity_mps, last.acceleration_mps2]),
                                 last.plan_id)
        self._last_sample = (now_b, last)

    def _step_refused(self, sample) -> bool:
        """The last line: a setpoint may move from the last one only as far as v_max allows in the time between
        them (+ `step_margin_m`), or onto the vehicle (a replan from the measured state starts where it is). A
        step beyond that is refused and counted; the reference then brakes from the last setpoint sent."""
        if self._last_sample is None:
            return False
        t_prev, previous = self._last_sample
        p_prev = previous.position_m
        allowed = self.config.buffer.braking.limits.v_max_mps * max(sample.t_s - t_prev, 0.0) \
            + self.config.step_margin_m
        if float(np.linalg.norm(sample.position_m - p_prev)) <= allowed:
            return False
        pose = self._pose
        if pose is not None:
            at_t = self.buffer.epoch_ns + round(sample.t_s * 1e9)
            if float(np.linalg.norm(sample.position_m - predicted_position(pose, at_t))) \
                    <= self.config.measured_start_tol_m:
                return False
        count = self._counters.increment("setpoint_steps_refused")
        if count <= _LOG_FIRST or count % _LOG_EVERY == 0:
            self._log.error("setpoint step of %.3f m in %.3f s refused (#%d): braking from the last setpoint",
                            float(np.linalg.norm(sample.position_m - p_prev)), sample.t_s - t_prev, count)
        return True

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
        if self._takeoff_problem:
            self._start_fault = self._takeoff_problem
            return
        self._start_fault = ""
        if self.backend.estimator_ready():
            self._take_off(now_s)
        else:
            self._enter("wait_estimator")

    def _takeoff_column_problem(self) -> str:
        """'' when the column from the floor up to the start is certified (the takeoff flies it, and a stop during
        the takeoff lands down it), else why not."""
        if self._geometry is None:
            return ""
        clearance = float(column_clearance(np.array(self.config.start_m), self._geometry, self.config.floor_z_m))
        if clearance >= 0.0:
            return ""
        return (f"the takeoff column from the floor to the start {list(self.config.start_m)} is not certified "
                f"(clearance {clearance:.3f} m): not taking off")

    def _take_off(self, now_s: float) -> None:
        self.backend.takeoff(self.config.start_m[2], self.config.takeoff_duration_s)
        self._enter("takeoff", now_s + self.config.takeoff_duration_s)

    # --- health -------------------------------------------------------------------------------------------------
    def health(self, now_s: float, now_wall_ns: int) -> tuple[str, str]:
        """(Status.state, Status.fault); fault texts stay the same while the condition lasts."""
        link = self.backend.link_fault
        if link:
            return "fault", f"link: {link}"
        if self._phase == "holding":
            return "degraded", self._hold_reason
        if self._phase in ("settling", "landing_leg") and self._stop_cause == "mocap":
            return "degraded", (f"mocap lost: no pose for more than {self._mocap_lost_after_s:g} s; settling to "
                                f"land straight down")
        if self._phase in ("settling", "landing_leg", "landing", "done"):
            return "stopping", ""
        if self._phase == "wait_pose":
            return "starting", self._start_fault or ("" if self._pose is not None else "waiting for mocap poses")
        if self._phase != "streaming":
            return "starting", ""
        if now_s - self._pose_s > self.config.pose_timeout_s:
            return "degraded", f"mocap stale: no pose for more than {self.config.pose_timeout_s} s"
        now_b = self.buffer.seconds(self._clock.at(now_s, now_wall_ns))
        if self._clock.stepped:
            return "degraded", "the wall clock stepped away from the sample clock: plans wait until it is absorbed"
        if self._clock_note:
            return "degraded", self._clock_note
        if self.buffer.exhausted(now_b):
            # The text names the hold where the braking tail ends, not the moving reference: Status goes out on
            # every change of the text, and a moving position would make that 100 Hz.
            sample = self.buffer.sample(now_b)
            hold = self.buffer.hold_position_m
            return "degraded", (f"no validated plan: the horizon of plan {sample.plan_id} ran out; braking to a hold "
                                f"at {np.round(hold, 3).tolist()}")
        return "ok", ""
