"""The voxel grid and the planning domain Ω of a scene (docs/methods.md).

Grid origin = workspace min, shape = ceil(extent / h) per axis, voxel i covers [origin + h·i, origin + h·(i+1))
with centre origin + h·(i+½); index order (ix, iy, iz), x slowest. A voxel is unsafe when its centre is within
r + 1e-9 of a raw obstacle box or of a workspace face (r = body_radius + safety_margin). Ω is the 6-connected
free component(s) containing the goal voxels.

`build_domain` evaluates each box only on the index window its inflated box can reach, per axis with 1-D gaps,
so the cost is O(cells + Σ window sizes) and the memory a few grid-sized bool arrays.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from hfmpc.common.errors import InputError
from hfmpc.common.scene import Scene

TIE_EPS = 1e-9          # distance == r (up to this) is unsafe, deterministically (docs/methods.md)
NEAR_TIE_M = 1e-6       # a voxel whose safety changes if r moved by this much is reported as decided by a tie
_SHAPE_EPS = 1e-9       # ceil(extent / h) tolerance, so 12 / 0.08 = 150.00000000000003 gives 150 cells


def check_spacing(h: float) -> float:
    """Validated grid spacing h in m: a finite real number > 0."""
    if isinstance(h, (bool, np.bool_)) or not isinstance(h, (int, float, np.integer, np.floating)) \
            or not (math.isfinite(h) and h > 0):
        raise InputError("h", h, "grid spacing must be a finite number > 0")
    return float(h)


@dataclass(frozen=True, eq=False)
class VoxelGrid:
    origin: np.ndarray                  # (3,) m, the min corner of voxel (0, 0, 0)
    h: float                            # m, voxel edge
    shape: tuple[int, int, int]

    def __post_init__(self) -> None:
        origin = np.array(self.origin, dtype=np.float64)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise InputError("grid.origin", self.origin, "must be a finite 3-vector")
        if isinstance(self.h, bool) or not isinstance(self.h, (int, float)) or not (math.isfinite(self.h)
                                                                                    and self.h > 0):
            raise InputError("grid.h", self.h, "must be a finite number > 0")
        shape = tuple(self.shape)
        if len(shape) != 3 or not all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n > 0
                                      for n in shape):
            raise InputError("grid.shape", self.shape, "must be three positive integers")
        origin.flags.writeable = False
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "h", float(self.h))
        object.__setattr__(self, "shape", tuple(int(n) for n in shape))

    @classmethod
    def covering(cls, lo: np.ndarray, hi: np.ndarray, h: float) -> "VoxelGrid":
        """The grid with origin `lo` and ceil((hi − lo) / h) cells per axis."""
        extent = np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)
        shape = tuple(max(1, math.ceil(e / h - _SHAPE_EPS)) for e in extent)
        return cls(origin=np.asarray(lo, dtype=np.float64), h=h, shape=shape)

    @property
    def upper(self) -> np.ndarray:
        """(3,) the max corner of the last voxel (>= the workspace max)."""
        return self.origin + self.h * np.array(self.shape)

    @property
    def voxel_volume(self) -> float:
        return self.h ** 3

    def axis_centers(self, axis: int) -> np.ndarray:
        """Voxel-centre coordinates along one axis: origin + h·(i+½)."""
        return self.origin[axis] + self.h * (np.arange(self.shape[axis]) + 0.5)

    def centers(self) -> np.ndarray:
        """All voxel centres, shape grid.shape + (3,)."""
        axes = np.meshgrid(*(self.axis_centers(a) for a in range(3)), indexing="ij")
        return np.stack(axes, axis=-1)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Whether each point lies in some voxel (half-open cells): shape (...)."""
        p = _points(points, "points")
        rel = (p - self.origin) / self.h
        return np.all((rel >= 0) & (rel < np.array(self.shape)), axis=-1)

    def voxel_of(self, points: np.ndarray, field: str = "points") -> np.ndarray:
        """Integer voxel index (..., 3) of each point; a point outside the grid is an InputError naming it."""
        p = _points(points, field)
        idx = np.floor((p - self.origin) / self.h).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=-1).reshape(-1)
        if not np.all(inside):
            i = int(np.argmin(inside))
            raise InputError(f"{field}[{i}]" if p.ndim > 1 else field, p.reshape(-1, 3)[i].tolist(),
                             f"outside the voxel grid {self.origin.tolist()}..{self.upper.tolist()}")
        return idx


