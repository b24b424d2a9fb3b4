"""Episode metrics and the success rule (docs/reference.md), computed on the continuous trajectory to stated tolerances.

- path length ∫|v|dt: |v| is the root of a quartic per segment; segments are cut at the roots of its derivative
  (so a stop, where |v| has a kink, falls on a cut) and integrated by adaptive Gauss–Legendre (~1e-12 relative).
- minimum clearance: min over t of the distance from p(t) to the nearest raw obstacle or workspace face, minus the
  body radius. The workspace part is exact (per-axis extrema of the cubics); the obstacle part is a Lipschitz
  branch and bound (|d(p(t)) - d(p(s))| <= max|v| |t - s|) that stops when the bound gap is below 1e-6 m.
- RMS jerk sqrt((1/T)∫|j|²dt): exact, jerk is piecewise constant.
- success: the first instant at which the vehicle has spent `dwell_s` inside the goal ball with |v| <= 0.3 m/s and
  |a| <= 0.5 m/s² throughout, with body clearance >= 0 from the start up to that instant. The set where the three
  hold is found exactly (roots of polynomials of degree 6, 4 and 2 per segment).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from hfmpc.common import dynamics
from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_signed_distances, checked_boxes, checked_workspace, nearest_box_distance
from hfmpc.common.scene import Scene
from hfmpc.common.trajectory import Segments, polynomial_roots

CLEARANCE_TOL_M = 1e-6
_PATH_REL_TOL = 1e-12
_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)
_CLEARANCE_SAMPLES_PER_SEGMENT = 8
_CHUNK_ELEMENTS = 2_000_000     # bounds the (points × boxes) temporaries of the clearance search
_MAX_LEVELS = 200


@dataclass(frozen=True)
class SuccessRule:
    speed_max_mps: float = 0.3
    accel_max_mps2: float = 0.5
    dwell_s: float = 0.3

    def __post_init__(self) -> None:
        for name in ("speed_max_mps", "accel_max_mps2", "dwell_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
                    or value <= 0.0:
                raise InputError(name, value, "must be a finite number > 0")
            object.__setattr__(self, name, float(value))


def _trajectory(traj: object) -> Segments:
    if not isinstance(traj, Segments):
        raise InputError("traj", type(traj).__name__, "must be a hfmpc.common.trajectory.Segments")
    return traj


def _nonnegative(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or value < 0.0:
        raise InputError(name, value, "must be a finite number >= 0")
    return float(value)


# --- path length --------------------------------------------------------------------------------------------------
def path_length_m(traj: Segments) -> float:
    """Arc length ∫|v(t)|dt of the continuous trajectory."""
    traj = _trajectory(traj)
    q = traj.speed_squared_coefficients()
    kinks = polynomial_roots(q[:, 1:] * np.arange(1.0, 5.0), 0.0, traj.dt_s)       # critical points of |v|²
    cuts = np.sort(np.concatenate([np.zeros((len(traj), 1)), kinks, traj.dt_s[:, None]], axis=1), axis=1)
    lo, hi = cuts[:, :-1], cuts[:, 1:]
    keep = np.isfinite(hi) & (hi > lo)
    seg = np.broadcast_to(np.arange(len(traj))[:, None], lo.shape)[keep]
    vel = np.stack([traj.x0[:, 3:6], traj.x0[:, 6:9], traj.jerk / 2.0], axis=1)      # v(tau) = c0 + c1 tau + c2 tau²
    return _adaptive_speed_integral(vel, seg, lo[keep], hi[keep], traj.duration_s)


def _gauss_legendre_speed(vel: np.ndarray, seg: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    half = 0.5 * (b - a)
    tau = (0.5 * (a + b))[:, None] + half[:, None] * _GL_X                           # (I, nodes)
    c = vel[seg]                                                                      # (I, 3, 3)
    v = c[:, None, 0, :] + tau[..., None] * (c[:, None, 1, :] + tau[..., None] * c[:, None, 2, :])
    return half * (np.linalg.norm(v, axis=-1) @ _GL_W)


def _adaptive_speed_integral(vel: np.ndarray, seg: np.ndarray, a: np.ndarray, b: np.ndarray,
                             duration_s: float) -> float:
    """Sum of ∫|v| over the intervals; each is bisected until one GL rule and its two halves agree to its share
    of the relative error budget (the halves, far more accurate than that test, are kept)."""
    whole = _gauss_legendre_speed(vel, seg, a, b)
    budget_per_s = _PATH_REL_TOL * float(whole.sum()) / duration_s
    parts: list[np.ndarray] = []
    for _ in range(_MAX_LEVELS):
        mid = 0.5 * (a + b)
        left, right = _gauss_legendre_speed(vel, seg, a, mid), _gauss_legendre_speed(vel, seg, mid, b)
        done = (np.abs(whole - (left + right)) <= budget_per_s * (b - a)) | (mid <= a) | (mid >= b)
        parts.append((left + right)[done])
        todo = ~done
        if not todo.any():
            break
        a, b = np.concatenate([a[todo], mid[todo]]), np.concatenate([mid[todo], b[todo]])
        seg = np.concatenate([seg[todo], seg[todo]])
        whole = np.concatenate([left[todo], right[todo]])
    else:
        parts.append(whole)
    return float(math.fsum(np.concatenate(parts)))


# --- RMS jerk -----------------------------------------------------------------------------------------------------
def rms_jerk_mps3(traj: Segments) -> float:
    """sqrt((1/T)∫|j|²dt), exact for piecewise-constant jerk."""
    traj = _trajectory(traj)
    return math.sqrt(math.fsum(np.einsum("ki,ki->k", traj.jerk, traj.jerk) * traj.dt_s) / traj.duration_s)


# --- clearance ----------------------------------------------------------------------------------------------------
def min_clearance_m(traj: Segments, *, obstacles_lo: np.ndarray, obstacles_hi: np.ndarray,
                    workspace_min: np.ndarray, workspace_max: np.ndarray, body_radius_m: float) -> float:
    """min over t of (distance from p(t) to the nearest raw obstacle surface or workspace face) - body radius.

    Distances are signed (negative inside an obstacle or outside the workspace). The returned value is attained by
    the trajectory and exceeds the true minimum by at most CLEARANCE_TOL_M.
    """
    traj = _trajectory(traj)
    lo, hi = checked_boxes("obstacles", obstacles_lo, obstacles_hi)
    ws_min, ws_max = checked_workspace(workspace_min, workspace_max)
    radius = _nonnegative("body_radius_m", body_radius_m)
    ext_lo, ext_hi = traj.position_bounds()
    best = float(min((ext_lo - ws_min).min(), (ws_max - ext_hi).min()))    # exact: min over t commutes with min
    if len(lo):
        best = _min_box_distance(traj, lo, hi, ext_lo, ext_hi, best)
    return best - radius


def _segment_positions(traj: Segments, seg: np.ndarray, tau: np.ndarray) -> np.ndarray:
    return dynamics.step(traj.x0[seg], traj.jerk[seg], tau[:, None])[:, 0:3]


def _min_box_distance(traj: Segments, lo: np.ndarray, hi: np.ndarray, ext_lo: np.ndarray, ext_hi: np.ndarray,
                      upper: float) -> float:
    """min(upper, min over t and boxes of the signed distance to a box), within CLEARANCE_TOL_M, attained."""
    m, n_boxes = len(traj), len(lo)
    chunk = max(1, _CHUNK_ELEMENTS // n_boxes)
    starts = traj.x0[:, 0:3]
    for i in range(0, m, chunk):
        upper = min(upper, float(nearest_box_distance(starts[i:i + chunk], lo, hi).min()))
    # (segment, box) pairs that can come below the current upper bound: the segment's exact bounding box is near.
    seg_list, box_list = [], []
    for i in range(0, m, chunk):
        gap = np.maximum(np.maximum(lo[None] - ext_hi[i:i + chunk, None], ext_lo[i:i + chunk, None] - hi[None]), 0.0)
        near = np.sqrt(np.einsum("kbi,kbi->kb", gap, gap)) <= max(upper, 0.0) + CLEARANCE_TOL_M
        s, b = np.nonzero(near)
        seg_list.append(s + i)
        box_list.append(b)
    seg, box = np.concatenate(seg_list), np.concatenate(box_list)
    if len(seg) == 0:
        return upper
    speed = traj.max_speed_mps()
    grid = np.linspace(0.0, 1.0, _CLEARANCE_SAMPLES_PER_SEGMENT + 1)
    tau = traj.dt_s[seg][:, None] * grid                                                    # (P, S+1)
    pair = np.repeat(np.arange(len(seg)), len(grid))
    f = _pair_distance(_segment_positions(traj, seg[pair], tau.ravel()), lo[box[pair]], hi[box[pair]])
    f = f.reshape(tau.shape)
    upper = min(upper, float(f.min()))
    # intervals between consecutive samples: (pair, tau_a, tau_b, f_a, f_b)
    pid = np.repeat(np.arange(len(seg)), len(grid) - 1)
    ta, tb, fa, fb = tau[:, :-1].ravel(), tau[:, 1:].ravel(), f[:, :-1].ravel(), f[:, 1:].ravel()
    for _ in range(_MAX_LEVELS):
        bound = np.maximum(0.5 * (fa + fb - speed[seg[pid]] * (tb - ta)),        # Lipschitz
                           _hull_bound(traj, seg[pid], ta, tb, lo[box[pid]], hi[box[pid]]))
        open_ = bound < upper - CLEARANCE_TOL_M
        if not open_.any():
            return upper
        pid, ta, tb, fa, fb = pid[open_], ta[open_], tb[open_], fa[open_], fb[open_]
        tm = 0.5 * (ta + tb)
        fm = _pair_distance(_segment_positions(traj, seg[pid], tm), lo[box[pid]], hi[box[pid]])
        upper = min(upper, float(fm.min()))
        pid = np.concatenate([pid, pid])
        ta, tb = np.concatenate([ta, tm]), np.concatenate([tm, tb])
        fa, fb = np.concatenate([fa, fm]), np.concatenate([fm, fb])
    raise InputError("traj", f"max speed {float(speed.max())!r} m/s",
                     "too fast to resolve clearance to 1e-6 m in float64 time")


def _hull_bound(traj: Segments, seg: np.ndarray, ta: np.ndarray, tb: np.ndarray, lo: np.ndarray,
                hi: np.ndarray) -> np.ndarray:
    """Lower bound of the signed distance to box i over interval i, from the bounding box of the piece's Bézier
    control points (it contains the piece). Exact when the piece runs parallel to the box's nearest face or edge,
    where the Lipschitz bound would need a tiny step."""
    state = dynamics.step(traj.x0[seg], traj.jerk[seg], ta[:, None])
    ctrl = dynamics.stage_control_points(state, traj.jerk[seg], (tb - ta)[:, None])[0]    # (I, 4, 3)
    below, above = lo - ctrl.max(axis=1), ctrl.min(axis=1) - hi            # > 0: separated along that axis
    gap = np.maximum(np.maximum(below, above), 0.0)
    outside = np.sqrt(np.einsum("ki,ki->k", gap, gap))
    # overlapping bounding boxes: the signed distance is at least its largest per-axis term, max(lo - p, p - hi)
    return np.where(outside > 0.0, outside, np.maximum(below, above).max(axis=1))


def _pair_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance from points[i] to box i: (P,)."""
    return box_signed_distances(points, lo[:, None, :], hi[:, None, :])[:, 0]


