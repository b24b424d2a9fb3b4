"""Reverse 26-connected Dijkstra field: costs against scipy's graph Dijkstra, corner cutting, successor directions."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from reference_fields import no_corner_cutting_edges, reference_dijkstra_cost
from hfmpc.common.dijkstra import solve_dijkstra

H = 0.25


def random_domain(seed: int, shape=(7, 6, 5), free_fraction=0.72, goals=2):
    rng = np.random.default_rng(seed)
    omega = rng.random(shape) < free_fraction
    goal = np.zeros(shape, dtype=bool)
    free = np.argwhere(omega)
    for idx in free[rng.choice(len(free), size=goals, replace=False)]:
        goal[tuple(idx)] = True
    return omega, goal


@pytest.mark.parametrize("seed", range(8))
def test_costs_match_scipy_graph_dijkstra(seed):
    omega, goal = random_domain(seed)
    solution = solve_dijkstra(omega, goal, H)
    expected = reference_dijkstra_cost(omega, goal, H)
    expected[~omega] = np.inf
    reached = np.isfinite(expected)
    assert reached.sum() > goal.sum() + 10          # the grid is connected enough to be a real test
    np.testing.assert_array_equal(np.isfinite(solution.cost), reached)
    np.testing.assert_allclose(solution.cost[reached], expected[reached], rtol=1e-12, atol=0)


def test_open_box_costs_are_3d_octile_distances():
    omega = np.ones((9, 7, 6), dtype=bool)
    goal = np.zeros_like(omega)
    goal[2, 3, 1] = True
    cost = solve_dijkstra(omega, goal, H).cost
    for idx in np.ndindex(omega.shape):
        d3, d2, d1 = sorted(abs(idx[a] - (2, 3, 1)[a]) for a in range(3))
        expected = H * (math.sqrt(3) * d3 + math.sqrt(2) * (d2 - d3) + (d1 - d2))
        assert cost[idx] == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_edge_diagonal_past_a_blocked_corner_is_not_taken():
    omega = np.ones((2, 2, 1), dtype=bool)
    omega[1, 0, 0] = False                     # blocks the corner of the (0,0) -> (1,1) diagonal
    goal = np.zeros_like(omega)
    goal[1, 1, 0] = True
    solution = solve_dijkstra(omega, goal, H)
    assert solution.cost[0, 0, 0] == pytest.approx(2 * H)          # around the corner, not sqrt(2)·H
    np.testing.assert_array_equal(solution.direction[0, 0, 0], [0.0, 1.0, 0.0])


def test_body_diagonal_through_a_partly_blocked_block_is_not_taken():
    omega = np.ones((2, 2, 2), dtype=bool)
    omega[1, 0, 0] = False
    goal = np.zeros_like(omega)
    goal[1, 1, 1] = True
    solution = solve_dijkstra(omega, goal, H)
    assert solution.cost[0, 0, 0] == pytest.approx((1 + math.sqrt(2)) * H)     # not sqrt(3)·H
    # (0,0,1), (0,1,0) and (0,1,1) all start an optimal route; the exact tie goes to the first in MOVES order
    np.testing.assert_array_equal(solution.direction[0, 0, 0], [0.0, 0.0, 1.0])


@pytest.mark.parametrize("seed", range(4))
def test_every_direction_points_to_an_allowed_successor_on_a_shortest_path(seed):
    omega, goal = random_domain(100 + seed, shape=(8, 7, 6))
    solution = solve_dijkstra(omega, goal, H)
    src, dst, length = no_corner_cutting_edges(omega, H)
    edges = {(s, d): w for s, d, w in zip(src, dst, length)}
    cost, direction = solution.cost, solution.direction
    checked = 0
    for idx in np.ndindex(omega.shape):
        d = direction[idx]
        if goal[idx] or not np.isfinite(cost[idx]):
            np.testing.assert_array_equal(d, 0.0)
            continue
        assert np.linalg.norm(d) == pytest.approx(1.0, abs=1e-15)
        move = np.rint(d / np.abs(d).max()).astype(int)
        np.testing.assert_allclose(d, move / np.linalg.norm(move), atol=1e-15)
        succ = tuple(np.array(idx) + move)
        key = (np.ravel_multi_index(idx, omega.shape), np.ravel_multi_index(succ, omega.shape))
        assert key in edges, f"{idx} -> {succ} is not an allowed move"
        assert cost[succ] < cost[idx]
        assert cost[idx] == pytest.approx(cost[succ] + edges[key], rel=1e-12)
        checked += 1
    assert checked > 100


def test_voxels_outside_omega_and_unreachable_components_get_inf_and_zero():
    omega = np.zeros((6, 3, 3), dtype=bool)
    omega[0:2] = True                  # component with the goal
    omega[4:6] = True                  # separate component
    goal = np.zeros_like(omega)
    goal[0, 1, 1] = True
    solution = solve_dijkstra(omega, goal, H)
    assert np.isfinite(solution.cost[0:2]).all()
    assert np.isinf(solution.cost[2:]).all()
    np.testing.assert_array_equal(solution.direction[2:], 0.0)
    assert (np.linalg.norm(solution.direction[0:2], axis=-1) > 0).sum() == omega[0:2].size - 1


def test_solution_is_deterministic_and_read_only():
    omega, goal = random_domain(7, shape=(12, 10, 8))
    first, second = solve_dijkstra(omega, goal, H), solve_dijkstra(omega, goal, H)
    np.testing.assert_array_equal(first.cost, second.cost)
    np.testing.assert_array_equal(first.direction, second.direction)
    assert first.seconds > 0
    with pytest.raises(ValueError):
        first.cost[0, 0, 0] = 1.0


def test_bad_input_names_the_field():
    omega, goal = random_domain(1)
    cases = [
        (lambda: solve_dijkstra(omega.astype(np.uint8), goal, H), "omega"),
        (lambda: solve_dijkstra(omega, goal[:, :, :-1], H), "goal"),
        (lambda: solve_dijkstra(omega, np.zeros_like(goal), H), "goal"),
        (lambda: solve_dijkstra(omega, goal | ~omega, H), "goal"),
        (lambda: solve_dijkstra(omega[0], goal[0], H), "omega"),
        (lambda: solve_dijkstra(omega, goal, 0.0), "h"),
        (lambda: solve_dijkstra(omega, goal, float("nan")), "h"),
        (lambda: solve_dijkstra(omega, goal, True), "h"),
    ]
    for call, field in cases:
        with pytest.raises(InputError) as info:
            call()
        assert info.value.field == field
