"""Piecewise constant-jerk trajectories (docs/reference.md `--traj`) and exact extrema of their segment polynomials.

A trajectory is M segments; segment k starts at time t0_s[k] in state x0[k] = [p, v, a] and applies jerk[k] for
dt_s[k] seconds, so within it position is a cubic, velocity a quadratic and acceleration a linear polynomial of the
local time tau = t - t0_s[k] in [0, dt_s[k]]. Segments are contiguous in time; their states need not be (a replan
from a measured state starts a new segment off the old reference), `continuity_errors` tells.

The polynomial helpers at the end find real roots and maxima of such polynomials on an interval exactly up to
floating point: the roots of each derivative split the interval into pieces on which the next lower derivative is
monotone, so every root is bracketed and found by bisection (no root is missed, no companion-matrix round-off).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numba
import numpy as np

from hfmpc.common import dynamics
from hfmpc.common.errors import InputError

NPZ_KEYS = ("t0", "dt", "x0", "jerk")       # docs/reference.md `--traj` arrays, in this order
_TIME_REL_EPS = 16.0 * np.finfo(np.float64).eps
_TIME_ABS_TOL_S = 1e-9


def _time_tol(t: np.ndarray | float) -> np.ndarray | float:
    """How far two times may differ and still be the same instant (float64 spacing grows with |t|)."""
    return np.maximum(_TIME_ABS_TOL_S, _TIME_REL_EPS * np.abs(t))


def _finite_array(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise InputError(name, value, f"must be numeric ({exc})") from None
    if arr.ndim != len(shape) or any(want is not None and got != want for got, want in zip(arr.shape, shape)):
        wanted = "(" + ", ".join("M" if s is None else str(s) for s in shape) + ")"
        raise InputError(name, value, f"must have shape {wanted}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InputError(name, value, "must be finite")
    return arr


@dataclass(frozen=True, eq=False)
class Segments:
    t0_s: np.ndarray    # (M,) segment start times, s
    dt_s: np.ndarray    # (M,) segment durations, s, > 0
    x0: np.ndarray      # (M, 9) state [p, v, a] at each segment start
    jerk: np.ndarray    # (M, 3) constant jerk of each segment, m/s³

    def __post_init__(self) -> None:
        t0 = _finite_array("t0_s", self.t0_s, (None,))
        if len(t0) == 0:
            raise InputError("t0_s", self.t0_s, "a trajectory needs at least one segment")
        m = len(t0)
        dt = _finite_array("dt_s", self.dt_s, (m,))
        x0 = _finite_array("x0", self.x0, (m, dynamics.STATE_DIM))
        jerk = _finite_array("jerk", self.jerk, (m, dynamics.INPUT_DIM))
        if (dt <= 0.0).any():
            k = int(np.argmax(dt <= 0.0))
            raise InputError(f"dt_s[{k}]", float(dt[k]), "segment durations must be > 0")
        ends = t0[:-1] + dt[:-1]
        bad = np.abs(t0[1:] - ends) > _time_tol(t0[1:])
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError(f"t0_s[{k + 1}]", float(t0[k + 1]),
                             f"segment {k + 1} must start where segment {k} ends ({float(ends[k])!r} s)")
        for name, arr in (("t0_s", t0), ("dt_s", dt), ("x0", x0), ("jerk", jerk)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    # --- construction -------------------------------------------------------------------------------------------
    @classmethod
    def from_plan(cls, x0: np.ndarray, t0_s: float, dt_s: float | np.ndarray, jerks: np.ndarray) -> Segments:
        """Roll a plan (start state, start time, stage length(s), jerks (N, 3)) out with the dynamics model."""
        jerks = _finite_array("jerks", jerks, (None, dynamics.INPUT_DIM))
        n = len(jerks)
        if n == 0:
            raise InputError("jerks", jerks, "a plan needs at least one stage")
        start = _finite_array("x0", x0, (dynamics.STATE_DIM,))
        t_start = float(_finite_array("t0_s", t0_s, ()))
        uniform = np.ndim(dt_s) == 0
        dts = np.full(n, float(_finite_array("dt_s", dt_s, ()))) if uniform else _finite_array("dt_s", dt_s, (n,))
        if (dts <= 0.0).any():
            raise InputError("dt_s", dt_s, "stage lengths must be > 0")
        if uniform:
            states = dynamics.rollout(start, jerks, float(dts[0]))
        else:
            states = np.empty((n + 1, dynamics.STATE_DIM))
            states[0] = start
            for k in range(n):
                states[k + 1] = dynamics.step(states[k], jerks[k], float(dts[k]))
        t0 = t_start + np.concatenate([[0.0], np.cumsum(dts[:-1])])
        return cls(t0, dts, states[:-1], jerks)

    @classmethod
    def concatenate(cls, parts: Sequence[Segments]) -> Segments:
        """Join trajectories that follow each other in time (each starts where the previous one ends)."""
        if len(parts) == 0:
            raise InputError("parts", parts, "need at least one trajectory to concatenate")
        for i, part in enumerate(parts):
            if not isinstance(part, Segments):
                raise InputError(f"parts[{i}]", part, "must be a Segments")
        for i in range(1, len(parts)):
            prev_end, start = parts[i - 1].end_s, parts[i].start_s
            if abs(start - prev_end) > _time_tol(start):
                raise InputError(f"parts[{i}].t0_s[0]", start, f"must equal the previous part's end {prev_end!r} s")
        return cls(np.concatenate([p.t0_s for p in parts]), np.concatenate([p.dt_s for p in parts]),
                   np.concatenate([p.x0 for p in parts]), np.concatenate([p.jerk for p in parts]))

    def slice(self, t_a: float, t_b: float) -> Segments:
        """The part on [t_a, t_b] (within [start_s, end_s]); a cut inside a segment re-evaluates its start state."""
        t_a, t_b = self._time_in_range("t_a", t_a), self._time_in_range("t_b", t_b)
        if t_b - t_a <= _time_tol(t_b):
            raise InputError("t_b", t_b, f"must be later than t_a = {t_a!r} s")
        seg_end = self.t0_s + self.dt_s
        lo = np.maximum(self.t0_s, t_a)
        hi = np.minimum(seg_end, t_b)
        overlap = hi - lo
        keep = overlap > _time_tol(hi)
        if not keep.any():          # a span of a few tolerances across a boundary: keep its longest part
            keep = overlap == overlap.max()
        first = int(np.argmax(keep))
        x0 = self.x0[keep].copy()
        x0[0] = dynamics.step(self.x0[first], self.jerk[first], float(lo[first] - self.t0_s[first]))
        return Segments(lo[keep], overlap[keep], x0, self.jerk[keep])

    def truncate(self, t_end_s: float) -> Segments:
        """The part on [start_s, t_end_s]."""
        return self.slice(self.start_s, t_end_s)

    # --- npz (docs/reference.md `--traj`) ---------------------------------------------------------------------------------
    def to_npz_arrays(self) -> dict[str, np.ndarray]:
        return {"t0": self.t0_s.copy(), "dt": self.dt_s.copy(), "x0": self.x0.copy(), "jerk": self.jerk.copy()}

    @classmethod
    def from_npz_arrays(cls, arrays: Mapping[str, object]) -> Segments:
        keys = set(arrays.keys())
        missing, unknown = set(NPZ_KEYS) - keys, keys - set(NPZ_KEYS)
        if missing:
            raise InputError("traj", sorted(missing), f"missing arrays; a trajectory file holds {list(NPZ_KEYS)}")
        if unknown:
            raise InputError("traj", sorted(unknown), f"unknown arrays; a trajectory file holds {list(NPZ_KEYS)}")
        return cls(arrays["t0"], arrays["dt"], arrays["x0"], arrays["jerk"])

    # --- time and states ----------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.t0_s)

    @property
    def start_s(self) -> float:
        return float(self.t0_s[0])

    @property
    def end_s(self) -> float:
        return float(self.t0_s[-1] + self.dt_s[-1])

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s

    def end_states(self) -> np.ndarray:
        """State at the end of every segment, (M, 9)."""
        return dynamics.step(self.x0, self.jerk, self.dt_s[:, None])

    def end_state(self) -> np.ndarray:
        return self.end_states()[-1]

    def continuity_errors(self) -> np.ndarray:
        """Max |x0[k+1] - end state of segment k| over the 9 state entries, per boundary: (M-1,)."""
        return np.abs(self.x0[1:] - self.end_states()[:-1]).max(axis=1, initial=0.0)

    def is_continuous(self, tol: float = 1e-9) -> bool:
        return bool((self.continuity_errors() <= tol).all())

    def _time_in_range(self, name: str, t: float) -> float:
        t = float(_finite_array(name, t, ()))
        if t < self.start_s - _time_tol(self.start_s) or t > self.end_s + _time_tol(self.end_s):
            raise InputError(name, t, f"outside the trajectory's time span [{self.start_s!r}, {self.end_s!r}] s")
        return min(max(t, self.start_s), self.end_s)

    def sample(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Exact (p, v, a, j) at time(s) t, each of shape t.shape + (3,). At a segment boundary the later one wins."""
        try:
            times = np.asarray(t, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError("t", t, "must be numeric") from None
        tol_lo, tol_hi = _time_tol(self.start_s), _time_tol(self.end_s)
        if not np.isfinite(times).all() or (times < self.start_s - tol_lo).any() or (times > self.end_s + tol_hi).any():
            raise InputError("t", t, f"must be finite and within [{self.start_s!r}, {self.end_s!r}] s")
        idx = np.clip(np.searchsorted(self.t0_s, times, side="right") - 1, 0, len(self) - 1)
        tau = np.clip(times - self.t0_s[idx], 0.0, self.dt_s[idx])
        state = dynamics.step(self.x0[idx], self.jerk[idx], tau[..., None])
        return state[..., 0:3], state[..., 3:6], state[..., 6:9], self.jerk[idx].copy()

    # --- segment polynomials and their exact extrema ------------------------------------------------------------
    def position_coefficients(self) -> np.ndarray:
        """Power-basis coefficients of p(tau) per segment and axis, ascending: (M, 4, 3) = [p, v, a/2, j/6]."""
        return np.stack([self.x0[:, 0:3], self.x0[:, 3:6], self.x0[:, 6:9] / 2.0, self.jerk / 6.0], axis=1)

    def speed_squared_coefficients(self) -> np.ndarray:
        """Coefficients of the quartic |v(tau)|², ascending: (M, 5)."""
        c0, c1, c2 = self.x0[:, 3:6], self.x0[:, 6:9], self.jerk / 2.0      # v(tau) = c0 + c1 tau + c2 tau²
        dot = lambda u, w: np.einsum("ki,ki->k", u, w)  # noqa: E731
        return np.stack([dot(c0, c0), 2.0 * dot(c0, c1), dot(c1, c1) + 2.0 * dot(c0, c2), 2.0 * dot(c1, c2),
                         dot(c2, c2)], axis=1)

    def position_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact per-axis min and max of p over each segment: two (M, 3) arrays."""
        c = np.moveaxis(self.position_coefficients(), 2, 1).reshape(-1, 4)        # (3M, 4), axis fastest
        ends = np.repeat(self.dt_s, 3)
        hi = _segment_max(c, ends).reshape(-1, 3)
        lo = -_segment_max(-c, ends).reshape(-1, 3)
        return lo, hi

    def max_speed_mps(self) -> np.ndarray:
        """Exact max |v| over each segment: (M,)."""
        return np.sqrt(np.maximum(_segment_max(self.speed_squared_coefficients(), self.dt_s), 0.0))

    def max_acceleration_mps2(self) -> np.ndarray:
        """Exact max |a| over each segment: (M,). a is linear in tau, so its norm (convex) peaks at an end."""
        return np.maximum(np.linalg.norm(self.x0[:, 6:9], axis=1), np.linalg.norm(self.end_states()[:, 6:9], axis=1))

    def jerk_norm_mps3(self) -> np.ndarray:
        return np.linalg.norm(self.jerk, axis=1)


# --- real roots and maxima of polynomials on an interval ------------------------------------------------------------
def _validated_polynomials(coeffs: object, lo: object, hi: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = _finite_array("coeffs", coeffs, (None, None))
    if c.shape[1] < 2:
        raise InputError("coeffs", coeffs, "need degree >= 1 (at least 2 ascending coefficients per row)")
    k = len(c)
    try:
        a = np.ascontiguousarray(np.broadcast_to(_finite_array("lo", lo, (None,) * np.ndim(lo)), (k,)))
        b = np.ascontiguousarray(np.broadcast_to(_finite_array("hi", hi, (None,) * np.ndim(hi)), (k,)))
    except ValueError:
        raise InputError("lo/hi", (np.shape(lo), np.shape(hi)), f"must broadcast to ({k},)") from None
    if (a > b).any():
        i = int(np.argmax(a > b))
        raise InputError(f"hi[{i}]", float(b[i]), f"interval end must be >= its start {float(a[i])!r}")
    return np.ascontiguousarray(c), a, b


def polynomial_roots(coeffs: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray) -> np.ndarray:
    """Real roots in [lo, hi] of each row of ascending coefficients (K, n+1): (K, n) sorted, NaN-padded.

    Every root where the polynomial changes sign is found to full precision, and so is a zero at lo or hi (to
    within the rounding error of evaluating it there);
    a root where it only touches zero (even multiplicity) may be missed, which never changes its sign pattern on
    the interval. An identically zero row has no roots.
    """
    c, a, b = _validated_polynomials(coeffs, lo, hi)
    out = np.full((len(c), c.shape[1] - 1), np.nan)
    _batch_roots(c, a, b, out)
    return out


def _segment_max(coeffs: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """polynomial_max on [0, dt_s] of coefficients made from a Segments's own arrays: finite and dt_s > 0 by
    construction, so they skip the validation (the validator asks for these on every candidate)."""
    return _batch_max(np.ascontiguousarray(coeffs), np.zeros(len(coeffs)), np.ascontiguousarray(dt_s))


def polynomial_max(coeffs: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray) -> np.ndarray:
    """Max over [lo, hi] of each row of ascending coefficients (K, n+1): (K,), exact up to rounding."""
    c, a, b = _validated_polynomials(coeffs, lo, hi)
    return _batch_max(c, a, b)


@numba.njit(cache=True)
def _horner(c, deg, x):
    y = c[deg]
    for i in range(deg - 1, -1, -1):
        y = y * x + c[i]
    return y


@numba.njit(cache=True)
def _at_end(c, deg, x):
    """The polynomial at an interval end, snapped to 0 within Horner's rounding bound: a root that lies exactly at
    the end (e.g. the end of a stage) must not be lost to a last-bit sign error."""
    y = _horner(c, deg, x)
    bound = abs(c[deg])
    for i in range(deg - 1, -1, -1):
        bound = bound * abs(x) + abs(c[i])
    return 0.0 if abs(y) <= 4.0 * (deg + 1) * 2.220446049250313e-16 * bound else y


@numba.njit(cache=True)
def _bisect(c, deg, lo, hi, f_lo):
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        f_mid = _horner(c, deg, mid)
        if f_mid == 0.0:
            return mid
        if (f_mid < 0.0) == (f_lo < 0.0):
            lo = mid
            f_lo = f_mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@numba.njit(cache=True)
def _fill_derivatives(c, deriv):
    """deriv[m, :n+1-m] = ascending coefficients of the m-th derivative of c (degree n)."""
    n = c.shape[0] - 1
    deriv[0, :] = c
    for m in range(1, n + 1):
        for i in range(n + 1 - m):
            deriv[m, i] = deriv[m - 1, i + 1] * (i + 1)


@numba.njit(cache=True)
def _derivative_roots(deriv, order, a, b, out, scratch):
    """Roots in [a, b] of derivative `order` (0 = the polynomial), sorted into out; returns their count.

    From the highest derivative down: the roots of derivative m+1 cut [a, b] into pieces where derivative m is
    monotone, so each of its roots is the one sign change on a piece.
    """
    n = deriv.shape[0] - 1
    count = 0
    for m in range(n - 1, order - 1, -1):
        deg = n - m
        c = deriv[m]
        nonzero = False
        for i in range(deg + 1):
            if c[i] != 0.0:
                nonzero = True
        found = 0
        if nonzero:
            left = a
            f_left = _at_end(c, deg, left)
            for piece in range(count + 1):
                right = out[piece] if piece < count else b
                f_right = _at_end(c, deg, right) if piece == count else _horner(c, deg, right)
                if f_left == 0.0:
                    if found == 0 or scratch[found - 1] != left:
                        scratch[found] = left
                        found += 1
                elif f_right != 0.0 and (f_left < 0.0) != (f_right < 0.0):
                    scratch[found] = _bisect(c, deg, left, right, f_left)
                    found += 1
                left = right
                f_left = f_right
                if found >= deg:
                    break
            if found < deg and f_left == 0.0 and left == b and (found == 0 or scratch[found - 1] != b):
                scratch[found] = b
                found += 1
        out[:found] = scratch[:found]
        count = found
    return count


@numba.njit(cache=True)
def _batch_roots(coeffs, a, b, out):
    n = coeffs.shape[1] - 1
    deriv = np.zeros((n + 1, n + 1))
    roots = np.empty(n + 1)
    scratch = np.empty(n + 1)
    for k in range(coeffs.shape[0]):
        _fill_derivatives(coeffs[k], deriv)
        count = _derivative_roots(deriv, 0, a[k], b[k], roots, scratch)
        out[k, :count] = roots[:count]


@numba.njit(cache=True)
def _batch_max(coeffs, a, b):
    n = coeffs.shape[1] - 1
    deriv = np.zeros((n + 1, n + 1))
    roots = np.empty(n + 1)
    scratch = np.empty(n + 1)
    best = np.empty(coeffs.shape[0])
    for k in range(coeffs.shape[0]):
        c = coeffs[k]
        value = max(_horner(c, n, a[k]), _horner(c, n, b[k]))
        _fill_derivatives(c, deriv)
        count = _derivative_roots(deriv, 1, a[k], b[k], roots, scratch)
        for i in range(count):
            value = max(value, _horner(c, n, roots[i]))
        best[k] = value
    return best
