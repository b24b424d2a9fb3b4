"""Numba kernel of the braking tail's stage-length search (`hfmpc.common.braking.braking_tail` is its validating wrapper).

The arithmetic follows `hfmpc.common.braking.limit_ratios` (the numpy reference) operation by operation — the same
products, sums and divisions in the same order, 3-sums in the order numpy's reductions take, the quartic maxima by the
very helpers `hfmpc.common.trajectory.polynomial_max` runs — so the two agree to the last bit in practice (tests allow 1e-12).

numba's cache=True keys a kernel on this file only: after an edit of the hfmpc.common.trajectory helpers, delete
common/__pycache__/_braking_kernels.* or the cached kernel keeps the old helpers.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from hfmpc.common.trajectory import _derivative_roots, _fill_derivatives, _horner

_QUARTIC = 4


@numba.njit(cache=True)
def _norm3(u):
    """As np.linalg.norm(..., axis=1) sums a row of 3: left to right."""
    return math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])


@numba.njit(cache=True)
def _dot3(u, w):
    """As np.einsum("ki,ki->k") sums a row of 3 (numpy 2.4, x86-64: two SIMD lanes, the odd term into the first)."""
    return u[0] * w[0] + u[2] * w[2] + u[1] * w[1]


@numba.njit(cache=True)
def _fill_speed_squared(v, a, j, c2, coeffs):
    """coeffs = ascending coefficients of ‖v + a tau + j tau²/2‖² (as hfmpc.common.braking._speed_squared_max)."""
    for i in range(3):
        c2[i] = 0.5 * j[i]
    coeffs[0] = _dot3(v, v)
    coeffs[1] = 2.0 * _dot3(v, a)
    coeffs[2] = _dot3(a, a) + 2.0 * _dot3(v, c2)
    coeffs[3] = 2.0 * _dot3(a, c2)
    coeffs[4] = _dot3(c2, c2)


@numba.njit(cache=True)
def _end_value(coeffs, t):
    return max(_horner(coeffs, _QUARTIC, 0.0), _horner(coeffs, _QUARTIC, t))


@numba.njit(cache=True)
def _quartic_max(coeffs, t, deriv, roots, scratch):
    """max over [0, t], as hfmpc.common.trajectory._batch_max computes it for one row."""
    value = _end_value(coeffs, t)
    _fill_derivatives(coeffs, deriv)
    count = _derivative_roots(deriv, 1, 0.0, t, roots, scratch)
    for i in range(count):
        value = max(value, _horner(coeffs, _QUARTIC, roots[i]))
    return value


@numba.njit(cache=True)
def _fill_stages(v0, a0, t, work):
    """work[0:4] = j1, j2 (as hfmpc.common.braking.braking_jerks), then v and a after stage 1."""
    for i in range(3):
        work[0, i] = -v0[i] / (t * t) - 1.5 * a0[i] / t
        work[1, i] = v0[i] / (t * t) + 0.5 * a0[i] / t
        work[2, i] = v0[i] + a0[i] * t + 0.5 * work[0, i] * t * t
        work[3, i] = a0[i] + work[0, i] * t


@numba.njit(cache=True)
def _jerk_accel_ratio(v0, a0, accel0_mps2, t, a_max, j_max, work):
    """max(‖j‖/j_max, ‖a‖/a_max) of the tail with stage length t (a(2T) = 0); fills work (`_fill_stages`)."""
    _fill_stages(v0, a0, t, work)
    jerk = max(_norm3(work[0]), _norm3(work[1])) / j_max
    accel = max(accel0_mps2, _norm3(work[3])) / a_max
    return max(jerk, accel)


@numba.njit(cache=True)
def _lower_ratio(jerk_accel, v0, a0, t, v_max, work, coeffs):
    """max(jerk_accel, ‖v‖/v_max at the stage ends): cheap, no root finding, and never above the exact ratio
    (`_ratio` maxes these very numbers with the interior speeds). Fills coeffs (2, 5), the stages' ‖v‖² quartics."""
    _fill_speed_squared(v0, a0, work[0], work[4], coeffs[0])
    _fill_speed_squared(work[2], work[3], work[1], work[4], coeffs[1])
    ends = max(_end_value(coeffs[0], t), _end_value(coeffs[1], t))
    return max(jerk_accel, math.sqrt(max(ends, 0.0)) / v_max)


