"""Slow, obviously-correct references for the field code: Dijkstra costs, the two direction queries, and H solved
as one plain linear system (no log space).

Written independently of hfmpc.services.field (plain Python loops, scipy graph Dijkstra and spsolve), for tests.
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg


def no_corner_cutting_edges(omega: np.ndarray, h: float) -> tuple[list[int], list[int], list[float]]:
    """Directed edges (src, dst, length) of the 26-connected grid graph over Ω without corner cutting.

    A move by d is an edge when every voxel i + e with e_k in {0, d_k} (the unit block the move spans) is in Ω.
    """
    nx, ny, nz = omega.shape
    src, dst, length = [], [], []
    for i, j, k in itertools.product(range(nx), range(ny), range(nz)):
        for d in itertools.product((-1, 0, 1), repeat=3):
            if d == (0, 0, 0):
                continue
            block = itertools.product(*[(0, dk) if dk else (0,) for dk in d])
            inside = True
            for e in block:
                a, b, c = i + e[0], j + e[1], k + e[2]
                if not (0 <= a < nx and 0 <= b < ny and 0 <= c < nz and omega[a, b, c]):
                    inside = False
                    break
            if inside:
                src.append(np.ravel_multi_index((i, j, k), omega.shape))
                dst.append(np.ravel_multi_index((i + d[0], j + d[1], k + d[2]), omega.shape))
                length.append(h * math.sqrt(sum(abs(x) for x in d)))
    return src, dst, length


def reference_dijkstra_cost(omega: np.ndarray, goal: np.ndarray, h: float) -> np.ndarray:
    """Cost-to-goal by scipy.sparse.csgraph.dijkstra over the independently built edge set (inf: unreachable)."""
    src, dst, length = no_corner_cutting_edges(omega, h)
    n = omega.size
    graph = scipy.sparse.csr_matrix((length, (dst, src)), shape=(n, n))    # reversed: search from the goal
    cost = scipy.sparse.csgraph.dijkstra(graph, directed=True, indices=np.flatnonzero(goal), min_only=True)
    return cost.reshape(omega.shape)


def _cell(points_k: np.ndarray, origin: np.ndarray, h: float) -> tuple[list[int], list[float]]:
    s = [(float(points_k[a]) - float(origin[a])) / h - 0.5 for a in range(3)]
    base = [math.floor(x) for x in s]
    return base, [s[a] - base[a] for a in range(3)]


def _corner_weight(t: list[float], corner: tuple[int, int, int]) -> float:
    w = 1.0
    for a in range(3):
        w *= t[a] if corner[a] else 1.0 - t[a]
    return w


def reference_harmonic_directions(u: np.ndarray, origin: np.ndarray, h: float, points: np.ndarray) -> np.ndarray:
    """docs/methods.md by plain loops: rescale the 8 corner log values, gradient of the trilinear interpolant, normalise."""
    out = np.zeros((len(points), 3))
    for k, p in enumerate(points):
        base, t = _cell(p, origin, h)
        values = {}
        for corner in itertools.product((0, 1), repeat=3):
            idx = tuple(base[a] + corner[a] for a in range(3))
            inside = all(0 <= idx[a] < u.shape[a] for a in range(3))
            values[corner] = float(u[idx]) if inside else -math.inf
        finite = [v for v in values.values() if v != -math.inf]
        if not finite:
            continue
        top = max(finite)
        grad = [0.0, 0.0, 0.0]
        for corner, v in values.items():
            w = math.exp(v - top)
            for a in range(3):
                # d/dt_a of the corner's trilinear basis: ±(product of the other two factors)
                sign = 1.0 if corner[a] else -1.0
                others = 1.0
                for b in range(3):
                    if b != a:
                        others *= t[b] if corner[b] else 1.0 - t[b]
                grad[a] += sign * others * w
        norm = math.sqrt(sum(g * g for g in grad))
        if norm >= 1e-12:
            out[k] = [g / norm for g in grad]
    return out


def reference_dijkstra_directions(direction: np.ndarray, origin: np.ndarray, h: float,
                                  points: np.ndarray) -> np.ndarray:
    """Trilinear blend of the 8 node directions, zero-direction and out-of-array nodes dropped, normalised."""
    out = np.zeros((len(points), 3))
    for k, p in enumerate(points):
        base, t = _cell(p, origin, h)
        total = 0.0
        blend = [0.0, 0.0, 0.0]
        for corner in itertools.product((0, 1), repeat=3):
            idx = tuple(base[a] + corner[a] for a in range(3))
            if not all(0 <= idx[a] < direction.shape[a] for a in range(3)):
                continue
            d = direction[idx]
            if not d.any():
                continue
            w = _corner_weight(t, corner)
            total += w
            for a in range(3):
                blend[a] += w * float(d[a])
        if total == 0.0:
            continue
        blend = [b / total for b in blend]
        norm = math.sqrt(sum(b * b for b in blend))
        if norm >= 1e-12:
            out[k] = [b / norm for b in blend]
    return out


def linear_harmonic_h(omega: np.ndarray, goal: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """H of the 7-point Laplace problem solved directly in `dtype` (no log space): the plain approach.

    H = 1 on goal voxels, 0 outside Ω (and outside the array); every other voxel of Ω has 6·H_i = Σ H_neighbours.
    """
    unknown = omega & ~goal
    index = -np.ones(omega.shape, dtype=np.int64)
    index[unknown] = np.arange(int(unknown.sum()))
    rows, cols, vals = [], [], []
    rhs = np.zeros(int(unknown.sum()))
    for i, j, k in np.argwhere(unknown):
        row = index[i, j, k]
        rows.append(row)
        cols.append(row)
        vals.append(6.0)
        for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
            a, b, c = i + d[0], j + d[1], k + d[2]
            if not (0 <= a < omega.shape[0] and 0 <= b < omega.shape[1] and 0 <= c < omega.shape[2]):
                continue
            if goal[a, b, c]:
                rhs[row] += 1.0
            elif unknown[a, b, c]:
                rows.append(row)
                cols.append(index[a, b, c])
                vals.append(-1.0)
    n = len(rhs)
    matrix = scipy.sparse.csc_matrix((vals, (rows, cols)), shape=(n, n)).astype(dtype)
    solution = scipy.sparse.linalg.spsolve(matrix, rhs.astype(dtype))
    h = np.zeros(omega.shape, dtype=dtype)
    h[goal] = 1.0
    h[unknown] = solution
    return h


def corridor_log_h(n_cells: int) -> np.ndarray:
    """Exact u = log H along a dead-end corridor one voxel wide, cell 0 being the goal (u = 0).

    Each corridor cell has 2 corridor neighbours and 4 unsafe ones (the last cell 1 and 5), so 6·H_i = H_{i−1} +
    H_{i+1} with H_n = 0. The ratios r_i = H_i / H_{i−1} obey r_{n−1} = 1/6 and r_i = 1/(6 − r_{i+1}); summing
    their logs never forms H itself, so nothing underflows.
    """
    ratio = np.empty(n_cells)
    ratio[n_cells - 1] = 1.0 / 6.0
    for i in range(n_cells - 2, 0, -1):
        ratio[i] = 1.0 / (6.0 - ratio[i + 1])
    ratio[0] = 1.0
    return np.cumsum(np.log(ratio))
