"""The fine-level and guess kernels of the harmonic solvers (services/field/_harmonic_kernels and _guess_kernels)
against slow numpy/python references, on padded problems (tests/harmonic_problems.py); the Galerkin kernels are in
tests/test_galerkin_kernels.py."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import logsumexp

from hfmpc.services.field import _guess_kernels as N
from hfmpc.services.field import _harmonic_kernels as K
from harmonic_problems import STEPS, fine_setup, interior, neighbours, pad, random_problem

LOG6 = math.log(6.0)


def ref_log_residual(u: np.ndarray, free: np.ndarray) -> float:
    with np.errstate(invalid="ignore", divide="ignore"):
        v = logsumexp(neighbours(u), axis=0) - LOG6
        r = np.abs(np.expm1(v - interior(u)))
    mask = interior(free) & np.isfinite(interior(u))
    r = np.where(np.isneginf(v), 1.0, r)
    return float(r[mask].max()) if mask.any() else 0.0


# ---------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(5))
def test_log_residual_matches_numpy(seed):
    u, free = random_problem(np.random.default_rng(seed))
    u[1, 1, 1] = -np.inf                                 # a free voxel with H = 0 is excluded
    assert K._log_residual(u, free) == pytest.approx(ref_log_residual(u, free), rel=1e-12)


def chain_solution(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A straight 1-voxel chain along x: each free voxel has 2 free neighbours, so H_i = (H_i-1 + H_i+1) / 6 and
    H = exp(−k i) with 2 cosh k = 6 is exact; both chain ends are fixed at that value. u reaches −1.76 n."""
    k = math.acosh(3.0)
    u = np.full((n + 2, 3, 3), -np.inf)
    u[:, 1, 1] = -k * np.arange(n + 2)
    free = np.zeros(u.shape, dtype=np.bool_)
    free[1:-1, 1, 1] = True
    return u, free


def test_log_residual_of_an_exact_solution_far_below_float64_range():
    u, free = chain_solution(1200)
    assert u[free].min() < -2000                          # H = exp(u) is 0 in float64 over most of the chain
    assert K._log_residual(u, free) < 1e-12
    u[600, 1, 1] += 1e-6                                  # a relative error of 1e-6 in H, 1e-260 below float64
    assert K._log_residual(u, free) == pytest.approx(ref_log_residual(u, free), rel=1e-9)
    assert 0.9e-6 < K._log_residual(u, free) < 1.1e-6


def ref_reference_sweep(u: np.ndarray, free: np.ndarray) -> float:
    """Plain python lexicographic sweep, ix slowest."""
    max_du = 0.0
    nx, ny, nz = u.shape
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                if not free[i, j, k]:
                    continue
                nb = [u[i + dx, j + dy, k + dz] for dx, dy, dz in STEPS]
                v = -np.inf if max(nb) == -np.inf else float(logsumexp(nb)) - LOG6
                old = u[i, j, k]
                if v != old:
                    max_du = max(max_du, abs(v - old) if old != -np.inf else np.inf)
                u[i, j, k] = v
    return max_du


@pytest.mark.parametrize("seed", range(4))
def test_reference_sweep_matches_python(seed):
    u, free = random_problem(np.random.default_rng(seed))
    u[free & (np.random.default_rng(seed + 9).random(u.shape) < 0.3)] = -np.inf
    got, want = u.copy(), u.copy()
    for _ in range(3):
        du_got = K._reference_sweep(got, free)
        du_want = ref_reference_sweep(want, free)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        assert du_got == pytest.approx(du_want, rel=1e-12)


def ref_closure(s: np.ndarray, free: np.ndarray) -> np.ndarray:
    s = s.copy()
    while True:
        with np.errstate(invalid="ignore"):
            best = neighbours(s).max(axis=0) - LOG6
        new = interior(s).copy()
        f = interior(free)
        new[f] = np.maximum(new[f], best[f])
        if np.array_equal(new, interior(s)):
            return s
        s[1:-1, 1:-1, 1:-1] = new


