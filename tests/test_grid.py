"""Voxel grid and domain (docs/methods.md) against a slow every-cell × every-box reference and analytic cases."""
from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances, workspace_face_distance
from hfmpc.common.grid import Domain, VoxelGrid, build_domain
from hfmpc.common.scene import GoalRegion, Scene, Vehicle, load_scene

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def make_scene(ws_min, ws_max, lo, hi, goal, goal_radius=0.3, h=0.1, body=0.1, margin=0.05,
               goal_pixels=None) -> Scene:
    lo = np.array(lo, dtype=float).reshape(-1, 3)
    return Scene(name="t", workspace_min=np.array(ws_min, float), workspace_max=np.array(ws_max, float),
                 vehicle=Vehicle(body, margin), resolution=h, goal=GoalRegion(np.array(goal, float), goal_radius),
                 obstacle_names=tuple(f"b{i}" for i in range(len(lo))), obstacles_lo=lo,
                 obstacles_hi=np.array(hi, dtype=float).reshape(-1, 3), starts=np.zeros((0, 3)),
                 goal_pixels_xy=np.zeros((0, 2, 2)) if goal_pixels is None else np.array(goal_pixels, float))


def reference_domain(scene: Scene, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """unsafe, goal, omega by brute force: every centre against every box, flood fill by hand."""
    shape = tuple(int(np.ceil((scene.workspace_max[a] - scene.workspace_min[a]) / h - 1e-9)) for a in range(3))
    idx = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), axis=-1)
    centers = scene.workspace_min + h * (idx + 0.5)
    r = scene.vehicle.inflation
    unsafe = workspace_face_distance(centers, scene.workspace_min, scene.workspace_max) <= r + 1e-9
    if len(scene.obstacles_lo):
        unsafe |= (box_distances(centers, scene.obstacles_lo, scene.obstacles_hi) <= r + 1e-9).any(axis=-1)
    goal = (np.linalg.norm(centers - scene.goal.center, axis=-1) <= scene.goal.radius) & ~unsafe
    omega = np.zeros(shape, dtype=bool)
    queue = deque(map(tuple, np.argwhere(goal)))
    for cell in queue:
        omega[cell] = True
    while queue:
        cell = queue.popleft()
        for axis in range(3):
            for step in (-1, 1):
                n = list(cell)
                n[axis] += step
                n = tuple(n)
                if 0 <= n[axis] < shape[axis] and not unsafe[n] and not omega[n]:
                    omega[n] = True
                    queue.append(n)
    return unsafe, goal, omega


def random_scene(seed: int) -> tuple[Scene, float]:
    rng = np.random.default_rng(seed)
    ws_min = rng.uniform(-1, 1, 3)
    ws_max = ws_min + rng.uniform(1.0, 2.2, 3)
    n = int(rng.integers(1, 9))
    centre = rng.uniform(ws_min - 0.2, ws_max + 0.2, (n, 3))     # some boxes stick out of the workspace
    half = rng.uniform(0.02, 0.4, (n, 3))
    h = float(rng.uniform(0.06, 0.13))
    goal = ws_min + 0.5 * (ws_max - ws_min)
    keep = box_distances(goal, centre - half, centre + half) > 0.6   # keep the goal free
    return make_scene(ws_min, ws_max, centre[keep] - half[keep], centre[keep] + half[keep], goal, 0.35, h), h


@pytest.mark.parametrize("seed", range(8))
def test_domain_matches_brute_force_reference(seed):
    scene, h = random_scene(seed)
    d = build_domain(scene)
    unsafe, goal, omega = reference_domain(scene, h)
    assert d.grid.shape == unsafe.shape
    np.testing.assert_array_equal(d.unsafe, unsafe)
    np.testing.assert_array_equal(d.goal, goal)
    np.testing.assert_array_equal(d.omega, omega)
    assert d.inflation == pytest.approx(0.15)


