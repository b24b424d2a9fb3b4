"""Path simplification for Adapted IPC: collinear pruning of the A* voxel route, then greedy line-of-sight
shortcutting checked exactly in continuous space.

Line of sight is decided by the exact distance from a segment to each raw obstacle box (the inflated obstacle is
{p : dist(p, box) <= r}) and by the segment's endpoints against the inflated workspace (a box, so the endpoints
decide it). The squared distance from a segment point p(t) to a box is piecewise quadratic and convex in t, with
pieces cut where a coordinate crosses a box face; minimising each piece in closed form gives the exact minimum.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import checked_boxes, checked_workspace


@njit(cache=True)
def _segment_box_closest(a, b, lo, hi, dist, t_out):
    """For every (segment s, box q): min over t in [0, 1] of dist(a_s + t (b_s − a_s), box q), and its t."""
    n_seg, n_box = a.shape[0], lo.shape[0]
    cuts = np.empty(8)
    for s in range(n_seg):
        d = b[s] - a[s]
        for q in range(n_box):
            n_cuts = 2
            cuts[0] = 0.0
            cuts[1] = 1.0
            for i in range(3):
                if d[i] != 0.0:
                    for face in (lo[q, i], hi[q, i]):
                        t = (face - a[s, i]) / d[i]
                        if 0.0 < t < 1.0:
                            cuts[n_cuts] = t
                            n_cuts += 1
            c = np.sort(cuts[:n_cuts])
            best, best_t = np.inf, 0.0
            for k in range(n_cuts - 1):
                t0, t1 = c[k], c[k + 1]
                tm = 0.5 * (t0 + t1)
                # On this piece each axis gap is 0 or an affine function alpha + beta t of t.
                ab, bb = 0.0, 0.0
                for i in range(3):
                    x = a[s, i] + tm * d[i]
                    if x < lo[q, i]:
                        ab += (a[s, i] - lo[q, i]) * d[i]
                        bb += d[i] * d[i]
                    elif x > hi[q, i]:
                        ab += (a[s, i] - hi[q, i]) * d[i]
                        bb += d[i] * d[i]
                t = t0 if bb == 0.0 else min(max(-ab / bb, t0), t1)
                sq = 0.0
                for i in range(3):
                    x = a[s, i] + t * d[i]
                    gap = max(max(lo[q, i] - x, x - hi[q, i]), 0.0)
                    sq += gap * gap
                if sq < best:
                    best, best_t = sq, t
            dist[s, q] = math.sqrt(best)
            t_out[s, q] = best_t


def segment_box_closest(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Exact distance from each segment [a_s, b_s] (S, 3) to each box [lo_q, hi_q] (B, 3), and the segment
    parameter t in [0, 1] of a closest point: shapes (S, B), (S, B)."""
    a_arr, b_arr = _checked_segments(a, b)
    lo_arr, hi_arr = checked_boxes("boxes", lo, hi)
    dist, t = np.empty((len(a_arr), len(lo_arr))), np.empty((len(a_arr), len(lo_arr)))
    _segment_box_closest(a_arr, b_arr, lo_arr, hi_arr, dist, t)
    return dist, t


def segments_clear(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, ws_min: np.ndarray,
                   ws_max: np.ndarray, clearance_m: float) -> np.ndarray:
    """Whether each segment keeps more than `clearance_m` from every box and from every workspace face: (S,)."""
    a_arr, b_arr = _checked_segments(a, b)
    ws_lo, ws_hi = checked_workspace(ws_min, ws_max)
    if not (math.isfinite(clearance_m) and clearance_m >= 0.0):
        raise InputError("clearance_m", clearance_m, "must be finite and >= 0")
    inside = np.ones(len(a_arr), dtype=bool)
    for end in (a_arr, b_arr):
        inside &= np.all((end > ws_lo + clearance_m) & (end < ws_hi - clearance_m), axis=1)
    if len(lo) == 0:
        return inside
    dist, _ = segment_box_closest(a_arr, b_arr, lo, hi)
    return inside & np.all(dist > clearance_m, axis=1)


