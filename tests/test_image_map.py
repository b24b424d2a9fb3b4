"""Image maps: pixel rectangles cover the obstacle pixels exactly, world coordinates follow docs/reference.md"""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hfmpc.common.image_map import image_goal_rectangles, image_obstacle_boxes, pixel_rectangles


def _coverage(rects: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    count = np.zeros(shape, dtype=np.int64)
    for r0, r1, c0, c1 in rects:
        count[r0:r1, c0:c1] += 1
    return count


@settings(max_examples=200, deadline=None)
@given(arrays(bool, st.tuples(st.integers(1, 12), st.integers(1, 12))))
def test_rectangles_cover_every_true_pixel_exactly_once(mask):
    rects = pixel_rectangles(mask)
    assert np.all(rects[:, 0] < rects[:, 1]) and np.all(rects[:, 2] < rects[:, 3])
    np.testing.assert_array_equal(_coverage(rects, mask.shape), mask.astype(np.int64))


def test_rectangles_merge_runs():
    mask = np.zeros((20, 30), dtype=bool)
    mask[2:9, 3:17] = True        # one block
    mask[12:14, :] = True         # a full-width bar
    mask[:, 25:27] = True         # a full-height bar crossing it
    rects = pixel_rectangles(mask)
    np.testing.assert_array_equal(_coverage(rects, mask.shape), mask.astype(np.int64))
    assert len(rects) <= 5
    assert len(pixel_rectangles(np.ones((50, 40), dtype=bool))) == 1
    assert len(pixel_rectangles(np.zeros((5, 5), dtype=bool))) == 0


def test_world_boxes_follow_row_zero_is_top():
    grey = np.full((4, 5), 128, dtype=np.uint8)
    grey[0, 1] = 0            # top row, second column
    grey[3, 4] = 255          # bottom row, last column
    lo, hi = image_obstacle_boxes(grey, 0.5, np.array([10.0, 20.0]), (0.2, 1.8))
    np.testing.assert_allclose(lo, [[10.5, 21.5, 0.2]])
    np.testing.assert_allclose(hi, [[11.0, 22.0, 1.8]])
    goal = image_goal_rectangles(grey, 0.5, np.array([10.0, 20.0]))
    np.testing.assert_allclose(goal, [[[12.0, 20.0], [12.5, 20.5]]])
