"""Adapted IPC's A*: shortest routes against the Dijkstra field's costs and a slow heapq reference, route validity,
and clear errors."""
from __future__ import annotations

import heapq
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.grid import build_domain
from hfmpc.common.scene import load_scene
from hfmpc.common.dijkstra import solve_dijkstra
from hfmpc.services.planner.ipc.astar import astar_route, astar_voxels

H = 0.25
SCENES = Path(__file__).resolve().parents[1] / "scenes"


def reference_astar_cost(omega: np.ndarray, start: tuple, goal: tuple, h: float) -> float:
    """Plain Dijkstra (no heuristic) with heapq over the 26-connected grid without corner cutting, written from the
    definition."""
    best = {start: 0.0}
    queue = [(0.0, start)]
    while queue:
        cost, node = heapq.heappop(queue)
        if node == goal:
            return cost
        if cost > best[node]:
            continue
        for d in itertools.product((-1, 0, 1), repeat=3):
            if d == (0, 0, 0):
                continue
            block = [tuple(node[a] + e[a] for a in range(3))
                     for e in itertools.product(*[(0, dk) if dk else (0,) for dk in d])]
            if not all(all(0 <= v[a] < omega.shape[a] for a in range(3)) and omega[v] for v in block):
                continue
            nxt = tuple(node[a] + d[a] for a in range(3))
            c = cost + h * math.sqrt(sum(abs(x) for x in d))
            if c < best.get(nxt, math.inf):
                best[nxt] = c
                heapq.heappush(queue, (c, nxt))
    return math.inf


def random_case(seed: int, shape=(9, 8, 6), free_fraction=0.75):
    rng = np.random.default_rng(seed)
    omega = rng.random(shape) < free_fraction
    free = np.argwhere(omega)
    start, goal = (tuple(int(v) for v in free[i]) for i in rng.choice(len(free), size=2, replace=False))
    return omega, start, goal


def assert_valid_route(omega: np.ndarray, voxels: np.ndarray, start: tuple, goal: tuple, h: float) -> float:
    """Every step is one of the 26 moves, inside Ω with its whole unit block; returns the route length."""
    assert tuple(voxels[0]) == start and tuple(voxels[-1]) == goal
    length = 0.0
    for a, b in zip(voxels[:-1], voxels[1:]):
        d = b - a
        assert np.abs(d).max() == 1
        for e in itertools.product(*[(0, dk) if dk else (0,) for dk in d]):
            assert omega[tuple(a + np.array(e))]
        length += h * math.sqrt(np.abs(d).sum())
    return length


@pytest.mark.parametrize("seed", range(10))
def test_costs_match_the_dijkstra_field_and_the_heapq_reference(seed):
    omega, start, goal = random_case(seed)
    goal_mask = np.zeros_like(omega)
    goal_mask[goal] = True
    field_cost = solve_dijkstra(omega, goal_mask, H).cost[start]
    reference = reference_astar_cost(omega, start, goal, H)
    if not math.isfinite(reference):
        with pytest.raises(InputError, match="no route"):
            astar_voxels(omega, start, goal, H)
        assert not math.isfinite(field_cost)
        return
    route = astar_voxels(omega, start, goal, H)
    assert route.cost_m == pytest.approx(reference, rel=1e-12)
    assert route.cost_m == pytest.approx(field_cost, rel=1e-12)
    assert assert_valid_route(omega, route.voxels, start, goal, H) == pytest.approx(route.cost_m, rel=1e-12)


def test_open_grid_route_is_the_octile_distance():
    omega = np.ones((12, 9, 7), dtype=bool)
    route = astar_voxels(omega, (0, 1, 2), (11, 6, 3), 0.1)
    d1, d2, d3 = sorted((11, 5, 1))
    expected = 0.1 * (math.sqrt(3) * d1 + math.sqrt(2) * (d2 - d1) + (d3 - d2))
    assert route.cost_m == pytest.approx(expected, rel=1e-12)
    # The admissible heuristic is exact here: A* settles only nodes on optimal routes, far fewer than the grid.
    assert route.expanded < omega.size // 4


def test_wall_forces_the_route_through_its_hole():
    omega = np.ones((9, 9, 3), dtype=bool)
    omega[4, :, :] = False
    omega[4, 7, 1] = True                       # the only hole
    route = astar_voxels(omega, (0, 1, 1), (8, 1, 1), 1.0)
    assert [4, 7, 1] in route.voxels.tolist()
    assert_valid_route(omega, route.voxels, (0, 1, 1), (8, 1, 1), 1.0)


@pytest.mark.parametrize("start, goal, needle", [
    ((0, 0, 0), (5, 0, 0), "goal"),             # outside the grid
    ((1, 1, 1), (2, 2, 2), "start"),            # start not free
    ((0.5, 0, 0), (2, 0, 0), "start"),          # not integer
])
def test_bad_voxels_are_named(start, goal, needle):
    omega = np.ones((3, 3, 3), dtype=bool)
    omega[1, 1, 1] = False
    with pytest.raises(InputError, match=needle):
        astar_voxels(omega, start, goal, 1.0)


def test_bad_mask_and_spacing():
    with pytest.raises(InputError, match="omega"):
        astar_voxels(np.ones((3, 3)), (0, 0), (1, 1), 1.0)
    with pytest.raises(InputError, match="h"):
        astar_voxels(np.ones((3, 3, 3), dtype=bool), (0, 0, 0), (1, 1, 1), float("nan"))


def test_positions_outside_omega_are_refused():
    scene = load_scene(SCENES / "arena.toml")
    domain = build_domain(scene)
    with pytest.raises(InputError, match="start"):
        astar_route(domain, [0.5, 0.5, 0.5], scene.goal.center)        # inside an arena box
    with pytest.raises(InputError, match="goal"):
        astar_route(domain, scene.starts[0], [1.4, 1.4, 0.05])          # below the inflated floor
    route = astar_route(domain, scene.starts[0], scene.goal.center)
    assert route.cost_m >= np.linalg.norm(scene.goal.center - scene.starts[0]) - 2 * domain.grid.h
