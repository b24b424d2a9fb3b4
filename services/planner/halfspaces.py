"""Obstacle half-spaces of the planner's QP (docs/methods.md, step 4): per stage, the plane separating the convex
hull of the stage's nominal control points from a nearby raw box, shifted by the inflation radius so that it supports
the rounded inflated box. Distances and normals come from Wolfe's minimum-norm-point algorithm (numba).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances
from hfmpc.services.planner.arrays import finite_array

_TOUCHING_M = 1e-12               # hull–box distances at or below this count as intersecting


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
    pts = finite_array("points", points, (None, None, 3))
    lo = finite_array("lo", lo, (len(pts), 3))
    hi = finite_array("hi", hi, (len(pts), 3))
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
    cps = finite_array("control_points", control_points, (None, None, 3))
    lo = finite_array("lo", lo, (None, 3))
    hi = finite_array("hi", hi, (len(lo), 3))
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
