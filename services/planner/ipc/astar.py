"""A* on the shared voxel grid's free set Ω (docs/methods.md): 26-connected, Euclidean edge costs h·{1, √2, √3}, no
corner cutting (a diagonal move needs every voxel of the unit block it spans in Ω) — the graph of the Dijkstra
field (docs/methods.md), so the two agree on every shortest-route length.

Heuristic: the 3-D octile distance h·(√3 d₁ + √2 (d₂ − d₁) + (d₃ − d₂)) with d₁ ≤ d₂ ≤ d₃ the sorted |Δindex|:
the exact cost on an obstacle-free grid, hence admissible and consistent, and A* returns a shortest route.
IPC's own A* heuristic over-estimates (it trades optimality for fewer expansions); we keep the admissible one so
that the baseline's route is the same optimum the Dijkstra field encodes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from hfmpc.common._indexed_heap import _place, _sift_down
from hfmpc.common.errors import InputError
from hfmpc.common.grid import Domain
from hfmpc.common._dijkstra_kernels import MOVES, move_tables

_SQRT2, _SQRT3 = math.sqrt(2.0), math.sqrt(3.0)


@dataclass(frozen=True, eq=False)
class GridPath:
    voxels: np.ndarray      # (K, 3) int64 voxel indices from the start voxel to the goal voxel
    cost_m: float           # route length over voxel centres, Σ h·{1, √2, √3}
    expanded: int           # nodes A* settled (for benchmarks)


@njit(cache=True)
def _octile(i, goal, ny, nz, h):
    di = abs(i // (ny * nz) - goal // (ny * nz))
    dj = abs((i // nz) % ny - (goal // nz) % ny)
    dk = abs(i % nz - goal % nz)
    lo = min(di, min(dj, dk))
    hi = max(di, max(dj, dk))
    mid = di + dj + dk - lo - hi
    return h * (1.7320508075688772 * lo + 1.4142135623730951 * (mid - lo) + (hi - mid))


@njit(cache=True)
def _astar(free, start, goal, ny, nz, h, move_offsets, move_costs, block_offsets, block_sizes):
    """Shortest route start → goal over the padded flat free mask: (parent array, route cost, settled count).

    The cost is inf when the goal is unreachable. A node reached again more cheaply after it was settled (possible
    only through rounding of the consistent heuristic) is re-queued, so the result is optimal regardless.
    """
    n = free.size
    g = np.full(n, np.inf)
    f = np.full(n, np.inf)
    parent = np.full(n, -1, dtype=np.int64)
    heap = np.empty(n, dtype=np.int64)
    where = np.full(n, -1, dtype=np.int64)      # heap slot; -1 not queued, -2 settled
    g[start] = 0.0
    f[start] = _octile(start, goal, ny, nz, h)
    _place(heap, where, f, start, 0)
    size = 1
    settled = 0
    while size > 0:
        i = heap[0]
        size -= 1
        where[i] = -2
        if size > 0:
            heap[0] = heap[size]
            where[heap[0]] = 0
            _sift_down(heap, where, f, 0, size)
        settled += 1
        if i == goal:
            break
        for m in range(move_offsets.size):
            j = i + move_offsets[m]
            c = g[i] + move_costs[m]
            if c >= g[j]:
                continue
            allowed = True
            for b in range(block_sizes[m]):
                if not free[i + block_offsets[m, b]]:
                    allowed = False
                    break
            if not allowed:
                continue
            g[j] = c
            f[j] = c + _octile(j, goal, ny, nz, h)
            parent[j] = i
            if where[j] >= 0:
                _place(heap, where, f, j, where[j])      # decrease-key: sift up from its slot
            else:
                _place(heap, where, f, j, size)
                size += 1
    return parent, g[goal], settled


def astar_voxels(omega: np.ndarray, start: tuple[int, int, int], goal: tuple[int, int, int], h: float) -> GridPath:
    """Shortest 26-connected route (no corner cutting) over the bool mask `omega` from voxel `start` to `goal`."""
    if not isinstance(omega, np.ndarray) or omega.dtype != np.bool_ or omega.ndim != 3 or 0 in omega.shape:
        raise InputError("omega", getattr(omega, "shape", type(omega).__name__),
                         "must be a non-empty 3-D numpy bool array")
    if isinstance(h, bool) or not isinstance(h, (int, float)) or not (math.isfinite(h) and h > 0.0):
        raise InputError("h", h, "must be a finite number > 0")
    ends = []
    for name, voxel in (("start", start), ("goal", goal)):
        idx = np.asarray(voxel)
        if idx.shape != (3,) or not np.issubdtype(idx.dtype, np.integer):
            raise InputError(name, voxel, "must be three integer voxel indices")
        if np.any(idx < 0) or np.any(idx >= omega.shape):
            raise InputError(name, tuple(int(v) for v in idx), f"outside the grid of shape {omega.shape}")
        if not omega[tuple(idx)]:
            raise InputError(name, tuple(int(v) for v in idx), "not a free voxel (outside omega)")
        ends.append(tuple(int(v) + 1 for v in idx))                        # padded coordinates
    free = np.pad(omega, 1, constant_values=False)
    move_offsets, block_offsets, block_sizes = move_tables(free.shape)
    move_costs = float(h) * np.sqrt(np.abs(MOVES).sum(axis=1).astype(np.float64))
    start_flat, goal_flat = (int(np.ravel_multi_index(e, free.shape)) for e in ends)
    parent, cost, settled = _astar(free.ravel(), start_flat, goal_flat, free.shape[1], free.shape[2], float(h),
                                   move_offsets, move_costs, block_offsets, block_sizes)
    if not math.isfinite(cost):
        raise InputError("goal", tuple(e - 1 for e in ends[1]),
                         f"no route from start voxel {tuple(e - 1 for e in ends[0])} (not connected in omega)")
    route = [goal_flat]
    while route[-1] != start_flat:
        route.append(int(parent[route[-1]]))
    voxels = np.array(np.unravel_index(np.array(route[::-1]), free.shape)).T - 1
    return GridPath(voxels=voxels.astype(np.int64), cost_m=float(cost), expanded=int(settled))


def astar_route(domain: Domain, start_m: np.ndarray, goal_m: np.ndarray) -> GridPath:
    """A* between the voxels containing two positions; each must lie in Ω (InputError naming it otherwise)."""
    if not isinstance(domain, Domain):
        raise InputError("domain", type(domain).__name__, "must be a hfmpc.common.grid.Domain")
    voxels = []
    for name, point in (("start", start_m), ("goal", goal_m)):
        p = np.asarray(point, dtype=np.float64)
        domain.require_in_omega(p, name)
        voxels.append(tuple(int(v) for v in domain.grid.voxel_of(p, name)))
    return astar_voxels(np.ascontiguousarray(domain.omega), voxels[0], voxels[1], domain.grid.h)