def test_resolution_override_matches_reference():
    scene, _ = random_scene(42)
    d = build_domain(scene, 0.07)
    unsafe, goal, omega = reference_domain(scene, 0.07)
    assert d.grid.h == 0.07
    np.testing.assert_array_equal(d.unsafe, unsafe)
    np.testing.assert_array_equal(d.omega, omega)


def test_workspace_only_analytic_count():
    # centres 0.05..0.95; safe iff farther than r = 0.15 from both faces: 0.25..0.75 -> 6 per axis.
    # 0.15 and 0.85 are exactly r away (ties, unsafe); voxels unsafe only through such ties: 8³ − 6³
    d = build_domain(make_scene([0, 0, 0], [1, 1, 1], [], [], [0.5, 0.5, 0.5]))
    assert d.grid.shape == (10, 10, 10)
    assert np.count_nonzero(~d.unsafe) == 6 ** 3 == np.count_nonzero(d.omega)
    assert d.free_volume_m3 == pytest.approx(216e-3)
    assert d.near_ties == 8 ** 3 - 6 ** 3
    # h = 0.08: 13 cells (the last one pokes out), centres 0.04..1.0, safe 0.20..0.84 -> 9 per axis, no ties
    d = build_domain(make_scene([0, 0, 0], [1, 1, 1], [], [], [0.5, 0.5, 0.5], h=0.08))
    assert d.grid.shape == (13, 13, 13)
    assert d.near_ties == 0 and np.count_nonzero(~d.unsafe) == 9 ** 3


def test_rounded_inflation_not_a_grown_box():
    # a thin box along z; a centre diagonal from its edge at distance 0.14 < r is unsafe, 0.16 is not, although
    # both are within r of the box per axis (the per-axis grown box would mark both unsafe)
    s = make_scene([0, 0, 0], [2, 2, 1], [[0.0, 0.0, 0.0]], [[0.9, 0.9, 1.0]], [1.7, 1.7, 0.5], h=0.1)
    d = build_domain(s)
    c0, c1 = d.grid.axis_centers(0), d.grid.axis_centers(1)
    i, j = int(np.argmin(abs(c0 - 1.0))), int(np.argmin(abs(c1 - 1.0)))   # centre (0.95/1.05, ...)
    gap = np.hypot(c0[i] - 0.9, c1[j] - 0.9)
    assert d.unsafe[i, j, 5] == (gap <= 0.15)
    k = int(np.argmin(abs(c0 - 1.05)))
    assert np.hypot(c0[k] - 0.9, c1[k] - 0.9) == pytest.approx(np.hypot(0.15, 0.15))
    assert not d.unsafe[k, k, 5]                     # 0.212 m from the edge: free (a grown box says unsafe)
    assert d.unsafe[k, int(np.argmin(abs(c1 - 0.85))), 5]   # beside the face, 0.15 away in x: tie -> unsafe


def test_ties_are_unsafe_and_counted():
    # h = 0.3, r = 0.15 = h/2: the outer layer is exactly r from the faces
    d = build_domain(make_scene([0, 0, 0], [1.2, 1.2, 1.2], [], [], [0.6, 0.6, 0.6], goal_radius=0.3, h=0.3))
    assert d.grid.shape == (4, 4, 4)
    assert np.count_nonzero(~d.unsafe) == 8
    assert d.near_ties == 64 - 8
    # a box face 0.15 from centres adds ties only where nothing else makes them unsafe
    d2 = build_domain(make_scene([0, 0, 0], [2.4, 2.4, 2.4], [[0.0, 0.0, 0.0]], [[1.2, 2.4, 2.4]],
                                 [1.8, 1.2, 1.2], goal_radius=0.3, h=0.3))
    assert np.all(d2.unsafe[4])                    # centre x = 1.35, 0.15 from the box face at 1.2
    # free: x in {1.65, 1.95} and y, z in 0.45..1.95 (6 each); ties: every other voxel of layers x >= 1.35
    assert np.count_nonzero(~d2.unsafe) == 2 * 6 * 6
    assert d2.near_ties == 4 * 8 * 8 - 2 * 6 * 6


