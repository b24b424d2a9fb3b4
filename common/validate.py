"""Continuous-time validation of planner candidates (docs/methods.md). Library only: no Zenoh.

Every check is a certificate over the whole horizon, so a pass implies the constraint holds for all t:
- well_formed:  shapes x0 (9,), t0 and dt scalars, jerks (1 <= N <= max_stages, 3); all finite;
                dt in [min_dt_s, max_dt_s].
- continuity:   |x0 - reference state at t0| (max over the 9 entries) <= continuity_tol.
- stale:        now_s - t0_s <= staleness_limit_s.
- future:       t0_s - now_s <= max_lead_s (two planner periods: a plan for the far future is no plan to fly).
- jerk:         max |j_k| <= j_max (constant per stage).
- acceleration: max |a| <= a_max; a is linear per stage and |.| convex, so the stage ends are exact.
- speed:        max |v| <= v_max; |v|² is a quartic per stage, maximised exactly (roots of its cubic derivative).
- workspace:    the cubic p(t) stays in the workspace shrunk by the inflation r, from its exact per-axis extrema.
- obstacles:    p(t) never enters a rounded inflated box {dist(p, raw box) <= r}. Per stage and nearby box: pick the
                nearest of three samples; closer than r is a witnessed violation; otherwise the half-space through
                the box's closest point, pushed out by r, contains the rounded box, and if all four Bézier control
                points of the (sub)stage lie beyond it the curve does too (convex hull). Else bisect the stage;
                a part still uncertified after the depth or piece budget (config) is a failure.
- braking_tail: (config.braking_tail, default on) the fallback the streamer flies if no later plan arrives: the
                braking tail of the candidate's end state (`hfmpc.common.reference.tail_after`, under
                config.limits) stays in the inflated workspace and clear of the inflated obstacles (the same two
                certificates), and it exists within the limits (an end state outside the brakable set fails).
The limit checks allow a relative tolerance, the geometric ones an absolute one (config).

ValidationResult.worst holds, per evaluated check, the worst value: well_formed = number of problems; continuity = max
state mismatch; stale = now_s - t0_s (s); future = t0_s - now_s (s); jerk/acceleration/speed = the maximum norm; workspace = min margin to the
inflated workspace (m, negative outside); obstacles = min of (distance to a raw box - r) in m: a certified lower
bound when the check passes, the most negative witnessed value when it fails (absent when the scene has no boxes);
braking_tail = the smaller of the tail's workspace and obstacle values, in the same sense (for an end state at rest,
the empty tail: the end position's).
ValidationResult.worst also says, with the braking tail, where a landing could start: `landing_column` is the clearance (m,
>= 0: certified) of the descent column below the tail's rest position (hfmpc.common.landing). It is no
check: a plan above a low box is a good plan, and its landing needs a leg first.
"""
from __future__ import annotations

import math
import numbers
import time
from dataclasses import dataclass, field

import numba
import numpy as np

from hfmpc.common.braking import BrakingConfig, BrakingTail
from hfmpc.common.config_fields import store_finite_nonnegative
from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances, checked_boxes, checked_workspace, column_distances
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.reference import tail_after
from hfmpc.common.scene import Scene
from hfmpc.common.trajectory import Segments

LANDING_COLUMN = "landing_column"       # ValidationResult.worst: no check, the landing certificate (module docstring)
CHECKS = ("well_formed", "continuity", "stale", "future", "jerk", "acceleration", "speed", "workspace", "obstacles",
          "braking_tail")


