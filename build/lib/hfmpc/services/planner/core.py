"""The direction-field-agnostic planner core (docs/methods.md steps 1–4): one HF-MPC cycle, no Zenoh.

`PlannerCore.plan` takes a direction provider `directions_fn(points (N,3)) -> (N,3)` (unit rows, zero rows where
there is no guidance) — harmonic or Dijkstra, in process or over Zenoh — so HF-MPC and Dijkstra-MPC are this same
code. Obstacles enter the QP as one supporting half-space per stage and nearby inflated obstacle, built about the
nominal rollout: the plane separating the convex hull of the stage's nominal control points from the raw box,
shifted by the inflation radius (so it supports the rounded inflated box).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numba
import numpy as np

from hfmpc.common.dynamics import stage_control_points
from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.scene import Scene
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.qp import (HfMpcQp, QpInputs, goal_distances, speed_targets, terminal_position_weight)

DirectionsFn = Callable[[np.ndarray], np.ndarray]

_UNIT_TOLERANCE = 1e-6            # |‖d‖ − 1| allowed for a provider's direction row (as the wire messages)
_ZERO_DIRECTION_NORM = 1e-12      # at or below: the provider has no guidance there
_TOUCHING_M = 1e-12               # hull–box distances at or below this count as intersecting


# ------------------------------------------------------------------------------------------------------------------
# Step 1: the initial state

@dataclass(frozen=True)
class InitialState:
    state: np.ndarray       # (9,) x0 = [p, v, a]
    source: str             # "reference" or "measured"
    deviation_m: float      # ‖p_measured − p_reference‖


def select_initial_state(reference_state: np.ndarray, measured_state: np.ndarray, threshold_m: float
                         ) -> InitialState:
    """x0 for the next cycle: the reference state (where the committed stages end) unless the measured position
    deviates from it by more than `threshold_m`, then the measured state."""
    reference = _finite_array("reference_state", reference_state, (9,))
    measured = _finite_array("measured_state", measured_state, (9,))
    if not (math.isfinite(threshold_m) and threshold_m > 0.0):
        raise InputError("threshold_m", threshold_m, "must be finite and > 0")
    deviation = float(np.linalg.norm(measured[0:3] - reference[0:3]))
    if deviation > threshold_m:
        return InitialState(state=measured, source="measured", deviation_m=deviation)
    return InitialState(state=reference, source="reference", deviation_m=deviation)


def shifted_jerks(previous_jerks: np.ndarray | None, committed_stages: int, horizon_stages: int) -> np.ndarray:
    """Nominal jerk sequence: the previous one shifted by the committed stages, its last stage repeated; zeros at
    the very start (no previous plan)."""
    if previous_jerks is None:
        return np.zeros((horizon_stages, 3))
    previous = _finite_array("prev_jerks", previous_jerks, (horizon_stages, 3))
    return np.concatenate([previous[committed_stages:], np.repeat(previous[-1:], committed_stages, axis=0)])


def aligned_previous(future: np.ndarray, n: int, commit: int) -> np.ndarray:
    """An (n, 3) sequence whose shift by `commit` (last stage repeated) is `future` padded with its last stage."""
    padded = np.concatenate([future, np.repeat(future[-1:], max(0, n - len(future)), axis=0)])[: n - commit]
    return np.concatenate([np.zeros((commit, 3)), padded])


# ------------------------------------------------------------------------------------------------------------------
# Obstacle half-spaces

@numba.njit(cache=True)
def _affine_min_norm(pts, corral, size, alpha):
    """Weights (summing to 1) of the point of minimum norm in the affine hull of pts[corral[:size]]."""
    base = pts[corral[0]]
    if size == 1:
        alpha[0] = 1.0
        return
    m = size - 1
    gram = np.empty((m, m))
    rhs = np.empty(m)
    trace = 0.0
    for i in range(m):
        di = pts[corral[i + 1]] - base
        rhs[i] = -(di[0] * base[0] + di[1] * base[1] + di[2] * base[2])
        for j in range(m):
            dj = pts[corral[j + 1]] - base
            gram[i, j] = di[0] * dj[0] + di[1] * dj[1] + di[2] * dj[2]
        trace += gram[i, i]
    for i in range(m):
        gram[i, i] += 1e-15 * trace + 1e-300
    beta = np.linalg.solve(gram, rhs)
    alpha[0] = 1.0 - beta.sum()
    alpha[1:size] = beta


@numba.njit(cache=True)
def _min_norm_point(pts, hull_weights):
    """Wolfe's algorithm: the point of conv(pts) nearest the origin; writes the weights of pts into hull_weights.

    Finite in exact arithmetic; in 3-D the corral holds at most 4 affinely independent points.
    """
    m = pts.shape[0]
    scale = 0.0
    best = 0
    best_norm = np.inf
    for i in range(m):
        nn = pts[i, 0] ** 2 + pts[i, 1] ** 2 + pts[i, 2] ** 2
        scale = max(scale, nn)
        if nn < best_norm:
            best_norm = nn
            best = i
    tol = 1e-13 * scale
    corral = np.zeros(4, dtype=np.int64)
    weights = np.zeros(4)
    alpha = np.zeros(4)
    corral[0] = best
    weights[0] = 1.0
    size = 1
    x = pts[best].copy()
    for _major in range(100):
        xx = x[0] * x[0] + x[1] * x[1] + x[2] * x[2]
        if xx <= tol:
            break
        j = 0
        lowest = np.inf
        for i in range(m):
            xp = x[0] * pts[i, 0] + x[1] * pts[i, 1] + x[2] * pts[i, 2]
            if xp < lowest:
                lowest = xp
                j = i
        if xx - lowest <= tol or size == 4:
            break
        in_corral = False
        for i in range(size):
            if corral[i] == j:
                in_corral = True
        if in_corral:
            break
        corral[size] = j
        weights[size] = 0.0
        size += 1
        for _minor in range(8):
            _affine_min_norm(pts, corral, size, alpha)
            if np.all(alpha[:size] > 1e-14):
                weights[:size] = alpha[:size]
                break
            theta = 1.0
            for i in range(size):
                if alpha[i] <= 1e-14 and weights[i] - alpha[i] > 0.0:
                    theta = min(theta, weights[i] / (weights[i] - alpha[i]))
            kept = 0
            for i in range(size):
                w = (1.0 - theta) * weights[i] + theta * alpha[i]
                if w > 1e-14:
                    corral[kept] = corral[i]
                    weights[kept] = w
                    kept += 1
            size = max(kept, 1)
        total = weights[:size].sum()
        x[:] = 0.0
        for i in range(size):
            weights[i] /= total
            x += weights[i] * pts[corral[i]]
    hull_weights[:] = 0.0
    for i in range(size):
        hull_weights[corral[i]] += weights[i]


@numba.njit(cache=True)
def _hull_box_separation(points, lo, hi, distance, normal, hull_point):
    """For each pair m: distance between conv(points[m]) and the box [lo[m], hi[m]], the unit normal of the
    separating plane (from the box toward the hull) and the hull point where it is attained.

    The closest point of the Minkowski difference conv(points) − box (32 points) to the origin gives all three.
    Intersecting pairs get distance 0 and the outward normal of the box face the hull centroid is least deep
    behind (the shallowest way out).
    """
    n_pairs, n_points = points.shape[0], points.shape[1]
    diff = np.empty((8 * n_points, 3))
    weights = np.empty(8 * n_points)
    for m in range(n_pairs):
        for i in range(n_points):
            for c in range(8):
                corner = (lo[m, 0] if c & 1 == 0 else hi[m, 0], lo[m, 1] if c & 2 == 0 else hi[m, 1],
                          lo[m, 2] if c & 4 == 0 else hi[m, 2])
                for a in range(3):
                    diff[8 * i + c, a] = points[m, i, a] - corner[a]
        _min_norm_point(diff, weights)
        x = np.zeros(3)
        hull_point[m, :] = 0.0
        for r in range(8 * n_points):
            x += weights[r] * diff[r]
            hull_point[m, :] += weights[r] * points[m, r // 8]
        d = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
        if d > _TOUCHING_M:
            distance[m] = d
            normal[m, :] = x / d
            continue
        distance[m] = 0.0
        centroid = np.zeros(3)
        for i in range(n_points):
            centroid += points[m, i] / n_points
        shallowest = np.inf
        normal[m, :] = 0.0
        for a in range(3):
            below, above = centroid[a] - lo[m, a], hi[m, a] - centroid[a]
            if below < shallowest:
                shallowest = below
                normal[m, :] = 0.0
                normal[m, a] = -1.0
            if above < shallowest:
                shallowest = above
                normal[m, :] = 0.0
                normal[m, a] = 1.0
        hull_point[m, :] = centroid


def hull_box_separation(points: np.ndarray, lo: np.ndarray, hi: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance between conv(points[m]) (M, P, 3) and boxes [lo[m], hi[m]] (M, 3), the unit normal from the box
    toward the hull of the separating plane, and the hull point attaining it: shapes (M,), (M, 3), (M, 3).

    Every hull point x satisfies normal·x >= support_box(normal) + distance.
    """
    pts = _finite_array("points", points, (None, None, 3))
    lo = _finite_array("lo", lo, (len(pts), 3))
    hi = _finite_array("hi", hi, (len(pts), 3))
    if pts.shape[1] < 1:
        raise InputError("points", pts.shape, "need at least one point per hull")
    if np.any(lo > hi):
        raise InputError("hi", hi, "every box needs lo <= hi")
    distance, normal, hull_point = np.empty(len(pts)), np.empty((len(pts), 3)), np.empty((len(pts), 3))
    _hull_box_separation(np.ascontiguousarray(pts), np.ascontiguousarray(lo), np.ascontiguousarray(hi),
                         distance, normal, hull_point)
    return distance, normal, hull_point


