"""Numba kernels of the direction queries (private: use `hfmpc.services.field.query`), one loop over K points.

A point p lies in the cell of voxel-centre nodes base .. base+1 with base = floor((p − origin)/h − ½) and local
coordinates t ∈ [0, 1)³; nodes outside the array are treated as unsafe.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# Below this norm (rescaled harmonic gradient per cell, or blended Dijkstra vector) the guidance is zero.
ZERO_GUIDANCE_NORM = 1e-12


@njit(cache=True, inline="always")
def _cell(origin, h, points, k):
    """Base node (bx, by, bz) of the cell holding points[k] and its local coordinates (tx, ty, tz) in [0, 1)."""
    sx = (points[k, 0] - origin[0]) / h - 0.5
    sy = (points[k, 1] - origin[1]) / h - 0.5
    sz = (points[k, 2] - origin[2]) / h - 0.5
    bx = math.floor(sx)
    by = math.floor(sy)
    bz = math.floor(sz)
    return bx, by, bz, sx - bx, sy - by, sz - bz


@njit(cache=True)
def _harmonic_directions(u, origin, h, points):
    nx, ny, nz = u.shape
    out = np.zeros((points.shape[0], 3))
    w = np.empty((2, 2, 2))
    for k in range(points.shape[0]):
        bx, by, bz, tx, ty, tz = _cell(origin, h, points, k)
        top = -np.inf
        for a in range(2):
            for b in range(2):
                for c in range(2):
                    i = bx + a
                    j = by + b
                    l = bz + c
                    v = -np.inf
                    if 0 <= i < nx and 0 <= j < ny and 0 <= l < nz:
                        v = u[i, j, l]
                    w[a, b, c] = v
                    if v > top:
                        top = v
        if top == -np.inf:
            continue
        for a in range(2):
            for b in range(2):
                for c in range(2):
                    w[a, b, c] = math.exp(w[a, b, c] - top)
        gx = ((1 - ty) * (1 - tz) * (w[1, 0, 0] - w[0, 0, 0]) + ty * (1 - tz) * (w[1, 1, 0] - w[0, 1, 0])
              + (1 - ty) * tz * (w[1, 0, 1] - w[0, 0, 1]) + ty * tz * (w[1, 1, 1] - w[0, 1, 1]))
        gy = ((1 - tx) * (1 - tz) * (w[0, 1, 0] - w[0, 0, 0]) + tx * (1 - tz) * (w[1, 1, 0] - w[1, 0, 0])
              + (1 - tx) * tz * (w[0, 1, 1] - w[0, 0, 1]) + tx * tz * (w[1, 1, 1] - w[1, 0, 1]))
        gz = ((1 - tx) * (1 - ty) * (w[0, 0, 1] - w[0, 0, 0]) + tx * (1 - ty) * (w[1, 0, 1] - w[1, 0, 0])
              + (1 - tx) * ty * (w[0, 1, 1] - w[0, 1, 0]) + tx * ty * (w[1, 1, 1] - w[1, 1, 0]))
        norm = math.sqrt(gx * gx + gy * gy + gz * gz)
        if norm >= ZERO_GUIDANCE_NORM:
            out[k, 0] = gx / norm
            out[k, 1] = gy / norm
            out[k, 2] = gz / norm
    return out


@njit(cache=True)
def _dijkstra_directions(direction, origin, h, points):
    nx, ny, nz = direction.shape[0], direction.shape[1], direction.shape[2]
    out = np.zeros((points.shape[0], 3))
    for k in range(points.shape[0]):
        bx, by, bz, tx, ty, tz = _cell(origin, h, points, k)
        total = 0.0
        vx = 0.0
        vy = 0.0
        vz = 0.0
        for a in range(2):
            for b in range(2):
                for c in range(2):
                    i = bx + a
                    j = by + b
                    l = bz + c
                    if not (0 <= i < nx and 0 <= j < ny and 0 <= l < nz):
                        continue
                    dx = direction[i, j, l, 0]
                    dy = direction[i, j, l, 1]
                    dz = direction[i, j, l, 2]
                    if dx == 0.0 and dy == 0.0 and dz == 0.0:
                        continue
                    weight = (tx if a else 1 - tx) * (ty if b else 1 - ty) * (tz if c else 1 - tz)
                    total += weight
                    vx += weight * dx
                    vy += weight * dy
                    vz += weight * dz
        if total == 0.0:
            continue
        vx /= total
        vy /= total
        vz /= total
        norm = math.sqrt(vx * vx + vy * vy + vz * vz)
        if norm >= ZERO_GUIDANCE_NORM:
            out[k, 0] = vx / norm
            out[k, 1] = vy / norm
            out[k, 2] = vz / norm
    return out
