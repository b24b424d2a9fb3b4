"""When the map changes under a flight (docs/architecture.md, "Map changes"): is the executing reference still safe
against the new obstacles, and if not, the earliest braking plan certified against them. No Zenoh.

The validator asks at once when a map version arrives. The reference it holds is what the streamer flies: the
accepted plans, then the braking tail of the last one, then rest. If that path, from now to rest, passes the
workspace and obstacle certificates of `hfmpc.common.validate` against the new geometry, nothing changes.
Otherwise the braking starts are tried on the plan's stage grid, from the first one at least BRAKE_LEAD_S ahead
(the plan must reach the streamer before its t0) to the reference's rest: the reference up to the start, then the
braking tail of its state there (`hfmpc.common.braking`). The earliest start whose path is certified is flown. If
none is, the earliest start is flown anyway (it stops soonest) and the result says it is not certified: an
obstacle inside the braking distance is reported, never met silently. A reference already at rest (or coming to
rest before a brake could start) has nothing to brake: its hold position is checked, and one inside the new
obstacles is reported (`safe` False, no brake).

The braking plan is a Trajectory from the reference state at its t0 (x0_source "reference": the streamer checks
its continuity), the tail's two stages split into sub-stages of at most BRAKE_STAGE_S, with a plan id at or above
BRAKE_PLAN_ID_BASE (above every planner id: those are wall-clock ns). Braking tails are deterministic, so the
planner checks a braking plan by making it again (`is_braking_plan`) before it continues from it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hfmpc.common.braking import BrakingTail, braking_tail
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Trajectory, wall_clock_ns
from hfmpc.common.reference import ExecutingReference, at_rest
from hfmpc.common.trajectory import Segments
from hfmpc.common.validate import ValidatorConfig, ValidatorGeometry, path_clearance

BRAKE_PLAN_ID_BASE = 1 << 62
BRAKE_LEAD_S = 0.03
BRAKE_STAGE_S = 0.05
_MATCH_TOL = 1e-9


@dataclass(frozen=True)
class Recheck:
    """The answer: `safe` (the reference needs no change), else the braking plan and whether it is certified."""
    safe: bool
    brake: Trajectory | None
    certified: bool
    margin_m: float         # the certified (or, uncertified, the worst witnessed) clearance of the path flown
    tried: int              # braking starts examined


@dataclass(frozen=True)
class BrakeChoice:
    """`earliest_brake`'s answer, in reference seconds: `safe` (nothing to change), or the braking start `t_s`
    (None: at rest already) with the reference state there, and whether its path is certified."""
    safe: bool
    t_s: float | None
    state: np.ndarray | None
    certified: bool
    margin_m: float
    tried: int


def earliest_brake(reference: ExecutingReference, now_s: float, grid_t0_s: float, dt_s: float,
                   geometry: ValidatorGeometry, config: ValidatorConfig = ValidatorConfig()) -> BrakeChoice:
    """The module docstring's search on `reference` at `now_s`, braking starts on the grid `grid_t0_s + k dt_s`."""
    start_s, rest_s = max(now_s, reference.start_s), reference.rest_s
    if rest_s <= start_s + BRAKE_LEAD_S:        # at rest by the time a brake could start: nothing to brake
        hold = at_rest(reference.hold_position_m)
        margin, violated = path_clearance(Segments(np.array([start_s]), np.array([BRAKE_STAGE_S]), hold[None, :],
                                                   np.zeros((1, 3))), geometry, config)
        return BrakeChoice(not violated, None, None, not violated, margin, 0)
    margin, violated = path_clearance(reference.segments(start_s, rest_s), geometry, config)
    if not violated:
        return BrakeChoice(True, None, None, True, margin, 0)
    first = max(math.ceil((now_s + BRAKE_LEAD_S - grid_t0_s) / dt_s - 1e-9), 0)
    last = max(math.floor((rest_s - grid_t0_s) / dt_s + 1e-9), first)
    worst = -math.inf
    for tried, k in enumerate(range(first, last + 1), 1):
        t_b = grid_t0_s + k * dt_s
        state = reference.state_at(t_b)
        tail = braking_tail(state, config.braking)
        margin, violated = _brake_path_clearance(reference, start_s, t_b, tail, geometry, config)
        if not violated and tail.within_limits:
            return BrakeChoice(False, t_b, state, True, margin, tried)
        if tried == 1:
            worst = margin
    t_b = grid_t0_s + first * dt_s
    return BrakeChoice(False, t_b, reference.state_at(t_b), False, worst, last + 1 - first)


