"""Numba kernels of the reverse 26-connected Dijkstra field (private: use `hfmpc.common.dijkstra`).

All kernels work on the grid padded by one boundary voxel per side and flattened (C order), so a move from an
interior voxel never leaves the array. A voxel's allowed moves are a 26-bit mask: bit m is set when move MOVES[m]
stays in Ω and so does every voxel of the unit block it spans (no corner cutting).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from hfmpc.common._indexed_heap import _sift_down, _sift_up

# The 26 moves in a fixed order; it is also the tie-break order when two successors cost exactly the same.
MOVES = np.array([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                  if (dx, dy, dz) != (0, 0, 0)], dtype=np.int64)
MAX_BLOCK = 8


def move_tables(padded_shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat offsets of the 26 moves, flat offsets of the voxels of each move's unit block, and block sizes."""
    strides = np.array([padded_shape[1] * padded_shape[2], padded_shape[2], 1], dtype=np.int64)
    move_offsets = MOVES @ strides
    block_offsets = np.zeros((len(MOVES), MAX_BLOCK), dtype=np.int64)
    block_sizes = np.zeros(len(MOVES), dtype=np.int64)
    for m, move in enumerate(MOVES):
        corners = {(0, 0, 0)}
        for axis in range(3):
            if move[axis] != 0:
                corners |= {tuple(c[a] if a != axis else move[axis] for a in range(3)) for c in corners}
        for b, corner in enumerate(sorted(corners)):
            block_offsets[m, b] = np.array(corner, dtype=np.int64) @ strides
        block_sizes[m] = len(corners)
    return move_offsets, block_offsets, block_sizes


@njit(cache=True)
def _allowed_moves(free, block_offsets, block_sizes):
    """26-bit allowed-move mask per padded flat voxel (0 for voxels outside Ω and for the padding)."""
    masks = np.zeros(free.size, dtype=np.uint32)
    n_moves = block_sizes.size
    for i in range(free.size):
        if not free[i]:
            continue
        mask = np.uint32(0)
        for m in range(n_moves):
            ok = True
            for b in range(block_sizes[m]):
                if not free[i + block_offsets[m, b]]:
                    ok = False
                    break
            if ok:
                mask |= np.uint32(1) << np.uint32(m)
        masks[i] = mask
    return masks


@njit(cache=True)
def _reverse_dijkstra(masks, goal_indices, move_offsets, move_costs):
    """Cost-to-goal of every padded flat voxel (inf where unreachable), by an indexed binary heap."""
    n = masks.size
    cost = np.full(n, np.inf)
    heap = np.empty(n, dtype=np.int64)
    where = np.full(n, -1, dtype=np.int64)      # heap slot; -1 never queued, -2 settled
    size = 0
    for g in goal_indices:
        if where[g] == -1:
            cost[g] = 0.0
            heap[size] = g
            where[g] = size
            size += 1
            _sift_up(heap, where, cost, size - 1)
    n_moves = move_offsets.size
    while size > 0:
        i = heap[0]
        size -= 1
        where[i] = -2
        if size > 0:
            heap[0] = heap[size]
            where[heap[0]] = 0
            _sift_down(heap, where, cost, 0, size)
        mask = masks[i]
        ci = cost[i]
        for m in range(n_moves):
            if (mask >> np.uint32(m)) & np.uint32(1) == 0:
                continue
            j = i + move_offsets[m]
            if where[j] == -2:
                continue
            c = ci + move_costs[m]
            if c < cost[j]:
                cost[j] = c
                if where[j] == -1:
                    heap[size] = j
                    where[j] = size
                    size += 1
                    _sift_up(heap, where, cost, size - 1)
                else:
                    _sift_up(heap, where, cost, where[j])
    return cost


@njit(cache=True)
def _successor_directions(masks, cost, is_goal, move_offsets, move_costs, unit_moves):
    """Unit vector to the successor minimising (edge cost + its cost-to-goal); zero at goal and unreached voxels."""
    n = masks.size
    direction = np.zeros((n, 3))
    n_moves = move_offsets.size
    for i in range(n):
        if is_goal[i] or cost[i] == np.inf:
            continue
        mask = masks[i]
        best = np.inf
        best_m = -1
        for m in range(n_moves):
            if (mask >> np.uint32(m)) & np.uint32(1) == 0:
                continue
            c = cost[i + move_offsets[m]] + move_costs[m]
            if c < best:
                best = c
                best_m = m
        direction[i, 0] = unit_moves[best_m, 0]
        direction[i, 1] = unit_moves[best_m, 1]
        direction[i, 2] = unit_moves[best_m, 2]
    return direction