@pytest.mark.parametrize("seed", range(5))
def test_closure_matches_brute_force_fixed_point(seed):
    rng = np.random.default_rng(seed)
    s, free = random_problem(rng, shape=(9, 8, 6))
    s[free & (rng.random(s.shape) < 0.6)] = -np.inf      # many holes to fill
    got = s.copy()
    N._closure(got, free)
    np.testing.assert_array_equal(got, ref_closure(s, free))
    assert np.array_equal(got[~free], s[~free])          # fixed voxels untouched


def test_closure_fills_a_long_corridor_with_the_single_neighbour_bound():
    free = np.zeros((3, 3, 2002), dtype=np.bool_)
    free[1, 1, 2:-1] = True
    s = np.full(free.shape, -np.inf)
    s[1, 1, 1] = 0.0
    N._closure(s, free)
    np.testing.assert_allclose(s[1, 1, 2:-1], -LOG6 * np.arange(1, 2000), rtol=1e-13)


def ref_coarsen(val: np.ndarray, free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blocks of the interior, with the array extended by fixed H = 0 voxels to even sizes."""
    v, f = interior(val), interior(free)
    shape = tuple(2 * ((n + 1) // 2) for n in v.shape)
    ve = np.full(shape, -np.inf)
    fe = np.zeros(shape, dtype=np.bool_)
    ve[:v.shape[0], :v.shape[1], :v.shape[2]] = v
    fe[:v.shape[0], :v.shape[1], :v.shape[2]] = f
    blocks = lambda a: a.reshape(shape[0] // 2, 2, shape[1] // 2, 2, shape[2] // 2, 2).transpose(0, 2, 4, 1, 3, 5) \
        .reshape(shape[0] // 2, shape[1] // 2, shape[2] // 2, 8)
    vb, fb = blocks(ve), blocks(fe)
    cfree = fb.all(axis=-1)
    with np.errstate(divide="ignore"):
        n_fixed = (~fb).sum(axis=-1)
        cval = logsumexp(np.where(fb, -np.inf, vb), axis=-1) - np.log(np.maximum(n_fixed, 1))
    cval = np.where(cfree, -np.inf, cval)
    return pad(cval, -np.inf), pad(cfree, False)


@pytest.mark.parametrize("shape", [(6, 4, 8), (7, 5, 3), (9, 9, 9)])
def test_coarsen_problem_matches_numpy(shape):
    rng = np.random.default_rng(sum(shape))
    val, free = random_problem(rng, shape, p_free=0.9)
    cshape = tuple((n - 1) // 2 + 2 for n in val.shape)
    cval, cfree = np.full(cshape, -np.inf), np.zeros(cshape, dtype=np.bool_)
    N._coarsen_problem(val, free, cval, cfree)
    want_val, want_free = ref_coarsen(val, free)
    np.testing.assert_array_equal(cfree, want_free)
    np.testing.assert_allclose(cval[~cfree], want_val[~cfree], rtol=1e-12, atol=1e-12)


def ref_prolong(cu: np.ndarray, free: np.ndarray, linear_span: float) -> np.ndarray:
    """Trilinear interpolation between coarse centres, python loops: of u where the 8 corners are finite and within
    `linear_span`, else of H = exp(cu) (in log space)."""
    s = np.full(free.shape, -np.inf)
    for i, j, k in np.argwhere(free):
        pos = [0.5 * i + 0.25, 0.5 * j + 0.25, 0.5 * k + 0.25]       # fine centre in padded coarse index units
        lo = [int(math.floor(p)) for p in pos]
        t = [p - l for p, l in zip(pos, lo)]
        terms, weights = [], []
        for corner in np.ndindex(2, 2, 2):
            weights.append(np.prod([t[a] if corner[a] else 1 - t[a] for a in range(3)]))
            terms.append(cu[lo[0] + corner[0], lo[1] + corner[1], lo[2] + corner[2]])
        terms, weights = np.array(terms), np.array(weights)
        if np.isneginf(terms).all():
            continue
        if np.isfinite(terms).all() and terms.max() - terms.min() < linear_span:
            s[i, j, k] = float(weights @ terms)
        else:
            s[i, j, k] = logsumexp(terms, b=weights)
    return s


@pytest.mark.parametrize("spread", [0.1, 5.0])
def test_prolong_log_matches_python(spread):
    rng = np.random.default_rng(3)
    cu = pad(rng.normal(0.0, spread, (4, 3, 5)), -np.inf)
    cu[2, 2, 2] = -np.inf
    free = pad(rng.random((8, 6, 9)) < 0.8, False)
    got = np.full(free.shape, -np.inf)
    N._prolong_log(cu, got, free)
    want = ref_prolong(cu, free, N._LINEAR_SPAN)
    finite = np.isfinite(want)
    np.testing.assert_array_equal(np.isfinite(got), finite)
    np.testing.assert_allclose(got[finite], want[finite], rtol=0, atol=1e-12)
    # where it interpolates u, that is the H interpolant to second order in the corner spread
    h_space = ref_prolong(cu, free, 0.0)
    assert np.abs(got[finite] - h_space[finite]).max() <= N._LINEAR_SPAN ** 2 / 8


def expected_coefficients(s: np.ndarray, live: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", over="ignore"):
        want = np.exp(neighbours(s) - interior(s)) / 6.0
    want = np.where(np.isfinite(want) & interior(live), want, 0.0)
    return pad(np.moveaxis(want, 0, -1), 0.0)[..., 1:-1]


@pytest.mark.parametrize("seed", range(3))
def test_fine_coefficients_match_numpy(seed):
    s, live, coef = fine_setup(seed)
    np.testing.assert_allclose(coef, expected_coefficients(s, live), rtol=1e-14)
    assert coef[live].max() <= 1.0 + 1e-15                # the closure bounds every coefficient by 1
    assert (coef[~live] == 0).all()


def ref_smooth(s, w, coef, live, nsweeps, first_octant, limit):
    """Python Gauss-Seidel in the kernel's octant orderings, coefficients re-derived from s; a cell leaving
    [1/limit, limit] gets its update in log space instead: s_i = log mean(H_nb), w_i = 1."""
    s, w = s.copy(), w.copy()
    nx, ny, nz = w.shape
    for sweep in range(nsweeps):
        o = K._OCTANTS[(first_octant + sweep) % 8]
        order = [range(1, n - 1) if o[a] > 0 else range(n - 2, 0, -1) for a, n in enumerate((nx, ny, nz))]
        for i in order[0]:
            for j in order[1]:
                for k in order[2]:
                    if not live[i, j, k]:
                        continue
                    nb = [(i + dx, j + dy, k + dz) for dx, dy, dz in STEPS]
                    with np.errstate(invalid="ignore", over="ignore"):
                        c = np.exp(np.array([s[p] for p in nb]) - s[i, j, k]) / 6.0
                    v = sum(c[d] * w[p] for d, p in enumerate(nb) if w[p] > 0)
                    w[i, j, k] = v
                    if not 1.0 / limit < v < limit:
                        with np.errstate(divide="ignore"):
                            s[i, j, k] = logsumexp([s[p] + np.log(w[p]) for p in nb]) - LOG6
                        w[i, j, k] = 1.0
    return s, w


@pytest.mark.parametrize("seed, octant", [(0, 0), (1, 3), (2, 6)])
def test_fine_smooth_is_gauss_seidel_in_octant_order(seed, octant):
    s, live, coef = fine_setup(seed)
    rng = np.random.default_rng(seed)
    w = np.isfinite(s).astype(np.float64)
    w[live] = rng.uniform(0.5, 2.0, int(live.sum()))
    want_s, want_w = ref_smooth(s, w, coef, live, 3, octant, K._RESCALE_LIMIT)
    got_s, got_w = s.copy(), w.copy()
    assert K._fine_smooth(got_s, got_w, coef, live, 3, octant) == 0
    np.testing.assert_allclose(got_w, want_w, rtol=1e-13)
    np.testing.assert_array_equal(got_s, want_s)


def test_fine_smooth_folds_huge_corrections_into_the_scale():
    # A corridor whose guess decays far too fast: one sweep along it raises H by ~e^2000, beyond float64; the
    # kernel folds w into s on the way, so it stays finite and matches the python sweep.
    free = np.zeros((3, 3, 1203), dtype=np.bool_)
    free[1, 1, 2:-2] = True
    s = np.full(free.shape, -np.inf)
    s[1, 1, 1:-1] = -3.5 * np.arange(1201)                    # fixed ends (z = 1: H = 1), guess far too low
    live = free.copy()
    coef = np.zeros(s.shape + (6,))
    K._fine_coefficients(s, live, coef)
    w = np.isfinite(s).astype(np.float64)
    got_s, got_w = s.copy(), w.copy()
    folded = K._fine_smooth(got_s, got_w, coef, live, 1, 0)
    want_s, want_w = ref_smooth(s, w, coef, live, 1, 0, K._RESCALE_LIMIT)
    assert folded > 10 and np.isfinite(got_w).all() and got_w[live].max() < K._RESCALE_LIMIT
    u_got = got_s[live] + np.log(got_w[live])
    np.testing.assert_allclose(u_got, want_s[live] + np.log(want_w[live]), rtol=1e-12)
    assert (u_got - s[live])[-1] > 2000
    np.testing.assert_allclose(coef, expected_coefficients(got_s, live), rtol=1e-12)   # coefficients follow s


def test_fine_residual_and_restriction_match_numpy():
    s, live, coef = fine_setup(4, shape=(8, 6, 7))
    rng = np.random.default_rng(5)
    w = np.isfinite(s).astype(np.float64)
    w[live] = rng.uniform(0.5, 2.0, int(live.sum()))
    beta = rng.uniform(0.1, 1.0, s.shape).astype(np.float32)
    cshape = tuple((n - 1) // 2 + 2 for n in s.shape)
    f = np.zeros(cshape)
    r_max, r_sum, w_min, w_max = K._fine_residual(w, coef, beta, live, f)
    g = (np.moveaxis(coef, -1, 0)[:, 1:-1, 1:-1, 1:-1] * neighbours(w)).sum(axis=0)
    mask = interior(live)
    r = np.where(mask, g - interior(w), 0.0) / np.where(mask, interior(w), 1.0)
    assert r_max == pytest.approx(np.abs(r[mask]).max(), rel=1e-13)
    assert r_sum == pytest.approx(np.abs(r[mask]).sum(), rel=1e-12)
    assert (w_min, w_max) == (interior(w)[mask].min(), interior(w)[mask].max())
    want = np.zeros(cshape)
    for (i, j, k) in np.argwhere(mask):
        want[(i + 2) // 2, (j + 2) // 2, (k + 2) // 2] += beta[i + 1, j + 1, k + 1] * r[i, j, k]
    np.testing.assert_allclose(f, want, rtol=1e-12, atol=1e-15)


def test_recenter_and_fine_prolong():
    s = np.array([[[0.0, -3.0, -np.inf]]]).repeat(3, axis=0).repeat(3, axis=1)
    live = np.zeros(s.shape, dtype=np.bool_)
    live[1, 1, 1] = True
    w = np.ones(s.shape)
    w[1, 1, 1] = 2.5
    e = np.zeros((2, 2, 2))
    e[1, 1, 1] = 10.0                                    # 1 + 2 * 10 = 21, clipped to 4
    K._fine_prolong(e, w, live, 2.0, 0.25, 4.0)
    assert w[1, 1, 1] == 10.0 and (w[~live] == 1.0).all()
    K._recenter(s, w, live)
    assert s[1, 1, 1] == pytest.approx(-3.0 + math.log(10.0)) and w[1, 1, 1] == 1.0
