"""Polytopes inscribed in a ball: linear stand-ins for the Euclidean limits ‖v‖ ≤ v_max, ‖a‖ ≤ a_max, ‖j‖ ≤ j_max.

A polytope {x : G x ≤ h} whose vertices all lie in the ball of radius r is contained in the ball (the ball is
convex), so a QP that keeps Bézier control points in it bounds the Euclidean norm over the whole stage.

Shape: the cube ∩ octahedron family. With cube half-width c and octahedron offset |x|+|y|+|z| ≤ o, o = 2c gives
the cuboctahedron, whose 12 vertices (±c, ±c, 0)… all lie on the sphere. Within the family it has the largest
inscribed sphere (c = r/√2 ≈ 0.707 r: the bound every direction is guaranteed, here the axis directions — the
directions corridors of box scenes run along), at ~56 % of the ball's volume; the volume-optimal member (o ≈ 2.2c)
gains 4 % volume but lowers the axis bound to ≈ 0.69 r. 14 facets keep the QP small.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from hfmpc.common.errors import InputError

_CUBE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
_OCTAHEDRON_NORMALS = np.array(list(itertools.product((1.0, -1.0), repeat=3))) / np.sqrt(3.0)
# Offsets for cube half-width 1 and octahedron |x|+|y|+|z| <= 2 (the cuboctahedron), before scaling to the ball.
_UNIT_NORMALS = np.vstack([_CUBE_NORMALS, _OCTAHEDRON_NORMALS])
_UNIT_OFFSETS = np.concatenate([np.ones(6), np.full(8, 2.0 / np.sqrt(3.0))])


@dataclass(frozen=True)
class BallPolytope:
    """{x : normals @ x <= offsets}, every vertex within `radius` of the origin."""
    normals: np.ndarray     # (F, 3) unit facet normals
    offsets: np.ndarray     # (F,)
    radius: float           # the ball it is inscribed in

    @property
    def inscribed_radius(self) -> float:
        """Radius of the largest origin-centred ball inside the polytope: the bound guaranteed in every direction."""
        return float(self.offsets.min())


def polytope_vertices(normals: np.ndarray, offsets: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Vertices of {x : normals @ x <= offsets} by brute force: every facet triple's intersection that is feasible.

    Duplicates (several triples meeting at one vertex) are merged. Shape (V, 3).
    """
    normals = np.asarray(normals, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.float64)
    triples = np.array(list(itertools.combinations(range(len(normals)), 3)))
    mats = normals[triples]                                   # (T, 3, 3)
    regular = np.abs(np.linalg.det(mats)) > 1e-12
    points = np.linalg.solve(mats[regular], offsets[triples[regular]][..., None])[..., 0]
    feasible = np.all(points @ normals.T <= offsets + tol, axis=1)
    points = points[feasible]
    unique: list[np.ndarray] = []
    for p in points:
        if not any(np.max(np.abs(p - q)) <= 1e-9 for q in unique):
            unique.append(p)
    return np.array(unique)


def inscribed_ball_polytope(radius: float) -> BallPolytope:
    """The cuboctahedron of circumradius `radius` as 14 half-spaces (6 cube + 8 octahedron facets)."""
    if not np.isfinite(radius) or radius <= 0.0:
        raise InputError("radius", radius, "must be finite and > 0")
    unit_circumradius = np.linalg.norm(polytope_vertices(_UNIT_NORMALS, _UNIT_OFFSETS), axis=1).max()
    return BallPolytope(normals=_UNIT_NORMALS.copy(), offsets=_UNIT_OFFSETS * (radius / unit_circumradius),
                        radius=float(radius))