@dataclass(frozen=True, eq=False)
class Domain:
    grid: VoxelGrid
    unsafe: np.ndarray          # bool grid.shape: centre within r of an obstacle box or a workspace face
    goal: np.ndarray            # bool grid.shape: free voxels in the goal region (a subset of omega)
    omega: np.ndarray           # bool grid.shape: free component(s) containing the goal voxels
    inflation: float            # r, m
    near_ties: int = 0          # voxels whose safety is decided by the tie rule (|distance − r| <= 1e-6)

    @property
    def free_volume_m3(self) -> float:
        return float(np.count_nonzero(self.omega)) * self.grid.voxel_volume

    def in_omega(self, points: np.ndarray) -> np.ndarray:
        """Whether the voxel containing each point is in Ω (False outside the grid): shape (...)."""
        p = _points(points, "points")
        inside = self.grid.contains(p)
        result = np.zeros(p.shape[:-1], dtype=bool)
        if np.any(inside):
            idx = np.floor((p[inside] - self.grid.origin) / self.grid.h).astype(np.int64)
            result[inside] = self.omega[idx[:, 0], idx[:, 1], idx[:, 2]]
        return result

    def require_in_omega(self, points: np.ndarray, field: str) -> None:
        """InputError naming `field[i]` and the point for the first point (row of (S, 3)) outside Ω."""
        p = _points(points, field)
        flat = p.reshape(-1, 3)
        ok = self.in_omega(flat)
        if not np.all(ok):
            i = int(np.argmin(ok))
            where = f"{field}[{i}]" if p.ndim > 1 else field
            raise InputError(where, [float(v) for v in flat[i]],
                             "not in the free space connected to the goal (omega) at "
                             f"h = {self.grid.h:g} m, inflation {self.inflation:g} m")


def build_domain(scene: Scene, resolution: float | None = None) -> Domain:
    """Unsafe, goal and Ω masks of `scene` on its grid (docs/methods.md); `resolution` overrides the scene's h."""
    h = scene.resolution if resolution is None else resolution
    if isinstance(h, bool) or not isinstance(h, (int, float)) or not (math.isfinite(h) and h > 0):
        raise InputError("resolution", h, "must be a finite number > 0")
    grid = VoxelGrid.covering(scene.workspace_min, scene.workspace_max, float(h))
    r = scene.vehicle.inflation
    unsafe, strict, loose = _workspace_masks(grid, scene.workspace_min, scene.workspace_max, r)
    for lo, hi in zip(scene.obstacles_lo, scene.obstacles_hi):
        _mark_box(grid, lo, hi, r, unsafe, strict, loose)
    near_ties = int(np.count_nonzero(loose & ~strict))
    free = ~unsafe
    if not free.any():
        raise InputError("resolution", grid.h, f"no free voxel: inflated obstacles and workspace faces (r = {r:g} m) "
                         "cover the whole grid")
    goal = _goal_mask(grid, scene) & free
    if not goal.any():
        raise InputError("goal.center", [float(v) for v in scene.goal.center],
                         f"no free voxel centre in the goal region at h = {grid.h:g} m (goal inside an inflated "
                         "obstacle or too small)")
    labels, _ = ndimage.label(free, structure=ndimage.generate_binary_structure(3, 1))
    goal_labels = np.unique(labels[goal])
    omega = np.isin(labels, goal_labels)
    for mask in (unsafe, goal, omega):
        mask.flags.writeable = False
    return Domain(grid=grid, unsafe=unsafe, goal=goal, omega=omega, inflation=r, near_ties=near_ties)


