"""Inscribed ball polytopes: every vertex inside the ball, tight, the analytic cuboctahedron, its volume."""
import itertools

import numpy as np
import pytest
from scipy.spatial import ConvexHull, HalfspaceIntersection

from hfmpc.common.errors import InputError
from hfmpc.services.planner.polytope import inscribed_ball_polytope, polytope_vertices


@pytest.mark.parametrize("radius", [1.4, 2.5, 6.0, 1e-3])
def test_every_vertex_lies_in_the_ball_and_one_touches_it(radius):
    poly = inscribed_ball_polytope(radius)
    norms = np.linalg.norm(polytope_vertices(poly.normals, poly.offsets), axis=1)
    assert norms.max() <= radius * (1 + 1e-12)
    assert norms.max() >= radius * (1 - 1e-12)          # as large as the family allows: it touches the sphere


def test_vertices_are_the_analytic_cuboctahedron():
    r = 1.4
    poly = inscribed_ball_polytope(r)
    c = r / np.sqrt(2.0)
    expected = set()
    for axes in itertools.permutations(range(3), 2):
        for signs in itertools.product((1, -1), repeat=2):
            v = [0.0, 0.0, 0.0]
            v[axes[0]], v[axes[1]] = signs[0] * c, signs[1] * c
            expected.add(tuple(np.round(v, 9)))
    found = {tuple(np.round(v, 9)) for v in polytope_vertices(poly.normals, poly.offsets)}
    assert found == expected and len(found) == 12
    assert poly.inscribed_radius == pytest.approx(c)


def test_brute_force_vertices_match_scipy_halfspace_intersection():
    poly = inscribed_ball_polytope(2.5)
    hs = HalfspaceIntersection(np.hstack([poly.normals, -poly.offsets[:, None]]), np.zeros(3))
    ours = polytope_vertices(poly.normals, poly.offsets)
    theirs = np.unique(np.round(hs.intersections, 9), axis=0)
    assert len(theirs) == len(ours)
    for v in theirs:
        assert np.min(np.linalg.norm(ours - v, axis=1)) < 1e-8


def test_volume_fraction_is_the_cuboctahedron_s():
    r = 6.0
    poly = inscribed_ball_polytope(r)
    volume = ConvexHull(polytope_vertices(poly.normals, poly.offsets)).volume
    # cuboctahedron with circumradius r has edge r and volume 5√2/3 r³
    assert volume == pytest.approx(5 * np.sqrt(2) / 3 * r ** 3, rel=1e-9)
    fraction = volume / (4 / 3 * np.pi * r ** 3)
    assert fraction == pytest.approx(5 * np.sqrt(2) / (4 * np.pi), rel=1e-9)   # ≈ 0.563


def test_sampled_members_are_in_the_ball_and_the_inscribed_sphere_is_inside():
    rng = np.random.default_rng(3)
    poly = inscribed_ball_polytope(1.4)
    points = rng.uniform(-1.5, 1.5, size=(200_000, 3))
    inside = np.all(points @ poly.normals.T <= poly.offsets, axis=1)
    assert inside.sum() > 10_000
    assert np.linalg.norm(points[inside], axis=1).max() <= 1.4
    sphere = rng.normal(size=(20_000, 3))
    sphere *= poly.inscribed_radius * (1 - 1e-12) / np.linalg.norm(sphere, axis=1, keepdims=True)
    assert np.all(sphere @ poly.normals.T <= poly.offsets)


@pytest.mark.parametrize("radius", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_radius_is_an_input_error(radius):
    with pytest.raises(InputError, match="radius"):
        inscribed_ball_polytope(radius)
