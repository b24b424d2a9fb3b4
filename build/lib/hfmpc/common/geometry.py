"""Exact geometry of axis-aligned boxes, vectorised over points and boxes.

A box set is two (B, 3) arrays `lo`, `hi`. Points are (..., 3). The inflated obstacle of radius r is the rounded
box {p : dist(p, box) <= r} (Minkowski sum with a ball); the inflated workspace is the workspace shrunk by r.
"""
from __future__ import annotations

import numpy as np


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have a trailing axis of 3, got shape {p.shape}")
    return p


def closest_point_on_boxes(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Closest point of each box to each point: shape (..., B, 3). Inside a box the point itself."""
    p = _as_points(points)[..., None, :]
    return np.clip(p, lo, hi)


def box_distances(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Euclidean distance from each point to each (solid) box, 0 inside: shape (..., B)."""
    p = _as_points(points)[..., None, :]
    gap = np.maximum(np.maximum(lo - p, p - hi), 0.0)
    return np.sqrt(np.einsum("...i,...i->...", gap, gap))


def box_signed_distances(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance to each box surface (negative inside): shape (..., B)."""
    p = _as_points(points)[..., None, :]
    d = np.maximum(lo - p, p - hi)
    outside = np.sqrt(np.einsum("...i,...i->...", np.maximum(d, 0.0), np.maximum(d, 0.0)))
    inside = np.minimum(d.max(axis=-1), 0.0)
    return outside + inside


def nearest_box_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance to the nearest box (+inf when there are no boxes): shape (...)."""
    p = _as_points(points)
    if len(lo) == 0:
        return np.full(p.shape[:-1], np.inf)
    return box_signed_distances(p, lo, hi).min(axis=-1)


def workspace_face_distance(points: np.ndarray, ws_min: np.ndarray, ws_max: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest workspace face (negative outside): shape (...)."""
    p = _as_points(points)
    return np.minimum(p - ws_min, ws_max - p).min(axis=-1)


def clearance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, ws_min: np.ndarray,
              ws_max: np.ndarray) -> np.ndarray:
    """Distance to the nearest raw obstacle surface or workspace face (negative inside either): shape (...)."""
    return np.minimum(nearest_box_distance(points, lo, hi), workspace_face_distance(points, ws_min, ws_max))


def column_distances(points: np.ndarray, floor_z: float, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance from the vertical segment between each point and the floor z = floor_z to each box: shape (..., B).
    Exact: sqrt(d_xy² + d_z²), d_xy the distance of the point's (x, y) to the box's footprint, d_z the gap between
    the segment's z range [floor_z, p_z] and the box's."""
    p = _as_points(points)[..., None, :]
    gap_xy = np.maximum(np.maximum(lo[:, :2] - p[..., :2], p[..., :2] - hi[:, :2]), 0.0)
    gap_z = np.maximum(np.maximum(lo[:, 2] - p[..., 2], floor_z - hi[:, 2]), 0.0)
    return np.sqrt(np.einsum("...i,...i->...", gap_xy, gap_xy) + gap_z * gap_z)


def supporting_halfspace(point: np.ndarray, lo: np.ndarray, hi: np.ndarray, radius: float
                         ) -> tuple[np.ndarray, float] | None:
    """Half-space {x : n·x >= b} that contains `point` and excludes the rounded box of `radius` around [lo, hi].

    It supports the rounded box at its point closest to `point`, with the normal n from the obstacle toward `point`.
    Returns None when `point` lies inside the raw box (no outward normal is defined).
    """
    q = np.clip(point, lo, hi)
    gap = np.asarray(point, dtype=np.float64) - q
    dist = float(np.linalg.norm(gap))
    if dist <= 1e-12:
        return None
    n = gap / dist
    return n, float(n @ q) + radius


def checked_boxes(name: str, lo: object, hi: object) -> tuple[np.ndarray, np.ndarray]:
    """Float64 copies of a box set (B, 3) each, finite, lo <= hi per axis; InputError names the bad box."""
    from hfmpc.common.errors import InputError  # local: this section was appended to a file that predates it

    arrays = []
    for part, value in (("lo", lo), ("hi", hi)):
        try:
            arr = np.array(value, dtype=np.float64, copy=True)
        except (TypeError, ValueError):
            raise InputError(f"{name}_{part}", value, "must be numeric with shape (B, 3)") from None
        if arr.size == 0:
            arr = np.zeros((0, 3))
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise InputError(f"{name}_{part}", value, f"must have shape (B, 3), got {arr.shape}")
        arrays.append(arr)
    lo_arr, hi_arr = arrays
    if lo_arr.shape != hi_arr.shape:
        raise InputError(f"{name}_hi", hi, f"shape {hi_arr.shape} differs from {name}_lo's {lo_arr.shape}")
    bad = ~(np.isfinite(lo_arr) & np.isfinite(hi_arr)).all(axis=1) | (lo_arr > hi_arr).any(axis=1)
    if bad.any():
        b = int(np.argmax(bad))
        raise InputError(f"{name}[{b}]", (lo_arr[b].tolist(), hi_arr[b].tolist()), "must be finite with lo <= hi")
    return lo_arr, hi_arr


def checked_workspace(ws_min: object, ws_max: object) -> tuple[np.ndarray, np.ndarray]:
    """Float64 copies of the workspace corners (3,) each, finite, min < max per axis."""
    from hfmpc.common.errors import InputError  # local: this section was appended to a file that predates it

    if np.shape(ws_min) != (3,) or np.shape(ws_max) != (3,):
        raise InputError("workspace", (ws_min, ws_max), "workspace_min and workspace_max must have shape (3,)")
    lo, hi = checked_boxes("workspace", np.reshape(ws_min, (1, 3)), np.reshape(ws_max, (1, 3)))
    if (lo >= hi).any():
        raise InputError("workspace_max", hi[0].tolist(), f"must exceed workspace_min {lo[0].tolist()} per axis")
    return lo[0], hi[0]