def _workspace_masks(grid: VoxelGrid, ws_min: np.ndarray, ws_max: np.ndarray, r: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unsafe, strictly unsafe, loosely unsafe) masks from the workspace faces alone."""
    face = [np.minimum(grid.axis_centers(a) - ws_min[a], ws_max[a] - grid.axis_centers(a)) for a in range(3)]

    def any_axis(per_axis: list[np.ndarray]) -> np.ndarray:
        return per_axis[0][:, None, None] | per_axis[1][None, :, None] | per_axis[2][None, None, :]

    return (any_axis([d <= r + TIE_EPS for d in face]), any_axis([d < r - NEAR_TIE_M for d in face]),
            any_axis([d <= r + NEAR_TIE_M for d in face]))


def _mark_box(grid: VoxelGrid, lo: np.ndarray, hi: np.ndarray, r: float, unsafe: np.ndarray, strict: np.ndarray,
              loose: np.ndarray) -> None:
    """OR one inflated box into the masks, touching only the index window it can reach."""
    reach = r + NEAR_TIE_M
    window, gaps_sq = [], []
    for a in range(3):
        i0 = max(0, math.floor((lo[a] - reach - grid.origin[a]) / grid.h - 0.5))
        i1 = min(grid.shape[a], math.ceil((hi[a] + reach - grid.origin[a]) / grid.h - 0.5) + 1)
        if i0 >= i1:
            return
        c = grid.origin[a] + grid.h * (np.arange(i0, i1) + 0.5)
        gap = np.maximum(np.maximum(lo[a] - c, c - hi[a]), 0.0)
        window.append(slice(i0, i1))
        gaps_sq.append(gap * gap)
    dist = np.sqrt(gaps_sq[0][:, None, None] + gaps_sq[1][None, :, None] + gaps_sq[2][None, None, :])
    w = tuple(window)
    unsafe[w] |= dist <= r + TIE_EPS
    strict[w] |= dist < r - NEAR_TIE_M
    loose[w] |= dist <= r + NEAR_TIE_M


def _goal_mask(grid: VoxelGrid, scene: Scene) -> np.ndarray:
    """Voxels whose centre is in the goal ball or, for image maps, over a goal pixel."""
    goal = np.zeros(grid.shape, dtype=bool)
    center, radius = scene.goal.center, scene.goal.radius
    window, offsets_sq = [], []
    for a in range(3):
        i0 = max(0, math.floor((center[a] - radius - grid.origin[a]) / grid.h - 0.5))
        i1 = min(grid.shape[a], math.ceil((center[a] + radius - grid.origin[a]) / grid.h - 0.5) + 1)
        c = grid.origin[a] + grid.h * (np.arange(i0, i1) + 0.5)
        window.append(slice(i0, i1))
        offsets_sq.append((c - center[a]) ** 2)
    dist = np.sqrt(offsets_sq[0][:, None, None] + offsets_sq[1][None, :, None] + offsets_sq[2][None, None, :])
    goal[tuple(window)] = dist <= radius
    cx, cy = grid.axis_centers(0), grid.axis_centers(1)
    for (x0, y0), (x1, y1) in scene.goal_pixels_xy:
        over_x = (cx >= x0) & (cx < x1)
        over_y = (cy >= y0) & (cy < y1)
        goal |= (over_x[:, None] & over_y[None, :])[:, :, None]
    return goal


def _points(points: np.ndarray, field: str) -> np.ndarray:
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(field, points, "must be numeric points of shape (..., 3)") from None
    if p.ndim == 0 or p.shape[-1] != 3:
        raise InputError(field, f"shape={p.shape}", "points must have shape (..., 3)")
    if not np.all(np.isfinite(p)):
        bad = np.argwhere(~np.all(np.isfinite(p.reshape(-1, 3)), axis=-1))[0][0]
        raise InputError(f"{field}[{int(bad)}]" if p.ndim > 1 else field, p.reshape(-1, 3)[bad].tolist(),
                         "must be finite")
    return p
