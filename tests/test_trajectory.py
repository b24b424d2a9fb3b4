"""Segments type: exact sampling against the continuous model, slicing, joining, npz, polynomial extrema."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
from hypothesis import given, settings
from hypothesis import strategies as st

from hfmpc.common import dynamics
from hfmpc.common.errors import InputError
from hfmpc.common.trajectory import NPZ_KEYS, Segments, polynomial_max, polynomial_roots


def random_plan(seed: int, n: int = 12, dt: float | np.ndarray = 0.05, t0: float = 3.0) -> Segments:
    rng = np.random.default_rng(seed)
    x0 = np.concatenate([rng.uniform(-2, 2, 3), rng.normal(0, 1, 3), rng.normal(0, 2, 3)])
    return Segments.from_plan(x0, t0, dt, rng.normal(0, 5, (n, 3)))


def expm_state(x: np.ndarray, jerk: np.ndarray, tau: float) -> np.ndarray:
    """State after tau under constant jerk from the continuous model p' = v, v' = a, a' = j, j' = 0."""
    a_c = np.zeros((12, 12))
    a_c[0:3, 3:6] = a_c[3:6, 6:9] = a_c[6:9, 9:12] = np.eye(3)
    return (scipy.linalg.expm(a_c * tau) @ np.concatenate([x, jerk]))[:9]


def test_sample_matches_matrix_exponential_of_continuous_model():
    traj = random_plan(1, n=9, dt=np.array([0.05, 0.02, 0.1, 0.05, 0.07, 0.01, 0.05, 0.3, 0.04]))
    rng = np.random.default_rng(2)
    times = np.concatenate([rng.uniform(traj.start_s, traj.end_s, 200), traj.t0_s, [traj.end_s]])
    p, v, a, j = traj.sample(times)
    for i, t in enumerate(times):
        k = min(int(np.searchsorted(traj.t0_s, t, side="right")) - 1, len(traj) - 1)
        want = expm_state(traj.x0[k], traj.jerk[k], t - traj.t0_s[k])
        np.testing.assert_allclose(np.concatenate([p[i], v[i], a[i]]), want, rtol=1e-11, atol=1e-11)
        np.testing.assert_array_equal(j[i], traj.jerk[k])
    # the plan's own segment starts are the exact rollout: each equals expm of the previous one
    for k in range(len(traj) - 1):
        np.testing.assert_allclose(traj.x0[k + 1], expm_state(traj.x0[k], traj.jerk[k], traj.dt_s[k]),
                                   rtol=1e-11, atol=1e-11)


def in_convex_hull(points: np.ndarray, x: np.ndarray) -> float:
    """Residual of the best convex combination of `points` (K, 3) reproducing x: 0 when x is in their hull."""
    lhs = np.vstack([points.T, np.ones(len(points))])
    _, residual = scipy.optimize.nnls(lhs, np.concatenate([x, [1.0]]))
    return residual


def test_bezier_hull_of_every_stage_contains_dense_states():
    traj = random_plan(3, n=12)
    for k in range(len(traj)):
        pos_cp, vel_cp, acc_cp = dynamics.stage_control_points(traj.x0[k], traj.jerk[k], traj.dt_s[k])
        times = traj.t0_s[k] + np.linspace(0.0, traj.dt_s[k], 41)
        p, v, a, _ = traj.sample(times)
        for i in range(len(times)):
            assert in_convex_hull(pos_cp, p[i]) < 1e-9
            assert in_convex_hull(vel_cp, v[i]) < 1e-9
            assert in_convex_hull(acc_cp, a[i]) < 1e-9
        # the membership test does discriminate: a point just beyond the hull's bounding box is outside
        assert in_convex_hull(pos_cp, pos_cp.max(axis=0) + 1e-3) > 1e-4


def test_end_state_and_continuity():
    rng = np.random.default_rng(4)
    x0, jerks = rng.normal(size=9), rng.normal(size=(12, 3))
    traj = Segments.from_plan(x0, 0.0, 0.05, jerks)
    np.testing.assert_allclose(traj.end_state(), dynamics.rollout(x0, jerks, 0.05)[-1], rtol=1e-14, atol=1e-14)
    assert traj.is_continuous()
    assert traj.continuity_errors().max() < 1e-12
    bumped = traj.x0.copy()
    bumped[7, 4] += 2e-9
    broken = Segments(traj.t0_s, traj.dt_s, bumped, traj.jerk)
    errors = broken.continuity_errors()
    assert int(np.argmax(errors)) == 6 and errors[6] == pytest.approx(2e-9, rel=1e-3)
    assert not broken.is_continuous(tol=1e-9)
    assert broken.is_continuous(tol=1e-8)


def test_duration_and_times():
    traj = Segments.from_plan(np.zeros(9), 10.0, np.array([0.1, 0.2, 0.3]), np.zeros((3, 3)))
    np.testing.assert_allclose(traj.t0_s, [10.0, 10.1, 10.3])
    assert traj.start_s == 10.0 and traj.end_s == pytest.approx(10.6) and traj.duration_s == pytest.approx(0.6)
    assert len(traj) == 3


def test_slice_and_truncate_agree_with_the_original():
    traj = random_plan(5, n=12)
    part = traj.slice(3.0123, 3.4567)
    assert part.start_s == pytest.approx(3.0123) and part.end_s == pytest.approx(3.4567)
    assert part.is_continuous(tol=1e-12)
    times = np.linspace(3.0123, 3.4567, 301)
    for got, want in zip(part.sample(times), traj.sample(times)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    inner = traj.slice(3.11, 3.13)                      # inside one segment
    assert len(inner) == 1 and inner.duration_s == pytest.approx(0.02)
    np.testing.assert_allclose(inner.end_state(), np.concatenate(traj.sample(3.13)[:3]), rtol=1e-12, atol=1e-12)
    head = traj.truncate(3.1)                           # on a segment boundary: no zero-length segment
    assert len(head) == 2 and head.end_s == pytest.approx(3.1)
    boundary = float(traj.t0_s[4])
    tiny = traj.slice(boundary - 0.7e-9, boundary + 0.8e-9)   # each side shorter than the time tolerance
    assert len(tiny) == 1 and tiny.t0_s[0] == boundary
    with pytest.raises(InputError, match="t_b"):
        traj.slice(3.2, 3.2)
    with pytest.raises(InputError, match="t_a"):
        traj.slice(2.0, 3.2)


def test_concatenate_joins_in_time_and_rejects_gaps():
    a = random_plan(6, n=4, t0=0.0)
    b = Segments.from_plan(a.end_state(), a.end_s, 0.1, np.ones((3, 3)))
    joined = Segments.concatenate([a, b])
    assert len(joined) == 7 and joined.duration_s == pytest.approx(0.5)
    assert joined.is_continuous()
    np.testing.assert_allclose(joined.sample(0.35)[0], b.sample(0.35)[0], rtol=1e-14)
    late = Segments.from_plan(a.end_state(), a.end_s + 0.01, 0.1, np.ones((3, 3)))
    with pytest.raises(InputError, match=r"parts\[1\]"):
        Segments.concatenate([a, late])
    with pytest.raises(InputError, match="parts"):
        Segments.concatenate([])


def test_npz_round_trip_with_exactly_the_spec_keys(tmp_path):
    traj = random_plan(7)
    arrays = traj.to_npz_arrays()
    assert tuple(arrays) == NPZ_KEYS == ("t0", "dt", "x0", "jerk")
    np.savez(tmp_path / "traj.npz", **arrays)
    with np.load(tmp_path / "traj.npz") as data:
        back = Segments.from_npz_arrays(data)
    for name in ("t0_s", "dt_s", "x0", "jerk"):
        np.testing.assert_array_equal(getattr(back, name), getattr(traj, name))
    with pytest.raises(InputError, match="missing"):
        Segments.from_npz_arrays({k: v for k, v in arrays.items() if k != "jerk"})
    with pytest.raises(InputError, match="unknown"):
        Segments.from_npz_arrays({**arrays, "extra": np.zeros(3)})


@pytest.mark.parametrize("change, field", [
    (dict(dt_s=np.array([0.1, 0.0])), r"dt_s\[1\]"),
    (dict(t0_s=np.array([0.0, 0.2])), r"t0_s\[1\]"),
    (dict(x0=np.array([[0.0] * 9, [np.nan] + [0.0] * 8])), "x0"),
    (dict(jerk=np.zeros((2, 2))), "jerk"),
    (dict(t0_s=np.zeros(0), dt_s=np.zeros(0), x0=np.zeros((0, 9)), jerk=np.zeros((0, 3))), "t0_s"),
    (dict(t0_s=["a", "b"]), "t0_s"),
])
def test_bad_trajectory_arrays_name_the_field(change, field):
    fields = dict(t0_s=np.array([0.0, 0.1]), dt_s=np.array([0.1, 0.1]), x0=np.zeros((2, 9)), jerk=np.zeros((2, 3)))
    fields.update(change)
    with pytest.raises(InputError, match=field):
        Segments(**fields)


def test_bad_plans_and_sample_times_raise():
    with pytest.raises(InputError, match="dt_s"):
        Segments.from_plan(np.zeros(9), 0.0, -0.05, np.zeros((3, 3)))
    with pytest.raises(InputError, match="jerks"):
        Segments.from_plan(np.zeros(9), 0.0, 0.05, np.zeros((0, 3)))
    with pytest.raises(InputError, match="x0"):
        Segments.from_plan(np.zeros(6), 0.0, 0.05, np.zeros((3, 3)))
    traj = random_plan(8)
    with pytest.raises(InputError, match="t="):
        traj.sample(traj.end_s + 1e-6)
    with pytest.raises(InputError, match="t="):
        traj.sample(np.array([traj.start_s, np.nan]))


def test_sample_is_vectorised_and_the_later_segment_wins_at_a_boundary():
    traj = random_plan(9)
    p, v, a, j = traj.sample(np.full((4, 5), traj.t0_s[3]))
    assert p.shape == v.shape == a.shape == j.shape == (4, 5, 3)
    np.testing.assert_array_equal(j[0, 0], traj.jerk[3])
    np.testing.assert_allclose(p[0, 0], traj.x0[3, 0:3], rtol=0, atol=1e-15)
    assert traj.sample(traj.end_s)[0].shape == (3,)


# --- exact extrema ------------------------------------------------------------------------------------------------
def test_polynomial_roots_of_products_with_known_roots():
    # (x - 0.2)(x - 0.5)(x + 3): two roots in [0, 1]; x² (x - 1): a double root on an end, a simple root on the other
    c1 = np.polynomial.polynomial.polyfromroots([0.2, 0.5, -3.0])
    c2 = np.polynomial.polynomial.polyfromroots([0.0, 0.0, 1.0])
    roots = polynomial_roots(np.stack([c1, c2]), 0.0, 1.0)
    np.testing.assert_allclose(roots[0, :2], [0.2, 0.5], atol=1e-14)
    assert np.isnan(roots[0, 2])
    np.testing.assert_allclose(roots[1, :2], [0.0, 1.0], atol=1e-14)
    assert np.isnan(polynomial_roots(np.array([[1.0, 0.0, 1.0]]), -5, 5)).all()      # 1 + x² has no real root
    assert np.isnan(polynomial_roots(np.zeros((1, 4)), 0, 1)).all()


@settings(max_examples=150, deadline=None)
@given(st.lists(st.floats(-1.0, 2.0), min_size=1, max_size=6), st.floats(0.1, 10.0))
def test_polynomial_roots_find_every_separated_simple_root(roots, scale):
    roots = np.unique(np.round(roots, 3))
    if len(roots) > 1 and np.diff(roots).min() < 1e-2:
        return
    coeffs = scale * np.polynomial.polynomial.polyfromroots(roots)
    found = polynomial_roots(coeffs[None], 0.0, 1.0)[0]
    found = found[np.isfinite(found)]
    inside = roots[(roots >= 0.0) & (roots <= 1.0)]
    assert len(found) == len(inside)
    np.testing.assert_allclose(found, inside, atol=1e-9)


def test_polynomial_max_against_dense_sampling_and_by_hand():
    rng = np.random.default_rng(10)
    coeffs = rng.normal(size=(50, 5))
    lo, hi = rng.uniform(-1, 0, 50), rng.uniform(0, 1, 50)
    got = polynomial_max(coeffs, lo, hi)
    for k in range(50):
        x = np.linspace(lo[k], hi[k], 200001)
        dense = np.polynomial.polynomial.polyval(x, coeffs[k]).max()
        assert dense - 1e-12 <= got[k] <= dense + 1e-8
    assert polynomial_max(np.array([[0.0, 1.0, -1.0]]), 0.0, 1.0)[0] == pytest.approx(0.25, abs=1e-15)  # x - x²
    with pytest.raises(InputError, match="hi"):
        polynomial_max(np.array([[0.0, 1.0]]), 1.0, 0.0)
    with pytest.raises(InputError, match="coeffs"):
        polynomial_max(np.array([[1.0]]), 0.0, 1.0)


def test_segment_bounds_and_max_speed_against_dense_sampling():
    traj = random_plan(11, n=20, dt=0.2)
    lo, hi = traj.position_bounds()
    vmax = traj.max_speed_mps()
    amax = traj.max_acceleration_mps2()
    for k in range(len(traj)):
        p, v, a, _ = traj.sample(traj.t0_s[k] + np.linspace(0, traj.dt_s[k], 20001))
        np.testing.assert_allclose(lo[k], p.min(axis=0), atol=1e-9)
        np.testing.assert_allclose(hi[k], p.max(axis=0), atol=1e-9)
        assert vmax[k] == pytest.approx(np.linalg.norm(v, axis=1).max(), abs=1e-8)
        assert amax[k] == pytest.approx(np.linalg.norm(a, axis=1).max(), abs=1e-12)
    # by hand: v(t) = (1 - 2t, 0, 0) over 1 s has max speed 1 (at both ends), position max 0.25 at t = 0.5
    by_hand = Segments(np.zeros(1), np.ones(1), np.array([[0, 0, 0, 1, 0, 0, -2, 0, 0.0]]), np.zeros((1, 3)))
    assert by_hand.max_speed_mps()[0] == pytest.approx(1.0, abs=1e-15)
    assert by_hand.position_bounds()[1][0, 0] == pytest.approx(0.25, abs=1e-15)
    assert by_hand.position_bounds()[0][0, 0] == pytest.approx(0.0, abs=1e-15)