@dataclass(frozen=True)
class ValidatorConfig:
    limits: VehicleLimits = field(default_factory=VehicleLimits)
    limit_rel_tol: float = 1e-6             # a norm may exceed its limit by this fraction
    geometry_tol_m: float = 1e-6            # the curve may reach this far into the inflated geometry
    continuity_tol: float = 1e-6            # max |x0 - reference| per state entry (m, m/s, m/s²)
    staleness_limit_s: float = 0.05         # a candidate whose t0 lies further in the past is stale
    max_lead_s: float = 0.2                 # and one whose t0 lies further in the future is refused
    min_dt_s: float = 1e-3                  # stage lengths outside [min_dt_s, max_dt_s] are not well formed
    max_dt_s: float = 1.0
    max_stages: int = 64
    max_subdivision_depth: int = 40         # obstacle certificate: a stage is halved at most this often
    max_obstacle_pieces: int = 100_000      # and at most this many (sub)stage-box pairs are examined per candidate
    braking_tail: bool = True               # certify the fallback braking tail of every candidate's end state
    braking_grid_step_s: float = BrakingConfig().grid_step_s    # the tail's stage-length grid: keep it the
    braking_max_stage_s: float = BrakingConfig().max_stage_s    # streamer's (BufferConfig.braking), or they differ
    floor_z_m: float = 0.0                  # where a landing's descent column ends

    def __post_init__(self) -> None:
        if not isinstance(self.limits, VehicleLimits):
            raise InputError("limits", self.limits, "must be a VehicleLimits")
        if not isinstance(self.braking_tail, bool):
            raise InputError("braking_tail", self.braking_tail, "must be True or False")
        self.braking            # the tail's grid values are checked there
        if isinstance(self.floor_z_m, bool) or not isinstance(self.floor_z_m, numbers.Real) \
                or not math.isfinite(self.floor_z_m):
            raise InputError("floor_z_m", self.floor_z_m, "must be a finite number")
        store_finite_nonnegative(self, ("limit_rel_tol", "geometry_tol_m", "continuity_tol", "staleness_limit_s",
                                        "max_lead_s", "min_dt_s", "max_dt_s"))
        if not 0.0 < self.min_dt_s <= self.max_dt_s:
            raise InputError("min_dt_s", self.min_dt_s, f"must lie in (0, max_dt_s = {self.max_dt_s}]")
        for name, hi in (("max_subdivision_depth", 60), ("max_obstacle_pieces", 10 ** 9), ("max_stages", 10 ** 4)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 0 <= value <= hi:
                raise InputError(name, value, f"must be an integer in [0, {hi}]")

    @property
    def braking(self) -> BrakingConfig:
        """The braking tail's configuration: the candidate's limits, the tail's grid."""
        try:
            return BrakingConfig(limits=self.limits, grid_step_s=self.braking_grid_step_s,
                                 max_stage_s=self.braking_max_stage_s)
        except InputError as exc:
            raise InputError(f"braking_{exc.field}", exc.value, exc.reason) from None


@dataclass(frozen=True, eq=False)
class ValidatorGeometry:
    """The scene as the validator needs it, checked once: raw boxes, workspace and inflation r."""
    workspace_min: np.ndarray       # (3,)
    workspace_max: np.ndarray       # (3,)
    obstacles_lo: np.ndarray        # (B, 3) raw boxes
    obstacles_hi: np.ndarray        # (B, 3)
    inflation_m: float              # r = body_radius + safety_margin

    def __post_init__(self) -> None:
        ws_min, ws_max = checked_workspace(self.workspace_min, self.workspace_max)
        lo, hi = checked_boxes("obstacles", self.obstacles_lo, self.obstacles_hi)
        r = self.inflation_m
        if isinstance(r, bool) or not isinstance(r, numbers.Real) or not math.isfinite(r) or r < 0.0:
            raise InputError("inflation_m", r, "must be a finite number >= 0")
        if (ws_max - ws_min <= 2.0 * r).any():
            raise InputError("inflation_m", r, f"leaves no inflated workspace inside [{ws_min}, {ws_max}]")
        for name, arr in (("workspace_min", ws_min), ("workspace_max", ws_max), ("obstacles_lo", lo),
                          ("obstacles_hi", hi)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "inflation_m", float(r))

    @classmethod
    def from_scene(cls, scene: Scene) -> ValidatorGeometry:
        return cls(scene.workspace_min, scene.workspace_max, scene.obstacles_lo, scene.obstacles_hi,
                   scene.vehicle.inflation)


@dataclass(frozen=True)
class ValidationResult:
    accepted: bool
    failed: tuple[str, ...]         # names from CHECKS, in that order
    worst: dict[str, float]         # worst value per evaluated check (module docstring)
    seconds: float                  # wall time spent validating


def validate(candidate: tuple, geometry: ValidatorGeometry, *, reference_state_at_t0: np.ndarray | None,
             now_s: float, config: ValidatorConfig = ValidatorConfig()) -> ValidationResult:
    """Check a candidate (x0 (9,), t0_s, dt_s, jerks (N, 3)) over its whole horizon.

    reference_state_at_t0 is the executing reference's state at the candidate's t0, or None when there is none to
    continue (the first plan, or a declared replan from a measured state): then continuity is not checked.
    A malformed candidate is a rejection (well_formed); malformed geometry, reference, now_s or config raise.
    """
    start = time.perf_counter()
    if not isinstance(geometry, ValidatorGeometry):
        raise InputError("geometry", type(geometry).__name__, "must be a ValidatorGeometry")
    if not isinstance(config, ValidatorConfig):
        raise InputError("config", type(config).__name__, "must be a ValidatorConfig")
    now = _finite_scalar("now_s", now_s)
    reference = None if reference_state_at_t0 is None else _reference_state(reference_state_at_t0)

    problems, parsed = _parse_candidate(candidate, config)
    if parsed is None:
        return ValidationResult(False, ("well_formed",), {"well_formed": float(problems)}, time.perf_counter() - start)
    x0, t0, dt, jerks = parsed
    traj = Segments.from_plan(x0, t0, dt, jerks)
    limits, rel = config.limits, 1.0 + config.limit_rel_tol
    worst: dict[str, float] = {"well_formed": 0.0}
    failed: list[str] = []

    def record(name: str, value: float, ok: bool) -> None:
        worst[name] = float(value)
        if not ok:
            failed.append(name)

    if reference is not None:
        jump = float(np.abs(x0 - reference).max())
        record("continuity", jump, jump <= config.continuity_tol)
    age = now - t0
    record("stale", age, age <= config.staleness_limit_s)
    record("future", -age, -age <= config.max_lead_s)
    j_max = float(traj.jerk_norm_mps3().max())
    record("jerk", j_max, j_max <= limits.j_max_mps3 * rel)
    a_max = float(traj.max_acceleration_mps2().max())
    record("acceleration", a_max, a_max <= limits.a_max_mps2 * rel)
    v_max = float(traj.max_speed_mps().max())
    record("speed", v_max, v_max <= limits.v_max_mps * rel)

    tol = config.geometry_tol_m
    ext_lo, ext_hi = traj.position_bounds()
    ws_margin = _workspace_margin(ext_lo, ext_hi, geometry)
    record("workspace", ws_margin, ws_margin >= -tol)
    if len(geometry.obstacles_lo):
        margin, violated = _obstacle_check(traj, ext_lo, ext_hi, geometry, tol, config.max_subdivision_depth,
                                           config.max_obstacle_pieces)
        record("obstacles", margin, not violated)
    if config.braking_tail:
        tail = tail_after(traj, config.braking)      # the tail the executing reference flies after this plan
        margin, violated = _tail_geometry(tail, traj.end_s, geometry, config)
        record("braking_tail", margin, tail.within_limits and not violated)
        worst[LANDING_COLUMN] = float(landing_column_clearance(tail.rest_position_m, geometry, config.floor_z_m))
    return ValidationResult(not failed, tuple(failed), worst, time.perf_counter() - start)


def _workspace_margin(ext_lo: np.ndarray, ext_hi: np.ndarray, geometry: ValidatorGeometry) -> float:
    """Min margin of per-segment extents (M, 3) to the inflated workspace (negative outside)."""
    r = geometry.inflation_m
    return float(min((ext_lo - (geometry.workspace_min + r)).min(), ((geometry.workspace_max - r) - ext_hi).min()))


def _tail_geometry(tail: BrakingTail, t0_s: float, geometry: ValidatorGeometry, config: ValidatorConfig
                   ) -> tuple[float, bool]:
    """(worst margin, violated?) of the braking tail against the inflated workspace and obstacles."""
    r, tol = geometry.inflation_m, config.geometry_tol_m
    if tail.empty:
        p = tail.rest_position_m
        margin = _workspace_margin(p[None, :], p[None, :], geometry)
        violated = margin < -tol
        if len(geometry.obstacles_lo):
            clear = float(box_distances(p, geometry.obstacles_lo, geometry.obstacles_hi).min()) - r
            margin, violated = min(margin, clear), violated or clear < -tol
        return margin, violated
    return path_clearance(tail.trajectory(t0_s), geometry, config)


def path_clearance(traj: Segments, geometry: ValidatorGeometry, config: ValidatorConfig = ValidatorConfig()
                   ) -> tuple[float, bool]:
    """(worst margin, violated?) of a path against the inflated workspace and obstacles: the workspace and obstacle
    certificates of `validate`, for any constant-jerk segments (a braking tail, a stretch of the reference)."""
    tol = config.geometry_tol_m
    ext_lo, ext_hi = traj.position_bounds()
    margin = _workspace_margin(ext_lo, ext_hi, geometry)
    violated = margin < -tol
    if len(geometry.obstacles_lo):
        clear, hit = _obstacle_check(traj, ext_lo, ext_hi, geometry, tol, config.max_subdivision_depth,
                                     config.max_obstacle_pieces)
        margin, violated = min(margin, clear), violated or hit
    return margin, violated


def landing_column_clearance(points: np.ndarray, geometry: ValidatorGeometry, floor_z_m: float) -> np.ndarray:
    """Clearance (m; >= 0 certified) of the descent columns below points (..., 3): the smallest distance of the
    column to a raw box minus r, and of the points' horizontal margins to the inflated workspace walls
    (`hfmpc.common.geometry.column_distances`; hfmpc.common.landing)."""
    r = geometry.inflation_m
    walls = np.minimum(points[..., :2] - (geometry.workspace_min[:2] + r),
                       (geometry.workspace_max[:2] - r) - points[..., :2]).min(axis=-1)
    if not len(geometry.obstacles_lo):
        return walls
    distance = column_distances(points, floor_z_m, geometry.obstacles_lo, geometry.obstacles_hi)
    return np.minimum(walls, distance.min(axis=-1) - r)


def _finite_scalar(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise InputError(name, value, "must be a finite number")
    return float(value)


def _reference_state(value: object) -> np.ndarray:
    try:
        ref = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("reference_state_at_t0", value, "must be numeric with shape (9,)") from None
    if ref.shape != (9,) or not np.isfinite(ref).all():
        raise InputError("reference_state_at_t0", value, "must be finite with shape (9,)")
    return ref


def _parse_candidate(candidate: object, config: ValidatorConfig
                     ) -> tuple[int, tuple[np.ndarray, float, float, np.ndarray] | None]:
    """(number of problems, parsed candidate or None)."""
    try:
        x0, t0, dt, jerks = candidate
        x0 = np.asarray(x0, dtype=np.float64)
        t0 = np.asarray(t0, dtype=np.float64)
        dt = np.asarray(dt, dtype=np.float64)
        jerks = np.asarray(jerks, dtype=np.float64)
    except (TypeError, ValueError):
        return 1, None
    problems = int(x0.shape != (9,)) + int(t0.shape != ()) + int(dt.shape != ())
    problems += int(jerks.ndim != 2 or jerks.shape[1:] != (3,) or not 1 <= len(jerks) <= config.max_stages)
    if problems:
        return problems, None
    problems = int((~np.isfinite(x0)).sum() + (~np.isfinite(jerks)).sum()) + int(not np.isfinite(t0))
    problems += int(not (np.isfinite(dt) and config.min_dt_s <= dt <= config.max_dt_s))
    if problems:
        return problems, None
    return 0, (x0, float(t0), float(dt), jerks)


def _obstacle_check(traj: Segments, ext_lo: np.ndarray, ext_hi: np.ndarray, geometry: ValidatorGeometry,
                    tol: float, max_depth: int, max_pieces: int) -> tuple[float, bool]:
    """(worst margin, violated?) against the rounded inflated boxes; boxes far from the horizon only bound it."""
    lo, hi, r = geometry.obstacles_lo, geometry.obstacles_hi, geometry.inflation_m
    gap = np.maximum(np.maximum(lo - ext_hi.max(axis=0), ext_lo.min(axis=0) - hi), 0.0)
    far_margin = np.sqrt(np.einsum("bi,bi->b", gap, gap)) - r
    near = far_margin <= tol
    margin = float(far_margin[~near].min()) if (~near).any() else math.inf
    if not near.any():
        return margin, False
    near_margin, violated = _stage_box_margins(traj.x0, traj.jerk, traj.dt_s, ext_lo, ext_hi, lo[near], hi[near],
                                               r, tol, max_depth, max_pieces)
    return min(margin, near_margin), violated


@numba.njit(cache=True)
def _position(x0, jerk, tau, out):
    for i in range(3):
        out[i] = x0[i] + tau * (x0[3 + i] + tau * (0.5 * x0[6 + i] + tau * jerk[i] / 6.0))


@numba.njit(cache=True)
def _box_gap(x, lo, hi, q):
    """Distance from x to the box [lo, hi]; q receives the box's closest point."""
    d2 = 0.0
    for i in range(3):
        q[i] = min(max(x[i], lo[i]), hi[i])
        d2 += (x[i] - q[i]) ** 2
    return math.sqrt(d2)


@numba.njit(cache=True)
def _stage_box_margins(x0, jerk, dt, ext_lo, ext_hi, lo, hi, radius, tol, max_depth, max_pieces):
    """min over stages and boxes of (certified lower bound | witnessed value) of dist(p(t), box) - radius.

    Returns (that value, violated). Running out of depth or pieces is a violation: that part is not certified.
    """
    worst = np.inf
    violated = False
    pieces = 0
    cap = max_depth + 2
    stack_a = np.empty(cap)
    stack_b = np.empty(cap)
    stack_depth = np.empty(cap, dtype=np.int64)
    samples = np.empty((3, 3))
    ctrl = np.empty((4, 3))
    q = np.empty(3)
    best_q = np.empty(3)
    normal = np.empty(3)
    for k in range(x0.shape[0]):
        for b in range(lo.shape[0]):
            g2 = 0.0
            for i in range(3):
                g = max(lo[b, i] - ext_hi[k, i], ext_lo[k, i] - hi[b, i], 0.0)
                g2 += g * g
            g = math.sqrt(g2) - radius
            if g > tol:                       # the stage's exact extent is clear of this rounded box
                worst = min(worst, g)
                continue
            top = 1
            stack_a[0] = 0.0
            stack_b[0] = dt[k]
            stack_depth[0] = 0
            while top > 0:
                top -= 1
                ta, tb, depth = stack_a[top], stack_b[top], stack_depth[top]
                h = tb - ta
                _position(x0[k], jerk[k], ta, samples[0])
                _position(x0[k], jerk[k], 0.5 * (ta + tb), samples[1])
                _position(x0[k], jerk[k], tb, samples[2])
                best_d = np.inf
                best = 0
                for s in range(3):
                    d = _box_gap(samples[s], lo[b], hi[b], q)
                    if d < best_d:
                        best_d = d
                        best = s
                        best_q[:] = q
                if best_d == 0.0 or best_d - radius < -tol:
                    violated = True
                    worst = min(worst, best_d - radius)
                    continue
                # Bézier control points of p on [ta, tb] from the Taylor expansion at ta
                for i in range(3):
                    v = x0[k, 3 + i] + ta * (x0[k, 6 + i] + 0.5 * ta * jerk[k, i])
                    a = x0[k, 6 + i] + ta * jerk[k, i]
                    ctrl[0, i] = samples[0, i]
                    ctrl[1, i] = samples[0, i] + v * h / 3.0
                    ctrl[2, i] = samples[0, i] + 2.0 * v * h / 3.0 + a * h * h / 6.0
                    ctrl[3, i] = samples[2, i]
                offset = radius
                for i in range(3):
                    normal[i] = (samples[best, i] - best_q[i]) / best_d
                    offset += normal[i] * best_q[i]
                lowest = np.inf
                for c in range(4):
                    proj = 0.0
                    for i in range(3):
                        proj += normal[i] * ctrl[c, i]
                    lowest = min(lowest, proj - offset)
                if lowest >= -tol:
                    worst = min(worst, lowest)
                elif depth >= max_depth or pieces >= max_pieces:
                    violated = True                 # not certified within the subdivision budget
                    worst = min(worst, lowest)
                else:
                    pieces += 2
                    mid = 0.5 * (ta + tb)
                    stack_a[top], stack_b[top], stack_depth[top] = mid, tb, depth + 1
                    stack_a[top + 1], stack_b[top + 1], stack_depth[top + 1] = ta, mid, depth + 1
                    top += 2
    return worst, violated
