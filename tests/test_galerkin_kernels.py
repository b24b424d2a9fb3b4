"""The Galerkin aggregation kernels (services/field/_galerkin_kernels) against P^T S Ã P built with scipy.sparse, and
the coarse levels' smoothing, residual and prolongation against numpy."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp

from hfmpc.services.field import _galerkin_kernels as G
from harmonic_problems import STEPS, fine_setup, interior, neighbours, pad


# ---------------------------------------------------------------------------------------------------------------
# Galerkin aggregation: the kernels' coarse rows against P^T S Ã P built with scipy.sparse.

def relative_operator(s, live, coef):
    """Sparse Ã over live cells: Ã_ii = 1, Ã_ij = −c_ij for live neighbours j."""
    cells = [tuple(c) for c in np.argwhere(live)]
    index = {c: n for n, c in enumerate(cells)}
    rows, cols, vals = [], [], []
    for n, (i, j, k) in enumerate(cells):
        rows.append(n), cols.append(n), vals.append(1.0)
        for d, (dx, dy, dz) in enumerate(STEPS):
            m = index.get((i + dx, j + dy, k + dz))
            if m is not None:
                rows.append(n), cols.append(m), vals.append(-coef[i, j, k, d])
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(cells),) * 2), cells


def galerkin_reference(a, cells, log_s, cshape):
    """Row-normalised P^T S A P for piecewise-constant aggregation of 2×2×2 blocks; its coarse cells and S."""
    parents = [((i + 1) // 2, (j + 1) // 2, (k + 1) // 2) for i, j, k in cells]
    coarse = sorted(set(parents))
    cindex = {c: n for n, c in enumerate(coarse)}
    p = sp.csr_matrix((np.ones(len(cells)), (range(len(cells)), [cindex[q] for q in parents])),
                      shape=(len(cells), len(coarse)))
    s_fine = np.exp(np.array([log_s[c] for c in cells]))
    m = p.T @ sp.diags(s_fine) @ a @ p
    s_coarse = p.T @ s_fine
    return sp.diags(1.0 / s_coarse) @ m, coarse, p.T @ sp.diags(s_fine) @ a, s_coarse


def rows_from_kernel(c, dg, coarse, cshape):
    n = len(coarse)
    index = {q: m for m, q in enumerate(coarse)}
    dense = np.zeros((n, n))
    for m, (i, j, k) in enumerate(coarse):
        dense[m, m] = dg[i, j, k]
        for d, (dx, dy, dz) in enumerate(STEPS):
            q = index.get((i + dx, j + dy, k + dz))
            if q is not None:
                dense[m, q] -= c[i, j, k, d]
            else:
                assert c[i, j, k, d] == 0.0
    return dense


@pytest.mark.parametrize("seed", range(3))
def test_aggregation_is_the_galerkin_product_at_two_levels(seed):
    s, live, coef = fine_setup(seed, shape=(9, 8, 10))
    beta = np.zeros(s.shape, dtype=np.float32)
    cshape = tuple((n - 1) // 2 + 2 for n in s.shape)
    live1, log_s1 = np.zeros(cshape, dtype=np.bool_), np.full(cshape, -np.inf)
    c1, dg1 = np.zeros(cshape + (6,)), np.ones(cshape)
    G._aggregate_fine(s, live, coef, beta, live1, log_s1, c1, dg1)

    a0, cells0 = relative_operator(s, live, coef)
    a1, coarse1, _, s1 = galerkin_reference(a0, cells0, 2.0 * s, cshape)
    np.testing.assert_allclose(rows_from_kernel(c1, dg1, coarse1, cshape), a1.toarray(), rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(np.exp([log_s1[q] for q in coarse1]), s1, rtol=1e-12)
    assert sorted(map(tuple, np.argwhere(live1))) == coarse1
    # beta_i = S_i / S_parent
    for i, j, k in cells0:
        parent = ((i + 1) // 2, (j + 1) // 2, (k + 1) // 2)
        assert beta[i, j, k] == pytest.approx(math.exp(2 * s[i, j, k] - log_s1[parent]), rel=1e-6)
    # symmetric in the S-weighted form: diag(S_I) A_1 is symmetric (P^T S Ã P with S Ã symmetric)
    m1 = np.diag(s1) @ a1.toarray()
    np.testing.assert_allclose(m1, m1.T, rtol=1e-10, atol=1e-14 * np.abs(m1).max())

    # level 2 from level 1 by the generic kernel
    c2shape = tuple((n - 1) // 2 + 2 for n in cshape)
    beta1 = np.zeros(cshape)
    live2, log_s2 = np.zeros(c2shape, dtype=np.bool_), np.full(c2shape, -np.inf)
    c2, dg2 = np.zeros(c2shape + (6,)), np.ones(c2shape)
    G._aggregate(live1, log_s1, c1, dg1, beta1, live2, log_s2, c2, dg2)
    a2, coarse2, _, _ = galerkin_reference(sp.csr_matrix(a1), coarse1, log_s1, c2shape)
    np.testing.assert_allclose(rows_from_kernel(c2, dg2, coarse2, c2shape), a2.toarray(), rtol=1e-10, atol=1e-14)


def test_coarse_smooth_residual_and_prolong_match_numpy():
    rng = np.random.default_rng(11)
    shape = (6, 5, 7)
    live = pad(rng.random(shape) < 0.8, False)
    c = np.where(live[..., None], rng.uniform(0.0, 0.2, live.shape + (6,)), 0.0)
    for d, (dx, dy, dz) in enumerate(STEPS):                      # no couplings to non-live cells
        c[..., d] *= np.roll(live, (-dx, -dy, -dz), axis=(0, 1, 2))
    dg = np.where(live, c.sum(axis=-1) + rng.uniform(0.1, 0.5, live.shape), 1.0)
    f = np.where(live, rng.normal(size=live.shape), 0.0)
    e0 = np.where(live, rng.normal(size=live.shape), 0.0)

    want = e0.copy()
    for color in (0, 1):
        for i, j, k in np.argwhere(live):
            if (i + j + k) & 1 == color:
                g = sum(c[i, j, k, d] * want[i + dx, j + dy, k + dz] for d, (dx, dy, dz) in enumerate(STEPS))
                want[i, j, k] = (f[i, j, k] + g) / dg[i, j, k]
    got = e0.copy()
    G._coarse_smooth(got, f, c, dg, live, 1, 0)
    np.testing.assert_allclose(got, want, rtol=1e-14)

    beta = np.where(live, rng.uniform(0.1, 1.0, live.shape), 0.0)
    cshape = tuple((n - 1) // 2 + 2 for n in live.shape)
    fc = np.zeros(cshape)
    G._coarse_residual(e0, f, c, dg, live, beta, fc)
    g = (np.moveaxis(c, -1, 0)[:, 1:-1, 1:-1, 1:-1] * neighbours(e0)).sum(axis=0)
    r = np.where(interior(live), interior(f) + g - interior(dg) * interior(e0), 0.0) * interior(beta)
    want_fc = np.zeros(cshape)
    for i, j, k in np.argwhere(interior(live)):
        want_fc[(i + 2) // 2, (j + 2) // 2, (k + 2) // 2] += r[i, j, k]
    np.testing.assert_allclose(fc, want_fc, rtol=1e-12, atol=1e-15)

    e = e0.copy()
    ec = rng.normal(size=cshape)
    G._coarse_prolong(ec, e, live, 1.5)
    parent = ec[tuple(np.meshgrid(*[(np.arange(n) + 1) // 2 for n in live.shape], indexing="ij"))]
    np.testing.assert_allclose(e, np.where(live, e0 + 1.5 * parent, e0), rtol=1e-14)
