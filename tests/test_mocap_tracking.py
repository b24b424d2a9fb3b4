"""The bridge's per-body tracking (hfmpc.services.mocap.tracking) and frame handling (hfmpc.services.mocap.bridge):
latency, frame transform, the velocity filter against its analytic lag and a naive reference, and every gate."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hfmpc.common.errors import InputError
from hfmpc.common.pose_gate import PoseGateConfig
from hfmpc.common.resources import shipped_scene
from hfmpc.common.scene import load_scene
from hfmpc.common.vehicles import FrameTransform, VehicleSpec
from hfmpc.services.mocap.bridge import Bridge, mock_rigid_bodies, start_pose_in_mocap
from hfmpc.services.mocap.tracking import BodyTracker, TrackingConfig, filter_gain, velocity_lag_s

GATE = PoseGateConfig((-3.0, -3.0, 0.0), (3.0, 3.0, 2.5))
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])      # w, x, y, z
T0 = 1_700_000_000_000_000_000
PERIOD_NS = 8_333_333                       # 120 Hz


def feed(tracker, positions, t0_ns=T0, period_ns=PERIOD_NS):
    return [tracker.frame(t0_ns + k * period_ns, p, LEVEL) for k, p in enumerate(positions)]


def naive_velocities(times_s, positions, tau_s):
    """The filter written out: backward differences, then v += (1 - exp(-dt/tau)) (d - v), v starting at d."""
    v = None
    out = []
    for k in range(1, len(times_s)):
        dt = times_s[k] - times_s[k - 1]
        d = [(positions[k][i] - positions[k - 1][i]) / dt for i in range(3)]
        if v is None:
            v = d
        else:
            a = 1.0 - math.exp(-dt / tau_s)
            v = [v[i] + a * (d[i] - v[i]) for i in range(3)]
        out.append(v)
    return np.array(out)


def test_the_first_frame_waits_for_a_derivative_then_poses_carry_capture_time_minus_latency():
    tracker = BodyTracker(FrameTransform(), GATE, TrackingConfig(latency_s=0.004))
    (first, why), (second, why2) = feed(tracker, [np.array([0.0, 0.0, 1.0]), np.array([0.01, 0.0, 1.0])])
    assert first is None and why == "awaiting_velocity"
    assert why2 == "" and second.capture_ns == T0 + PERIOD_NS - 4_000_000
    np.testing.assert_allclose(second.velocity_mps, [0.01 / (PERIOD_NS * 1e-9), 0.0, 0.0])


def test_a_constant_velocity_is_reproduced_exactly_and_a_ramp_lags_by_the_documented_amount():
    tracker = BodyTracker(FrameTransform(), GATE, TrackingConfig(velocity_tau_s=0.02))
    dt = PERIOD_NS * 1e-9
    out = feed(tracker, [np.array([0.5 * k * dt, 0.0, 1.0]) for k in range(50)])
    np.testing.assert_allclose([p.velocity_mps[0] for p, _ in out[1:]], 0.5, rtol=1e-9)
    # Constant acceleration: v(t) = a t; the filtered estimate settles at a (t - lag).
    accel = 2.0
    tracker = BodyTracker(FrameTransform(), GATE, TrackingConfig(velocity_tau_s=0.02))
    out = feed(tracker, [np.array([0.5 * accel * (k * dt) ** 2 - 1.0, 0.0, 1.0]) for k in range(120)])
    pose, _ = out[-1]
    t = 119 * dt
    lag = (t - pose.velocity_mps[0] / accel)
    assert lag == pytest.approx(velocity_lag_s(dt, 0.02), rel=1e-3)
    assert velocity_lag_s(1 / 120, 0.02) == pytest.approx(0.0203, abs=2e-4)     # the figure docs/hardware.md quotes


def test_the_filter_matches_the_naive_reference_with_noise_and_lost_frames():
    rng = np.random.default_rng(3)
    keep = np.ones(200, dtype=bool)
    keep[[17, 18, 40, 91, 92, 93]] = False          # lost frames widen the step
    times = [k * PERIOD_NS for k in range(200) if keep[k]]
    truth = [np.array([np.sin(3e-9 * t), 0.3 * np.cos(2e-9 * t), 1.0 + 1e-10 * t]) for t in times]
    noisy = [p + rng.normal(0.0, 5e-4, 3) for p in truth]
    tracker = BodyTracker(FrameTransform(), GATE, TrackingConfig(velocity_tau_s=0.03))
    poses = [tracker.frame(T0 + t, p, LEVEL)[0] for t, p in zip(times, noisy)]
    got = np.array([p.velocity_mps for p in poses[1:]])
    want = naive_velocities([t * 1e-9 for t in times], [p.tolist() for p in noisy], 0.03)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_the_frame_transform_applies_to_position_orientation_and_velocity():
    y_up = FrameTransform(np.array([1.0, 2.0, 0.0]), np.array([0.7071068, 0.0, 0.0, 0.7071068]))
    tracker = BodyTracker(y_up, GATE)
    # In the Y-up frame the body climbs along +y at 1 m/s: in the scene it climbs along +z.
    dt = PERIOD_NS * 1e-9
    out = feed(tracker, [np.array([0.0, 1.0 + k * dt, 0.0]) for k in range(3)])
    pose, _ = out[-1]
    np.testing.assert_allclose(pose.position_m, [1.0, 2.0, 1.0 + 2 * dt], atol=1e-6)
    np.testing.assert_allclose(pose.velocity_mps, [0.0, 0.0, 1.0], atol=1e-5)
    body_up = Rotation.from_quat(pose.orientation_xyzw).apply([0.0, 1.0, 0.0])
    np.testing.assert_allclose(body_up, [0.0, 0.0, 1.0], atol=1e-6)


@pytest.mark.parametrize("position, orientation, outcome", [
    (None, None, "tracking_lost"),
    (np.array([np.nan, 0.0, 1.0]), LEVEL, "tracking_lost"),
    (np.array([0.0, 0.0, 1.0]), np.array([np.nan, 0.0, 0.0, 0.0]), "tracking_lost"),
    (np.array([0.0, 0.0]), LEVEL, "tracking_lost"),
    (np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 0.0]), "bad_orientation"),
    (np.array([0.0, 0.0, 1.0]), np.array([2.0, 0.0, 0.0, 0.0]), "bad_orientation"),
])
def test_lost_and_invalid_bodies_are_counted_not_published(position, orientation, outcome):
    tracker = BodyTracker(FrameTransform(), GATE)
    feed(tracker, [np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])])
    assert tracker.frame(T0 + 2 * PERIOD_NS, position, orientation) == (None, outcome)
    pose, why = tracker.frame(T0 + 3 * PERIOD_NS, np.array([0.0, 0.0, 1.0]), LEVEL)
    assert why == "" and pose is not None      # no latch: the next good frame goes out


def test_gates_refuse_non_monotone_jumps_and_outside_and_leave_the_filter_alone():
    tracker = BodyTracker(FrameTransform(), GATE)
    feed(tracker, [np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])])
    assert tracker.frame(T0 + PERIOD_NS, np.array([0.0, 0.0, 1.0]), LEVEL) == (None, "non_monotone")
    assert tracker.frame(T0 + 2 * PERIOD_NS, np.array([1.0, 0.0, 1.0]), LEVEL) == (None, "teleport")
    assert tracker.frame(T0 + 3 * PERIOD_NS, np.array([0.0, 0.0, 9.0]), LEVEL) == (None, "outside_workspace")
    pose, why = tracker.frame(T0 + 4 * PERIOD_NS, np.array([0.0, 0.0, 1.0]), LEVEL)
    assert why == "" and not pose.velocity_mps.any()       # the refused frames left no trace in the derivative


def test_after_a_long_gap_the_track_restarts_and_a_glitch_cannot_seed_it():
    tracker = BodyTracker(FrameTransform(), GATE)
    feed(tracker, [np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])])
    later = T0 + 2_000_000_000
    assert tracker.frame(later, np.array([1.0, 1.0, 1.0]), LEVEL) == (None, "awaiting_velocity")
    # One of these two is a glitch (6 m/s): no velocity from them; the next pair starts the track.
    assert tracker.frame(later + PERIOD_NS, np.array([1.05, 1.0, 1.0]), LEVEL) == (None, "teleport")
    pose, why = tracker.frame(later + 2 * PERIOD_NS, np.array([1.05, 1.0, 1.0]), LEVEL)
    assert why == "" and not pose.velocity_mps.any() and tracker.gate.reacquired == 1


def test_configs_and_arguments_are_validated():
    with pytest.raises(InputError, match="latency_s"):
        TrackingConfig(latency_s=-0.001)
    with pytest.raises(InputError, match="velocity_tau_s"):
        TrackingConfig(velocity_tau_s=float("nan"))
    with pytest.raises(InputError, match="transform"):
        BodyTracker("identity", GATE)
    assert filter_gain(0.01, 0.0) == 1.0


def test_the_bridge_serves_each_vehicle_from_its_body_and_places_mock_bodies_at_their_starts():
    scene = load_scene(shipped_scene("arena"))
    y_up = FrameTransform(np.array([0.5, 0.0, 0.0]), np.array([0.7071068, 0.0, 0.0, 0.7071068]))
    vehicles = {"cf1": VehicleSpec("cf1", "sim", "udp://a", "body-a", None, 30.0, y_up),
                "cf2": VehicleSpec("cf2", "sim", "udp://b", "body-b", np.array([1.0, 1.0, 1.0]), 0.0,
                                   FrameTransform())}
    p, q = start_pose_in_mocap(vehicles["cf1"], scene)
    np.testing.assert_allclose(y_up.position(p), scene.starts[0], atol=1e-9)
    scene_q = y_up.orientation(np.array([q[1], q[2], q[3], q[0]]))
    assert Rotation.from_quat(scene_q).as_euler("zyx", degrees=True)[0] == pytest.approx(30.0, abs=1e-6)
    text = mock_rigid_bodies(vehicles, scene)
    assert text.startswith("body-a(") and ";body-b(1.000000,1.000000,1.000000,1.000000,0.000000," in text
    bridge = Bridge(vehicles, scene, TrackingConfig())
    frame = {"body-a": (p, q), "body-b": (np.array([1.0, 1.0, 1.0]), LEVEL)}
    bridge.process(T0, frame)
    outcomes = bridge.process(T0 + PERIOD_NS, {"body-a": (p, q)})
    assert [(o.vehicle, o.refusal) for o in outcomes] == [("cf1", ""), ("cf2", "tracking_lost")]
    np.testing.assert_allclose(outcomes[0].pose.position_m, scene.starts[0], atol=1e-6)
