"""Safe Flight Corridors from the known obstacle boxes (docs/methods.md), in the spirit of Liu et al. 2017.

Around each path segment: the segment's bounding box grown by a margin and cut to the inflated workspace, then one
separating half-space per obstacle whose inflated (rounded) box reaches into that bounding box. The half-space's
normal points from the obstacle's closest point q to the segment's closest point; its plane supports the inflated
obstacle at q + r·n (q maximises n·x over the raw box, so the rounded box lies on the far side), pushed toward
the segment by up to `shrink` but at most half way (the segment stays strictly inside). So every corridor
contains its segment and excludes every inflated obstacle: those reaching the bounding box by their own plane, the
others by the box faces.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import checked_boxes, checked_workspace
from hfmpc.services.planner.ipc.simplify import segment_box_closest

_REACH_TOL_M = 1e-9         # an inflated obstacle this close to the bounding box gets its own plane


@dataclass(frozen=True, eq=False)
class Corridor:
    normals: np.ndarray         # (F, 3) unit rows: the corridor is {p : normals @ p <= offsets}
    offsets: np.ndarray         # (F,)
    segment: np.ndarray         # (2, 3) the path segment it was built around
    obstacles: np.ndarray       # (F - 6,) index of the raw box behind each plane after the 6 box faces

    def contains(self, points: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Whether each point (..., 3) satisfies every row to within `tol`: shape (...)."""
        p = np.asarray(points, dtype=np.float64)
        return np.all(p @ self.normals.T <= self.offsets + tol, axis=-1)


def build_corridors(path: np.ndarray, lo: np.ndarray, hi: np.ndarray, ws_min: np.ndarray, ws_max: np.ndarray,
                    inflation_m: float, box_margin_m: float, shrink_m: float) -> list[Corridor]:
    """One corridor per segment of `path` (K, 3); every segment must be clear of the inflated obstacles and
    inside the inflated workspace (as `simplify.shortcut` returns them), else InputError naming it."""
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2 or not np.all(np.isfinite(p)):
        raise InputError("path", np.shape(path), "must be a finite (K >= 2, 3) polyline")
    lo, hi = checked_boxes("obstacles", lo, hi)
    ws_lo, ws_hi = checked_workspace(ws_min, ws_max)
    for name, value in (("inflation_m", inflation_m), ("box_margin_m", box_margin_m), ("shrink_m", shrink_m)):
        if not (np.isfinite(value) and value >= 0.0):
            raise InputError(name, value, "must be finite and >= 0")
    inner_lo, inner_hi = ws_lo + inflation_m, ws_hi - inflation_m
    a, b = p[:-1], p[1:]
    outside = ~np.all((p >= inner_lo) & (p <= inner_hi), axis=1)
    if outside.any():
        k = int(np.argmax(outside))
        raise InputError(f"path[{k}]", p[k].tolist(), "outside the inflated workspace")
    if len(lo):
        dist, t = segment_box_closest(a, b, lo, hi)
    corridors = []
    for s in range(len(a)):
        box_lo = np.maximum(np.minimum(a[s], b[s]) - box_margin_m, inner_lo)
        box_hi = np.minimum(np.maximum(a[s], b[s]) + box_margin_m, inner_hi)
        normals = [np.eye(3), -np.eye(3)]
        offsets = [box_hi, -box_lo]
        near = np.zeros(0, dtype=np.int64)
        if len(lo):
            gap = np.maximum(np.maximum(lo - box_hi, box_lo - hi), 0.0)
            near = np.flatnonzero(np.sqrt(np.einsum("qi,qi->q", gap, gap)) <= inflation_m + _REACH_TOL_M)
            blocked = near[dist[s, near] <= inflation_m]
            if len(blocked):
                q = int(blocked[0])
                raise InputError(f"path segment {s}", [a[s].tolist(), b[s].tolist()],
                                 f"within the inflation {inflation_m:g} m of obstacle {q} "
                                 f"(distance {dist[s, q]:.4f} m)")
            on_segment = a[s] + t[s, near, None] * (b[s] - a[s])                        # (Q, 3)
            on_box = np.clip(on_segment, lo[near], hi[near])
            n = (on_segment - on_box) / dist[s, near, None]
            push = np.minimum(shrink_m, 0.5 * (dist[s, near] - inflation_m))
            # n·x >= n·q + r + push  <=>  −n·x <= −(n·q + r + push)
            normals.append(-n)
            offsets.append(-(np.einsum("qi,qi->q", n, on_box) + inflation_m + push))
        corridors.append(Corridor(normals=np.vstack(normals), offsets=np.concatenate(offsets),
                                  segment=np.stack([a[s], b[s]]), obstacles=near))
    return corridors
