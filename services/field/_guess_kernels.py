"""Numba kernels of the fast harmonic solver's initial guess (private: `_harmonic_fast.py` drives them):
the max-plus closure and the geometric coarsening and prolongation of nested iteration.

Grids are padded by one ghost layer fixed at H = 0, as in `_harmonic_kernels.py`.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from hfmpc.services.field._harmonic_kernels import LOG6, NEG_INF

_LINEAR_SPAN = 0.5      # corner spread in u below which the guess interpolates u instead of H (no exp)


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
