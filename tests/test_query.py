"""Direction queries: numba kernels against the slow references, analytic cases, edges of the grid, bad input."""
from __future__ import annotations

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from reference_fields import (corridor_log_h, linear_harmonic_h, reference_dijkstra_directions,
                              reference_harmonic_directions)
from hfmpc.common.dijkstra import solve_dijkstra
from hfmpc.services.field.harmonic import solve_harmonic
from hfmpc.services.field.query import dijkstra_directions, harmonic_directions

ORIGIN = np.array([-1.0, 0.5, 2.0])
H = 0.25                # a power of two, so node coordinates and (p - origin) / h are exact


def random_log_field(rng, shape=(6, 5, 4), unsafe_fraction=0.3):
    u = rng.normal(scale=3.0, size=shape) - 5.0
    u[rng.random(shape) < unsafe_fraction] = -np.inf
    return u


def random_direction_field(rng, shape=(6, 5, 4), zero_fraction=0.3):
    d = rng.normal(size=shape + (3,))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d[rng.random(shape) < zero_fraction] = 0.0
    return d


def points_in_box(rng, shape, k):
    """Uniform points in the grid box, plus its 8 corners and points on each face."""
    hi = ORIGIN + H * np.array(shape)
    inner = ORIGIN + rng.random((k, 3)) * (hi - ORIGIN)
    lo_hi = np.stack([ORIGIN, hi])
    corners = np.array([[lo_hi[c[a], a] for a in range(3)] for c in np.ndindex(2, 2, 2)])
    faces = inner[:6].copy()
    for f in range(6):
        faces[f, f % 3] = (ORIGIN, hi)[f // 3][f % 3]
    return np.vstack([inner, corners, faces])


def box_domain(shape=(9, 8, 7), goal_at=(6, 5, 4)):
    omega = np.ones(shape, dtype=bool)
    omega[0, :, :] = omega[-1, :, :] = omega[:, 0, :] = omega[:, -1, :] = omega[:, :, 0] = omega[:, :, -1] = False
    omega[3, 1:6, 1:6] = False                          # an internal wall with a gap
    goal = np.zeros(shape, dtype=bool)
    goal[goal_at] = True
    return omega, goal


def node(idx):
    return ORIGIN + H * (np.asarray(idx, dtype=float) + 0.5)


@pytest.mark.parametrize("seed", range(5))
def test_harmonic_kernel_matches_reference_on_random_points(seed):
    rng = np.random.default_rng(seed)
    u = random_log_field(rng)
    points = points_in_box(rng, u.shape, 400)
    got = harmonic_directions(u, ORIGIN, H, points)
    want = reference_harmonic_directions(u, ORIGIN, H, points)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    norms = np.linalg.norm(got, axis=1)
    assert ((np.abs(norms - 1) < 1e-12) | (norms == 0)).all()
    assert (norms > 0).sum() > 300


@pytest.mark.parametrize("seed", range(5))
def test_dijkstra_kernel_matches_reference_on_random_points(seed):
    rng = np.random.default_rng(seed)
    d = random_direction_field(rng)
    points = points_in_box(rng, d.shape[:3], 400)
    got = dijkstra_directions(d, ORIGIN, H, points)
    want = reference_dijkstra_directions(d, ORIGIN, H, points)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert (np.linalg.norm(got, axis=1) > 0).sum() > 300


def test_harmonic_directions_do_not_depend_on_the_scale_of_h():
    # H·e^-c has the same directions as H; at c = 1000 H itself (e^-1005..) is far below the float64 range
    rng = np.random.default_rng(11)
    u = random_log_field(rng)
    points = points_in_box(rng, u.shape, 300)
    base = harmonic_directions(u, ORIGIN, H, points)
    for shift in (700.0, 1000.0, 5000.0):
        np.testing.assert_allclose(harmonic_directions(u - shift, ORIGIN, H, points), base, atol=1e-9)
    np.testing.assert_allclose(harmonic_directions(u - 1000.0, ORIGIN, H, points[:40]),
                               reference_harmonic_directions(u - 1000.0, ORIGIN, H, points[:40]), atol=1e-12)


def test_harmonic_direction_of_an_affine_h_is_its_gradient_on_nodes_faces_and_inside():
    # trilinear interpolation reproduces an affine H exactly, so its gradient is exact everywhere between the
    # first and last node centres: on nodes, on cell faces and inside cells alike
    shape = (5, 6, 4)
    grad = np.array([0.3, -0.2, 0.1])
    h_values = 10.0 + np.einsum("ijka,a->ijk", np.stack(np.indices(shape), axis=-1), grad)
    u = np.log(h_values)
    rng = np.random.default_rng(3)
    cells = rng.integers(0, np.array(shape) - 1, size=(50, 3))
    on_nodes = node(cells)
    on_faces = node(cells + np.where(np.arange(3) == rng.integers(0, 3, size=(50, 1)), 0.0, rng.random((50, 3))))
    inside = node(cells + rng.random((50, 3)))
    for points in (on_nodes, on_faces, inside):
        got = harmonic_directions(u, ORIGIN, H, points)
        np.testing.assert_allclose(got, np.broadcast_to(grad / np.linalg.norm(grad), got.shape), atol=1e-12)


def test_on_the_grid_box_faces_the_outside_counts_as_unsafe():
    u = np.zeros((4, 4, 4))                    # H = 1 on every node: only the outside makes a gradient
    hi = ORIGIN + H * 4
    mid = node((1.5, 1.5, 1.5))
    points, expected = [], []
    for axis in range(3):
        for side, face in ((+1.0, ORIGIN[axis]), (-1.0, hi[axis])):
            p = mid.copy()
            p[axis] = face
            points.append(p)
            expected.append(side * np.eye(3)[axis])
    points.append(ORIGIN.copy())
    expected.append(np.ones(3) / np.sqrt(3))
    got = harmonic_directions(u, ORIGIN, H, np.array(points))
    np.testing.assert_allclose(got, expected, atol=1e-12)
    np.testing.assert_array_equal(harmonic_directions(u, ORIGIN, H, mid[None]), 0.0)   # flat: no guidance


def test_inside_an_obstacle_guidance_is_zero():
    u = np.zeros((8, 8, 8))
    u[2:7, 2:7, 2:7] = -np.inf
    d = np.zeros((8, 8, 8, 3))
    d[..., 0] = 1.0
    d[2:7, 2:7, 2:7] = 0.0
    deep = np.array([node((3.2, 4.5, 5.9)), node((4, 4, 4)), node((2.0, 2.0, 2.0))])
    np.testing.assert_array_equal(harmonic_directions(u, ORIGIN, H, deep), 0.0)
    np.testing.assert_array_equal(dijkstra_directions(d, ORIGIN, H, deep), 0.0)
    # half a cell outside the obstacle's nodes the free corners pull outward, away from it
    edge = node((1.5, 4.0, 4.0))
    np.testing.assert_allclose(harmonic_directions(u, ORIGIN, H, edge[None]), [[-1.0, 0.0, 0.0]], atol=1e-12)


def test_next_to_the_goal_both_fields_point_into_it():
    omega, goal = box_domain()
    with np.errstate(divide="ignore"):
        u = np.log(linear_harmonic_h(omega, goal))
    dijkstra = solve_dijkstra(omega, goal, H).direction
    target = node((6, 5, 4))
    # on the 6 face-neighbour nodes the trilinear gradient is one-sided (the cell on the far side), so only
    # roughly toward the goal; inside the cells around the goal it points at it closely
    on_nodes = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    in_cells = np.array([[0.7, 0.3, -0.4], [-0.5, 0.9, 0.2], [0.5, 0.5, 0.5], [-0.6, -0.6, -0.6], [0.9, -0.1, 0.1]])
    for offsets, min_cosine in ((on_nodes, 0.7), (in_cells, 0.9)):
        points = target + H * offsets
        toward = -offsets / np.linalg.norm(offsets, axis=1, keepdims=True)
        for directions in (harmonic_directions(u, ORIGIN, H, points),
                           dijkstra_directions(dijkstra, ORIGIN, H, points)):
            cosines = np.einsum("ka,ka->k", directions, toward)
            assert (cosines > min_cosine).all(), cosines


def test_dijkstra_query_on_a_node_returns_that_nodes_direction():
    omega, goal = box_domain()
    direction = solve_dijkstra(omega, goal, H).direction
    idx = [(1, 1, 1), (2, 6, 3), (5, 1, 5), (7, 6, 5)]
    got = dijkstra_directions(direction, ORIGIN, H, node(idx))
    np.testing.assert_allclose(got, direction[tuple(np.array(idx).T)], atol=1e-15)
    # on the goal node itself every other corner has weight zero and the goal's own direction is zero
    np.testing.assert_array_equal(dijkstra_directions(direction, ORIGIN, H, node([(6, 5, 4)])), 0.0)


def test_opposite_dijkstra_directions_cancel_to_zero():
    d = np.zeros((2, 1, 1, 3))
    d[0, 0, 0] = [1.0, 0.0, 0.0]
    d[1, 0, 0] = [-1.0, 0.0, 0.0]
    np.testing.assert_array_equal(dijkstra_directions(d, ORIGIN, H, node([(0.5, 0, 0)])), 0.0)


def test_points_outside_the_grid_box_or_not_finite_are_named():
    rng = np.random.default_rng(0)
    u = random_log_field(rng)
    d = random_direction_field(rng)
    good = node([(1, 1, 1), (2, 2, 2), (3, 3, 3)])
    hi = ORIGIN + H * np.array(u.shape)
    for bad_point in (ORIGIN - [1e-9, 0, 0], hi + [0, 0, 1e-9], [np.nan, 1.0, 2.5], [np.inf, 1.0, 2.5]):
        points = good.copy()
        points[2] = bad_point
        for query, field in ((harmonic_directions, u), (dijkstra_directions, d)):
            with pytest.raises(InputError) as info:
                query(field, ORIGIN, H, points)
            assert info.value.field == "points[2]"
            np.testing.assert_array_equal(info.value.value, points[2])


def test_bad_fields_shapes_and_grids_raise_input_error():
    rng = np.random.default_rng(1)
    u = random_log_field(rng)
    d = random_direction_field(rng)
    p = node([(1, 1, 1)])
    u_nan, u_pos_inf, d_long = u.copy(), u.copy(), d.copy()
    u_nan[1, 2, 3] = np.nan
    u_pos_inf[0, 0, 1] = np.inf
    d_long[2, 2, 2] = [1.0, 1.0, 0.0]
    cases = [
        (lambda: harmonic_directions(u_nan, ORIGIN, H, p), "u[1, 2, 3]"),
        (lambda: harmonic_directions(u_pos_inf, ORIGIN, H, p), "u[0, 0, 1]"),
        (lambda: harmonic_directions(u.astype(np.float32), ORIGIN, H, p), "u"),
        (lambda: harmonic_directions(u[0], ORIGIN, H, p), "u"),
        (lambda: dijkstra_directions(d_long, ORIGIN, H, p), "direction[2, 2, 2]"),
        (lambda: dijkstra_directions(d[..., :2], ORIGIN, H, p), "direction"),
        (lambda: harmonic_directions(u, ORIGIN, H, p[:, :2]), "points"),
        (lambda: harmonic_directions(u, ORIGIN, H, p[0]), "points"),
        (lambda: harmonic_directions(u, ORIGIN, H, np.array([["a", "b", "c"]])), "points"),
        (lambda: harmonic_directions(u, ORIGIN, H, [[0.5, 1.0, 2.5], [0.5, 1.0]]), "points"),
        (lambda: harmonic_directions(u, ORIGIN[:2], H, p), "origin"),
        (lambda: harmonic_directions(u, [0.0, np.nan, 0.0], H, p), "origin"),
        (lambda: dijkstra_directions(d, ORIGIN, -H, p), "h"),
        (lambda: dijkstra_directions(d, ORIGIN, float("inf"), p), "h"),
    ]
    for call, field in cases:
        with pytest.raises(InputError) as info:
            call()
        assert info.value.field == field


def test_empty_query_gives_empty_result():
    u = np.zeros((2, 2, 2))
    assert harmonic_directions(u, ORIGIN, H, np.zeros((0, 3))).shape == (0, 3)


def serpentine_corridor(rows=13, row_len=45):
    """A one-voxel-wide corridor winding through the z = 1 plane (rows along y joined at alternate ends).

    Returns (omega, goal, path): the goal is the first cell of `path`, the route of 597 cells to its far end.
    """
    omega = np.zeros((2 * rows + 1, row_len + 2, 3), dtype=bool)
    path = []
    for r in range(rows):
        ys = range(1, row_len + 1) if r % 2 == 0 else range(row_len, 0, -1)
        path += [(2 * r + 1, y, 1) for y in ys]
        if r < rows - 1:
            path.append((2 * r + 2, ys[-1], 1))
    path = np.array(path)
    omega[tuple(path.T)] = True
    goal = np.zeros_like(omega)
    goal[tuple(path[0])] = True
    return omega, goal, path


def test_log_space_guidance_survives_a_long_corridor_where_plain_h_underflows():
    omega, goal, path = serpentine_corridor()
    along = tuple(path.T)
    centres = node(path)
    first_zero = {}
    zero_guidance = {}
    for dtype in (np.float64, np.float32):
        h_plain = linear_harmonic_h(omega, goal, dtype)
        zero = np.flatnonzero(h_plain[along] == 0.0)
        # underflow, not a bad solve: H is positive and decreasing right up to the first exact zero
        assert len(zero) > 0 and (zero == np.arange(zero[0], len(path))).all()
        assert (np.diff(h_plain[along][: zero[0]].astype(np.float64)) < 0).all()
        first_zero[dtype] = int(zero[0])
        with np.errstate(divide="ignore"):
            u_plain = np.log(h_plain.astype(np.float64))
        zero_guidance[dtype] = int((np.linalg.norm(harmonic_directions(u_plain, ORIGIN, H, centres), axis=1)
                                    == 0).sum())
    assert 400 < first_zero[np.float64] < len(path) and first_zero[np.float32] < 70
    assert 0 < zero_guidance[np.float64] < zero_guidance[np.float32]

    solution = solve_harmonic(omega, goal)
    exact = np.full(omega.shape, -np.inf)
    exact[along] = corridor_log_h(len(path))
    assert np.isneginf(solution.u[~omega]).all()
    assert np.isfinite(solution.u[along]).all() and solution.u[along][-1] < -1000     # H ~ 1e-456 at the far end
    np.testing.assert_allclose(solution.u[along], exact[along], rtol=1e-6)
    directions = harmonic_directions(solution.u, ORIGIN, H, centres)
    assert (np.linalg.norm(directions, axis=1) > 0.999).all()
    np.testing.assert_allclose(directions, harmonic_directions(exact, ORIGIN, H, centres), atol=1e-5)