# --- success ------------------------------------------------------------------------------------------------------
def goal_dwell_end_s(traj: Segments, *, goal_center: np.ndarray, goal_radius_m: float,
                     rule: SuccessRule = SuccessRule()) -> float | None:
    """First instant that ends `rule.dwell_s` of continuous stay in the goal ball at low speed and acceleration.

    None when it never happens. Collisions are not considered here (see success_time_s).
    """
    traj = _trajectory(traj)
    try:
        center = np.array(goal_center, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("goal_center", goal_center, "must be numeric with shape (3,)") from None
    if center.shape != (3,) or not np.isfinite(center).all():
        raise InputError("goal_center", goal_center, "must be finite with shape (3,)")
    radius = _nonnegative("goal_radius_m", goal_radius_m)
    if not isinstance(rule, SuccessRule):
        raise InputError("rule", rule, "must be a SuccessRule")
    ext_lo, ext_hi = traj.position_bounds()
    gap = np.maximum(np.maximum(ext_lo - center, center - ext_hi), 0.0)
    near = np.flatnonzero(np.einsum("ki,ki->k", gap, gap) <= radius * radius)
    if len(near) == 0:
        return None
    polys = _dwell_polynomials(traj, near, center, radius, rule)                 # 3 × (K, deg+1), <= 0 is good
    dt = traj.dt_s[near]
    cuts = np.concatenate([np.zeros((len(near), 1)), dt[:, None]]
                          + [polynomial_roots(c, 0.0, dt) for c in polys], axis=1)
    cuts = np.sort(cuts, axis=1)
    a, b = cuts[:, :-1], cuts[:, 1:]
    mid = 0.5 * (a + b)
    good = np.isfinite(b) & (b > a)
    for c in polys:
        good &= np.where(np.isfinite(mid), _polyval(c, np.nan_to_num(mid)), np.inf) <= 0.0
    t0 = traj.t0_s[near][:, None]
    starts, ends = (t0 + a)[good], (t0 + b)[good]                               # sorted: rows by time, cuts sorted
    run_start, run_end = None, None
    for s, e in zip(starts, ends):
        if run_end is not None and s <= run_end + 1e-12 * max(1.0, abs(s)):
            run_end = e
        else:
            run_start, run_end = s, e
        if run_end - run_start >= rule.dwell_s - 1e-12:
            return float(run_start + rule.dwell_s)
    return None


def _dwell_polynomials(traj: Segments, rows: np.ndarray, center: np.ndarray, radius: float,
                       rule: SuccessRule) -> list[np.ndarray]:
    """|p - c|² - R², |v|² - s², |a|² - a² per segment in `rows`, ascending coefficients."""
    pc = traj.position_coefficients()[rows]                                  # (K, 4, 3)
    pc[:, 0, :] -= center
    dist2 = np.zeros((len(rows), 7))
    for i in range(4):
        for j in range(4):
            dist2[:, i + j] += np.einsum("ki,ki->k", pc[:, i], pc[:, j])
    dist2[:, 0] -= radius * radius
    speed2 = traj.speed_squared_coefficients()[rows]
    speed2[:, 0] -= rule.speed_max_mps ** 2
    acc, jerk = traj.x0[rows, 6:9], traj.jerk[rows]
    acc2 = np.stack([np.einsum("ki,ki->k", acc, acc) - rule.accel_max_mps2 ** 2,
                     2.0 * np.einsum("ki,ki->k", acc, jerk), np.einsum("ki,ki->k", jerk, jerk)], axis=1)
    return [dist2, speed2, acc2]


def _polyval(coeffs: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Row k's ascending polynomial at each x[k, :]."""
    y = np.zeros_like(x) + coeffs[:, -1:]
    for i in range(coeffs.shape[1] - 2, -1, -1):
        y = y * x + coeffs[:, i:i + 1]
    return y


def success_time_s(traj: Segments, *, goal_center: np.ndarray, goal_radius_m: float, obstacles_lo: np.ndarray,
                   obstacles_hi: np.ndarray, workspace_min: np.ndarray, workspace_max: np.ndarray,
                   body_radius_m: float, rule: SuccessRule = SuccessRule()) -> float | None:
    """When the episode succeeds (goal dwell completed with clearance >= 0 until then), or None."""
    t_done = goal_dwell_end_s(traj, goal_center=goal_center, goal_radius_m=goal_radius_m, rule=rule)
    if t_done is None:
        return None
    clear = min_clearance_m(traj.truncate(t_done), obstacles_lo=obstacles_lo, obstacles_hi=obstacles_hi,
                            workspace_min=workspace_min, workspace_max=workspace_max, body_radius_m=body_radius_m)
    return t_done if clear >= 0.0 else None


# --- one episode --------------------------------------------------------------------------------------------------
def episode_metrics(traj: Segments, scene: Scene, rule: SuccessRule = SuccessRule()) -> dict[str, object]:
    """The trajectory part of docs/reference.md's `--json`: success, collision, duration_s, path_length_m, min_clearance_m,
    rms_jerk, plus success_time_s (None without success).

    A successful episode ends at its success time, so then every metric covers [start, success time]; otherwise the
    whole trajectory. collision means body clearance < 0 somewhere in the covered span.
    """
    traj = _trajectory(traj)
    if not isinstance(scene, Scene):
        raise InputError("scene", type(scene).__name__, "must be a hfmpc.common.scene.Scene")
    geometry = dict(obstacles_lo=scene.obstacles_lo, obstacles_hi=scene.obstacles_hi,
                    workspace_min=scene.workspace_min, workspace_max=scene.workspace_max,
                    body_radius_m=scene.vehicle.body_radius)
    t_dwell = goal_dwell_end_s(traj, goal_center=scene.goal.center, goal_radius_m=scene.goal.radius, rule=rule)
    covered = traj if t_dwell is None else traj.truncate(t_dwell)
    clearance = min_clearance_m(covered, **geometry)
    success = t_dwell is not None and clearance >= 0.0
    if t_dwell is not None and not success:
        covered = traj
        clearance = min_clearance_m(covered, **geometry)
    return {
        "success": success,
        "success_time_s": t_dwell if success else None,
        "collision": clearance < 0.0,
        "duration_s": covered.duration_s,
        "path_length_m": path_length_m(covered),
        "min_clearance_m": clearance,
        "rms_jerk": rms_jerk_mps3(covered),
    }
