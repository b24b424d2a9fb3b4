"""The executing reference (docs/architecture.md), as the planner and the validator rebuild it from accepted plans: each
accepted plan from its t0 until the next accepted plan starts; past its horizon the braking tail of its end state
(`hfmpc.common.braking`, default limits: what the streamer's buffer flies), then the tail's end position at rest (the
hover the streamer falls back to); exact at stage boundaries (the rolled-out state itself, so that a plan starting there
continues its predecessor bit for bit). Times are wall clock ns.

`plan_state_at` is that reference for one plan, `ReferenceHistory` for the sequence of plans accepted so far.
"""
from __future__ import annotations

import functools
import math
import numbers

import numpy as np

from hfmpc.common import dynamics
from hfmpc.common.braking import BrakingTail, braking_tail
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Trajectory
from hfmpc.common.trajectory import Segments

_BOUNDARY_TOL_S = 1e-9             # a time this close to a stage boundary is that boundary


def at_rest(position_m: np.ndarray) -> np.ndarray:
    """The state [p, v, a] (9,) of holding `position_m` still."""
    return np.concatenate([position_m, np.zeros(6)])


@functools.lru_cache(maxsize=64)
def _tail_of(end_state_bytes: bytes) -> BrakingTail:
    """The braking tail of a plan's end state, computed once per plan (states are looked up every cycle)."""
    return braking_tail(np.frombuffer(end_state_bytes, dtype=np.float64))


def plan_tail(plan: Trajectory) -> BrakingTail:
    """The braking tail the streamer flies after `plan`'s horizon."""
    return _tail_of(dynamics.rollout(plan.x0, plan.jerk_mps3, plan.dt_s)[-1].tobytes())


def plan_state_at(plan: Trajectory, t_ns: int) -> np.ndarray:
    """State [p, v, a] (9,) of the reference an accepted `plan` defines at wall time `t_ns` (not before its t0).

    Exact at stage boundaries (the rolled-out state itself, as the planner's next x0); past the horizon the braking
    tail of the end state, then its end position at rest, which is what the streamer flies once a plan runs out.
    """
    if not isinstance(plan, Trajectory):
        raise InputError("plan", type(plan).__name__, "must be a hfmpc.common.messages.Trajectory")
    if isinstance(t_ns, bool) or not isinstance(t_ns, (int, np.integer)):
        raise InputError("t_ns", t_ns, "must be an integer (wall clock ns)")
    tau = (int(t_ns) - plan.t0_ns) * 1e-9
    if tau < -_BOUNDARY_TOL_S:
        raise InputError("t_ns", int(t_ns), f"before the plan's start t0_ns={plan.t0_ns}")
    dt, n = plan.dt_s, plan.stages
    boundary = round(tau / dt)
    if boundary <= n and abs(tau - boundary * dt) <= _BOUNDARY_TOL_S:
        return dynamics.rollout(plan.x0, plan.jerk_mps3[:boundary], dt)[-1]
    if tau > n * dt:
        return _tail_state(plan_tail(plan), tau - n * dt)
    k = min(int(math.floor(tau / dt)), n - 1)
    return dynamics.step(dynamics.rollout(plan.x0, plan.jerk_mps3[:k], dt)[-1], plan.jerk_mps3[k], tau - k * dt)


def _tail_state(tail: BrakingTail, tau: float) -> np.ndarray:
    """The tail's state `tau` seconds after its start; at rest at its end position once it is over."""
    if tau >= tail.duration_s:
        return at_rest(tail.rest_position_m)
    k = min(int(math.floor(tau / tail.stage_s)), len(tail.jerks) - 1)
    return dynamics.step(tail.states[k], tail.jerks[k], tau - k * tail.stage_s)


def _tail_jerk(tail: BrakingTail, tau: float) -> np.ndarray:
    if tau >= tail.duration_s:
        return np.zeros(3)
    return tail.jerks[min(int(math.floor(tau / tail.stage_s)), len(tail.jerks) - 1)].copy()


