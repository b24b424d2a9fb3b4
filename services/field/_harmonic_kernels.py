"""Numba kernels of the log-space harmonic solvers: the log stencil, the reference sweep, the exact residual and the
fast solver's fine level (private: `harmonic.py` validates, it and `_harmonic_fast.py` drive them). The fast
solver's initial guess lives in `_guess_kernels.py`, its coarse levels in `_galerkin_kernels.py`.

Every grid array here is padded by one ghost layer on each side, so interior cells are [1, n] per axis and the
ghost layer is fixed with H = 0 (u = −inf, w = 0, never live).

Fast solver notation (see harmonic.py for the method): `s` is a per-cell log scale, `w = H / exp(s)` the unknown of
the linear system w_i = Σ_j c_ij w_j with c_ij = exp(s_j − s_i) / 6. Its fine-level coefficients coef[i, j, k, d]
are one contiguous record per cell in direction order d = (−x, +x, −y, +y, −z, +z); beta[i, j, k] (float32: it
shapes the coarse correction, not the fixed point) is each cell's aggregation weight into its 2×2×2 parent.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

LOG6 = math.log(6.0)
NEG_INF = -np.inf


# ---------------------------------------------------------------------------------------------------------------
# Log-space stencil pieces shared by the reference sweep and the exact residual.

@njit(cache=True, inline="always")
def _log_mean6(a0, a1, a2, a3, a4, a5):
    """log((e^a0 + … + e^a5) / 6), rescaled by the largest term; −inf when all are −inf."""
    m = max(a0, a1, a2, a3, a4, a5)
    if m == NEG_INF:
        return NEG_INF
    t = (math.exp(a0 - m) + math.exp(a1 - m) + math.exp(a2 - m) + math.exp(a3 - m) + math.exp(a4 - m)
         + math.exp(a5 - m))
    return m + math.log(t) - LOG6


@njit(cache=True)
def _reference_sweep(u, free):
    """One in-place lexicographic Gauss-Seidel sweep u_i ← logsumexp(u_nb) − log 6 (ix slowest). Returns max |Δu|
    (inf while a voxel first becomes finite)."""
    nx, ny, nz = u.shape
    max_du = 0.0
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                if not free[i, j, k]:
                    continue
                v = _log_mean6(u[i - 1, j, k], u[i + 1, j, k], u[i, j - 1, k], u[i, j + 1, k],
                               u[i, j, k - 1], u[i, j, k + 1])
                old = u[i, j, k]
                if v != old:
                    du = abs(v - old) if old != NEG_INF else np.inf
                    if du > max_du:
                        max_du = du
                u[i, j, k] = v
    return max_du


@njit(cache=True)
def _log_residual(u, free):
    """max over free voxels with H > 0 of |H_i − mean(H_nb)| / H_i = |expm1(log mean(H_nb) − u_i)|."""
    nx, ny, nz = u.shape
    worst = 0.0
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                if not free[i, j, k] or u[i, j, k] == NEG_INF:
                    continue
                v = _log_mean6(u[i - 1, j, k], u[i + 1, j, k], u[i, j - 1, k], u[i, j + 1, k],
                               u[i, j, k - 1], u[i, j, k + 1])
                r = abs(math.expm1(v - u[i, j, k])) if v != NEG_INF else 1.0
                if r > worst:
                    worst = r
    return worst


# ---------------------------------------------------------------------------------------------------------------
# Fine level of the fast solver.

@njit(cache=True)
def _fine_coefficients(s, live, coef):
    """coef[i, j, k, d] = exp(s_nb(d) − s_i) / 6 for live cells (0 towards H = 0 neighbours), 0 elsewhere. Each face
    factor is computed once; its reciprocal serves the opposite cell (c_ij c_ji = 1/36)."""
    nx, ny, nz = s.shape
    coef[:] = 0.0
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                si = s[i, j, k]
                if si == NEG_INF:
                    continue
                for d in range(3):       # the faces towards +x, +y, +z
                    if d == 0:
                        ni, nj, nk = i + 1, j, k
                    elif d == 1:
                        ni, nj, nk = i, j + 1, k
                    else:
                        ni, nj, nk = i, j, k + 1
                    sn = s[ni, nj, nk]
                    if sn == NEG_INF:
                        continue
                    e = math.exp(sn - si)
                    if live[i, j, k]:
                        coef[i, j, k, 2 * d + 1] = e / 6.0
                    if live[ni, nj, nk]:
                        coef[ni, nj, nk, 2 * d] = 1.0 / (6.0 * e)


@njit(cache=True, inline="always")
def _stencil(w, c, i, j, k):
    return (c[0] * w[i - 1, j, k] + c[1] * w[i + 1, j, k] + c[2] * w[i, j - 1, k] + c[3] * w[i, j + 1, k]
            + c[4] * w[i, j, k - 1] + c[5] * w[i, j, k + 1])


# Sweep orderings: pairs of opposite octants (sign of the step along x, y, z), so 2 consecutive sweeps carry a
# correction down any corridor segment that runs monotonically in x, y and z, and 8 cover every such direction.
_OCTANTS = np.array([[1, 1, 1], [-1, -1, -1], [1, -1, 1], [-1, 1, -1], [1, 1, -1], [-1, -1, 1], [1, -1, -1],
                     [-1, 1, 1]], dtype=np.int64)
_RESCALE_LIMIT = 1e60   # a w beyond [1/limit, limit] is folded into s at once (huge corrections run down corridors)


@njit(cache=True, inline="always")
def _log_value(s, w, i, j, k):
    return s[i, j, k] + math.log(w[i, j, k]) if w[i, j, k] > 0.0 else NEG_INF


@njit(cache=True)
def _fold_into_scale(s, w, coef, live, i, j, k):
    """Gauss-Seidel update of one live cell done in log space, s_i = log mean(H_nb), w_i = 1, and the 6 + 6
    coefficients involving it recomputed: exact at any magnitude, where w itself would overflow or underflow."""
    s[i, j, k] = _log_mean6(_log_value(s, w, i - 1, j, k), _log_value(s, w, i + 1, j, k),
                            _log_value(s, w, i, j - 1, k), _log_value(s, w, i, j + 1, k),
                            _log_value(s, w, i, j, k - 1), _log_value(s, w, i, j, k + 1))
    w[i, j, k] = 1.0
    si = s[i, j, k]
    for d in range(6):
        ni = i + (d == 1) - (d == 0)
        nj = j + (d == 3) - (d == 2)
        nk = k + (d == 5) - (d == 4)
        sn = s[ni, nj, nk]
        finite = sn != NEG_INF
        coef[i, j, k, d] = math.exp(sn - si) / 6.0 if finite else 0.0
        if live[ni, nj, nk]:
            coef[ni, nj, nk, d ^ 1] = math.exp(si - sn) / 6.0


@njit(cache=True)
def _fine_smooth(s, w, coef, live, nsweeps, first_octant):
    """Lexicographic Gauss-Seidel sweeps w_i ← Σ c_ij w_j in the orderings _OCTANTS[first_octant], [+1], …: a sweep
    carries information the whole length of a corridor segment running its way (red-black ordering moves it two
    cells per sweep). Returns how many cells were folded into s (their coarse operators are then stale)."""
    nx, ny, nz = w.shape
    folded = 0
    for sweep in range(nsweeps):
        o = _OCTANTS[(first_octant + sweep) % 8]
        i0, i1 = (1, nx - 1) if o[0] > 0 else (nx - 2, 0)
        j0, j1 = (1, ny - 1) if o[1] > 0 else (ny - 2, 0)
        k0, k1 = (1, nz - 1) if o[2] > 0 else (nz - 2, 0)
        for i in range(i0, i1, o[0]):
            for j in range(j0, j1, o[1]):
                for k in range(k0, k1, o[2]):
                    if live[i, j, k]:
                        v = _stencil(w, coef[i, j, k], i, j, k)
                        w[i, j, k] = v
                        if not (1.0 / _RESCALE_LIMIT < v < _RESCALE_LIMIT):
                            _fold_into_scale(s, w, coef, live, i, j, k)
                            folded += 1
    return folded


@njit(cache=True)
def _fine_residual(w, coef, beta, live, f_coarse):
    """Relative residual r_i = (Σ c_ij w_j − w_i) / w_i of every live cell, restricted into f_coarse[parent] +=
    beta_i r_i (f_coarse must be zeroed by the caller, and may be a dummy (1,1,1) array when there is no coarse
    level). Returns (max |r|, Σ |r|, min w, max w) over live cells."""
    nx, ny, nz = w.shape
    r_max = 0.0
    r_sum = 0.0
    w_min = np.inf
    w_max = 0.0
    restrict = f_coarse.shape[0] > 1
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                if not live[i, j, k]:
                    continue
                wi = w[i, j, k]
                r = (_stencil(w, coef[i, j, k], i, j, k) - wi) / wi
                r_sum += abs(r)
                r_max = max(r_max, abs(r))
                w_min = min(w_min, wi)
                w_max = max(w_max, wi)
                if restrict:
                    f_coarse[(i + 1) >> 1, (j + 1) >> 1, (k + 1) >> 1] += beta[i, j, k] * r
    return r_max, r_sum, w_min, w_max


@njit(cache=True)
def _fine_prolong(e_coarse, w, live, alpha, lo, hi):
    """Relative coarse correction: w_i ← w_i · clip(1 + alpha · e_parent, lo, hi)."""
    nx, ny, nz = w.shape
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                if live[i, j, k]:
                    factor = 1.0 + alpha * e_coarse[(i + 1) >> 1, (j + 1) >> 1, (k + 1) >> 1]
                    w[i, j, k] *= min(max(factor, lo), hi)


@njit(cache=True)
def _recenter(s, w, live):
    """Fold the solved relative factor into the scale: s ← s + log w, w ← 1 on live cells."""
    nx, ny, nz = s.shape
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                if live[i, j, k]:
                    s[i, j, k] += math.log(w[i, j, k])
                    w[i, j, k] = 1.0
