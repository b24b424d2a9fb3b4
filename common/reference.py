"""The executing reference (docs/architecture.md): what the vehicle flies, given the plans accepted so far.

The rule: each accepted plan from its t0 until the next accepted plan starts; past its horizon the braking tail of
its end state (`hfmpc.common.braking`), then the tail's end position at rest (the hold). Before the first plan, the
hold of `reset_hold` (without one: the first plan's start at rest). The streamer's own moves replace the plans:
`brake_from` (the braking tail of a given state, then its hold) and `fly_leg` (a landing leg from the hold).

`ExecutingReference` keeps that reference as constant-jerk segments in seconds since its epoch (a wall-clock
instant), each naming its plan and its mode, one of MODES: "track" (a plan), "brake" (a braking tail), "hold" (at
rest: before the first plan, in a gap between plans, after a tail) or "land" (a landing leg). The streamer's buffer
streams it, the planner takes its next start from it, the validator checks continuity against it, the in-process
episode flies it and the flight summary rebuilds it from a log: one rule for all of them.

`state_at` is exact at segment boundaries (the stored rolled-out state itself, so that a plan starting there
continues its predecessor bit for bit); `sample` is what is streamed (`Segments.sample`; a horizon's last instant
still belongs to its plan); `segments` returns whole stored segments unchanged, cutting only the ones its span cuts.
A plan's braking tail is computed once (`tail_after`): the buffer's range check, the validator's certificate and
the reference all ask for the same one.
"""
from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from hfmpc.common import dynamics
from hfmpc.common.braking import BrakingConfig, BrakingTail, braking_tail
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Trajectory
from hfmpc.common.trajectory import Segments

MODES = ("track", "brake", "hold", "land")  # ReferenceSample.mode; per stored segment as an index into this
_TRACK, _BRAKE, _HOLD, _LAND = range(4)
_TIME_TOL_S = 1e-9                          # a time this close to a segment boundary is that boundary


def at_rest(position_m: np.ndarray) -> np.ndarray:
    """The state [p, v, a] (9,) of holding `position_m` still."""
    return np.concatenate([position_m, np.zeros(6)])


@functools.lru_cache(maxsize=64)
def _tail_of(end_state_bytes: bytes, braking: BrakingConfig) -> BrakingTail:
    return braking_tail(np.frombuffer(end_state_bytes, dtype=np.float64), braking)


def tail_after(plan: Segments, braking: BrakingConfig = BrakingConfig()) -> BrakingTail:
    """The braking tail flown after `plan`'s horizon: that of its end state, computed once per plan and config."""
    return _tail_of(plan.end_state().tobytes(), braking)


def plan_segments(plan: Trajectory, epoch_ns: int) -> Segments:
    """An accepted plan as constant-jerk segments in seconds since `epoch_ns`."""
    return Segments.from_plan(plan.x0, (plan.t0_ns - epoch_ns) * 1e-9, plan.dt_s, plan.jerk_mps3)


def plan_tail(plan: Trajectory, braking: BrakingConfig = BrakingConfig()) -> BrakingTail:
    """The braking tail the streamer flies after `plan`'s horizon."""
    return tail_after(plan_segments(plan, plan.t0_ns), braking)


def plan_state_at(plan: Trajectory, t_ns: int) -> np.ndarray:
    """State [p, v, a] (9,) at wall time `t_ns` (not before its t0) of the reference `plan` alone defines."""
    if not isinstance(plan, Trajectory):
        raise InputError("plan", type(plan).__name__, "must be a hfmpc.common.messages.Trajectory")
    if isinstance(t_ns, bool) or not isinstance(t_ns, (int, np.integer)):
        raise InputError("t_ns", t_ns, "must be an integer (wall clock ns)")
    reference = ExecutingReference(plan.t0_ns)
    reference.accept(plan)
    t_s = reference.seconds(int(t_ns))
    if t_s < -_TIME_TOL_S:
        raise InputError("t_ns", int(t_ns), f"before the plan's start t0_ns={plan.t0_ns}")
    return reference.state_at(t_s)


def reference_of(plans: Iterable[Trajectory], epoch_ns: int) -> ExecutingReference:
    """The reference the accepted `plans` make (taken in start order), in seconds since `epoch_ns`, all kept."""
    reference = ExecutingReference(epoch_ns)
    for plan in sorted(plans, key=lambda p: p.t0_ns):
        reference.accept(plan)
    return reference


