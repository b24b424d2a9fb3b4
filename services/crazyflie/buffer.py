"""The streamer's validated trajectory buffer: the reference the vehicle follows, as constant-jerk segments in
seconds since the buffer's epoch (a wall-clock instant), then the braking tail of the last plan's end state
(`hfmpc.common.braking`), then the tail's end position at rest.

Semantics (docs/architecture.md):
- An accepted plan replaces the buffered future from its start time t0 on; what lies before t0 is kept.
- A plan is rejected when it is stale (t0 older than `staleness_limit_s`, or its horizon already over), for the
  future (t0 more than `max_lead_s` ahead: taken, it would make every real plan after it out of order), out of
  order (t0 before the start of the plan accepted last), out of range (|p|, |v| beyond the 32.767 m, m/s a
  full-state packet carries; |a| beyond `max_acceleration_mps2`, which keeps the thrust axis within 30° of
  vertical so that attitude and body rates are defined; |j| beyond `max_jerk_mps3`, which with that keeps the body
  rates below 16 rad/s, inside the packet's range), or not continuous: a plan declared to start from the reference
  (x0_source = "reference") must start in the buffered reference state at t0 (within `continuity_tol`, the
  validator's check, redone here against the reference actually streamed). A plan replanned from the measured
  state (x0_source = "measured") is accepted without that check: the validator accepted the jump.
- After the last plan's horizon the reference brakes: the braking tail of that plan's end state (two constant-jerk
  stages within the vehicle limits of `config.braking`, continuous in p, v and a), then it holds the tail's end
  position at rest (hover). A plan that starts later than the horizon's end continues from the brake or the hold
  (the gap is filled with them). Before any plan, the reference is the hold of `reset_hold`.
- Sample modes: "track" on a plan, "brake" on the braking tail, "hold" at rest (before the first plan, in a gap,
  after the tail), "land" on a certified landing leg (`fly_leg`, from the hold).

This is the executing-reference rule of `hfmpc.common.reference` (which the planner and the validator use), kept here
as the stitched segments actually streamed rather than as the list of plans: samples come at 100 Hz in buffer
seconds and name their plan and mode, the hold before the first plan is `reset_hold`'s position (not the first
plan's start), and a restart in flight forgets every plan. The braking tail is computed once, when a plan is
accepted (not inside a 10 ms tick when the horizon runs out).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hfmpc.common import dynamics
from hfmpc.common.braking import BrakingConfig, BrakingTail, braking_tail
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Trajectory
from hfmpc.common.reference import at_rest
from hfmpc.common.trajectory import Segments
from hfmpc.common.flatness import GRAVITY_MPS2
from hfmpc.common.validate import ValidatorGeometry, validate

REJECT_REASONS = ("stale", "future", "out_of_order", "out_of_range", "discontinuous")
MODES = ("track", "brake", "hold", "land")  # ReferenceSample.mode, per buffered segment as an index into this
_TRACK, _BRAKE, _HOLD, _LAND = range(4)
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


@dataclass(frozen=True, eq=False)
class ReferenceSample:
    """The reference at one instant; `plan_id` −1 when no plan has been accepted yet."""
    t_s: float
    position_m: np.ndarray
    velocity_mps: np.ndarray
    acceleration_mps2: np.ndarray
    jerk_mps3: np.ndarray
    mode: str                           # one of MODES: "track" (a plan), "brake" (its braking tail), "hold" (at rest),
    #                                     "land" (a landing leg)
    plan_id: int


class TrajectoryBuffer:
    def __init__(self, epoch_ns: int, hold_position_m: np.ndarray, config: BufferConfig = BufferConfig()):
        if isinstance(epoch_ns, bool) or not isinstance(epoch_ns, int) or epoch_ns < 0:
            raise InputError("epoch_ns", epoch_ns, "must be an integer >= 0 (wall clock ns)")
        if not isinstance(config, BufferConfig):
            raise InputError("config", config, "must be a BufferConfig")
        self.epoch_ns = epoch_ns
        self.config = config
        self._segments: Segments | None = None          # plans, gaps, and the last plan's braking tail
        self._plan_ids = np.zeros(0, dtype=np.int64)      # per segment
        self._modes = np.zeros(0, dtype=np.int8)          # per segment, index into MODES
        self._horizon_end_s = -math.inf                   # end of the last plan's horizon (the tail starts there)
        self._last_start_s = -math.inf                    # t0 of the plan accepted last
        self.reset_hold(hold_position_m)

    # --- time base ----------------------------------------------------------------------------------------------
    def seconds(self, wall_ns: int) -> float:
        """Buffer time of a wall-clock instant."""
        return (wall_ns - self.epoch_ns) * 1e-9

    # --- state --------------------------------------------------------------------------------------------------
    def reset_hold(self, position_m: np.ndarray) -> None:
        """Forget every plan; hold `position_m` at rest (before the first plan, or after a restart in flight)."""
        p = np.asarray(position_m, dtype=np.float64)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise InputError("hold_position_m", position_m, "must be 3 finite numbers")
        if (np.abs(p) > PACKABLE_LIMIT).any():
            raise InputError("hold_position_m", position_m, f"beyond the ±{PACKABLE_LIMIT} m of a setpoint packet")
        self._segments = None
        self._plan_ids = np.zeros(0, dtype=np.int64)
        self._modes = np.zeros(0, dtype=np.int8)
        self._horizon_end_s = -math.inf
        self._hold_state = at_rest(p)
        self._hold_plan_id = -1
        self._last_start_s = -math.inf

    @property
    def has_plan(self) -> bool:
        return self._segments is not None

    @property
    def start_s(self) -> float | None:
        """Start of the kept reference (None: holding without a plan)."""
        return None if self._segments is None else self._segments.start_s

    @property
    def end_s(self) -> float | None:
        """End of the last plan's horizon, where the braking tail begins (None: holding without a plan)."""
        return None if self._segments is None else self._horizon_end_s

    @property
    def rest_s(self) -> float | None:
        """End of the braking tail, from which the reference holds at rest (None: holding without a plan)."""
        return None if self._segments is None else self._segments.end_s

    def exhausted(self, t_s: float) -> bool:
        """A plan was followed and its horizon ran out before t_s: the fallback (brake, then hold) is on."""
        return self._segments is not None and t_s > self._horizon_end_s + _TIME_TOL_S

    def state_at(self, t_s: float) -> np.ndarray:
        """Reference state [p, v, a] (9,) at t_s (not before the kept history)."""
        sample = self.sample(t_s)
        return np.concatenate([sample.position_m, sample.velocity_mps, sample.acceleration_mps2])

    def sample(self, t_s: float) -> ReferenceSample:
        t = float(t_s)
        if not math.isfinite(t):
            raise InputError("t_s", t_s, "must be finite")
        seg = self._segments
        if seg is None or t > seg.end_s + _TIME_TOL_S:
            zero = np.zeros(3)
            return ReferenceSample(t, self._hold_state[:3].copy(), zero, zero.copy(), zero.copy(), "hold",
                                   self._hold_plan_id)
        if t < seg.start_s - _TIME_TOL_S:
            raise InputError("t_s", t_s, f"before the buffered reference, which starts at {seg.start_s!r} s")
        k = min(int(np.searchsorted(seg.t0_s, t, side="right")) - 1, len(seg) - 1)
        k = max(k, 0)
        if self._modes[k] == _BRAKE and k > 0 and self._modes[k - 1] == _TRACK and t <= seg.t0_s[k] + _TIME_TOL_S:
            k -= 1                              # a horizon's last instant still belongs to its plan, bit for bit
            tau = min(max(t - seg.t0_s[k], 0.0), seg.dt_s[k])
            state = dynamics.step(seg.x0[k], seg.jerk[k], tau)
            p, v, a, j = state[0:3], state[3:6], state[6:9], seg.jerk[k].copy()
        else:
            p, v, a, j = seg.sample(t)
        return ReferenceSample(t, p, v, a, j, MODES[self._modes[k]], int(self._plan_ids[k]))

    # --- plans --------------------------------------------------------------------------------------------------
    def offer(self, plan: Trajectory, now_s: float) -> Decision:
        """Accept `plan` into the buffer, or say why not. `now_s`: buffer time of the decision."""
        if not isinstance(plan, Trajectory):
            raise InputError("plan", type(plan).__name__, "must be a hfmpc.common.messages.Trajectory")
        t0 = self.seconds(plan.t0_ns)
        incoming = Segments.from_plan(plan.x0, t0, plan.dt_s, plan.jerk_mps3)
        if t0 < now_s - self.config.staleness_limit_s or incoming.end_s <= now_s:
            return Decision(False, "stale", f"plan {plan.plan_id} starts {now_s - t0:.3f} s ago and ends "
                                            f"{now_s - incoming.end_s:+.3f} s from now (limit "
                                            f"{self.config.staleness_limit_s} s)")
        if t0 > now_s + self.config.max_lead_s:
            return Decision(False, "future", f"plan {plan.plan_id} starts {t0 - now_s:.3f} s from now (at most "
                                             f"{self.config.max_lead_s} s)")
        if t0 < self._last_start_s - _TIME_TOL_S:
            return Decision(False, "out_of_order", f"plan {plan.plan_id} starts at {t0:.3f} s, before the plan "
                                                   f"accepted last ({self._last_start_s:.3f} s)")
        if self._segments is not None and t0 < self._segments.start_s - _TIME_TOL_S:
            return Decision(False, "stale", f"plan {plan.plan_id} starts at {t0:.3f} s, before the kept "
                                            f"reference ({self._segments.start_s:.3f} s)")
        out_of_range = _range_violation(incoming, self.config)
        if out_of_range:
            return Decision(False, "out_of_range", f"plan {plan.plan_id}: {out_of_range}")
        tail = braking_tail(incoming.end_state(), self.config.braking)
        out_of_range = "" if tail.empty else _range_violation(tail.trajectory(incoming.end_s), self.config)
        if out_of_range:
            return Decision(False, "out_of_range", f"plan {plan.plan_id}'s braking tail: {out_of_range}")
        if plan.x0_source == "reference":
            jump = float(np.max(np.abs(plan.x0 - self.state_at(t0))))
            if jump > self.config.continuity_tol:
                return Decision(False, "discontinuous", f"plan {plan.plan_id} starts {jump:.3g} away from the "
                                                        f"reference state at t0 (tol {self.config.continuity_tol})")
        self._insert(incoming, tail, plan.plan_id, now_s)
        self._last_start_s = t0
        return Decision(True, "", f"plan {plan.plan_id} replaces the reference from {t0:.3f} s to "
                                  f"{incoming.end_s:.3f} s")

    def brake_from(self, t_s: float, state: np.ndarray, plan_id: int) -> None:
        """Forget the buffer and fly, from `t_s` on, the braking tail of `state` [p, v, a] (the last setpoint sent),
        then hold where it ends: the way out when the buffered reference can no longer be trusted."""
        x = np.asarray(state, dtype=np.float64)
        if x.shape != (9,) or not np.isfinite(x).all():
            raise InputError("state", state, "must be 9 finite numbers")
        tail = braking_tail(x, self.config.braking)
        if tail.empty:
            self._segments = Segments(np.array([t_s]), np.array([_TIME_TOL_S]), at_rest(x[0:3])[None, :],
                                        np.zeros((1, 3)))
            self._modes = np.array([_HOLD], dtype=np.int8)
        else:
            self._segments = tail.trajectory(t_s)
            self._modes = np.full(len(tail.jerks), _BRAKE, dtype=np.int8)
        self._plan_ids = np.full(len(self._segments), plan_id, dtype=np.int64)
        self._horizon_end_s = t_s
        self._hold_state = at_rest(tail.rest_position_m)
        self._hold_plan_id = plan_id

    @property
    def hold_position_m(self) -> np.ndarray:
        """Where the reference comes to rest: after the last braking tail (or the hold of `reset_hold`)."""
        return self._hold_state[:3].copy()

    def fly_leg(self, t_s: float, leg: Segments) -> None:
        """Forget the buffer and fly, from `t_s` on, the rest-to-rest `leg` (its own times start at 0) from the
        hold, then hold where it ends. The leg must start at the hold position: the reference is at rest there."""
        if not isinstance(leg, Segments):
            raise InputError("leg", type(leg).__name__, "must be a hfmpc.common.trajectory.Segments")
        start, end = leg.x0[0], leg.end_state()
        if (start[:3] != self._hold_state[:3]).any() or np.abs(start[3:]).max() > 0.0:
            raise InputError("leg", np.round(start, 6).tolist(), f"must start at rest at the hold "
                                                                 f"{self._hold_state[:3].tolist()}")
        if np.abs(end[3:]).max() > 1e-9:
            raise InputError("leg", np.round(end, 6).tolist(), "must end at rest")
        self._segments = Segments(leg.t0_s - leg.t0_s[0] + t_s, leg.dt_s, leg.x0, leg.jerk)
        self._modes = np.full(len(leg), _LAND, dtype=np.int8)
        self._plan_ids = np.full(len(leg), self._hold_plan_id, dtype=np.int64)
        self._horizon_end_s = self._segments.end_s
        self._hold_state = at_rest(end[:3])

    def restart_from(self, t_s: float, state: np.ndarray, plan_id: int) -> None:
        """`brake_from`, and forget the start of the plan accepted last: after a step of the time base (a large
        wall-clock step) the next plan may start before it and still be the newest."""
        self.brake_from(t_s, state, plan_id)
        self._last_start_s = -math.inf

    def prune(self, now_s: float) -> None:
        """Keep between `history_s` and twice that of the past (pruning in batches, not at every call)."""
        seg = self._segments
        cut = now_s - self.config.history_s
        if seg is None or cut - seg.start_s < self.config.history_s or cut >= seg.end_s - _TIME_TOL_S:
            return
        kept = seg.slice(cut, seg.end_s)
        self._plan_ids, self._modes = self._plan_ids[-len(kept):], self._modes[-len(kept):]
        self._segments = kept

    def _insert(self, incoming: Segments, tail: BrakingTail, plan_id: int, now_s: float) -> None:
        """The buffered reference (plans, gaps and braking tail) up to t0, then `incoming` and its braking tail."""
        t0 = incoming.start_s
        parts: list[Segments] = []
        ids: list[np.ndarray] = []
        modes: list[np.ndarray] = []
        seg = self._segments
        if seg is None or t0 > seg.end_s + _TIME_TOL_S:
            if seg is not None:
                parts.append(seg)
                ids.append(self._plan_ids)
                modes.append(self._modes)
            gap_start = now_s if seg is None else seg.end_s
            if t0 > gap_start + _TIME_TOL_S:
                parts.append(Segments(np.array([gap_start]), np.array([t0 - gap_start]),
                                        self._hold_state[None, :], np.zeros((1, 3))))
                ids.append(np.array([self._hold_plan_id]))
                modes.append(np.array([_HOLD], dtype=np.int8))
        elif t0 > seg.start_s + _TIME_TOL_S:
            kept = seg.truncate(t0)
            parts.append(kept)
            ids.append(self._plan_ids[:len(kept)])
            modes.append(self._modes[:len(kept)])
        parts.append(incoming)
        ids.append(np.full(len(incoming), plan_id, dtype=np.int64))
        modes.append(np.full(len(incoming), _TRACK, dtype=np.int8))
        if not tail.empty:
            parts.append(tail.trajectory(incoming.end_s))
            ids.append(np.full(len(tail.jerks), plan_id, dtype=np.int64))
            modes.append(np.full(len(tail.jerks), _BRAKE, dtype=np.int8))
        self._segments = Segments.concatenate(parts)
        self._plan_ids = np.concatenate(ids).astype(np.int64)
        self._modes = np.concatenate(modes)
        self._horizon_end_s = incoming.end_s
        self._hold_state = at_rest(tail.rest_position_m)
        self._hold_plan_id = plan_id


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
