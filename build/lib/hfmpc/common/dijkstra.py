"""Dijkstra guidance field (docs/methods.md): reverse 26-connected Dijkstra from the goal voxels over Ω.

Edge costs are Euclidean, h·{1, √2, √3}; a diagonal move is allowed only when every voxel of the unit block it
spans is in Ω (no corner cutting). Each voxel stores the unit vector to its minimum-cost successor, i.e. the
neighbour n minimising edge(i, n) + cost(n); exact ties go to the first move in `MOVES` order.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from hfmpc.common import _dijkstra_kernels as kernels
from hfmpc.common.errors import InputError, describe
from hfmpc.common.grid import check_spacing


@dataclass(frozen=True, eq=False)
class DijkstraSolution:
    cost: np.ndarray        # (nx, ny, nz) float64 cost-to-goal in m, inf where the goal is not reachable
    direction: np.ndarray   # (nx, ny, nz, 3) float64 unit vectors to the successor; zero at goal/unreached voxels
    seconds: float          # wall time of the solve


def check_masks(omega: np.ndarray, goal: np.ndarray) -> None:
    """Validate Ω and goal masks: same 3-D shape, bool, non-empty goal inside Ω."""
    for name, mask in (("omega", omega), ("goal", goal)):
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.ndim != 3 or 0 in mask.shape:
            raise InputError(name, describe(mask), "must be a non-empty 3-D numpy bool array")
    if goal.shape != omega.shape:
        raise InputError("goal", goal.shape, f"shape differs from omega's {omega.shape}")
    if not goal.any():
        raise InputError("goal", "no voxels", "the goal mask is empty")
    outside = np.argwhere(goal & ~omega)
    if len(outside):
        raise InputError("goal", tuple(int(i) for i in outside[0]), "goal voxel outside omega")


def solve_dijkstra(omega: np.ndarray, goal: np.ndarray, h: float) -> DijkstraSolution:
    """Cost-to-goal and successor directions over Ω (bool masks of one (nx, ny, nz) grid), spacing h in m."""
    check_masks(omega, goal)
    h = check_spacing(h)
    start = time.perf_counter()
    free = np.pad(omega, 1, constant_values=False)
    is_goal = np.pad(goal, 1, constant_values=False)
    move_offsets, block_offsets, block_sizes = kernels.move_tables(free.shape)
    move_lengths = np.sqrt(np.abs(kernels.MOVES).sum(axis=1).astype(np.float64))
    move_costs = h * move_lengths
    unit_moves = kernels.MOVES / move_lengths[:, None]
    masks = kernels._allowed_moves(free.ravel(), block_offsets, block_sizes)
    goal_indices = np.flatnonzero(is_goal)
    cost = kernels._reverse_dijkstra(masks, goal_indices, move_offsets, move_costs)
    direction = kernels._successor_directions(masks, cost, is_goal.ravel(), move_offsets, move_costs, unit_moves)
    inner = (slice(1, -1),) * 3
    cost = np.ascontiguousarray(cost.reshape(free.shape)[inner])
    direction = np.ascontiguousarray(direction.reshape(free.shape + (3,))[inner])
    seconds = time.perf_counter() - start
    cost.flags.writeable = False
    direction.flags.writeable = False
    return DijkstraSolution(cost=cost, direction=direction, seconds=seconds)