@dataclass(frozen=True, eq=False)
class ReferenceSample:
    """The reference at one instant; `plan_id` −1 when no plan has been accepted yet."""
    t_s: float
    position_m: np.ndarray
    velocity_mps: np.ndarray
    acceleration_mps2: np.ndarray
    jerk_mps3: np.ndarray
    mode: str                           # one of MODES
    plan_id: int


class ExecutingReference:
    """The executing reference (module docstring), in seconds since `epoch_ns` (None: the epoch of the first plan
    accepted). `hold_position_m` is held before the first plan (None: that plan's start). `braking` shapes every
    braking tail. `prune` keeps between `keep_s` and twice that of the past."""

    def __init__(self, epoch_ns: int | None = None, hold_position_m: np.ndarray | None = None, *,
                 braking: BrakingConfig = BrakingConfig(), keep_s: float = math.inf):
        if epoch_ns is not None and (isinstance(epoch_ns, bool) or not isinstance(epoch_ns, (int, np.integer))
                                     or epoch_ns < 0):
            raise InputError("epoch_ns", epoch_ns, "must be an integer >= 0 (wall clock ns)")
        if not isinstance(braking, BrakingConfig):
            raise InputError("braking", braking, "must be a BrakingConfig")
        if isinstance(keep_s, bool) or not isinstance(keep_s, numbers.Real) or math.isnan(keep_s) or keep_s <= 0.0:
            raise InputError("keep_s", keep_s, "must be a number > 0")
        self._epoch_ns = None if epoch_ns is None else int(epoch_ns)
        self.braking = braking
        self._keep_s = float(keep_s)
        self.reset_hold(hold_position_m)

    # --- time base ----------------------------------------------------------------------------------------------
    @property
    def epoch_ns(self) -> int | None:
        return self._epoch_ns

    def seconds(self, wall_ns: int) -> float:
        """Reference time of a wall-clock instant."""
        if self._epoch_ns is None:
            raise InputError("wall_ns", wall_ns, "no epoch yet: no plan has been accepted")
        return (wall_ns - self._epoch_ns) * 1e-9

    # --- what is kept -------------------------------------------------------------------------------------------
    @property
    def has_plan(self) -> bool:
        """Something is flown beyond the hold of `reset_hold` (a plan, a brake or a leg)."""
        return self._segments is not None

    @property
    def latest(self) -> Trajectory | None:
        """The plan accepted last (None before one, or once the streamer's own moves replaced the plans)."""
        return self._latest

    @property
    def last_start_s(self) -> float:
        """t0 of the plan accepted last (-inf: none since the last reset or restart)."""
        return self._last_start_s

    @property
    def start_s(self) -> float | None:
        """Start of the kept segments (None: holding without a plan)."""
        return None if self._segments is None else self._segments.start_s

    @property
    def end_s(self) -> float | None:
        """End of the last plan's horizon (or leg), where its braking tail begins (None: holding without a plan)."""
        return None if self._segments is None else self._horizon_end_s

    @property
    def rest_s(self) -> float | None:
        """End of the last braking tail, from which the reference holds at rest (None: holding without a plan)."""
        return None if self._segments is None else self._segments.end_s

    @property
    def hold_position_m(self) -> np.ndarray:
        """Where the reference comes to rest: after the last braking tail (or the hold of `reset_hold`)."""
        return self._require_hold()[:3].copy()

    def exhausted(self, t_s: float) -> bool:
        """A plan was followed and its horizon ran out before t_s: the fallback (brake, then hold) is on."""
        return self._segments is not None and t_s > self._horizon_end_s + _TIME_TOL_S

    # --- plans --------------------------------------------------------------------------------------------------
    def accept(self, plan: Trajectory) -> None:
        """`plan` replaces the reference from its t0 on (plans come in start order)."""
        if not isinstance(plan, Trajectory):
            raise InputError("plan", type(plan).__name__, "must be a hfmpc.common.messages.Trajectory")
        if self._epoch_ns is None:
            self._epoch_ns = plan.epoch_ns
        self.follow(plan_segments(plan, self._epoch_ns), plan.plan_id)
        self._latest = plan

    def follow(self, plan: Segments, plan_id: int) -> None:
        """The plan `plan` (its segments in reference seconds) replaces the reference from its start on: what lies
        before is kept; a gap after the kept reference's rest is held."""
        if not isinstance(plan, Segments):
            raise InputError("plan", type(plan).__name__, "must be a hfmpc.common.trajectory.Segments")
        t0 = plan.start_s
        if t0 < self._last_start_s - _TIME_TOL_S:
            raise InputError("plan.t0_s", t0, f"before the start of the plan accepted last ({self._last_start_s!r} s)")
        tail = tail_after(plan, self.braking)
        if self._hold_state is None:
            self._hold_state = self._before_state = at_rest(plan.x0[0, 0:3])
        parts: list[tuple[Segments, np.ndarray, np.ndarray]] = []
        seg = self._segments
        if seg is not None and t0 > seg.end_s + _TIME_TOL_S:
            parts.append((seg, self._plan_ids, self._modes))
            parts.append(self._held(seg.end_s, t0 - seg.end_s))
        elif seg is not None and t0 > seg.start_s + _TIME_TOL_S:
            kept = seg.truncate(t0)
            parts.append((kept, self._plan_ids[:len(kept)], self._modes[:len(kept)]))
        parts.append((plan, np.full(len(plan), plan_id, dtype=np.int64), np.full(len(plan), _TRACK, dtype=np.int8)))
        if not tail.empty:
            parts.append((tail.trajectory(plan.end_s), np.full(len(tail.jerks), plan_id, dtype=np.int64),
                          np.full(len(tail.jerks), _BRAKE, dtype=np.int8)))
        self._store(parts, plan.end_s, at_rest(tail.rest_position_m), plan_id)
        self._last_start_s = t0
        self._followed = plan

    def _held(self, t_s: float, duration_s: float) -> tuple[Segments, np.ndarray, np.ndarray]:
        return (Segments(np.array([t_s]), np.array([duration_s]), self._hold_state[None, :], np.zeros((1, 3))),
                np.array([self._hold_plan_id], dtype=np.int64), np.array([_HOLD], dtype=np.int8))

    def _store(self, parts: list[tuple[Segments, np.ndarray, np.ndarray]], horizon_end_s: float,
               hold_state: np.ndarray, hold_plan_id: int) -> None:
        self._segments = Segments.concatenate([p[0] for p in parts])
        self._plan_ids = np.concatenate([p[1] for p in parts]).astype(np.int64)
        self._modes = np.concatenate([p[2] for p in parts]).astype(np.int8)
        self._horizon_end_s = horizon_end_s
        self._hold_state = hold_state
        self._hold_plan_id = hold_plan_id

    # --- the streamer's own moves -------------------------------------------------------------------------------
    def reset_hold(self, position_m: np.ndarray | None) -> None:
        """Forget every plan; hold `position_m` at rest (None: the start of the first plan to come)."""
        hold = None
        if position_m is not None:
            p = np.asarray(position_m, dtype=np.float64)
            if p.shape != (3,) or not np.isfinite(p).all():
                raise InputError("hold_position_m", position_m, "must be 3 finite numbers")
            hold = at_rest(p)
        self._segments: Segments | None = None              # plans, gaps, tails, legs
        self._plan_ids = np.zeros(0, dtype=np.int64)          # per segment
        self._modes = np.zeros(0, dtype=np.int8)              # per segment, index into MODES
        self._horizon_end_s = -math.inf
        self._hold_state: np.ndarray | None = hold            # after the kept segments
        self._hold_plan_id = -1
        self._before_state: np.ndarray | None = hold          # before them (None: forgotten, or not known yet)
        self._last_start_s = -math.inf                        # t0 of the plan accepted last
        self._latest: Trajectory | None = None
        self._followed: Segments | None = None                # the plan accepted last, as segments

    def brake_from(self, t_s: float, state: np.ndarray, plan_id: int) -> None:
        """Forget the plans and fly, from `t_s` on, the braking tail of `state` [p, v, a] (the last setpoint sent),
        then hold where it ends: the way out when the reference can no longer be trusted."""
        x = np.asarray(state, dtype=np.float64)
        if x.shape != (9,) or not np.isfinite(x).all():
            raise InputError("state", state, "must be 9 finite numbers")
        tail = braking_tail(x, self.braking)
        if tail.empty:
            brake = Segments(np.array([t_s]), np.array([_TIME_TOL_S]), at_rest(x[0:3])[None, :], np.zeros((1, 3)))
            modes = np.array([_HOLD], dtype=np.int8)
        else:
            brake = tail.trajectory(t_s)
            modes = np.full(len(tail.jerks), _BRAKE, dtype=np.int8)
        self._store([(brake, np.full(len(brake), plan_id, dtype=np.int64), modes)], t_s,
                    at_rest(tail.rest_position_m), plan_id)
        self._forget_plans()

    def restart_from(self, t_s: float, state: np.ndarray, plan_id: int) -> None:
        """`brake_from`, and forget the start of the plan accepted last: after a step of the time base (a large
        wall-clock step) the next plan may start before it and still be the newest."""
        self.brake_from(t_s, state, plan_id)
        self._last_start_s = -math.inf

    def fly_leg(self, t_s: float, leg: Segments) -> None:
        """Forget the plans and fly, from `t_s` on, the rest-to-rest `leg` (its own times start at 0) from the
        hold, then hold where it ends. The leg must start at the hold position: the reference is at rest there."""
        if not isinstance(leg, Segments):
            raise InputError("leg", type(leg).__name__, "must be a hfmpc.common.trajectory.Segments")
        hold = self._require_hold()
        start, end = leg.x0[0], leg.end_state()
        if (start[:3] != hold[:3]).any() or np.abs(start[3:]).max() > 0.0:
            raise InputError("leg", np.round(start, 6).tolist(), f"must start at rest at the hold "
                                                                 f"{hold[:3].tolist()}")
        if np.abs(end[3:]).max() > 1e-9:
            raise InputError("leg", np.round(end, 6).tolist(), "must end at rest")
        flown = Segments(leg.t0_s - leg.t0_s[0] + t_s, leg.dt_s, leg.x0, leg.jerk)
        self._store([(flown, np.full(len(leg), self._hold_plan_id, dtype=np.int64),
                      np.full(len(leg), _LAND, dtype=np.int8))], flown.end_s, at_rest(end[:3]), self._hold_plan_id)
        self._forget_plans()

    def _forget_plans(self) -> None:
        self._before_state = None
        self._latest = None
        self._followed = None

    def prune(self, now_s: float) -> None:
        """Keep between `keep_s` and twice that of the past (pruning in batches, not at every call)."""
        seg = self._segments
        cut = now_s - self._keep_s
        if seg is None or cut - seg.start_s < self._keep_s or cut >= seg.end_s - _TIME_TOL_S:
            return
        kept = seg.slice(cut, seg.end_s)
        self._plan_ids, self._modes = self._plan_ids[-len(kept):], self._modes[-len(kept):]
        self._segments = kept
        self._before_state = None

    # --- queries ------------------------------------------------------------------------------------------------
    def _require_hold(self) -> np.ndarray:
        if self._hold_state is None:
            raise InputError("reference", "empty", "no plan has been accepted yet")
        return self._hold_state

    def _hold_sample(self, t: float, state: np.ndarray, plan_id: int) -> ReferenceSample:
        zero = np.zeros(3)
        return ReferenceSample(t, state[:3].copy(), zero, zero.copy(), zero.copy(), "hold", plan_id)

    def _check_kept(self, t_s: float) -> None:
        """t_s before the kept segments is the hold before the first plan, unless that part was forgotten."""
        if self._before_state is None:
            raise InputError("t_s", t_s, f"older than the kept reference, which starts at {self.start_s!r} s")

    def sample(self, t_s: float) -> ReferenceSample:
        """The reference at `t_s` as streamed: Segments.sample, a horizon's last instant still its plan's."""
        t = float(t_s)
        if not math.isfinite(t):
            raise InputError("t_s", t_s, "must be finite")
        seg = self._segments
        if seg is None or t > seg.end_s + _TIME_TOL_S:
            return self._hold_sample(t, self._require_hold(), self._hold_plan_id)
        if t < seg.start_s - _TIME_TOL_S:
            self._check_kept(t_s)
            return self._hold_sample(t, self._before_state, -1)
        k = max(min(int(np.searchsorted(seg.t0_s, t, side="right")) - 1, len(seg) - 1), 0)
        if self._modes[k] == _BRAKE and k > 0 and self._modes[k - 1] == _TRACK and t <= seg.t0_s[k] + _TIME_TOL_S:
            k -= 1                              # a horizon's last instant still belongs to its plan, bit for bit
            tau = min(max(t - seg.t0_s[k], 0.0), seg.dt_s[k])
            state = dynamics.step(seg.x0[k], seg.jerk[k], tau)
            p, v, a, j = state[0:3], state[3:6], state[6:9], seg.jerk[k].copy()
        else:
            p, v, a, j = seg.sample(t)
        return ReferenceSample(t, p, v, a, j, MODES[self._modes[k]], int(self._plan_ids[k]))

    def state_at(self, t_s: float) -> np.ndarray:
        """Reference state [p, v, a] (9,) at `t_s`; at a segment boundary the stored state itself."""
        t = float(t_s)
        seg = self._segments
        if seg is not None and math.isfinite(t) and abs(t - seg.end_s) <= _TIME_TOL_S:
            return seg.end_state()
        if seg is not None and math.isfinite(t):
            k = int(np.searchsorted(seg.t0_s, t - _TIME_TOL_S, side="left"))
            if k < len(seg) and abs(seg.t0_s[k] - t) <= _TIME_TOL_S:
                return seg.x0[k].copy()
        sample = self.sample(t_s)
        return np.concatenate([sample.position_m, sample.velocity_mps, sample.acceleration_mps2])

    def jerk_before(self, t_s: float) -> np.ndarray:
        """The jerk the reference applies just before `t_s` (zero while holding at rest)."""
        seg = self._segments
        if seg is None or t_s > seg.end_s + _TIME_TOL_S:
            self._require_hold()
            return np.zeros(3)
        k = int(np.searchsorted(seg.t0_s, t_s - _TIME_TOL_S, side="left")) - 1
        if k < 0:
            self._check_kept(t_s)
            return np.zeros(3)
        return seg.jerk[k].copy()

    def plan_future(self, t_s: float) -> np.ndarray | None:
        """The jerks of the stages of the plan accepted last from `t_s` (on its stage grid) on: empty once its
        horizon is over; None without such a plan."""
        plan = self._followed
        if plan is None:
            return None
        stage = max(round((t_s - plan.start_s) / float(plan.dt_s[0])), 0)
        return plan.jerk[stage:].copy()

    def segments(self, t_a_s: float, t_b_s: float) -> Segments:
        """The reference on [t_a_s, t_b_s] (from the kept start on) as constant-jerk segments: the stored ones
        unchanged where the span holds them whole, a cut one re-evaluated at the cut, then the hold."""
        seg = self._segments
        if seg is None or t_a_s < seg.start_s - _TIME_TOL_S or t_b_s <= t_a_s:
            raise InputError("t_a_s", t_a_s, f"need {self.start_s!r} <= t_a_s < t_b_s = {t_b_s!r}")
        parts = []
        if t_a_s < seg.end_s - _TIME_TOL_S:
            parts.append(_span(seg, max(t_a_s, seg.start_s), min(t_b_s, seg.end_s)))
        if t_b_s > seg.end_s + _TIME_TOL_S:
            start = seg.end_s if parts else t_a_s
            parts.append(Segments(np.array([start]), np.array([t_b_s - start]), self._hold_state[None, :],
                                  np.zeros((1, 3))))
        return Segments.concatenate(parts)


def _span(seg: Segments, t_a: float, t_b: float) -> Segments:
    """`seg` on [t_a, t_b] (inside it): whole segments unchanged (a bound within _TIME_TOL_S of a boundary is that
    boundary), the segment a bound cuts shortened, its start state re-evaluated at t_a."""
    ends = seg.t0_s + seg.dt_s
    first = int(np.searchsorted(ends, t_a + _TIME_TOL_S, side="right"))
    last = int(np.searchsorted(seg.t0_s, t_b - _TIME_TOL_S, side="left"))
    if last <= first:                   # a span within segments shorter than the tolerance
        return seg.slice(t_a, t_b)
    t0, dt = seg.t0_s[first:last].copy(), seg.dt_s[first:last].copy()
    x0, jerk = seg.x0[first:last].copy(), seg.jerk[first:last]
    if t_a > t0[0] + _TIME_TOL_S:
        x0[0] = dynamics.step(x0[0], jerk[0], t_a - t0[0])
        dt[0], t0[0] = t0[0] + dt[0] - t_a, t_a
    if t_b < t0[-1] + dt[-1] - _TIME_TOL_S:
        dt[-1] = t_b - t0[-1]
    return Segments(t0, dt, x0, jerk)
