"""2-D occupancy images extruded over a z slab (docs/reference.md `[image]`): pixel classes, rectangles, world boxes.

Grey 0 is obstacle, 255 is goal, anything else is free. Pixel (row, col) covers world
x ∈ [ox + col·m, ox + (col+1)·m], y ∈ [oy + (rows−1−row)·m, oy + (rows−row)·m] (row 0 is the top, max y).
Obstacle pixels are merged into disjoint rectangles whose union is exactly the obstacle pixel set, because every
downstream geometry routine costs O(boxes).
"""
from __future__ import annotations

import numpy as np

OBSTACLE_GREY = 0
GOAL_GREY = 255


def pixel_rectangles(mask: np.ndarray) -> np.ndarray:
    """Disjoint rectangles covering exactly the True pixels of a 2-D mask: (R, 4) int64 rows [r0, r1, c0, c1).

    Row runs are merged downward when consecutive rows have a run with the same column span; the same is done on
    the transpose, and the decomposition with fewer rectangles wins.
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {m.shape}")
    by_rows = _merged_runs(m)
    by_cols = _merged_runs(m.T)[:, [2, 3, 0, 1]]
    return by_rows if len(by_rows) <= len(by_cols) else by_cols


def _merged_runs(m: np.ndarray) -> np.ndarray:
    padded = np.zeros((m.shape[0], m.shape[1] + 2), dtype=np.int8)
    padded[:, 1:-1] = m
    edges = np.diff(padded, axis=1)
    starts_r, starts_c = np.nonzero(edges == 1)
    _, ends_c = np.nonzero(edges == -1)        # same row-major order as the starts: one end per start
    open_rects: dict[tuple[int, int], list[int]] = {}   # (c0, c1) -> [r0, r1) still extendable downward
    done: list[tuple[int, int, int, int]] = []
    for row, c0, c1 in zip(starts_r.tolist(), starts_c.tolist(), ends_c.tolist()):
        rect = open_rects.get((c0, c1))
        if rect is not None and rect[1] == row:
            rect[1] = row + 1
            continue
        if rect is not None:
            done.append((rect[0], rect[1], c0, c1))
        open_rects[(c0, c1)] = [row, row + 1]
    done.extend((r0, r1, c0, c1) for (c0, c1), (r0, r1) in open_rects.items())
    return np.array(sorted(done), dtype=np.int64).reshape(-1, 4)


def rectangles_to_xy(rects: np.ndarray, n_rows: int, meters_per_pixel: float, origin_xy: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """World xy corners of pixel rectangles [r0, r1, c0, c1): (lo (R, 2), hi (R, 2))."""
    r = np.asarray(rects, dtype=np.int64).reshape(-1, 4)
    ox, oy = float(origin_xy[0]), float(origin_xy[1])
    lo = np.stack([ox + r[:, 2] * meters_per_pixel, oy + (n_rows - r[:, 1]) * meters_per_pixel], axis=1)
    hi = np.stack([ox + r[:, 3] * meters_per_pixel, oy + (n_rows - r[:, 0]) * meters_per_pixel], axis=1)
    return lo, hi


def image_obstacle_boxes(grey: np.ndarray, meters_per_pixel: float, origin_xy: np.ndarray,
                         z_slab: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle pixels as merged world boxes over the slab: (lo (B, 3), hi (B, 3))."""
    lo_xy, hi_xy = rectangles_to_xy(pixel_rectangles(grey == OBSTACLE_GREY), grey.shape[0], meters_per_pixel,
                                    origin_xy)
    n = len(lo_xy)
    lo = np.column_stack([lo_xy, np.full(n, float(z_slab[0]))])
    hi = np.column_stack([hi_xy, np.full(n, float(z_slab[1]))])
    return lo, hi


def image_goal_rectangles(grey: np.ndarray, meters_per_pixel: float, origin_xy: np.ndarray) -> np.ndarray:
    """Goal pixels as merged world xy rectangles: (G, 2, 2) indexed [rect, lo/hi, x/y]."""
    lo_xy, hi_xy = rectangles_to_xy(pixel_rectangles(grey == GOAL_GREY), grey.shape[0], meters_per_pixel,
                                    origin_xy)
    return np.stack([lo_xy, hi_xy], axis=1)
