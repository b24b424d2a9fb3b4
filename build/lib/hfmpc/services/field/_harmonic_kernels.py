"""Numba kernels of the log-space harmonic solvers (private: `services/field/harmonic.py` validates and drives them).

Every grid array here is padded by one ghost layer on each side, so interior cells are [1, n] per axis and the
ghost layer is fixed with H = 0 (u = −inf, w = 0, never live). Cell colour is (i + j + k) & 1.

Fast solver notation (see harmonic.py for the method): `s` is a per-cell log scale, `w = H / exp(s)` the unknown of
the linear system w_i = Σ_j c_ij w_j with c_ij = exp(s_j − s_i) / 6. Its fine-level coefficients coef[i, j, k, d]
are one contiguous record per cell in direction order d = (−x, +x, −y, +y, −z, +z); beta[i, j, k] (float32: it
shapes the coarse correction, not the fixed point) is each cell's aggregation weight into its 2×2×2 parent.
Coarse levels hold the Galerkin operator in relative units: Dg_I e_I − Σ_d C_I,d e_nb(d) = f_I.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

LOG6 = math.log(6.0)
NEG_INF = -np.inf
_LINEAR_SPAN = 0.5      # corner spread in u below which the guess interpolates u instead of H (no exp)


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
# Max-plus closure s_i ≥ max_nb s_j − log 6 on free cells: a lower bound of the solution wherever s was one, it fills
# cells a coarse guess missed and bounds every coefficient c_ij ≤ 1 (no overflow). A binary max-heap, lazy deletion.

@njit(cache=True)
def _heap_push(keys, vals, n, key, val):
    if n == keys.size:
        bigger_keys = np.empty(2 * keys.size)
        bigger_vals = np.empty(2 * vals.size, np.int64)
        bigger_keys[:n] = keys
        bigger_vals[:n] = vals
        keys = bigger_keys
        vals = bigger_vals
    i = n
    keys[i] = key
    vals[i] = val
    while i > 0:
        parent = (i - 1) >> 1
        if keys[parent] >= keys[i]:
            break
        keys[parent], keys[i] = keys[i], keys[parent]
        vals[parent], vals[i] = vals[i], vals[parent]
        i = parent
    return keys, vals, n + 1


@njit(cache=True)
def _heap_pop(keys, vals, n):
    key = keys[0]
    val = vals[0]
    n -= 1
    keys[0] = keys[n]
    vals[0] = vals[n]
    i = 0
    while True:
        left = 2 * i + 1
        best = i
        if left < n and keys[left] > keys[best]:
            best = left
        if left + 1 < n and keys[left + 1] > keys[best]:
            best = left + 1
        if best == i:
            break
        keys[best], keys[i] = keys[i], keys[best]
        vals[best], vals[i] = vals[i], vals[best]
        i = best
    return key, val, n


@njit(cache=True)
def _closure(s, free):
    """In place: s_q ← max(s_q, s_p − log 6) for every free q next to p, propagated to a fixed point."""
    nx, ny, nz = s.shape
    flat = s.ravel()
    free_flat = free.ravel()
    steps = (ny * nz, -ny * nz, nz, -nz, 1, -1)
    keys = np.empty(1024)
    vals = np.empty(1024, np.int64)
    n = 0
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                sp = s[i, j, k]
                if sp == NEG_INF:
                    continue
                low = sp - LOG6
                p = (i * ny + j) * nz + k
                for d in range(6):
                    q = p + steps[d]
                    if free_flat[q] and flat[q] < low:
                        keys, vals, n = _heap_push(keys, vals, n, sp, p)
                        break
    while n > 0:
        key, p, n = _heap_pop(keys, vals, n)
        if key < flat[p]:
            continue
        candidate = key - LOG6
        for d in range(6):
            q = p + steps[d]
            if free_flat[q] and candidate > flat[q]:
                flat[q] = candidate
                keys, vals, n = _heap_push(keys, vals, n, candidate, q)


# ---------------------------------------------------------------------------------------------------------------
# Geometric coarsening for the nested-iteration initial guess.

@njit(cache=True)
def _coarsen_problem(val, free, cval, cfree):
    """A 2×2×2 block is free when all 8 children are free (the coarse domain never crosses a wall); otherwise it is
    fixed at the log-mean H of its fixed children (children beyond the array count as H = 0)."""
    nx, ny, nz = val.shape
    cnx, cny, cnz = cval.shape
    for ci in range(1, cnx - 1):
        for cj in range(1, cny - 1):
            for ck in range(1, cnz - 1):
                n_fixed = 0
                m = NEG_INF
                for a in range(2):
                    for b in range(2):
                        for c in range(2):
                            i = 2 * ci - 1 + a
                            j = 2 * cj - 1 + b
                            k = 2 * ck - 1 + c
                            inside = i < nx - 1 and j < ny - 1 and k < nz - 1
                            if inside and free[i, j, k]:
                                continue
                            n_fixed += 1
                            if inside and val[i, j, k] > m:
                                m = val[i, j, k]
                cfree[ci, cj, ck] = n_fixed == 0
                if n_fixed == 0 or m == NEG_INF:
                    cval[ci, cj, ck] = NEG_INF
                    continue
                t = 0.0
                for a in range(2):
                    for b in range(2):
                        for c in range(2):
                            i = 2 * ci - 1 + a
                            j = 2 * cj - 1 + b
                            k = 2 * ck - 1 + c
                            if i < nx - 1 and j < ny - 1 and k < nz - 1 and not free[i, j, k]:
                                t += math.exp(val[i, j, k] - m)
                cval[ci, cj, ck] = m + math.log(t / n_fixed)


@njit(cache=True)
def _prolong_log(cu, s, free):
    """s at fine free cells = log of the trilinear interpolant of coarse H = exp(cu), rescaled by the local max
    (−inf corners count as H = 0, so the guess falls towards walls); −inf where all 8 corners are −inf. Where the 8
    corners are finite and within _LINEAR_SPAN it interpolates u itself: the same to second order, and no exp."""
    nx, ny, nz = s.shape
    for i in range(1, nx - 1):
        x = 0.5 * i + 0.25
        i0 = int(math.floor(x))
        fx = x - i0
        for j in range(1, ny - 1):
            y = 0.5 * j + 0.25
            j0 = int(math.floor(y))
            fy = y - j0
            for k in range(1, nz - 1):
                if not free[i, j, k]:
                    continue
                z = 0.5 * k + 0.25
                k0 = int(math.floor(z))
                fz = z - k0
                m = NEG_INF
                lo = np.inf
                for a in range(2):
                    for b in range(2):
                        for c in range(2):
                            v = cu[i0 + a, j0 + b, k0 + c]
                            m = max(m, v)
                            lo = min(lo, v)
                if m == NEG_INF:
                    s[i, j, k] = NEG_INF
                    continue
                # all corners finite and close: log of the H interpolant = interpolant of u to second order
                linear = m - lo < _LINEAR_SPAN
                acc = 0.0
                for a in range(2):
                    wa = fx if a else 1.0 - fx
                    for b in range(2):
                        wb = fy if b else 1.0 - fy
                        for c in range(2):
                            wc = fz if c else 1.0 - fz
                            v = cu[i0 + a, j0 + b, k0 + c]
                            acc += wa * wb * wc * (v if linear else math.exp(v - m))
                if linear:
                    s[i, j, k] = acc
                else:
                    s[i, j, k] = m + math.log(acc) if acc > 0.0 else NEG_INF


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
    """Level 1 from the fine level (w = 1, so S_i = exp(2 s_i)); writes beta_f."""
    nx, ny, nz = s.shape
    cnx, cny, cnz = live_c.shape
    log_s = np.full(s.shape, NEG_INF)
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                if live[i, j, k]:
                    log_s[i, j, k] = 2.0 * s[i, j, k]
    _coarse_weights(live, log_s, live_c, log_s_c)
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
                                if not (i < nx - 1 and j < ny - 1 and k < nz - 1 and live[i, j, k]):
                                    continue
                                beta = math.exp(log_s[i, j, k] - log_s_c[ci, cj, ck])
                                cf = coef[i, j, k]
                                beta_f[i, j, k] = beta
                                row[0] += beta
                                _accumulate(a, 0, beta, cf[0] if live[i - 1, j, k] else 0.0, row)
                                _accumulate(a, 1, beta, cf[1] if live[i + 1, j, k] else 0.0, row)
                                _accumulate(b, 2, beta, cf[2] if live[i, j - 1, k] else 0.0, row)
                                _accumulate(b, 3, beta, cf[3] if live[i, j + 1, k] else 0.0, row)
                                _accumulate(c, 4, beta, cf[4] if live[i, j, k - 1] else 0.0, row)
                                _accumulate(c, 5, beta, cf[5] if live[i, j, k + 1] else 0.0, row)
                dg_c[ci, cj, ck] = row[0] if live_c[ci, cj, ck] else 1.0
                for d in range(6):
                    c_c[ci, cj, ck, d] = row[1 + d]


@njit(cache=True)
def _aggregate(live_f, log_s_f, c_f, dg_f, beta_f, live_c, log_s_c, c_c, dg_c):
    """Level L+1 from level L ≥ 1; writes beta_f."""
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
                                row[0] += beta * dg_f[i, j, k]
                                cf = c_f[i, j, k]
                                _accumulate(a, 0, beta, cf[0], row)
                                _accumulate(a, 1, beta, cf[1], row)
                                _accumulate(b, 2, beta, cf[2], row)
                                _accumulate(b, 3, beta, cf[3], row)
                                _accumulate(c, 4, beta, cf[4], row)
                                _accumulate(c, 5, beta, cf[5], row)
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
