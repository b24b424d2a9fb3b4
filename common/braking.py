"""The certified braking tail: from any state x = [p, v, a], two equal-length constant-jerk stages that end at rest.

When the validated horizon runs out, the streamer flies this tail instead of stepping the reference to rest, and the
validator certifies it (geometry) for every candidate's end state, so the fallback motion is checked too.

Closed form (stage length T, jerks j1 then j2; per axis, exact under the triple integrator):
    a(2T) = a0 + (j1 + j2) T = 0
    v(2T) = v0 + 2 a0 T + (3/2 j1 + 1/2 j2) T² = 0
  ⇒ j1 = −v0/T² − 3 a0/(2T),  j2 = v0/T² + a0/(2T).
T is the smallest value k·grid_step_s (k = 1, 2, … up to max_stage_s) for which the whole tail satisfies the
Euclidean limits ‖v‖ ≤ v_max, ‖a‖ ≤ a_max, ‖j‖ ≤ j_max, each checked exactly: jerk is constant per stage, ‖a‖ of a
linear a(t) peaks at a stage end, ‖v‖² is a quartic per stage maximised with `hfmpc.common.trajectory.polynomial_max`.
For v0 alone the profile is symmetric (j1 = −j2), ‖a‖ peaks at ‖v0‖/T mid-way and the tail travels v0·T.

A state from which no grid T satisfies the limits (e.g. ‖v‖ at v_max and still speeding up: every continuation
exceeds v_max) still gets a tail to rest: the grid T with the smallest worst ratio max(‖v‖/v_max, ‖a‖/a_max,
‖j‖/j_max), flagged `within_limits = False`. A state at rest gets the empty tail, and so does one within
REST_TOL of rest (the rounding residue of a rest-to-rest plan, ~1e-16): holding it steps v and a by less than that.

The grid search runs in one numba kernel (`hfmpc.common._braking_kernels`, the same arithmetic in the same order);
`braking_tail_reference` is the same search over numpy `limit_ratios`, kept as the slow reference.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np

from hfmpc.common import dynamics
from hfmpc.common._braking_kernels import _search_stage
from hfmpc.common.errors import InputError
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.trajectory import Segments, polynomial_max

REST_TOL = 1e-9         # m/s and m/s²: per component, what counts as at rest
_FIRST_CHUNK = 16       # grid values examined in the first batch: the first feasible T is usually a few steps above
_CHUNK = 128            # the lower bound; later batches (rare, and the infeasible case) take this many


@dataclass(frozen=True)
class BrakingConfig:
    limits: VehicleLimits = field(default_factory=VehicleLimits)
    grid_step_s: float = 0.005          # stage lengths tried: k · grid_step_s
    max_stage_s: float = 2.0            # the longest stage length tried (the limit set needs at most 0.8 s)
    limit_rel_tol: float = 1e-9         # a norm may exceed its limit by this fraction (the rounding of ‖a0‖)

    def __post_init__(self) -> None:
        if not isinstance(self.limits, VehicleLimits):
            raise InputError("limits", self.limits, "must be a VehicleLimits")
        for name in ("grid_step_s", "max_stage_s", "limit_rel_tol"):
            value = getattr(self, name)
            positive = name != "limit_rel_tol"
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
                    or value < 0.0 or (positive and value == 0.0):
                raise InputError(name, value, f"must be a finite number {'>' if positive else '>='} 0")
            object.__setattr__(self, name, float(value))
        if self.max_stage_s < self.grid_step_s:
            raise InputError("max_stage_s", self.max_stage_s, f"must be >= grid_step_s = {self.grid_step_s}")
        if self.max_stage_s / self.grid_step_s > 1e6:
            raise InputError("grid_step_s", self.grid_step_s, "more than a million grid values up to max_stage_s")

    @property
    def grid_size(self) -> int:
        return int(math.floor(self.max_stage_s / self.grid_step_s + 1e-9))


@dataclass(frozen=True, eq=False)
class BrakingTail:
    """Stages of length `stage_s` with constant `jerks` (0 or 2 rows) from `start_state` to rest."""
    start_state: np.ndarray     # (9,) [p, v, a]
    stage_s: float              # T; 0.0 for the empty tail
    jerks: np.ndarray           # (K, 3), K = 0 (already at rest) or 2
    states: np.ndarray          # (K+1, 9): start, after stage 1, end (v, a zero up to rounding)
    within_limits: bool
    limit_ratio: float          # max(‖v‖/v_max, ‖a‖/a_max, ‖j‖/j_max) over the tail, exact; 0 for the empty tail

    @property
    def empty(self) -> bool:
        return len(self.jerks) == 0

    @property
    def duration_s(self) -> float:
        return self.stage_s * len(self.jerks)

    @property
    def rest_position_m(self) -> np.ndarray:
        """Where the tail comes to rest (the hold position after it)."""
        return self.states[-1, 0:3].copy()

    def trajectory(self, t0_s: float) -> Segments:
        """The tail as constant-jerk segments starting at t0_s (needs a non-empty tail)."""
        if self.empty:
            raise InputError("tail", "empty", "an empty braking tail has no segments")
        return Segments(t0_s + self.stage_s * np.arange(len(self.jerks), dtype=np.float64),
                          np.full(len(self.jerks), self.stage_s), self.states[:-1], self.jerks)


def braking_jerks(velocity_mps: np.ndarray, acceleration_mps2: np.ndarray, stage_s: np.ndarray | float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(j1, j2) that bring (v0, a0) to rest in two stages of length T (module docstring); broadcast over T."""
    t = np.asarray(stage_s, dtype=np.float64)[..., None]
    v0 = np.asarray(velocity_mps, dtype=np.float64)
    a0 = np.asarray(acceleration_mps2, dtype=np.float64)
    return -v0 / (t * t) - 1.5 * a0 / t, v0 / (t * t) + 0.5 * a0 / t