def box_support(normals: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """max over the box of n·x, for each (n, box) row: shape (...)."""
    return np.maximum(normals * lo, normals * hi).sum(axis=-1)


@dataclass(frozen=True)
class StageHalfspaces:
    """Per stage, up to K half-spaces n·x >= b that exclude a nearby inflated obstacle (nearest first)."""
    normals: np.ndarray         # (N, K, 3)
    offsets: np.ndarray         # (N, K)
    active: np.ndarray          # (N, K) bool
    obstacle: np.ndarray        # (N, K) index of the raw box, -1 for unused slots
    distance_m: np.ndarray      # (N, K) nominal stage hull → raw box distance (inf for unused slots)
    unconstrained: int          # obstacles within reach of a stage that found no free slot


def stage_halfspaces(control_points: np.ndarray, lo: np.ndarray, hi: np.ndarray, inflation_m: float,
                     search_radius_m: float, reach_m: float, slots: int) -> StageHalfspaces:
    """Half-spaces for stages with nominal position control points (N, 4, 3) against raw boxes (B, 3).

    Obstacles whose raw box lies within `search_radius_m` of a stage's control-point hull get a slot, nearest
    first; those within `reach_m` (where the stage could touch them) that find no slot are counted.
    """
    cps = _finite_array("control_points", control_points, (None, None, 3))
    lo = _finite_array("lo", lo, (None, 3))
    hi = _finite_array("hi", hi, (len(lo), 3))
    if isinstance(slots, bool) or not isinstance(slots, (int, np.integer)) or slots < 1:
        raise InputError("slots", slots, "must be an integer >= 1")
    n_stages = len(cps)
    normals = np.tile(np.array([1.0, 0.0, 0.0]), (n_stages, slots, 1))
    offsets = np.zeros((n_stages, slots))
    obstacle = np.full((n_stages, slots), -1, dtype=np.int64)
    distance = np.full((n_stages, slots), np.inf)
    if len(lo) == 0:
        return StageHalfspaces(normals, offsets, obstacle >= 0, obstacle, distance, 0)
    centroids = cps.mean(axis=1)
    spread = np.linalg.norm(cps - centroids[:, None], axis=2).max(axis=1)
    # A hull lies within `spread` of its centroid: this prefilter never drops a box within the search radius.
    near = box_distances(centroids, lo, hi) - spread[:, None] <= search_radius_m
    stage_idx, box_idx = np.nonzero(near)
    if len(stage_idx) == 0:
        return StageHalfspaces(normals, offsets, obstacle >= 0, obstacle, distance, 0)
    dist, normal, _ = hull_box_separation(cps[stage_idx], lo[box_idx], hi[box_idx])
    keep = dist <= search_radius_m
    stage_idx, box_idx, dist, normal = stage_idx[keep], box_idx[keep], dist[keep], normal[keep]
    order = np.lexsort((dist, stage_idx))
    stage_idx, box_idx, dist, normal = stage_idx[order], box_idx[order], dist[order], normal[order]
    first_of_stage = np.searchsorted(stage_idx, stage_idx, side="left")
    rank = np.arange(len(stage_idx)) - first_of_stage
    slotted = rank < slots
    s, r = stage_idx[slotted], rank[slotted]
    normals[s, r] = normal[slotted]
    offsets[s, r] = box_support(normal[slotted], lo[box_idx[slotted]], hi[box_idx[slotted]]) + inflation_m
    obstacle[s, r] = box_idx[slotted]
    distance[s, r] = dist[slotted]
    unconstrained = int(np.count_nonzero(~slotted & (dist <= reach_m)))
    return StageHalfspaces(normals, offsets, obstacle >= 0, obstacle, distance, unconstrained)


# ------------------------------------------------------------------------------------------------------------------
# Steps 2–4: one cycle

@dataclass(frozen=True)
class PlanResult:
    status: str                     # "solved" / "solved_inaccurate" (a candidate), else why there is none
    ok: bool                        # a candidate is available
    jerks: np.ndarray | None        # (N, 3) candidate jerks (None without a candidate)
    states: np.ndarray | None       # (N+1, 9) their exact rollout from x0
    x0: np.ndarray                  # (9,)
    iterations: int
    osqp_solve_ms: float            # OSQP's own solve time
    update_solve_ms: float          # wall time of update + solve
    nominal_jerks: np.ndarray       # (N, 3)
    nominal_states: np.ndarray      # (N+1, 9)
    directions: np.ndarray          # (N, 3) at nominal positions 1..N (zero rows: no guidance)
    speeds_mps: np.ndarray          # (N,) s_1..s_N
    terminal_weight: float
    halfspaces: StageHalfspaces
    violations: dict[str, float]    # worst exact-constraint violation per family of the returned jerks


class PlannerCore:
    """HF-MPC for one scene: fixed QP structure, one `plan` per replanning cycle."""

    def __init__(self, config: PlannerConfig, limits: VehicleLimits, scene: Scene):
        if not isinstance(config, PlannerConfig):
            raise InputError("config", type(config).__name__, "must be a PlannerConfig")
        if not isinstance(limits, VehicleLimits):
            raise InputError("limits", type(limits).__name__, "must be a VehicleLimits")
        if not isinstance(scene, Scene):
            raise InputError("scene", type(scene).__name__, "must be a Scene")
        self.config, self.limits, self.scene = config, limits, scene
        self.inflation_m = scene.vehicle.inflation
        self.workspace_lo = np.asarray(scene.workspace_min, dtype=np.float64) + self.inflation_m
        self.workspace_hi = np.asarray(scene.workspace_max, dtype=np.float64) - self.inflation_m
        if np.any(self.workspace_lo >= self.workspace_hi):
            raise InputError("scene.workspace", (scene.workspace_min, scene.workspace_max),
                             f"nothing is left after shrinking by the inflation {self.inflation_m} m")
        self.obstacles_lo = np.asarray(scene.obstacles_lo, dtype=np.float64).reshape(-1, 3)
        self.obstacles_hi = np.asarray(scene.obstacles_hi, dtype=np.float64).reshape(-1, 3)
        # A QP solution moves each control point by at most ρ per axis, so a stage stays within √3 ρ of its
        # nominal hull: obstacles farther than that plus the inflation can never be touched.
        self.reach_m = self.inflation_m + math.sqrt(3.0) * config.trust_region_m
        if config.obstacle_search_radius_m < self.reach_m:
            raise InputError("obstacle_search_radius_m", config.obstacle_search_radius_m,
                             f"must be >= inflation + sqrt(3) * trust_region_m = {self.reach_m:.3f} m")
        self.goal_center = np.asarray(scene.goal.center, dtype=np.float64)
        self.goal_radius_m = float(scene.goal.radius)
        self.qp = HfMpcQp(config, limits)
        # Load the numba kernel now (compiled or from its cache), not in the first cycle near an obstacle.
        hull_box_separation(np.zeros((1, 1, 3)), np.ones((1, 3)), np.full((1, 3), 2.0))

    def plan(self, x0: np.ndarray, prev_jerks: np.ndarray | None, prev_applied_jerk: np.ndarray | None,
             directions_fn: DirectionsFn) -> PlanResult:
        """One cycle from x0: nominal rollout, directions along it, half-spaces, QP.

        prev_jerks: the previous plan's (N, 3) jerks whose first committed stages end at x0 (None: no plan yet);
        prev_applied_jerk: the jerk applied just before x0 (None: zero).
        """
        c = self.config
        n = c.horizon_stages
        x0 = _finite_array("x0", x0, (9,))
        previous_jerk = (np.zeros(3) if prev_applied_jerk is None
                         else _finite_array("prev_applied_jerk", prev_applied_jerk, (3,)))
        nominal_jerks, nominal_states, query_points = self._nominal(x0, prev_jerks)
        positions = nominal_states[1:, 0:3]
        directions = _checked_directions(directions_fn(query_points), n)
        goal_distance = goal_distances(positions, self.goal_center, self.goal_radius_m)
        speeds = speed_targets(goal_distance, c, self.limits.a_max_mps2)
        terminal_weight = terminal_position_weight(float(goal_distance[-1]), c)
        cps = stage_control_points(nominal_states[:-1], nominal_jerks, c.dt_s)[0]
        halfspaces = stage_halfspaces(cps, self.obstacles_lo, self.obstacles_hi, self.inflation_m,
                                      c.obstacle_search_radius_m, self.reach_m, c.obstacle_slots)
        solution = self.qp.solve(QpInputs(
            x0=x0, nominal_jerks=nominal_jerks, directions=directions, speeds_mps=speeds,
            terminal_weight=terminal_weight, goal_position=self.goal_center, previous_jerk=previous_jerk,
            workspace_lo=self.workspace_lo, workspace_hi=self.workspace_hi,
            halfspace_normals=halfspaces.normals, halfspace_offsets=halfspaces.offsets,
            halfspace_active=halfspaces.active))
        return PlanResult(
            status=solution.status, ok=solution.accepted,
            jerks=solution.jerks if solution.accepted else None,
            states=solution.states if solution.accepted else None, x0=x0,
            iterations=solution.iterations, osqp_solve_ms=solution.osqp_solve_ms,
            update_solve_ms=solution.update_solve_ms, nominal_jerks=nominal_jerks, nominal_states=nominal_states,
            directions=directions, speeds_mps=speeds, terminal_weight=terminal_weight, halfspaces=halfspaces,
            violations=solution.violations)

    def _nominal(self, x0: np.ndarray, prev_jerks: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(nominal jerks, nominal states, query points) of a cycle from x0."""
        c = self.config
        nominal_jerks = shifted_jerks(prev_jerks, c.committed_stages, c.horizon_stages)
        nominal_states = self.qp.nominal(x0, nominal_jerks)
        # A nominal that leaves the workspace (a stale plan from a measured replan, say) is queried at its
        # projection onto the workspace box: there the field gives no guidance (boundary), and the QP's workspace
        # and trust-region rows do the rest. Querying outside the field's grid would be an error.
        query_points = np.clip(nominal_states[1:, 0:3], self.scene.workspace_min, self.scene.workspace_max)
        return nominal_jerks, nominal_states, query_points


def _checked_directions(raw: object, n_stages: int) -> np.ndarray:
    """The provider's answer as (N, 3): unit rows renormalised exactly, near-zero rows set to zero."""
    directions = _finite_array("directions", raw, (n_stages, 3))
    norms = np.linalg.norm(directions, axis=1)
    zero = norms <= _ZERO_DIRECTION_NORM
    unit = np.abs(norms - 1.0) <= _UNIT_TOLERANCE
    if np.any(~zero & ~unit):
        row = int(np.flatnonzero(~zero & ~unit)[0])
        raise InputError(f"directions[{row}]", directions[row], "must be a unit vector or zero")
    out = np.zeros_like(directions)
    out[unit] = directions[unit] / norms[unit, None]
    return out


def _finite_array(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(name, value, "must be a numeric array") from None
    if array.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, array.shape)):
        raise InputError(name, array.shape, f"expected shape {tuple('any' if s is None else s for s in shape)}")
    if not np.all(np.isfinite(array)):
        raise InputError(name, value, "must be finite")
    return array
