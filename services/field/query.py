"""Direction queries on voxel-centre fields (docs/methods.md), vectorised over K points.

Nodes sit at voxel centres origin + h·(i + ½); a query at p uses the 8 nodes around it (nodes outside the array
count as unsafe). Points must lie in the grid box [origin, origin + h·shape] and be finite.

- harmonic: the 8 log values u = log H are shifted by their largest finite value and exponentiated, so H itself
  never under- or overflows; the direction is the normalised gradient of that rescaled trilinear interpolant
  (zero when its norm per cell is below 1e-12 or no node is finite).
- Dijkstra: the trilinear blend of the 8 node directions, nodes with a zero direction dropped and the weights
  renormalised, then normalised (zero when no node remains or the blend cancels).
"""
from __future__ import annotations

import numpy as np

from hfmpc.common.errors import InputError, describe
from hfmpc.common.grid import check_spacing
from hfmpc.services.field import _query_kernels as kernels

UNIT_TOLERANCE = 1e-9


def check_grid(origin: np.ndarray, h: float) -> tuple[np.ndarray, float]:
    """Validated grid origin (3,) float64 and spacing h > 0."""
    o = _as_array(origin, "origin")
    if o.dtype.kind not in "fiu" or o.shape != (3,) or not np.isfinite(o).all():
        raise InputError("origin", origin, "must be 3 finite numbers")
    return np.ascontiguousarray(o, dtype=np.float64), check_spacing(h)


def check_log_field(u: np.ndarray) -> np.ndarray:
    """u = log H: a 3-D float64 array of finite values or −inf (no NaN, no +inf)."""
    if not isinstance(u, np.ndarray) or u.dtype != np.float64 or u.ndim != 3 or 0 in u.shape:
        raise InputError("u", describe(u), "must be a non-empty 3-D float64 array")
    bad = np.argwhere(np.isnan(u) | (u == np.inf))
    if len(bad):
        idx = tuple(int(i) for i in bad[0])
        raise InputError(f"u{list(idx)}", float(u[idx]), "log field values must be finite or -inf")
    return np.ascontiguousarray(u)


def check_direction_field(direction: np.ndarray) -> np.ndarray:
    """Node directions: a (nx, ny, nz, 3) float64 array whose rows are unit vectors or exactly zero."""
    if not isinstance(direction, np.ndarray) or direction.dtype != np.float64 or direction.ndim != 4 \
            or direction.shape[3] != 3 or 0 in direction.shape:
        raise InputError("direction", describe(direction), "must be a non-empty (nx, ny, nz, 3) float64 array")
    norm = np.sqrt(np.einsum("...i,...i->...", direction, direction))
    bad = np.argwhere(~((norm == 0.0) | (np.abs(norm - 1.0) <= UNIT_TOLERANCE)))
    if len(bad):
        idx = tuple(int(i) for i in bad[0])
        raise InputError(f"direction{list(idx)}", direction[idx].tolist(), "must be a unit vector or zero")
    return np.ascontiguousarray(direction)


def check_points(points: np.ndarray, origin: np.ndarray, h: float, shape: tuple[int, ...]) -> np.ndarray:
    """(K, 3) float64 finite points inside the grid box; the first bad one is named by index."""
    p = _as_array(points, "points")
    if p.dtype.kind not in "fiu" or p.ndim != 2 or p.shape[1] != 3:
        raise InputError("points", describe(p), "must be a (K, 3) array of real numbers")
    p = np.ascontiguousarray(p, dtype=np.float64)
    lo = origin
    hi = origin + h * np.asarray(shape[:3], dtype=np.float64)
    finite = np.isfinite(p).all(axis=1)
    if not finite.all():
        k = int(np.flatnonzero(~finite)[0])
        raise InputError(f"points[{k}]", p[k].tolist(), "not finite")
    inside = ((p >= lo) & (p <= hi)).all(axis=1)
    if not inside.all():
        k = int(np.flatnonzero(~inside)[0])
        raise InputError(f"points[{k}]", p[k].tolist(),
                         f"outside the field's grid box {lo.tolist()} .. {hi.tolist()}")
    return p


def harmonic_directions(u: np.ndarray, origin: np.ndarray, h: float, points: np.ndarray) -> np.ndarray:
    """(K, 3) unit directions of steepest ascent of H = exp(u) at `points`; zero rows where guidance vanishes."""
    u = check_log_field(u)
    origin, h = check_grid(origin, h)
    return kernels._harmonic_directions(u, origin, h, check_points(points, origin, h, u.shape))


def dijkstra_directions(direction: np.ndarray, origin: np.ndarray, h: float, points: np.ndarray) -> np.ndarray:
    """(K, 3) unit directions blended from the Dijkstra node directions; zero rows where none applies."""
    direction = check_direction_field(direction)
    origin, h = check_grid(origin, h)
    return kernels._dijkstra_directions(direction, origin, h, check_points(points, origin, h, direction.shape))


def _as_array(value: object, field: str) -> np.ndarray:
    try:
        return np.asarray(value)
    except (TypeError, ValueError) as exc:              # ragged nesting, for instance
        raise InputError(field, value, f"not an array ({exc})") from None