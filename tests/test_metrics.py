"""Episode metrics on analytic trajectories and against slow references (quadrature, dense sampling)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
from hypothesis import given, settings
from hypothesis import strategies as st

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import clearance
from hfmpc.common.metrics import (CLEARANCE_TOL_M, SuccessRule, episode_metrics, goal_dwell_end_s, min_clearance_m,
                            path_length_m, rms_jerk_mps3, success_time_s)
from hfmpc.common.scene import GoalRegion, Scene, Vehicle
from hfmpc.common.trajectory import Segments

WS_MIN, WS_MAX = np.array([-10.0, -10.0, 0.0]), np.array([20.0, 10.0, 5.0])
NO_BOXES = np.zeros((0, 3))


def segments(*pieces: tuple[float, list[float], list[float], list[float], list[float]]) -> Segments:
    """A trajectory from (dt, p, v, a, j) pieces laid end to end in time from t = 0 (states as given)."""
    dts = np.array([p[0] for p in pieces])
    t0 = np.concatenate([[0.0], np.cumsum(dts)[:-1]])
    return Segments(t0, dts, np.array([p[1] + p[2] + p[3] for p in pieces]), np.array([p[4] for p in pieces]))


def random_trajectory(seed: int, n: int = 30, dt: float = 0.05) -> Segments:
    rng = np.random.default_rng(seed)
    x0 = np.concatenate([[1.0, 0.0, 1.5], rng.normal(0, 0.8, 3), rng.normal(0, 1.0, 3)])
    return Segments.from_plan(x0, 0.0, dt, rng.normal(0, 6, (n, 3)))


# --- path length --------------------------------------------------------------------------------------------------
def test_path_length_straight_line_at_constant_speed():
    v = np.array([0.6, -0.3, 0.2])
    traj = Segments.from_plan(np.concatenate([[1, 2, 1], v, [0, 0, 0]]), 5.0,
                                np.array([0.05, 0.1, 0.02, 0.5, 0.33]), np.zeros((5, 3)))
    assert path_length_m(traj) == pytest.approx(np.linalg.norm(v) * 1.0, rel=1e-13)


def test_path_length_constant_acceleration_from_rest():
    a = np.array([0.3, 0.4, -1.2])
    traj = Segments.from_plan(np.concatenate([[0, 0, 2], [0, 0, 0], a]), 0.0, 0.05, np.zeros((40, 3)))
    assert path_length_m(traj) == pytest.approx(np.linalg.norm(a) * 2.0 ** 2 / 2.0, rel=1e-12)


def test_path_length_through_a_stop_and_back():
    # v = 1 - 2t on [0, 1.5]: 0.25 m forward, then 1 m back
    traj = segments((1.5, [0, 0, 1], [1, 0, 0], [-2, 0, 0], [0, 0, 0]))
    assert path_length_m(traj) == pytest.approx(1.25, rel=1e-12)


@pytest.mark.parametrize("c", [1.0, 1e-2, 1e-4, 1e-7])
def test_path_length_near_zero_speed_against_closed_form(c):
    # v(t) = (c, b (t - t_min), 0): |v| = sqrt(c² + b² (t - t_min)²), slowest c at t_min inside the segment
    b, t_min, dt = 2.0, 0.0317, 0.05

    def arc(u: float) -> float:
        return 0.5 * u * math.sqrt(c * c + b * b * u * u) + c * c / (2 * b) * math.asinh(b * u / c)

    traj = segments((dt, [0, 0, 1], [c, -b * t_min, 0], [0, b, 0], [0, 0, 0]))
    assert path_length_m(traj) == pytest.approx(arc(dt - t_min) + arc(t_min), rel=1e-9)


def quad_path_length(traj: Segments) -> float:
    """Slow reference: adaptive QUADPACK integration of |v| segment by segment."""
    total = 0.0
    for k in range(len(traj)):
        def speed(tau, k=k):
            v = traj.x0[k, 3:6] + traj.x0[k, 6:9] * tau + traj.jerk[k] * tau * tau / 2.0
            return float(np.linalg.norm(v))
        total += scipy.integrate.quad(speed, 0.0, traj.dt_s[k], epsabs=1e-15, epsrel=1e-13, limit=500)[0]
    return total


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_path_length_matches_quadrature_on_random_trajectories(seed):
    traj = random_trajectory(seed, n=20)
    assert path_length_m(traj) == pytest.approx(quad_path_length(traj), rel=1e-10)


def test_path_length_is_below_no_chord_sum():
    traj = random_trajectory(3, n=40)
    p = traj.sample(np.linspace(traj.start_s, traj.end_s, 100_001))[0]
    polyline = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    assert polyline <= path_length_m(traj) <= polyline * (1 + 1e-8)


# --- RMS jerk -----------------------------------------------------------------------------------------------------
def test_rms_jerk_by_hand():
    traj = segments((0.1, [0, 0, 1], [0, 0, 0], [0, 0, 0], [1, 0, 0]),
                    (0.3, [0, 0, 1], [0, 0, 0], [0, 0, 0], [0, 2, 0]),
                    (0.1, [0, 0, 1], [0, 0, 0], [0, 0, 0], [0, 0, 0]))
    # ∫|j|² = 1·0.1 + 4·0.3 = 1.3 over T = 0.5
    assert rms_jerk_mps3(traj) == pytest.approx(math.sqrt(1.3 / 0.5), rel=1e-14)


# --- clearance ----------------------------------------------------------------------------------------------------
def straight_pass(y: float, z: float, speed: float = 1.0, length_s: float = 9.0) -> Segments:
    n = int(round(length_s / 0.05))
    return Segments.from_plan(np.array([0.0, y, z, speed, 0, 0, 0, 0, 0]), 0.0, 0.05, np.zeros((n, 3)))


def clearance_of(traj: Segments, lo, hi, body: float = 0.1) -> float:
    return min_clearance_m(traj, obstacles_lo=np.array(lo, dtype=float), obstacles_hi=np.array(hi, dtype=float),
                           workspace_min=WS_MIN, workspace_max=WS_MAX, body_radius_m=body)


def test_clearance_of_a_straight_pass_by_a_box_face():
    got = clearance_of(straight_pass(0.4, 1.5), [[4, 1, 0]], [[5, 2, 3]])
    assert got == pytest.approx(0.6 - 0.1, abs=CLEARANCE_TOL_M)
    assert got >= 0.5                                         # the value is attained, never below the true minimum


def test_clearance_of_a_straight_pass_by_a_box_edge():
    got = clearance_of(straight_pass(0.4, 1.5), [[4.02, 1, 2]], [[5, 2, 3]])
    assert got == pytest.approx(math.hypot(0.6, 0.5) - 0.1, abs=CLEARANCE_TOL_M)


def test_clearance_to_the_workspace_floor_and_inside_a_box():
    assert clearance_of(straight_pass(0.0, 0.3), NO_BOXES, NO_BOXES) == pytest.approx(0.3 - 0.1, abs=1e-12)
    through = clearance_of(straight_pass(1.5, 1.5), [[4, 1, 0]], [[5, 2, 3]], body=0.0)
    assert through == pytest.approx(-0.5, abs=CLEARANCE_TOL_M)       # signed: half the box's depth at its centre


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_clearance_agrees_with_dense_sampling(seed):
    traj = random_trajectory(seed, n=30)
    rng = np.random.default_rng(seed)
    p_mid = traj.sample(traj.start_s + traj.duration_s * rng.uniform(size=6))[0]
    lo = p_mid + rng.uniform(-0.6, 0.3, (6, 3))
    hi = lo + rng.uniform(0.05, 0.5, (6, 3))
    got = clearance_of(traj, lo, hi)
    dt_dense = 2e-5
    times = np.arange(traj.start_s, traj.end_s, dt_dense)
    dense = clearance(traj.sample(times)[0], lo, hi, WS_MIN, WS_MAX).min() - 0.1
    lipschitz = float(traj.max_speed_mps().max()) * dt_dense / 2
    # both bracket the true minimum: [got - tol, got] and [dense - lipschitz, dense]
    assert dense - lipschitz <= got <= dense + CLEARANCE_TOL_M


def test_clearance_rejects_bad_geometry():
    traj = straight_pass(0.4, 1.5)
    with pytest.raises(InputError, match=r"obstacles\[0\]"):
        clearance_of(traj, [[4, 1, 0]], [[3, 2, 3]])
    with pytest.raises(InputError, match="body_radius_m"):
        clearance_of(traj, [[4, 1, 0]], [[5, 2, 3]], body=-0.1)
    with pytest.raises(InputError, match="traj"):
        min_clearance_m("not a trajectory", obstacles_lo=NO_BOXES, obstacles_hi=NO_BOXES, workspace_min=WS_MIN,
                        workspace_max=WS_MAX, body_radius_m=0.1)


# --- success ------------------------------------------------------------------------------------------------------
def cruise_then_brake(decel: float) -> tuple[Segments, np.ndarray]:
    """2 s at 1 m/s along x, then constant deceleration to rest, then 2 s at rest. Returns (traj, stop point)."""
    t_brake = 1.0 / decel
    stop = np.array([2.0 + 0.5 / decel, 0.0, 1.0])
    traj = segments((2.0, [0, 0, 1], [1, 0, 0], [0, 0, 0], [0, 0, 0]),
                    (t_brake, [2, 0, 1], [1, 0, 0], [-decel, 0, 0], [0, 0, 0]),
                    (2.0, list(stop), [0, 0, 0], [0, 0, 0], [0, 0, 0]))
    return traj, stop


def dwell(traj: Segments, center, radius: float = 0.3) -> float | None:
    return goal_dwell_end_s(traj, goal_center=np.asarray(center, dtype=float), goal_radius_m=radius)


def test_success_when_slow_enough_inside_the_goal_by_hand():
    traj, stop = cruise_then_brake(0.4)
    # |a| = 0.4 <= 0.5 while braking; |v| <= 0.3 from 1.75 s into the brake, at x = 3.1375, inside the ball
    assert dwell(traj, stop) == pytest.approx(2.0 + 1.75 + 0.3, abs=1e-12)


def test_success_waits_for_the_acceleration_limit():
    traj, stop = cruise_then_brake(0.6)
    # braking at 0.6 > 0.5 m/s² never counts: the dwell starts at rest
    assert dwell(traj, stop) == pytest.approx(2.0 + 1.0 / 0.6 + 0.3, abs=1e-12)


def test_no_success_when_passing_through_or_missing_the_goal():
    traj, stop = cruise_then_brake(0.4)
    assert dwell(traj, stop + [0.0, 0.5, 0.0]) is None               # stops 0.5 m beside the goal ball
    # slow (0.25 m/s) chord of 0.05 m through the ball: 0.2 s inside, shorter than the dwell
    offset = math.sqrt(0.3 ** 2 - 0.025 ** 2)
    slow = straight_pass(offset, 1.0, speed=0.25, length_s=8.0)
    assert dwell(slow, [1.0, 0.0, 1.0]) is None
    assert dwell(slow, [1.0, 0.0, 1.0], radius=0.31) is not None       # a slightly larger ball holds it long enough


def test_dwell_matches_dense_sampling_of_the_rule():
    rng = np.random.default_rng(12)
    traj = Segments.from_plan(np.array([0, 0, 1, 0.5, 0.2, 0, -0.3, 0, 0]), 0.0, 0.05,
                                rng.normal(0, 0.3, (80, 3)))
    center = traj.sample(1.2)[0] + [0.05, -0.03, 0.0]
    rule = SuccessRule(speed_max_mps=0.6, accel_max_mps2=0.8, dwell_s=0.3)
    got = goal_dwell_end_s(traj, goal_center=center, goal_radius_m=0.25, rule=rule)
    times = np.arange(traj.start_s, traj.end_s, 1e-4)
    p, v, a, _ = traj.sample(times)
    ok = (np.linalg.norm(p - center, axis=1) <= 0.25) & (np.linalg.norm(v, axis=1) <= 0.6) & \
        (np.linalg.norm(a, axis=1) <= 0.8)
    run = 0
    dense = None
    for i, flag in enumerate(ok):
        run = run + 1 if flag else 0
        if run * 1e-4 >= 0.3:
            dense = times[i]
            break
    assert dense is not None and got is not None
    assert got == pytest.approx(dense, abs=3e-4)


def test_success_requires_no_collision_until_then():
    traj, stop = cruise_then_brake(0.4)
    common = dict(goal_center=stop, goal_radius_m=0.3, workspace_min=WS_MIN, workspace_max=WS_MAX,
                  body_radius_m=0.1)
    clear = success_time_s(traj, obstacles_lo=NO_BOXES, obstacles_hi=NO_BOXES, **common)
    assert clear == pytest.approx(4.05, abs=1e-12)
    wall = dict(obstacles_lo=np.array([[1.0, 0.05, 0.0]]), obstacles_hi=np.array([[1.2, 1.0, 3.0]]))   # 5 cm away
    assert success_time_s(traj, **wall, **common) is None
    after = dict(obstacles_lo=np.array([[stop[0] + 0.15, -1, 0]]), obstacles_hi=np.array([[stop[0] + 1, 1, 3]]))
    # 0.15 m ahead of the stop point: the body touches only if it came closer than 0.1 m; it never does
    assert success_time_s(traj, **after, **common) == pytest.approx(4.05, abs=1e-12)


# --- one episode --------------------------------------------------------------------------------------------------
def scene_with(lo: np.ndarray, hi: np.ndarray, goal: np.ndarray) -> Scene:
    return Scene(name="metrics-test", workspace_min=WS_MIN, workspace_max=WS_MAX, vehicle=Vehicle(0.1, 0.05),
                 resolution=0.1, goal=GoalRegion(center=goal, radius=0.3),
                 obstacle_names=tuple(f"b{i}" for i in range(len(lo))), obstacles_lo=lo, obstacles_hi=hi,
                 starts=np.zeros((1, 3)))


def test_episode_metrics_of_a_successful_episode_cover_start_to_success():
    traj, stop = cruise_then_brake(0.4)
    scene = scene_with(np.array([[4.0, 1.0, 0.0]]), np.array([[5.0, 2.0, 3.0]]), stop)
    got = episode_metrics(traj, scene)
    assert set(got) == {"success", "success_time_s", "collision", "duration_s", "path_length_m", "min_clearance_m",
                        "rms_jerk"}
    assert got["success"] is True and got["collision"] is False
    assert got["success_time_s"] == pytest.approx(4.05, abs=1e-12)
    assert got["duration_s"] == pytest.approx(4.05, abs=1e-12)
    # by hand to t = 4.05: 2 m cruising, then 2.05 s of braking at 0.4 (v = 1 - 0.4 t): 2.05 - 0.2·2.05²
    assert got["path_length_m"] == pytest.approx(2.0 + 2.05 - 0.2 * 2.05 ** 2, rel=1e-12)
    assert got["min_clearance_m"] == pytest.approx(1.0 - 0.1, abs=CLEARANCE_TOL_M)  # the floor, 1 m below
    assert got["rms_jerk"] == 0.0


def test_episode_metrics_of_a_collision():
    traj, stop = cruise_then_brake(0.4)
    scene = scene_with(np.array([[1.0, -0.05, 0.0]]), np.array([[1.2, 1.0, 3.0]]), stop)
    got = episode_metrics(traj, scene)
    assert got["success"] is False and got["success_time_s"] is None and got["collision"] is True
    assert got["duration_s"] == pytest.approx(traj.duration_s)
    assert got["min_clearance_m"] == pytest.approx(-0.05 - 0.1, abs=CLEARANCE_TOL_M)
