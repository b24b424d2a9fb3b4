"""Adapted IPC's path simplification: exact segment–box distances against a slow reference, collinear pruning,
and shortcuts that stay clear of every inflated obstacle in continuous space."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances
from hfmpc.services.planner.ipc.simplify import (prune_collinear, route_polyline, segment_box_closest, segments_clear,
                                           shortcut, split_long)

WS_MIN, WS_MAX = np.zeros(3), np.array([6.0, 4.0, 3.0])


def reference_segment_box_distance(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Distance to a convex set is convex along a segment: the best of 1001 samples, refined by golden-section
    search on the bracket around it."""
    def f(t: np.ndarray) -> np.ndarray:
        return box_distances(a + np.asarray(t)[..., None] * (b - a), lo[None], hi[None])[..., 0]
    grid = np.linspace(0.0, 1.0, 1001)
    k = int(np.argmin(f(grid)))
    x0, x1 = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    g = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(60):
        c, d = x1 - g * (x1 - x0), x0 + g * (x1 - x0)
        if f(c) <= f(d):
            x1 = d
        else:
            x0 = c
    return float(min(f(grid[k]), f(0.5 * (x0 + x1))))


def random_boxes(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    lo = rng.uniform(WS_MIN, WS_MAX - 0.3, size=(count, 3))
    return lo, lo + rng.uniform(0.05, 1.2, size=(count, 3))


@pytest.mark.parametrize("seed", range(5))
def test_segment_box_distance_matches_the_reference(seed):
    rng = np.random.default_rng(seed)
    lo, hi = random_boxes(rng, 6)
    a, b = rng.uniform(WS_MIN, WS_MAX, size=(8, 3)), rng.uniform(WS_MIN, WS_MAX, size=(8, 3))
    dist, t = segment_box_closest(a, b, lo, hi)
    for s in range(len(a)):
        for q in range(len(lo)):
            assert dist[s, q] == pytest.approx(reference_segment_box_distance(a[s], b[s], lo[q], hi[q]),
                                               abs=1e-9)
            # t is where the minimum is attained.
            at_t = box_distances(a[s] + t[s, q] * (b[s] - a[s]), lo[q][None], hi[q][None])[0]
            assert at_t == pytest.approx(dist[s, q], abs=1e-12)


def test_segment_box_distance_analytic_cases():
    lo, hi = np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 1.0, 1.0]])
    cases = [  # (a, b, distance)
        ([-1.0, 2.0, 0.5], [2.0, 2.0, 0.5], 1.0),                   # parallel to a face
        ([2.0, 3.0, 0.5], [3.0, 2.0, 0.5], math.sqrt(2.0) * 1.5),   # past the (1, 1) edge: closest at t = 1/2
        ([0.5, 0.5, -1.0], [0.5, 0.5, 2.0], 0.0),                   # through the box
        ([1.5, 1.5, 1.5], [1.5, 1.5, 1.5], math.sqrt(0.75)),         # a point
    ]
    for a, b, expected in cases:
        dist, _ = segment_box_closest([a], [b], lo, hi)
        assert dist[0, 0] == pytest.approx(expected, abs=1e-12)


def test_prune_collinear_keeps_only_turns():
    voxels = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 1, 0], [4, 2, 0], [4, 3, 0], [4, 3, 1]])
    assert prune_collinear(voxels).tolist() == [0, 2, 4, 5, 6]
    assert prune_collinear(voxels[:2]).tolist() == [0, 1]
    with pytest.raises(InputError, match="voxels"):
        prune_collinear(np.zeros((0, 3)))


def test_route_polyline_runs_start_centres_goal():
    voxels = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 1, 0]])
    poly = route_polyline([0.1, 0.1, 0.1], [0.7, 0.9, 0.3], voxels, np.zeros(3), 0.4)
    np.testing.assert_allclose(poly, [[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [1.0, 0.2, 0.2], [1.0, 0.6, 0.2],
                                      [0.7, 0.9, 0.3]])
    on_centre = route_polyline([0.2, 0.2, 0.2], [1.0, 0.6, 0.2], voxels, np.zeros(3), 0.4)
    np.testing.assert_allclose(on_centre, [[0.2, 0.2, 0.2], [1.0, 0.2, 0.2], [1.0, 0.6, 0.2]])


def test_split_long_cuts_into_equal_pieces():
    out = split_long(np.array([[0.0, 0, 0], [3.0, 0, 0], [3.0, 0.5, 0]]), 1.0)
    np.testing.assert_allclose(out, [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [3, 0.5, 0]], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(1, 8))
def test_shortcuts_stay_clear_of_every_inflated_obstacle(seed, count):
    """A random free polyline (dense enough that its own segments are clear) shortcut: each resulting segment keeps
    more than r from every box (exact distances, checked again by the reference) and is inside the inflated
    workspace; the result starts and ends where the polyline does and is no longer than it."""
    rng = np.random.default_rng(seed)
    r = 0.15
    lo, hi = random_boxes(rng, count)
    waypoints = rng.uniform(WS_MIN + r + 0.05, WS_MAX - r - 0.05, size=(5, 3))
    dense = split_long(waypoints, 0.02)
    clear = np.concatenate([[True], segments_clear(dense[:-1], dense[1:], lo, hi, WS_MIN, WS_MAX, r)])
    if not clear.all():                      # keep the free prefix; skip cases that block right at the start
        dense = dense[:int(np.argmin(clear))]
    if len(dense) < 2:
        return
    path = shortcut(dense, lo, hi, WS_MIN, WS_MAX, r, 0.05)
    np.testing.assert_array_equal(path[0], dense[0])
    np.testing.assert_array_equal(path[-1], dense[-1])
    assert len(path) <= len(dense)
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).sum() <= np.linalg.norm(np.diff(dense, axis=0),
                                                                                axis=1).sum() + 1e-9
    assert np.all((path > WS_MIN + r) & (path < WS_MAX - r))
    for a, b in zip(path[:-1], path[1:]):
        for q in range(len(lo)):
            assert reference_segment_box_distance(a, b, lo[q], hi[q]) > r - 1e-9


def test_shortcut_goes_straight_when_nothing_is_in_the_way_and_around_when_something_is():
    poly = np.array([[0.5, 0.5, 1.0], [1.5, 0.5, 1.0], [2.5, 0.5, 1.0], [2.5, 2.0, 1.0], [5.0, 2.0, 1.0]])
    none = np.zeros((0, 3))
    np.testing.assert_array_equal(shortcut(poly, none, none, WS_MIN, WS_MAX, 0.15, 0.05), poly[[0, -1]])
    lo, hi = np.array([[3.0, 0.0, 0.0]]), np.array([[3.5, 1.7, 3.0]])        # blocks the straight line
    path = shortcut(poly, lo, hi, WS_MIN, WS_MAX, 0.15, 0.05)
    assert len(path) == 3
    assert segments_clear(path[:-1], path[1:], lo, hi, WS_MIN, WS_MAX, 0.2).all()


def test_a_blocked_polyline_is_an_error_naming_the_segment():
    poly = np.array([[0.5, 0.5, 1.0], [3.0, 0.5, 1.0]])
    lo, hi = np.array([[1.0, 0.0, 0.0]]), np.array([[1.5, 4.0, 3.0]])
    with pytest.raises(InputError, match="path"):
        shortcut(poly, lo, hi, WS_MIN, WS_MAX, 0.15, 0.05)