class ReferenceHistory:
    """The reference the streamer flies, from the plans accepted so far: each plan from its t0 until the next
    accepted plan starts; its end position at rest once its horizon is over; before the first plan, that plan's
    start at rest (the streamer holds the start). Plans whose successor started more than `keep_s` before the
    newest start are dropped."""

    def __init__(self, keep_s: float):
        if isinstance(keep_s, bool) or not isinstance(keep_s, numbers.Real) or not math.isfinite(keep_s) \
                or keep_s <= 0.0:
            raise InputError("keep_s", keep_s, "must be a finite number > 0")
        self._keep_ns = round(keep_s * 1e9)
        self._plans: list[Trajectory] = []
        self._dropped = False

    @property
    def latest(self) -> Trajectory | None:
        return self._plans[-1] if self._plans else None

    @property
    def start_ns(self) -> int | None:
        """Where the kept reference begins (None before any plan)."""
        return self._plans[0].t0_ns if self._plans else None

    def accept(self, plan: Trajectory) -> None:
        """`plan` replaces the reference from its t0 on (plans arrive in start order)."""
        if not isinstance(plan, Trajectory):
            raise InputError("plan", type(plan).__name__, "must be a hfmpc.common.messages.Trajectory")
        if self._plans and plan.t0_ns < self._plans[-1].t0_ns:
            raise InputError("plan.t0_ns", plan.t0_ns,
                             f"before the start of the plan accepted last ({self._plans[-1].t0_ns})")
        if self._plans and plan.t0_ns == self._plans[-1].t0_ns:
            self._plans.pop()
        self._plans.append(plan)
        while len(self._plans) >= 2 and self._plans[1].t0_ns <= plan.t0_ns - self._keep_ns:
            self._plans.pop(0)
            self._dropped = True

    def _active(self, t_ns: int) -> Trajectory:
        """The plan the reference follows at t_ns (t_ns at or after the first kept start)."""
        active = self._plans[0]
        for plan in self._plans[1:]:
            if plan.t0_ns > t_ns:
                break
            active = plan
        return active

    def _check_covered(self, t_ns: int) -> None:
        if not self._plans:
            raise InputError("t_ns", t_ns, "no plan has been accepted yet")
        if self._dropped and t_ns < self._plans[0].t0_ns:
            raise InputError("t_ns", t_ns, f"older than the kept reference, which starts at {self._plans[0].t0_ns}")

    def state_at(self, t_ns: int) -> np.ndarray:
        """Reference state [p, v, a] (9,) at wall time t_ns."""
        self._check_covered(t_ns)
        if t_ns < self._plans[0].t0_ns:
            return at_rest(self._plans[0].x0[0:3])
        return plan_state_at(self._active(t_ns), t_ns)

    def jerk_before(self, t_ns: int) -> np.ndarray:
        """The jerk the reference applies just before t_ns (zero while holding at rest)."""
        self._check_covered(t_ns)
        t_ns -= 1
        if t_ns < self._plans[0].t0_ns:
            return np.zeros(3)
        plan = self._active(t_ns)
        tau = (t_ns - plan.t0_ns) * 1e-9
        k = int(math.floor(tau / plan.dt_s))
        return plan.jerk_mps3[k].copy() if k < plan.stages else _tail_jerk(plan_tail(plan), tau - plan.stages * plan.dt_s)

    def segments(self, t_a_ns: int, t_b_ns: int, epoch_ns: int) -> Segments:
        """The reference on [t_a_ns, t_b_ns] (inside the kept span) as constant-jerk segments, in seconds since
        `epoch_ns`."""
        self._check_covered(t_a_ns)
        if t_a_ns < self._plans[0].t0_ns or t_b_ns <= t_a_ns:
            raise InputError("t_a_ns", t_a_ns, f"need {self._plans[0].t0_ns} <= t_a_ns < t_b_ns = {t_b_ns}")
        seconds = lambda t_ns: (t_ns - epoch_ns) * 1e-9  # noqa: E731
        parts = []
        for i, plan in enumerate(self._plans):
            span_end = self._plans[i + 1].t0_ns if i + 1 < len(self._plans) else t_b_ns
            lo, hi = max(plan.t0_ns, t_a_ns), min(span_end, t_b_ns)
            if hi <= lo:
                continue
            piece = Segments.from_plan(plan.x0, seconds(plan.t0_ns), plan.dt_s, plan.jerk_mps3)
            horizon_end_ns = plan.t0_ns + round(plan.stages * plan.dt_s * 1e9)
            if hi > horizon_end_ns:
                tail = plan_tail(plan)
                fallback = [piece] if tail.empty else [piece, tail.trajectory(piece.end_s)]
                if seconds(hi) > fallback[-1].end_s:
                    fallback.append(Segments(np.array([fallback[-1].end_s]),
                                             np.array([seconds(hi) - fallback[-1].end_s]),
                                             at_rest(tail.rest_position_m)[None, :], np.zeros((1, 3))))
                piece = Segments.concatenate(fallback)
            parts.append(piece.slice(seconds(lo), seconds(hi)))
        return Segments.concatenate(parts)