def test_omega_excludes_an_enclosed_free_pocket():
    # a hollow shell: six slabs around [1, 2]^3 leave a free pocket inside, not connected to the goal
    lo = [[0.8, 0.8, 0.8], [0.8, 0.8, 2.0], [0.8, 0.8, 0.8], [0.8, 2.0, 0.8], [0.8, 0.8, 0.8], [2.0, 0.8, 0.8]]
    hi = [[2.2, 2.2, 1.0], [2.2, 2.2, 2.2], [2.2, 1.0, 2.2], [2.2, 2.2, 2.2], [1.0, 2.2, 2.2], [2.2, 2.2, 2.2]]
    s = make_scene([0, 0, 0], [3, 3, 3], lo, hi, [2.6, 2.6, 2.6], h=0.1)
    d = build_domain(s)
    pocket = np.array([1.5, 1.5, 1.5])
    inside = tuple(d.grid.voxel_of(pocket))
    assert not d.unsafe[inside] and not d.omega[inside]
    assert d.omega[tuple(d.grid.voxel_of([0.5, 0.5, 0.5]))]
    free, omega = ~d.unsafe, d.omega
    assert np.count_nonzero(free & ~omega) > 0
    assert not d.in_omega(pocket)
    with pytest.raises(InputError) as info:
        d.require_in_omega(np.array([[0.5, 0.5, 0.5], pocket]), "start")
    assert info.value.field == "start[1]" and info.value.value == [1.5, 1.5, 1.5]
    _, _, ref_omega = reference_domain(s, 0.1)
    np.testing.assert_array_equal(omega, ref_omega)


def test_goal_without_free_voxels_is_an_error_naming_the_goal():
    # the goal sits in a slit narrower than 2 r: the loader's centre check passes, no voxel is free
    s = make_scene([0, 0, 0], [2, 2, 2], [[0.0, 0.0, 0.0], [1.22, 0.0, 0.0]], [[0.98, 1.5, 2], [2, 1.5, 2]],
                   [1.1, 0.5, 1.0], goal_radius=0.05)
    with pytest.raises(InputError) as info:
        build_domain(s)
    assert info.value.field == "goal.center" and info.value.value == [1.1, 0.5, 1.0]


def test_no_free_voxel_at_all_is_an_error():
    with pytest.raises(InputError, match="no free voxel"):
        build_domain(make_scene([0, 0, 0], [0.3, 0.3, 0.3], [], [], [0.15, 0.15, 0.15], h=0.1))


def test_image_goal_rectangles_add_goal_voxels():
    s = make_scene([0, 0, 0], [2, 2, 1], [], [], [0.5, 0.5, 0.5], goal_radius=0.1,
                   goal_pixels=[[[1.4, 1.4], [1.6, 1.6]]])
    d = build_domain(s)
    c = [d.grid.axis_centers(a) for a in range(3)]
    over = ((c[0] >= 1.4) & (c[0] < 1.6))[:, None, None] & ((c[1] >= 1.4) & (c[1] < 1.6))[None, :, None]
    expected = np.broadcast_to(over, d.grid.shape) & ~d.unsafe
    ball = np.linalg.norm(d.grid.centers() - s.goal.center, axis=-1) <= 0.1
    np.testing.assert_array_equal(d.goal, expected | (ball & ~d.unsafe))
    assert np.count_nonzero(expected) == 2 * 2 * 6     # x 1.45, 1.55; y the same; z 0.25..0.75


@pytest.mark.parametrize("bad", [0.0, -0.1, float("nan"), float("inf"), True, "0.1"])
def test_bad_resolution_is_an_input_error(bad):
    with pytest.raises(InputError) as info:
        build_domain(make_scene([0, 0, 0], [1, 1, 1], [], [], [0.5, 0.5, 0.5]), bad)
    assert info.value.field == "resolution"


# --------------------------------------------------------------------------------------------------- VoxelGrid

def test_grid_shape_tolerates_float_division():
    g = VoxelGrid.covering(np.array([0.0, -3.0, 0.0]), np.array([12.0, 3.0, 3.0]), 0.08)
    assert g.shape == (150, 75, 38)
    np.testing.assert_allclose(g.upper, [12.0, 3.0, 3.04])


