"""The streamer's validated trajectory buffer: the reference the vehicle follows, as constant-jerk segments in
seconds since the buffer's epoch (a wall-clock instant), then the braking tail of the last plan's end state
(`hfmpc.common.braking`), then the tail's end position at rest.

Semantics (docs/architecture.md):
- The reference itself is `hfmpc.common.reference.ExecutingReference`, the rule the planner and the validator
  use too: an accepted plan replaces the buffered future from its start time t0 on (what lies before t0 is kept);
  after the last plan's horizon its braking tail (two constant-jerk stages within the vehicle limits of
  `config.braking`, continuous in p, v and a), then the tail's end position at rest (hover); a plan that starts
  later than the horizon's end continues from the brake or the hold. Before any plan, the hold of `reset_hold`.
  Samples name their plan and mode ("track", "brake", "hold", "land" on a certified landing leg).
- A plan is rejected when it is stale (t0 older than `staleness_limit_s`, or its horizon already over), for the
  future (t0 more than `max_lead_s` ahead: taken, it would make every real plan after it out of order), out of
  order (t0 before the start of the plan accepted last), out of range (|p|, |v| beyond the 32.767 m, m/s a
  full-state packet carries; |a| beyond `max_acceleration_mps2`, which keeps the thrust axis within 30° of
  vertical so that attitude and body rates are defined; |j| beyond `max_jerk_mps3`, which with that keeps the body
  rates below 16 rad/s, inside the packet's range), or not continuous: a plan declared to start from the reference
  (x0_source = "reference") must start in the buffered reference state at t0 (within `continuity_tol`, the
  validator's check, redone here against the reference actually streamed). A plan replanned from the measured
  state (x0_source = "measured") is accepted without that check: the validator accepted the jump.
- The range check covers the plan's braking tail too, computed once when the plan is offered (not inside a 10 ms
  tick when the horizon runs out).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hfmpc.common.braking import BrakingConfig, braking_tail
from hfmpc.common.errors import InputError
from hfmpc.common.flatness import GRAVITY_MPS2
from hfmpc.common.messages import Trajectory
from hfmpc.common.reference import MODES, ExecutingReference, ReferenceSample, plan_segments, tail_after
from hfmpc.common.trajectory import Segments
from hfmpc.common.validate import ValidatorGeometry, validate

__all__ = ["MODES", "PACKABLE_LIMIT", "REJECT_REASONS", "BufferConfig", "Decision", "ReferenceSample",
           "TrajectoryBuffer", "warm_up"]

REJECT_REASONS = ("stale", "future", "out_of_order", "out_of_range", "discontinuous")
PACKABLE_LIMIT = 32.767         # int16 in mm (mm/s, mm/s²): the range of the full-state setpoint packet
_TIME_TOL_S = 1e-9
_MAX_ACCELERATION_MPS2 = 0.5 * GRAVITY_MPS2     # |a + g e3| >= g/2 and a tilt <= 30° (module docstring)
_MAX_JERK_MPS3 = 50.0


@dataclass(frozen=True)
class BufferConfig:
    staleness_limit_s: float = 0.1      # a plan whose t0 lies further in the past is stale
    max_lead_s: float = 0.2             # two planner periods: a plan starting later than that is refused
    continuity_tol: float = 1e-6        # max |x0 − reference(t0)| per state entry (m, m/s, m/s²)
    history_s: float = 1.0              # how much of the past the buffer keeps
    max_acceleration_mps2: float = _MAX_ACCELERATION_MPS2
    max_jerk_mps3: float = _MAX_JERK_MPS3
    braking: BrakingConfig = field(default_factory=BrakingConfig)      # the tail after a plan's horizon

    def __post_init__(self) -> None:
        if not isinstance(self.braking, BrakingConfig):
            raise InputError("braking", self.braking, "must be a BrakingConfig")
        for name in ("staleness_limit_s", "max_lead_s", "continuity_tol", "history_s", "max_acceleration_mps2",
                     "max_jerk_mps3"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value <= 0.0:
                raise InputError(name, value, "must be a finite number > 0")
        if self.max_acceleration_mps2 > _MAX_ACCELERATION_MPS2:
            raise InputError("max_acceleration_mps2", self.max_acceleration_mps2,
                             f"must be <= {_MAX_ACCELERATION_MPS2} (attitude and body rates stay defined)")
        if self.max_jerk_mps3 > _MAX_JERK_MPS3:
            raise InputError("max_jerk_mps3", self.max_jerk_mps3, f"must be <= {_MAX_JERK_MPS3} (body rates stay "
                                                                  f"within the packet's range)")


@dataclass(frozen=True)
class Decision:
    accepted: bool
    reason: str                         # "" when accepted, else one of REJECT_REASONS (or the streamer's own)
    detail: str


class TrajectoryBuffer(ExecutingReference):
    """The executing reference (`hfmpc.common.reference.ExecutingReference`, in seconds since `epoch_ns`) and the
    admission of plans into it (`offer`, module docstring)."""

    def __init__(self, epoch_ns: int, hold_position_m: np.ndarray, config: BufferConfig = BufferConfig()):
        if isinstance(epoch_ns, bool) or not isinstance(epoch_ns, int) or epoch_ns < 0:
            raise InputError("epoch_ns", epoch_ns, "must be an integer >= 0 (wall clock ns)")
        if not isinstance(config, BufferConfig):
            raise InputError("config", config, "must be a BufferConfig")
        self.config = config
        super().__init__(epoch_ns, hold_position_m, braking=config.braking, keep_s=config.history_s)

    def reset_hold(self, position_m: np.ndarray) -> None:
        """Forget every plan; hold `position_m` at rest (before the first plan, or after a restart in flight)."""
        p = np.asarray(position_m, dtype=np.float64)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise InputError("hold_position_m", position_m, "must be 3 finite numbers")
        if (np.abs(p) > PACKABLE_LIMIT).any():
            raise InputError("hold_position_m", position_m, f"beyond the ±{PACKABLE_LIMIT} m of a setpoint packet")
        super().reset_hold(p)

    def offer(self, plan: Trajectory, now_s: float) -> Decision:
        """Accept `plan` into the buffer, or say why not. `now_s`: buffer time of the decision."""
        if not isinstance(plan, Trajectory):
            raise InputError("plan", type(plan).__name__, "must be a hfmpc.common.messages.Trajectory")
        incoming = plan_segments(plan, self.epoch_ns)
        t0 = incoming.start_s
        if t0 < now_s - self.config.staleness_limit_s or incoming.end_s <= now_s:
            return Decision(False, "stale", f"plan {plan.plan_id} starts {now_s - t0:.3f} s ago and ends "
                                            f"{now_s - incoming.end_s:+.3f} s from now (limit "
                                            f"{self.config.staleness_limit_s} s)")
        if t0 > now_s + self.config.max_lead_s:
            return Decision(False, "future", f"plan {plan.plan_id} starts {t0 - now_s:.3f} s from now (at most "
                                             f"{self.config.max_lead_s} s)")
        if t0 < self.last_start_s - _TIME_TOL_S:
            return Decision(False, "out_of_order", f"plan {plan.plan_id} starts at {t0:.3f} s, before the plan "
                                                   f"accepted last ({self.last_start_s:.3f} s)")
        if self.has_plan and t0 < self.start_s - _TIME_TOL_S:
            return Decision(False, "stale", f"plan {plan.plan_id} starts at {t0:.3f} s, before the kept "
                                            f"reference ({self.start_s:.3f} s)")
        out_of_range = _range_violation(incoming, self.config)
        if out_of_range:
            return Decision(False, "out_of_range", f"plan {plan.plan_id}: {out_of_range}")
        tail = tail_after(incoming, self.config.braking)
        out_of_range = "" if tail.empty else _range_violation(tail.trajectory(incoming.end_s), self.config)
        if out_of_range:
            return Decision(False, "out_of_range", f"plan {plan.plan_id}'s braking tail: {out_of_range}")
        if plan.x0_source == "reference":
            jump = float(np.max(np.abs(plan.x0 - self.state_at(t0))))
            if jump > self.config.continuity_tol:
                return Decision(False, "discontinuous", f"plan {plan.plan_id} starts {jump:.3g} away from the "
                                                        f"reference state at t0 (tol {self.config.continuity_tol})")
        self.accept(plan)
        return Decision(True, "", f"plan {plan.plan_id} replaces the reference from {t0:.3f} s to "
                                  f"{incoming.end_s:.3f} s")


def warm_up() -> None:
    """Run the kernels every incoming plan needs once (the range check's exact extrema, its braking tail, the
    validator's certificates the streamer repeats), so that their compilation (or cache load) happens before the
    first plan arrives rather than inside a 10 ms tick; a spare streamer runs it before it is needed."""
    config = BufferConfig()
    # the box lies across the plan's path, so that the per-stage box certificate runs too (a far box only bounds)
    box = ValidatorGeometry(np.zeros(3), np.full(3, 4.0), np.array([[1.0, 0.6, 0.0]]), np.array([[2.0, 2.0, 2.0]]),
                            0.15)
    validate((np.array([1.0, 0.5, 1.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0]), 0.0, 0.05, np.full((12, 3), 0.1)), box,
             reference_state_at_t0=None, now_s=0.0)
    _range_violation(Segments.from_plan(np.zeros(9), 0.0, 0.05, np.ones((2, 3))), config)
    braking_tail(np.array([0.0, 0.0, 1.0, 0.5, 0.2, 0.0, 0.3, 0.0, 0.0]), config.braking)


def _range_violation(traj: Segments, config: BufferConfig) -> str:
    """'' when `traj` stays within the ranges of the module docstring (exact extrema), else what does not."""
    lo, hi = traj.position_bounds()
    position = max(float(np.max(np.abs(lo))), float(np.max(np.abs(hi))))
    if position > PACKABLE_LIMIT:
        return f"reaches |p| = {position:.3f} m beyond the ±{PACKABLE_LIMIT} m of a setpoint packet"
    speed = float(np.max(traj.max_speed_mps()))
    if speed > PACKABLE_LIMIT:
        return f"reaches |v| = {speed:.3f} m/s beyond the ±{PACKABLE_LIMIT} m/s of a setpoint packet"
    accel = float(np.max(traj.max_acceleration_mps2()))
    if accel > config.max_acceleration_mps2:
        return f"reaches |a| = {accel:.3f} m/s² beyond {config.max_acceleration_mps2:.3f} m/s²"
    jerk = float(np.max(traj.jerk_norm_mps3()))
    if jerk > config.max_jerk_mps3:
        return f"reaches |j| = {jerk:.3f} m/s³ beyond {config.max_jerk_mps3:.3f} m/s³"
    return ""