def recheck(reference: ExecutingReference, now_ns: int, geometry: ValidatorGeometry, *, map_version: int,
            config: ValidatorConfig = ValidatorConfig()) -> Recheck:
    """Recheck `reference` (the validator's) against `geometry` at wall time `now_ns` (module docstring)."""
    latest = reference.latest
    if latest is None or reference.rest_s is None:
        return Recheck(True, None, True, math.inf, 0)
    # The reference counts from its first plan's epoch; the latest plan may be of a newer mission (a restarted
    # planner): the grid is the latest plan's, placed on the reference's clock, and the plan is of its mission.
    grid_t0_s = reference.seconds(latest.t0_ns)
    choice = earliest_brake(reference, reference.seconds(now_ns), grid_t0_s, latest.dt_s, geometry, config)
    if choice.t_s is None:
        return Recheck(choice.safe, None, choice.certified, choice.margin_m, 0)
    dt_ns = round(latest.dt_s * 1e9)
    t_b_ns = latest.t0_ns + round((choice.t_s - grid_t0_s) / latest.dt_s) * dt_ns
    state = reference.state_at(reference.seconds(t_b_ns))
    plan = braking_plan(state, braking_tail(state, config.braking), latest.epoch_ns, t_b_ns, latest.method,
                        map_version)
    return Recheck(False, plan, choice.certified, choice.margin_m, choice.tried)


def _brake_path_clearance(reference: ExecutingReference, start_s: float, t_b: float, tail: BrakingTail,
                          geometry: ValidatorGeometry, config: ValidatorConfig) -> tuple[float, bool]:
    parts = [reference.segments(start_s, t_b)] if t_b > start_s + 1e-9 else []
    if not tail.empty:
        parts.append(tail.trajectory(t_b))
    if not parts:
        p = tail.rest_position_m
        parts.append(Segments(np.array([t_b]), np.array([1e-9]), np.concatenate([p, np.zeros(6)])[None, :],
                              np.zeros((1, 3))))
    return path_clearance(Segments.concatenate(parts), geometry, config)


def braking_plan(state: np.ndarray, tail: BrakingTail, epoch_ns: int, t0_ns: int, method: str,
                 map_version: int) -> Trajectory:
    """The braking tail of `state` from wall time `t0_ns` as a Trajectory of the mission `epoch_ns`."""
    if tail.empty:
        dt, jerks = BRAKE_STAGE_S, np.zeros((1, 3))
    else:
        pieces = math.ceil(tail.stage_s / BRAKE_STAGE_S - 1e-9)
        dt, jerks = tail.stage_s / pieces, np.repeat(tail.jerks, pieces, axis=0)
    return Trajectory(stamp_ns=wall_clock_ns(), seq=0, plan_id=BRAKE_PLAN_ID_BASE + (t0_ns - epoch_ns) // 1000,
                      epoch_ns=epoch_ns, t0_ns=t0_ns, dt_s=dt, x0=np.asarray(state, dtype=np.float64),
                      jerk_mps3=jerks, committed_stages=len(jerks), method=method, solve_ms=0.0,
                      x0_source="reference", map_version=map_version)


def is_braking_plan(plan: Trajectory, reference: ExecutingReference, config: ValidatorConfig = ValidatorConfig()
                    ) -> bool:
    """`plan` is the braking plan the validator makes from `reference` at its t0: made again here, equal."""
    if not isinstance(plan, Trajectory):
        raise InputError("plan", type(plan).__name__, "must be a hfmpc.common.messages.Trajectory")
    if plan.plan_id < BRAKE_PLAN_ID_BASE or plan.x0_source != "reference" or reference.epoch_ns != plan.epoch_ns \
            or reference.start_s is None or reference.seconds(plan.t0_ns) < reference.start_s:
        return False
    state = reference.state_at(reference.seconds(plan.t0_ns))
    if np.abs(state - plan.x0).max() > config.continuity_tol:
        return False
    again = braking_plan(plan.x0, braking_tail(plan.x0, config.braking), plan.epoch_ns, plan.t0_ns, plan.method,
                         plan.map_version)
    return again.plan_id == plan.plan_id and again.stages == plan.stages \
        and abs(again.dt_s - plan.dt_s) <= _MATCH_TOL and np.allclose(again.jerk_mps3, plan.jerk_mps3, rtol=0.0,
                                                                       atol=_MATCH_TOL)