def prune_collinear(voxels: np.ndarray) -> np.ndarray:
    """Indices of the route's voxels kept after dropping those between two equal moves (first and last kept)."""
    v = np.asarray(voxels, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError("voxels", np.shape(voxels), "must be a non-empty (K, 3) integer route")
    if len(v) <= 2:
        return np.arange(len(v))
    moves = np.diff(v, axis=0)
    turn = np.any(moves[1:] != moves[:-1], axis=1)
    return np.concatenate([[0], 1 + np.flatnonzero(turn), [len(v) - 1]])


def shortcut(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, ws_min: np.ndarray, ws_max: np.ndarray,
             inflation_m: float, margin_m: float) -> np.ndarray:
    """Greedy line-of-sight shortcutting of a polyline (K, 3): from each kept point, jump to the farthest later
    point whose segment keeps inflation + margin clearance; when none does, to the farthest with bare inflation
    clearance. Every returned segment is outside every inflated obstacle and inside the inflated workspace.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2 or not np.all(np.isfinite(p)):
        raise InputError("points", np.shape(points), "must be a finite (K >= 2, 3) polyline")
    kept = [0]
    while kept[-1] < len(p) - 1:
        i = kept[-1]
        ends = p[i + 1:]
        starts = np.broadcast_to(p[i], ends.shape)
        for clearance in (inflation_m + margin_m, inflation_m):
            ok = segments_clear(starts, ends, lo, hi, ws_min, ws_max, clearance)
            if ok.any():
                kept.append(i + 1 + int(np.flatnonzero(ok)[-1]))
                break
        else:
            raise InputError("path", [p[i].tolist(), p[i + 1].tolist()],
                             f"segment comes within the inflation {inflation_m:g} m of an obstacle or workspace face")
    return p[kept]


def _checked_segments(a: object, b: object) -> tuple[np.ndarray, np.ndarray]:
    out = []
    for name, value in (("a", a), ("b", b)):
        try:
            arr = np.ascontiguousarray(np.asarray(value, dtype=np.float64).reshape(-1, 3))
        except (TypeError, ValueError):
            raise InputError(name, value, "segment ends must be numeric (S, 3)") from None
        if not np.all(np.isfinite(arr)):
            raise InputError(name, value, "segment ends must be finite")
        out.append(arr)
    if out[0].shape != out[1].shape:
        raise InputError("b", out[1].shape, f"differs from a's shape {out[0].shape}")
    return out[0], out[1]


def route_polyline(start_m: np.ndarray, goal_m: np.ndarray, voxels: np.ndarray, origin_m: np.ndarray,
                   h_m: float) -> np.ndarray:
    """The A* route as points: the start, the centres of the voxels kept by collinear pruning, the goal. A centre
    within 1e-9 m of the start or the goal (one lying on its voxel's centre) is dropped: no zero-length segments."""
    centres = np.asarray(origin_m, dtype=np.float64) + h_m * (np.asarray(voxels)[prune_collinear(voxels)] + 0.5)
    start, goal = np.asarray(start_m, dtype=np.float64), np.asarray(goal_m, dtype=np.float64)
    apart = (np.linalg.norm(centres - start, axis=1) > 1e-9) & (np.linalg.norm(centres - goal, axis=1) > 1e-9)
    return np.vstack([start, centres[apart], goal])


def split_long(points: np.ndarray, max_length_m: float) -> np.ndarray:
    """The polyline with every segment longer than `max_length_m` cut into equal pieces no longer than it."""
    p = np.asarray(points, dtype=np.float64)
    if not (math.isfinite(max_length_m) and max_length_m > 0.0):
        raise InputError("max_length_m", max_length_m, "must be finite and > 0")
    out = [p[:1]]
    for a, b in zip(p[:-1], p[1:]):
        pieces = max(1, math.ceil(float(np.linalg.norm(b - a)) / max_length_m - 1e-12))
        out.append(a + np.outer(np.arange(1, pieces + 1) / pieces, b - a))
    return np.vstack(out)