@numba.njit(cache=True)
def _ratio(lower, t, v_max, coeffs, deriv, roots, scratch):
    """The exact worst ratio max(‖v‖/v_max, ‖a‖/a_max, ‖j‖/j_max), from `_lower_ratio`'s value and quartics."""
    speed2 = max(_quartic_max(coeffs[0], t, deriv, roots, scratch), _quartic_max(coeffs[1], t, deriv, roots, scratch))
    return max(lower, math.sqrt(max(speed2, 0.0)) / v_max)


@numba.njit(cache=True)
def _search_stage(x, accel0_mps2, step_s, n, k_low, bound, v_max, a_max, j_max, jerks_out):
    """(k, ratio, feasible) for the state x = [p, v, a], as hfmpc.common.braking.braking_tail_reference decides: the first
    k >= k_low with ratio(k·step_s) <= bound, else the k in 1..n of the least ratio (ties: the smaller k); the
    tail's two jerks go to jerks_out (2, 3). k = 0 when a ratio is not finite (a state too large to brake).

    The exact ratio is >= the cheap lower ratios (jerk and acceleration; then the speeds at the stage ends), so a k
    whose lower ratio already exceeds the bound (or, in the fallback, the best ratio so far) is decided without root
    finding."""
    v0, a0 = x[3:6], x[6:9]
    work = np.empty((5, 3))
    coeffs = np.empty((2, _QUARTIC + 1))
    deriv = np.zeros((_QUARTIC + 1, _QUARTIC + 1))
    roots = np.empty(_QUARTIC + 1)
    scratch = np.empty(_QUARTIC + 1)
    for k in range(k_low, n + 1):
        t = k * step_s
        lower = _jerk_accel_ratio(v0, a0, accel0_mps2, t, a_max, j_max, work)
        if lower <= bound:
            lower = _lower_ratio(lower, v0, a0, t, v_max, work, coeffs)
        if not math.isfinite(lower):
            return 0, lower, False
        if lower > bound:
            continue
        ratio = _ratio(lower, t, v_max, coeffs, deriv, roots, scratch)
        if not math.isfinite(ratio):
            return 0, ratio, False
        if ratio <= bound:
            jerks_out[:, :] = work[0:2]
            return k, ratio, True
    # No feasible k: the least ratio over the whole grid, examined in increasing lower ratio (a stable sort: equal
    # lower ratios in increasing k) until the lower ratio exceeds the best ratio found.
    lowers = np.empty(n)
    for k in range(1, n + 1):
        t = k * step_s
        lowers[k - 1] = _lower_ratio(_jerk_accel_ratio(v0, a0, accel0_mps2, t, a_max, j_max, work), v0, a0, t,
                                     v_max, work, coeffs)
        if not math.isfinite(lowers[k - 1]):
            return 0, lowers[k - 1], False
    best_ratio, best_k = math.inf, 0
    for i in np.argsort(lowers, kind="mergesort"):
        k = i + 1
        if lowers[i] > best_ratio:
            break
        if lowers[i] == best_ratio and k > best_k:      # at best a tie, lost to the smaller best_k
            continue
        t = k * step_s
        lower = _lower_ratio(_jerk_accel_ratio(v0, a0, accel0_mps2, t, a_max, j_max, work), v0, a0, t, v_max, work,
                             coeffs)
        ratio = _ratio(lower, t, v_max, coeffs, deriv, roots, scratch)
        if not math.isfinite(ratio):
            return 0, ratio, False
        if ratio < best_ratio or (ratio == best_ratio and k < best_k):
            best_ratio, best_k = ratio, k
    _fill_stages(v0, a0, best_k * step_s, work)
    jerks_out[:, :] = work[0:2]
    return best_k, best_ratio, False
