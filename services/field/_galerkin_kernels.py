"""Numba kernels of the fast harmonic solver's coarse levels (private: `_harmonic_fast.py` drives them): the
Galerkin aggregation of the fine-level system and the relaxation and transfers of the coarse corrections.

Grids are padded by one ghost layer that is never live, as in `_harmonic_kernels.py`. Coarse levels hold the
Galerkin operator in relative units, Dg_I e_I − Σ_d C_I,d e_nb(d) = f_I with directions d = (−x, +x, −y, +y, −z,
+z); their red-black relaxation colours a cell by (i + j + k) & 1.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from hfmpc.services.field._harmonic_kernels import NEG_INF


# ---------------------------------------------------------------------------------------------------------------
# Galerkin aggregation in relative units. A coarse cell aggregates its live children; the coarse basis function is
# the current solution shape on them, so with S_i = H_i^2 (fine) and S_I = Σ S_i, beta_i = S_i / S_I:
#   Dg_I = Σ_i beta_i (Dg_i − Σ_{d: nb in I} C_i,d),  C_I,d = Σ_i beta_i Σ_{d: nb in J} C_i,d,  f_I = Σ beta_i r_i.
# This is P^T A P of the symmetric H-space operator, row-scaled, so it stays an M-matrix and the correction is an
# energy-norm projection.

@njit(cache=True)
def _coarse_weights(live_f, log_s_f, live_c, log_s_c):
    """log S of each coarse cell (logsumexp of its live children); live_c = has a live child."""
    nx, ny, nz = live_f.shape
    cnx, cny, cnz = live_c.shape
    for ci in range(1, cnx - 1):
        for cj in range(1, cny - 1):
            for ck in range(1, cnz - 1):
                m = NEG_INF
                for a in range(2):
                    for b in range(2):
                        for c in range(2):
                            i = 2 * ci - 1 + a
                            j = 2 * cj - 1 + b
                            k = 2 * ck - 1 + c
                            if i < nx - 1 and j < ny - 1 and k < nz - 1 and live_f[i, j, k]:
                                m = max(m, log_s_f[i, j, k])
                live_c[ci, cj, ck] = m != NEG_INF
                if m == NEG_INF:
                    log_s_c[ci, cj, ck] = NEG_INF
                    continue
                t = 0.0
                for a in range(2):
                    for b in range(2):
                        for c in range(2):
                            i = 2 * ci - 1 + a
                            j = 2 * cj - 1 + b
                            k = 2 * ck - 1 + c
                            if i < nx - 1 and j < ny - 1 and k < nz - 1 and live_f[i, j, k]:
                                t += math.exp(log_s_f[i, j, k] - m)
                log_s_c[ci, cj, ck] = m + math.log(t)


@njit(cache=True, inline="always")
def _accumulate(parity, d, beta, coef, dg_and_c):
    """Add one fine coupling (direction d, child parity along d's axis) into the coarse row dg_and_c[0:7]."""
    if coef == 0.0:
        return
    inside = (d & 1) != parity   # −dir from the upper child or +dir from the lower child stays in the block
    if inside:
        dg_and_c[0] -= beta * coef
    else:
        dg_and_c[1 + d] += beta * coef


@njit(cache=True)
def _aggregate_fine(s, live, coef, beta_f, live_c, log_s_c, c_c, dg_c):
    """Level 1 from the fine level (w = 1, so S_i = exp(2 s_i), and Dg_i = 1); writes beta_f."""
    nx, ny, nz = s.shape
    log_s = np.full(s.shape, NEG_INF)
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                if live[i, j, k]:
                    log_s[i, j, k] = 2.0 * s[i, j, k]
    _galerkin(live, log_s, coef, np.ones((1, 1, 1)), True, beta_f, live_c, log_s_c, c_c, dg_c)


@njit(cache=True)
def _aggregate(live_f, log_s_f, c_f, dg_f, beta_f, live_c, log_s_c, c_c, dg_c):
    """Level L+1 from level L ≥ 1; writes beta_f."""
    _galerkin(live_f, log_s_f, c_f, dg_f, False, beta_f, live_c, log_s_c, c_c, dg_c)


@njit(cache=True)
def _galerkin(live_f, log_s_f, c_f, dg_f, unit_diagonal, beta_f, live_c, log_s_c, c_c, dg_c):
    """The coarse rows (dg_c, c_c) and weights beta_f of the level below live_f (dg_f unused with `unit_diagonal`).
    Couplings towards non-live cells are dropped: on the fine level they reach fixed cells, whose correction is zero;
    above it a coupling only ever reaches a live cell."""
    nx, ny, nz = live_f.shape
    cnx, cny, cnz = live_c.shape
    _coarse_weights(live_f, log_s_f, live_c, log_s_c)
    row = np.zeros(7)
    for ci in range(1, cnx - 1):
        for cj in range(1, cny - 1):
            for ck in range(1, cnz - 1):
                row[:] = 0.0
                if live_c[ci, cj, ck]:
                    for a in range(2):
                        for b in range(2):
                            for c in range(2):
                                i = 2 * ci - 1 + a
                                j = 2 * cj - 1 + b
                                k = 2 * ck - 1 + c
                                if not (i < nx - 1 and j < ny - 1 and k < nz - 1 and live_f[i, j, k]):
                                    continue
                                beta = math.exp(log_s_f[i, j, k] - log_s_c[ci, cj, ck])
                                beta_f[i, j, k] = beta
                                row[0] += beta if unit_diagonal else beta * dg_f[i, j, k]
                                cf = c_f[i, j, k]
                                _accumulate(a, 0, beta, cf[0] if live_f[i - 1, j, k] else 0.0, row)
                                _accumulate(a, 1, beta, cf[1] if live_f[i + 1, j, k] else 0.0, row)
                                _accumulate(b, 2, beta, cf[2] if live_f[i, j - 1, k] else 0.0, row)
                                _accumulate(b, 3, beta, cf[3] if live_f[i, j + 1, k] else 0.0, row)
                                _accumulate(c, 4, beta, cf[4] if live_f[i, j, k - 1] else 0.0, row)
                                _accumulate(c, 5, beta, cf[5] if live_f[i, j, k + 1] else 0.0, row)
                dg_c[ci, cj, ck] = row[0] if live_c[ci, cj, ck] else 1.0
                for d in range(6):
                    c_c[ci, cj, ck, d] = row[1 + d]


# ---------------------------------------------------------------------------------------------------------------
# Coarse-level relaxation and transfer (relative-error units).

@njit(cache=True)
def _coarse_smooth(e, f, c, dg, live, nsweeps, first_color):
    nx, ny, nz = e.shape
    for _ in range(nsweeps):
        for half in range(2):
            color = first_color ^ half
            for i in range(1, nx - 1):
                for j in range(1, ny - 1):
                    k0 = 1 + ((i + j + 1 + color) & 1)
                    for k in range(k0, nz - 1, 2):
                        if live[i, j, k]:
                            cc = c[i, j, k]
                            g = (cc[0] * e[i - 1, j, k] + cc[1] * e[i + 1, j, k] + cc[2] * e[i, j - 1, k]
                                 + cc[3] * e[i, j + 1, k] + cc[4] * e[i, j, k - 1] + cc[5] * e[i, j, k + 1])
                            e[i, j, k] = (f[i, j, k] + g) / dg[i, j, k]


@njit(cache=True)
def _coarse_residual(e, f, c, dg, live, beta, f_coarse):
    """f_coarse[parent] += beta_i (f_i + Σ C e_nb − Dg_i e_i) over live cells (f_coarse zeroed by the caller)."""
    nx, ny, nz = e.shape
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                if live[i, j, k]:
                    cc = c[i, j, k]
                    g = (cc[0] * e[i - 1, j, k] + cc[1] * e[i + 1, j, k] + cc[2] * e[i, j - 1, k]
                         + cc[3] * e[i, j + 1, k] + cc[4] * e[i, j, k - 1] + cc[5] * e[i, j, k + 1])
                    f_coarse[(i + 1) >> 1, (j + 1) >> 1, (k + 1) >> 1] += beta[i, j, k] * (
                        f[i, j, k] + g - dg[i, j, k] * e[i, j, k])


@njit(cache=True)
def _coarse_prolong(e_coarse, e, live, alpha):
    """e_i += alpha · e_parent (piecewise-constant aggregation prolongation)."""
    nx, ny, nz = e.shape
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                if live[i, j, k]:
                    e[i, j, k] += alpha * e_coarse[(i + 1) >> 1, (j + 1) >> 1, (k + 1) >> 1]