def test_centers_voxel_of_and_contains():
    g = VoxelGrid(origin=np.array([1.0, -2.0, 0.5]), h=0.25, shape=(4, 3, 2))
    centers = g.centers()
    assert centers.shape == (4, 3, 2, 3)
    np.testing.assert_allclose(centers[2, 1, 0], [1.0 + 0.625, -2.0 + 0.375, 0.5 + 0.125])
    idx = g.voxel_of(centers.reshape(-1, 3))
    np.testing.assert_array_equal(idx, np.argwhere(np.ones(g.shape, dtype=bool)))
    np.testing.assert_array_equal(g.voxel_of([1.0, -2.0, 0.5]), [0, 0, 0])     # min corner belongs to voxel 0
    points = np.array([[1.0, -2.0, 0.5], [2.0, -2.0, 0.5], [1.99, -1.26, 0.99], [0.99, -1.5, 0.6]])
    assert g.contains(points).tolist() == [True, False, True, False]          # the max face is outside
    with pytest.raises(InputError) as info:
        g.voxel_of(points, "start")
    assert info.value.field == "start[1]" and info.value.value == [2.0, -2.0, 0.5]
    with pytest.raises(InputError) as info:
        g.voxel_of([9.0, 9.0, 9.0], "goal")
    assert info.value.field == "goal"


@pytest.mark.parametrize("kwargs, field", [
    ({"origin": [0, 0], "h": 0.1, "shape": (1, 1, 1)}, "grid.origin"),
    ({"origin": [0, 0, np.nan], "h": 0.1, "shape": (1, 1, 1)}, "grid.origin"),
    ({"origin": [0, 0, 0], "h": 0.0, "shape": (1, 1, 1)}, "grid.h"),
    ({"origin": [0, 0, 0], "h": 0.1, "shape": (1, 0, 1)}, "grid.shape"),
    ({"origin": [0, 0, 0], "h": 0.1, "shape": (1, 1)}, "grid.shape"),
])
def test_grid_validation(kwargs, field):
    with pytest.raises(InputError) as info:
        VoxelGrid(**kwargs)
    assert info.value.field == field


def test_in_omega_outside_grid_is_false_and_nan_is_an_error():
    d = build_domain(make_scene([0, 0, 0], [1, 1, 1], [], [], [0.5, 0.5, 0.5]))
    assert d.in_omega(np.array([[0.5, 0.5, 0.5], [5, 5, 5], [0.05, 0.5, 0.5]])).tolist() == [True, False, False]
    with pytest.raises(InputError) as info:
        d.in_omega(np.array([[0.5, 0.5, 0.5], [np.nan, 0, 0]]))
    assert info.value.field == "points[1]"
    with pytest.raises(InputError):
        d.in_omega(np.zeros((2, 2)))
    assert isinstance(d, Domain) and not d.omega.flags.writeable


@pytest.mark.slow
def test_structured3d_fine_grid_matches_reference_slab_by_slab():
    """The h = 0.04 benchmark grid (3.4 M cells) against the brute-force unsafe mask, in x slabs."""
    s = load_scene(SCENES / "structured3d.toml")
    d = build_domain(s, 0.04)
    g = d.grid
    r = s.vehicle.inflation
    for i0 in range(0, g.shape[0], 25):
        idx = np.stack(np.meshgrid(np.arange(i0, min(i0 + 25, g.shape[0])), np.arange(g.shape[1]),
                                   np.arange(g.shape[2]), indexing="ij"), axis=-1)
        centers = g.origin + g.h * (idx + 0.5)
        unsafe = workspace_face_distance(centers, s.workspace_min, s.workspace_max) <= r + 1e-9
        unsafe |= (box_distances(centers, s.obstacles_lo, s.obstacles_hi) <= r + 1e-9).any(axis=-1)
        np.testing.assert_array_equal(d.unsafe[i0:i0 + 25], unsafe)