def braking_tail(state: np.ndarray, config: BrakingConfig = BrakingConfig()) -> BrakingTail:
    """The braking tail of `state` [p, v, a] (9,) under `config` (deterministic: same state, same tail).

    The grid search runs in one numba kernel; `braking_tail_reference` is the same search in numpy."""
    x = _checked_state(state, config)
    if np.abs(x[3:9]).max() <= REST_TOL:
        return _empty_tail(x)
    n, step, limits = config.grid_size, config.grid_step_s, config.limits
    with np.errstate(over="ignore"):       # an overflow is refused by _first_grid_index, by name
        accel0 = float(np.linalg.norm(x[6:9]))
    k_low = _first_grid_index(state, x, accel0, config)
    jerks = np.empty((2, 3))
    k, ratio, within = _search_stage(x, accel0, step, n, k_low, 1.0 + config.limit_rel_tol, limits.v_max_mps,
                                     limits.a_max_mps2, limits.j_max_mps3, jerks)
    if k == 0:
        raise InputError("state", state, "too large to brake: the tail's limit ratios overflow float64")
    stage_s = float(k * step)
    return BrakingTail(x, stage_s, jerks, dynamics.rollout(x, jerks, stage_s), bool(within), float(ratio))


def braking_tail_reference(state: np.ndarray, config: BrakingConfig = BrakingConfig()) -> BrakingTail:
    """`braking_tail` by numpy alone: `limit_ratios` over chunks of grid values (the slow reference)."""
    x = _checked_state(state, config)
    if np.abs(x[3:9]).max() <= REST_TOL:
        return _empty_tail(x)
    n, step, limits = config.grid_size, config.grid_step_s, config.limits
    bound = 1.0 + config.limit_rel_tol
    k_low = _first_grid_index(state, x, float(np.linalg.norm(x[6:9])), config)
    best_ratio, best_k = math.inf, 1
    first, size = k_low, _FIRST_CHUNK
    while first <= n:
        ks = np.arange(first, min(first + size, n + 1))
        ratios = limit_ratios(x[3:6], x[6:9], ks * step, limits)
        feasible = np.flatnonzero(ratios <= bound)
        if len(feasible):
            return _tail(x, float(ks[feasible[0]] * step), float(ratios[feasible[0]]), True)
        best_ratio, best_k = _better(best_ratio, best_k, ratios, ks)
        first, size = first + size, _CHUNK
    if k_low > 1:           # no feasible T: the least violation may lie below the bound too
        ks = np.arange(1, k_low)
        best_ratio, best_k = _better(best_ratio, best_k, limit_ratios(x[3:6], x[6:9], ks * step, limits), ks)
    return _tail(x, float(best_k * step), best_ratio, False)


