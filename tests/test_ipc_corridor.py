"""Safe Flight Corridors: each contains its segment and excludes every inflated obstacle (sampled densely inside
each rounded box and on its surface), on random box worlds and on the shipped scene's IPC path."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances
from hfmpc.common.scene import load_scene
from hfmpc.services.planner.ipc.config import IpcConfig
from hfmpc.services.planner.ipc.corridor import build_corridors
from hfmpc.services.planner.ipc.episode import plan_corridors
from hfmpc.services.planner.ipc.simplify import segments_clear, shortcut, split_long

SCENES = Path(__file__).resolve().parents[1] / "scenes"
WS_MIN, WS_MAX = np.zeros(3), np.array([6.0, 4.0, 3.0])
R = 0.15


def inflated_box_samples(lo: np.ndarray, hi: np.ndarray, r: float, rng: np.random.Generator,
                         count: int = 3000) -> np.ndarray:
    """Points of the rounded box {p : dist(p, [lo, hi]) <= r}: uniform in the raw box plus a ball offset of radius
    up to r (half of them exactly r: the surface, where a corridor is most likely to leak)."""
    base = rng.uniform(lo, hi, size=(count, 3))
    base[: count // 4] = np.where(rng.random((count // 4, 3)) < 0.5, lo, hi)          # raw corners and edges
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = np.where(np.arange(count) % 2 == 0, r, r * rng.random(count) ** (1 / 3))
    return base + direction * radius[:, None]


def assert_corridors_sound(corridors, path, lo, hi, rng):
    assert len(corridors) == len(path) - 1
    for s, corridor in enumerate(corridors):
        np.testing.assert_array_equal(corridor.segment, path[s:s + 2])
        np.testing.assert_allclose(np.linalg.norm(corridor.normals, axis=1), 1.0, rtol=1e-12)
        along = path[s] + np.linspace(0.0, 1.0, 50)[:, None] * (path[s + 1] - path[s])
        assert corridor.contains(along, tol=1e-9).all()
        for q in range(len(lo)):
            samples = inflated_box_samples(lo[q], hi[q], R, rng)
            assert box_distances(samples, lo[q][None], hi[q][None]).max() <= R + 1e-9
            assert not corridor.contains(samples).any(), (s, q)


@pytest.mark.parametrize("seed", range(6))
def test_random_worlds(seed):
    rng = np.random.default_rng(seed)
    lo = rng.uniform(WS_MIN, WS_MAX - 0.3, size=(7, 3))
    hi = lo + rng.uniform(0.1, 1.0, size=(7, 3))
    waypoints = rng.uniform(WS_MIN + R + 0.05, WS_MAX - R - 0.05, size=(4, 3))
    dense = split_long(waypoints, 0.02)
    clear = segments_clear(dense[:-1], dense[1:], lo, hi, WS_MIN, WS_MAX, R)
    dense = dense[: int(np.argmin(np.concatenate([clear, [False]]))) + 1]
    if len(dense) < 2:
        pytest.skip("random waypoint starts inside an inflated box")
    path = split_long(shortcut(dense, lo, hi, WS_MIN, WS_MAX, R, 0.05), 1.5)
    corridors = build_corridors(path, lo, hi, WS_MIN, WS_MAX, R, 0.6, 0.05)
    assert_corridors_sound(corridors, path, lo, hi, rng)
    # Obstacles reaching a corridor's bounding box got their own plane; the box faces come first.
    assert all(len(c.offsets) == 6 + len(c.obstacles) for c in corridors)


def test_shipped_scene_path():
    scene = load_scene(SCENES / "structured3d.toml")
    plan = plan_corridors(scene, scene.starts[7], IpcConfig())
    assert_corridors_sound(plan.corridors, plan.path, scene.obstacles_lo, scene.obstacles_hi,
                           np.random.default_rng(1))
    # Consecutive corridors overlap (both hold the shared vertex): the MPC can pass from one to the next.
    for a, b in zip(plan.corridors[:-1], plan.corridors[1:]):
        assert a.contains(a.segment[1], tol=1e-9) and b.contains(a.segment[1], tol=1e-9)


def test_plane_is_the_closest_point_plane_of_the_inflated_box():
    lo, hi = np.array([[2.0, 0.0, 0.0]]), np.array([[3.0, 1.0, 3.0]])
    path = np.array([[1.0, 1.5, 1.0], [4.0, 1.5, 1.0]])             # passes 0.5 m beside the box, parallel
    (corridor,) = build_corridors(path, lo, hi, WS_MIN, WS_MAX, R, 0.6, 0.05)
    # plane y >= 1 + r + push, push = min(shrink, (0.5 − r) / 2) = 0.05
    np.testing.assert_allclose(corridor.normals[6], [0.0, -1.0, 0.0], atol=1e-12)
    assert corridor.offsets[6] == pytest.approx(-(1.0 + R + 0.05), abs=1e-12)
    # box faces: segment bounding box grown by 0.6, cut by the inflated workspace
    np.testing.assert_allclose(corridor.offsets[:3], [4.6, 2.1, 1.6])
    np.testing.assert_allclose(corridor.offsets[3:6], [-0.4, -0.9, -0.4])


def test_segment_through_an_inflated_obstacle_is_an_error():
    lo, hi = np.array([[2.0, 0.0, 0.0]]), np.array([[3.0, 1.0, 3.0]])
    path = np.array([[1.0, 1.1, 1.0], [4.0, 1.1, 1.0]])             # 0.1 m beside the box: inside its inflation
    with pytest.raises(InputError, match="segment 0"):
        build_corridors(path, lo, hi, WS_MIN, WS_MAX, R, 0.6, 0.05)
    with pytest.raises(InputError, match="outside the inflated workspace"):
        build_corridors(np.array([[0.1, 1.0, 1.0], [1.0, 1.0, 1.0]]), lo, hi, WS_MIN, WS_MAX, R, 0.6, 0.05)
