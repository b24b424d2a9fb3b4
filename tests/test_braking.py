"""The braking tail: analytic cases, agreement with a slow brute-force reference, exact limits checked by dense
sampling, and the set of states it provably (densely tested) brakes within the limits."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hfmpc.common.braking import (REST_TOL, BrakingConfig, _first_grid_index, braking_jerks, braking_tail,
                            braking_tail_reference, limit_ratios)
from hfmpc.common.errors import InputError
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.trajectory import Segments

LIMITS = VehicleLimits()
CONFIG = BrakingConfig()
P0 = np.array([1.0, -2.0, 1.5])
# The certified set: ‖a‖ <= a_max and ‖v‖ + ‖a‖²/(2 j_max) <= v_max − margin. Without the margin it is the set of
# states that can brake at all along their acceleration (killing a at j_max first adds ‖a‖²/(2 j_max) of speed);
# the two-stage family reaches that boundary to within 0.012 m/s (measured), hence the margin.
CERTIFIED_MARGIN_MPS = 0.02


def state(v, a=(0.0, 0.0, 0.0), p=P0) -> np.ndarray:
    return np.concatenate([p, v, a]).astype(np.float64)


def in_certified_set(v: np.ndarray, a: np.ndarray, limits: VehicleLimits = LIMITS) -> bool:
    speed, accel = float(np.linalg.norm(v)), float(np.linalg.norm(a))
    return accel <= limits.a_max_mps2 and \
        speed + accel ** 2 / (2.0 * limits.j_max_mps3) <= limits.v_max_mps - CERTIFIED_MARGIN_MPS


# --- the slow reference: every grid T, jerks from a linear solve, exact extrema from hfmpc.common.trajectory ------------
def reference_tail_ratio(x: np.ndarray, stage_s: float, limits: VehicleLimits) -> tuple[float, Segments]:
    v0, a0 = x[3:6], x[6:9]
    t = stage_s
    system = np.array([[t, t], [1.5 * t * t, 0.5 * t * t]])      # a(2T) = 0, v(2T) = 0 per axis
    j = np.linalg.solve(system, np.stack([-a0, -v0 - 2.0 * a0 * t]))
    traj = Segments.from_plan(x, 0.0, t, j)
    ratio = max(float(traj.max_speed_mps().max()) / limits.v_max_mps,
                float(traj.max_acceleration_mps2().max()) / limits.a_max_mps2,
                float(traj.jerk_norm_mps3().max()) / limits.j_max_mps3)
    return ratio, traj


def reference_braking(x: np.ndarray, config: BrakingConfig = CONFIG) -> tuple[float, float]:
    """(smallest grid T within the limits, or the grid T of least violation; its ratio), by brute force."""
    best = (math.inf, 0.0)
    for k in range(1, config.grid_size + 1):
        t = k * config.grid_step_s
        ratio, _ = reference_tail_ratio(x, t, config.limits)
        if ratio <= 1.0 + config.limit_rel_tol:
            return t, ratio
        if ratio < best[0]:
            best = (ratio, t)
    return best[1], best[0]


def dense_maxima(tail) -> tuple[float, float, float]:
    traj = tail.trajectory(0.0)
    _p, v, a, j = traj.sample(np.linspace(traj.start_s, traj.end_s, 801))
    return (float(np.linalg.norm(v, axis=1).max()), float(np.linalg.norm(a, axis=1).max()),
            float(np.linalg.norm(j, axis=1).max()))


# --- analytic cases -------------------------------------------------------------------------------------------------
def test_at_rest_the_tail_is_empty():
    tail = braking_tail(state((0, 0, 0)))
    assert tail.empty and tail.duration_s == 0.0 and tail.within_limits and tail.limit_ratio == 0.0
    assert np.array_equal(tail.rest_position_m, P0)
    with pytest.raises(InputError):
        tail.trajectory(0.0)
    residue = braking_tail(state((1.5e-16, 0.0, 0.0), (0.0, -2.8e-17, 0.0)))    # what a rest-to-rest plan leaves
    assert residue.empty and np.array_equal(residue.rest_position_m, P0)
    assert not braking_tail(state((2 * REST_TOL, 0.0, 0.0))).empty


@pytest.mark.parametrize("v0", [[0.95, 0.0, 0.0], [0.3, -0.4, 0.1], [0.0, 0.0, -1.4], [1e-4, 0.0, 0.0]])
def test_pure_velocity_brakes_symmetrically_over_v0_T(v0):
    v0 = np.array(v0)
    speed = float(np.linalg.norm(v0))
    tail = braking_tail(state(v0))
    # ‖j‖ = ‖v0‖/T² and the peak ‖a‖ = ‖v0‖/T (mid-way); speed falls monotonically: the smallest admissible grid T
    needed = max(math.sqrt(speed / LIMITS.j_max_mps3), speed / LIMITS.a_max_mps2)
    expected = math.ceil(needed / CONFIG.grid_step_s - 1e-9) * CONFIG.grid_step_s
    assert tail.stage_s == pytest.approx(expected, abs=1e-12) and tail.within_limits
    np.testing.assert_allclose(tail.jerks[0], -v0 / tail.stage_s ** 2, rtol=1e-12)
    np.testing.assert_allclose(tail.jerks[1], -tail.jerks[0], rtol=1e-12)
    np.testing.assert_allclose(tail.states[1, 3:6], v0 / 2.0, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(tail.states[1, 6:9], -v0 / tail.stage_s, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(tail.rest_position_m, P0 + v0 * tail.stage_s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tail.states[-1, 3:9], 0.0, atol=1e-14)
    assert tail.duration_s == pytest.approx(2.0 * tail.stage_s)


def test_cruise_speed_brake_numbers():
    """From the 0.95 m/s cruise: T = 0.4 s (jerk-bound: sqrt(0.95/6) = 0.398 s), 0.8 s to rest over 0.38 m."""
    tail = braking_tail(state((0.95, 0.0, 0.0)))
    assert tail.stage_s == pytest.approx(0.4) and tail.rest_position_m[0] - P0[0] == pytest.approx(0.38)
    assert tail.limit_ratio == pytest.approx(0.95 / 0.16 / 6.0)


def test_pure_acceleration_closed_form():
    a0 = np.array([0.0, 2.0, 0.0])
    tail = braking_tail(state((0, 0, 0), a0))
    np.testing.assert_allclose(tail.jerks, np.stack(braking_jerks(np.zeros(3), a0, tail.stage_s)), rtol=1e-15)
    np.testing.assert_allclose(tail.states[1, 6:9], -a0 / 2.0, atol=1e-14)      # a(T) = −a0/2
    np.testing.assert_allclose(tail.states[-1, 3:9], 0.0, atol=1e-14)


def test_the_tail_is_deterministic_and_continuous_as_segments():
    x = state((0.7, -0.2, 0.3), (-1.0, 0.5, 0.8))
    first, second = braking_tail(x), braking_tail(x.copy())
    assert first.stage_s == second.stage_s and np.array_equal(first.states, second.states)
    traj = first.trajectory(12.5)
    assert traj.start_s == 12.5 and traj.end_s == pytest.approx(12.5 + first.duration_s)
    assert traj.is_continuous(1e-12) and np.array_equal(traj.x0[0], x)
    np.testing.assert_allclose(traj.end_state(), np.concatenate([first.rest_position_m, np.zeros(6)]), atol=1e-13)


# --- against the slow reference -------------------------------------------------------------------------------------
vectors = st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))


@settings(max_examples=25, deadline=None)
@given(vectors, vectors, st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_matches_the_brute_force_reference_and_dense_sampling(v_dir, a_dir, v_frac, a_frac):
    v = np.array(v_dir) * v_frac * LIMITS.v_max_mps / math.sqrt(3.0)
    a = np.array(a_dir) * a_frac * LIMITS.a_max_mps2 / math.sqrt(3.0)
    x = state(v, a)
    tail = braking_tail(x)
    if tail.empty:
        assert np.abs(x[3:9]).max() <= REST_TOL
        return
    ref_t, ref_ratio = reference_braking(x)
    assert tail.stage_s == pytest.approx(ref_t, abs=1e-12)
    assert tail.limit_ratio == pytest.approx(ref_ratio, rel=1e-9)
    assert tail.within_limits == (ref_ratio <= 1.0 + CONFIG.limit_rel_tol)
    _, ref_traj = reference_tail_ratio(x, ref_t, LIMITS)
    np.testing.assert_allclose(tail.jerks, ref_traj.jerk, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(tail.states[-1], np.concatenate([ref_traj.end_state()[:3], np.zeros(6)]), atol=1e-9)
    speed, accel, jerk = dense_maxima(tail)
    worst = max(speed / LIMITS.v_max_mps, accel / LIMITS.a_max_mps2, jerk / LIMITS.j_max_mps3)
    assert worst <= tail.limit_ratio * (1.0 + 1e-9)          # sampling never sees more than the exact maximum
    assert worst >= tail.limit_ratio * 0.99                  # and nearly reaches it (801 samples)
    if tail.within_limits and tail.stage_s > CONFIG.grid_step_s:
        shorter = limit_ratios(x[3:6], x[6:9], np.array([tail.stage_s - CONFIG.grid_step_s]), LIMITS)[0]
        assert shorter > 1.0 + CONFIG.limit_rel_tol              # the smallest grid T: one step less violates


# --- the certified set ----------------------------------------------------------------------------------------------
def test_every_state_of_the_certified_set_brakes_within_the_limits():
    """The limits are Euclidean, so feasibility depends only on ‖v‖, ‖a‖ and the angle between them: a dense grid
    over those three covers the whole set (directions included)."""
    failures, inside = [], 0
    for speed in np.linspace(0.0, LIMITS.v_max_mps, 15):
        for accel in np.linspace(0.0, LIMITS.a_max_mps2, 11):
            for angle in np.linspace(0.0, math.pi, 9):
                v = np.array([speed, 0.0, 0.0])
                a = accel * np.array([math.cos(angle), math.sin(angle), 0.0])
                if not in_certified_set(v, a):
                    continue
                inside += 1
                if not braking_tail(state(v, a)).within_limits:
                    failures.append((speed, accel, angle))
    assert inside > 700 and failures == []


@settings(max_examples=60, deadline=None)
@given(vectors, vectors, st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_random_states_of_the_certified_set_brake_within_the_limits(v_dir, a_dir, v_frac, a_frac):
    v, a = np.array(v_dir), np.array(a_dir)
    v = v / max(np.linalg.norm(v), 1e-9) * v_frac * LIMITS.v_max_mps
    a = a / max(np.linalg.norm(a), 1e-9) * a_frac * LIMITS.a_max_mps2
    if in_certified_set(v, a):
        tail = braking_tail(state(v, a))
        assert tail.within_limits and tail.limit_ratio <= 1.0 + CONFIG.limit_rel_tol


def test_a_state_that_cannot_brake_still_comes_to_rest_with_the_least_violation():
    """‖v‖ = v_max while still speeding up: every continuation exceeds v_max."""
    x = state((LIMITS.v_max_mps, 0.0, 0.0), (1.0, 0.0, 0.0))
    tail = braking_tail(x)
    assert not tail.within_limits and tail.limit_ratio > 1.0 and not tail.empty
    np.testing.assert_allclose(tail.states[-1, 3:9], 0.0, atol=1e-13)
    coarse = BrakingConfig(grid_step_s=0.02)
    ref_t, ref_ratio = reference_braking(x, coarse)
    fallback = braking_tail(x, coarse)
    assert fallback.stage_s == pytest.approx(ref_t) and fallback.limit_ratio == pytest.approx(ref_ratio, rel=1e-9)


def test_other_limits_and_grids():
    slow = VehicleLimits(v_max_mps=0.5, a_max_mps2=0.5, j_max_mps3=1.0)
    tail = braking_tail(state((0.4, 0.0, 0.0)), BrakingConfig(limits=slow, grid_step_s=0.01))
    assert tail.stage_s == pytest.approx(0.8) and tail.within_limits        # 0.4/0.5 = 0.8 s (acceleration-bound)
    assert braking_tail(state((0.4, 0.0, 0.0)), BrakingConfig(limits=slow)).stage_s == pytest.approx(0.8)


@pytest.mark.parametrize("bad, field", [
    (np.zeros(6), "state"), (np.full(9, np.nan), "state"), ("fast", "state"),
])
def test_bad_states_are_refused(bad, field):
    with pytest.raises(InputError) as info:
        braking_tail(bad)
    assert info.value.field == field


@pytest.mark.parametrize("kwargs, field", [
    ({"grid_step_s": 0.0}, "grid_step_s"), ({"max_stage_s": math.inf}, "max_stage_s"),
    ({"max_stage_s": 0.001}, "max_stage_s"), ({"limit_rel_tol": -1.0}, "limit_rel_tol"),
    ({"limits": (1.4, 2.5, 6.0)}, "limits"), ({"grid_step_s": 1e-9}, "grid_step_s"),
    ({"grid_step_s": True}, "grid_step_s"),
])
def test_bad_configs_are_refused(kwargs, field):
    with pytest.raises(InputError) as info:
        BrakingConfig(**kwargs)
    assert info.value.field == field
    with pytest.raises(InputError):
        braking_tail(state((1.0, 0.0, 0.0)), config="default")


# --- the numba kernel against the numpy reference (braking_tail_reference: limit_ratios over chunks) ----------------
def assert_same_tail(fast, slow):
    """The same decision (T, within_limits) and, to rounding, the same ratio, jerks and states."""
    assert fast.stage_s == slow.stage_s and fast.within_limits == slow.within_limits
    assert fast.limit_ratio == pytest.approx(slow.limit_ratio, rel=1e-12, abs=0.0)
    np.testing.assert_allclose(fast.jerks, slow.jerks, rtol=1e-12, atol=0.0)
    np.testing.assert_allclose(fast.states, slow.states, rtol=1e-12, atol=1e-15)


def end_state(v_dir, a_dir, speed_mps, accel_mps2) -> np.ndarray:
    """A realistic candidate end state: speed and acceleration magnitudes along (normalised) directions."""
    v, a = np.asarray(v_dir, dtype=float), np.asarray(a_dir, dtype=float)
    v = v / np.linalg.norm(v) * speed_mps if np.linalg.norm(v) > 1e-6 else np.zeros(3)
    a = a / np.linalg.norm(a) * accel_mps2 if np.linalg.norm(a) > 1e-6 else np.zeros(3)
    return state(v, a)


CONFIGS = [CONFIG, BrakingConfig(grid_step_s=0.01, max_stage_s=0.3),        # a short grid: often no feasible T
           BrakingConfig(limits=VehicleLimits(0.5, 0.5, 1.0), grid_step_s=0.02, limit_rel_tol=0.0)]


@settings(max_examples=150, deadline=None)
@given(vectors, vectors, st.floats(0.0, 1.5), st.floats(0.0, 3.0), st.sampled_from(range(len(CONFIGS))))
def test_the_kernel_decides_as_the_numpy_reference(v_dir, a_dir, speed, accel, config_index):
    config = CONFIGS[config_index]
    x = end_state(v_dir, a_dir, speed, accel)
    assert_same_tail(braking_tail(x, config), braking_tail_reference(x, config))


def test_the_kernel_decides_as_the_numpy_reference_on_seeded_end_states():
    rng = np.random.default_rng(20261213)
    directions = rng.normal(size=(300, 2, 3))
    speeds, accels = rng.uniform(0.0, 1.5, 300), rng.uniform(0.0, 3.0, 300)
    outcomes = set()
    for (v_dir, a_dir), speed, accel in zip(directions, speeds, accels):
        x = end_state(v_dir, a_dir, speed, accel)
        fast = braking_tail(x)
        assert_same_tail(fast, braking_tail_reference(x))
        outcomes.add(fast.within_limits)
    assert outcomes == {True, False}            # both the first-feasible search and the fallback were compared


def test_the_kernel_at_rest_and_within_rest_tol():
    for x in (state((0, 0, 0)), state((0.5 * REST_TOL, 0.0, 0.0), (0.0, 0.0, -REST_TOL))):
        fast, slow = braking_tail(x), braking_tail_reference(x)
        assert fast.empty and slow.empty and fast.limit_ratio == 0.0 and np.array_equal(fast.states, slow.states)


@pytest.mark.parametrize("v, a", [
    ((LIMITS.v_max_mps, 0.0, 0.0), (1.0, 0.0, 0.0)),       # at v_max and still speeding up: one least violation
    ((1.2, 0.3, 0.0), (2.5, 0.0, 0.0)),
    ((1.45, 0.0, 0.0), (-1.0, 0.0, 0.0)),                 # above v_max: ‖v0‖/v_max for ~300 T, a tie to the smallest
    ((1.45, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ((1.5, 0.0, 0.0), (0.0, 1.0, 0.0)),
])
def test_the_kernel_fallback_when_no_grid_value_is_feasible(v, a):
    x = state(v, a)
    fast = braking_tail(x)
    assert not fast.within_limits and fast.limit_ratio > 1.0
    assert_same_tail(fast, braking_tail_reference(x))
    every = limit_ratios(x[3:6], x[6:9], np.arange(1, CONFIG.grid_size + 1) * CONFIG.grid_step_s, LIMITS)
    assert fast.stage_s == (int(np.argmin(every)) + 1) * CONFIG.grid_step_s
    assert fast.limit_ratio == pytest.approx(every.min(), rel=1e-12)


def test_the_kernel_finds_a_first_feasible_value_beyond_the_first_chunk():
    """Acceleration along the velocity: the lower bound (jerk and acceleration only) is 40 grid steps short."""
    x = state((0.6, 0.0, 0.0), (1.0, 0.0, 0.0))
    k_low = _first_grid_index(x, x, 1.0, CONFIG)
    fast = braking_tail(x)
    k = round(fast.stage_s / CONFIG.grid_step_s)
    assert fast.within_limits and k >= k_low + 16           # the numpy reference's first chunk holds 16 values
    assert_same_tail(fast, braking_tail_reference(x))
    below = limit_ratios(x[3:6], x[6:9], np.arange(k_low, k) * CONFIG.grid_step_s, LIMITS)
    assert (below > 1.0 + CONFIG.limit_rel_tol).all()


@pytest.mark.parametrize("speed", [1e-4, 0.3, 0.95, 1.4])
def test_the_kernel_matches_the_analytic_pure_velocity_ratio(speed):
    """v0 alone: ‖j‖ = ‖v0‖/T², peak ‖a‖ = ‖v0‖/T, speed falls from ‖v0‖ monotonically."""
    v0 = speed * np.array([0.48, -0.6, 0.64])
    fast, slow = braking_tail(state(v0)), braking_tail_reference(state(v0))
    t = fast.stage_s
    expected = max(speed / t ** 2 / LIMITS.j_max_mps3, speed / t / LIMITS.a_max_mps2, speed / LIMITS.v_max_mps)
    assert fast.limit_ratio == pytest.approx(expected, rel=1e-12) and fast.within_limits
    assert_same_tail(fast, slow)


@pytest.mark.parametrize("speed", [1e150, 1e200])
def test_a_state_too_large_to_brake_is_refused_naming_the_state(speed):
    """1e150 m/s: the quartic's coefficients overflow; 1e200 m/s: already ‖v‖ does."""
    with pytest.raises(InputError) as info, np.errstate(over="raise"):     # and no overflow warning on the way
        braking_tail(state((speed, 0.0, 0.0)))
    assert info.value.field == "state"
    with pytest.raises(InputError), np.errstate(over="ignore"):     # numpy's reference overflows on the way
        braking_tail_reference(state((speed, 0.0, 0.0)))