def _checked_state(state: object, config: object) -> np.ndarray:
    if not isinstance(config, BrakingConfig):
        raise InputError("config", type(config).__name__, "must be a BrakingConfig")
    try:
        x = np.array(state, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError("state", state, "must be 9 numbers [p, v, a]") from None
    if x.shape != (dynamics.STATE_DIM,) or not np.isfinite(x).all():
        raise InputError("state", state, "must be 9 finite numbers [p, v, a]")
    return x


def _first_grid_index(state: object, x: np.ndarray, accel0_mps2: float, config: BrakingConfig) -> int:
    """k_low: one grid step under the lower bound of T, within 1..n."""
    with np.errstate(over="ignore"):       # an overflow is refused below, by name
        speed0 = float(np.linalg.norm(x[3:6]))
    lower_s = _stage_lower_bound_s(speed0, accel0_mps2, config.limits)
    if not (math.isfinite(speed0) and math.isfinite(accel0_mps2) and math.isfinite(lower_s)):
        raise InputError("state", state, "too large to brake: its norms overflow float64")
    steps = min(lower_s / config.grid_step_s, config.grid_size + 2.0)      # the clip keeps a tiny grid step finite
    return min(max(int(math.floor(steps)) - 1, 1), config.grid_size)


def _stage_lower_bound_s(speed0_mps: float, accel0_mps2: float, limits: VehicleLimits) -> float:
    """No T below this satisfies the limits (triangle inequality on a(T) = −v0/T − a0/2 and j2 = v0/T² + a0/(2T)):
    ‖v0‖/T − ‖a0‖/2 <= a_max and ‖v0‖/T² − ‖a0‖/(2T) <= j_max."""
    v, a = speed0_mps, accel0_mps2
    by_acceleration = v / (limits.a_max_mps2 + 0.5 * a)
    by_jerk = (-0.5 * a + math.sqrt(0.25 * a * a + 4.0 * limits.j_max_mps3 * v)) / (2.0 * limits.j_max_mps3)
    return max(by_acceleration, by_jerk)


def _better(best_ratio: float, best_k: int, ratios: np.ndarray, ks: np.ndarray) -> tuple[float, int]:
    """The smaller worst ratio (the smaller T on a tie: chunks come in increasing T, ties keep the earlier)."""
    i = int(np.argmin(ratios))
    if ratios[i] < best_ratio or (ratios[i] == best_ratio and ks[i] < best_k):
        return float(ratios[i]), int(ks[i])
    return best_ratio, best_k


def limit_ratios(velocity_mps: np.ndarray, acceleration_mps2: np.ndarray, stage_s: np.ndarray,
                 limits: VehicleLimits) -> np.ndarray:
    """max(‖v‖/v_max, ‖a‖/a_max, ‖j‖/j_max) over the two-stage tail, exactly, for each stage length in stage_s (K,)."""
    t = np.asarray(stage_s, dtype=np.float64)
    v0 = np.asarray(velocity_mps, dtype=np.float64)
    a0 = np.asarray(acceleration_mps2, dtype=np.float64)
    j1, j2 = braking_jerks(v0, a0, t)
    tt = t[:, None]
    v1 = v0 + a0 * tt + 0.5 * j1 * tt * tt          # the state after stage 1
    a1 = a0 + j1 * tt
    jerk = np.maximum(np.linalg.norm(j1, axis=1), np.linalg.norm(j2, axis=1)) / limits.j_max_mps3
    accel = np.maximum(np.linalg.norm(a0), np.linalg.norm(a1, axis=1)) / limits.a_max_mps2   # a(2T) = 0
    speed2 = np.maximum(_speed_squared_max(np.broadcast_to(v0, v1.shape), np.broadcast_to(a0, a1.shape), j1, t),
                        _speed_squared_max(v1, a1, j2, t))
    speed = np.sqrt(np.maximum(speed2, 0.0)) / limits.v_max_mps
    return np.maximum(np.maximum(jerk, accel), speed)


def _speed_squared_max(v: np.ndarray, a: np.ndarray, j: np.ndarray, t: np.ndarray) -> np.ndarray:
    """max over tau in [0, t] of ‖v + a tau + j tau²/2‖², per row."""
    c2 = 0.5 * j
    dot = lambda u, w: np.einsum("ki,ki->k", u, w)  # noqa: E731
    coeffs = np.stack([dot(v, v), 2.0 * dot(v, a), dot(a, a) + 2.0 * dot(v, c2), 2.0 * dot(a, c2), dot(c2, c2)],
                      axis=1)
    return polynomial_max(coeffs, 0.0, t)


def _empty_tail(x: np.ndarray) -> BrakingTail:
    return BrakingTail(x, 0.0, np.zeros((0, 3)), x[None, :].copy(), True, 0.0)


def _tail(x: np.ndarray, stage_s: float, ratio: float, within: bool) -> BrakingTail:
    j1, j2 = braking_jerks(x[3:6], x[6:9], stage_s)
    jerks = np.stack([j1, j2])
    return BrakingTail(x, stage_s, jerks, dynamics.rollout(x, jerks, stage_s), within, ratio)
