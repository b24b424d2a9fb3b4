"""Simulated motion capture (noise statistics, latency, dropouts, blackouts, frame numbering) and the simulator's
history it looks back into."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.services.mocap_sim.mocap import MocapConfig, MotionCapture
from hfmpc.services.mocap_sim.simulator import SimConfig, Simulator, TruthSample

TRUTH = TruthSample(1.0, np.array([1.0, 2.0, 0.5]), np.array([0.3, 0.0, -0.1]),
                    np.array([0.0, 0.0, math.sin(0.2), math.cos(0.2)]))
NOISELESS = dict(position_noise_m=0.0, orientation_noise_rad=0.0, velocity_noise_mps=0.0)


def frames(mocap: MotionCapture, n: int, period_s: float = 1 / 120) -> list:
    return [mocap.frame(TRUTH, k * period_s, 1_000_000 + k, 2_000_000 + k) for k in range(n)]


def test_noiseless_frames_are_the_truth():
    pose = MotionCapture(MocapConfig(**NOISELESS)).frame(TRUTH, 0.0, 123, 456)
    assert np.array_equal(pose.position_m, TRUTH.position_m) and np.array_equal(pose.velocity_mps, TRUTH.velocity_mps)
    assert np.allclose(pose.orientation_xyzw, TRUTH.orientation_xyzw, atol=1e-15)
    assert (pose.capture_ns, pose.stamp_ns, pose.seq) == (123, 456, 0)


def test_noise_has_the_configured_spread():
    config = MocapConfig(position_noise_m=0.002, orientation_noise_rad=0.01, velocity_noise_mps=0.05, seed=3)
    poses = frames(MotionCapture(config), 4000)
    dp = np.array([p.position_m - TRUTH.position_m for p in poses])
    dv = np.array([p.velocity_mps - TRUTH.velocity_mps for p in poses])
    assert np.allclose(dp.std(axis=0), 0.002, rtol=0.08) and np.abs(dp.mean(axis=0)).max() < 2e-4
    assert np.allclose(dv.std(axis=0), 0.05, rtol=0.08)
    angles = np.array([2 * math.acos(min(1.0, abs(float(np.dot(p.orientation_xyzw, TRUTH.orientation_xyzw)))))
                       for p in poses])
    assert np.sqrt((angles ** 2).mean()) == pytest.approx(0.01 * math.sqrt(3), rel=0.08)


def test_same_seed_same_frames_other_seed_other_frames():
    a = frames(MotionCapture(MocapConfig(seed=7)), 5)
    b = frames(MotionCapture(MocapConfig(seed=7)), 5)
    c = frames(MotionCapture(MocapConfig(seed=8)), 5)
    assert all(x == y for x, y in zip(a, b)) and any(x != y for x, y in zip(a, c))


def test_dropouts_lose_that_fraction_and_frame_numbers_show_the_gaps():
    poses = frames(MotionCapture(MocapConfig(dropout_probability=0.3, seed=1)), 3000)
    lost = sum(p is None for p in poses) / len(poses)
    assert lost == pytest.approx(0.3, abs=0.03)
    kept = [p for p in poses if p is not None]
    assert [p.seq for p in kept] == [k for k, p in enumerate(poses) if p is not None]


def test_blackouts_lose_every_frame_inside_the_window_only():
    mocap = MotionCapture(MocapConfig(blackouts=((0.5, 0.25), (2.0, 0.1))))
    period = 1 / 120
    poses = frames(mocap, 300, period)
    for k, pose in enumerate(poses):
        t = k * period
        inside = 0.5 <= t < 0.75 or 2.0 <= t < 2.1
        assert (pose is None) == inside, t


@pytest.mark.parametrize("field, value", [("rate_hz", 0.0), ("position_noise_m", -1.0), ("latency_s", 1.0),
                                          ("dropout_probability", 1.5), ("blackouts", ((1.0, -1.0),)),
                                          ("blackouts", [(1.0, 1.0)]), ("seed", -1), ("rate_hz", float("nan"))])
def test_bad_configs_are_refused(field, value):
    with pytest.raises(InputError) as info:
        MocapConfig(**{field: value})
    assert info.value.field.startswith(field)


def test_simulator_runs_whole_steps_and_keeps_the_remainder():
    sim = Simulator(np.array([0.0, 0.0, 0.0]), 0.0, config=SimConfig(physics_rate_hz=1000.0))
    sim.advance_to(0.0105)
    assert sim.t_s == pytest.approx(0.010)
    sim.advance_to(0.0112)
    assert sim.t_s == pytest.approx(0.011)


def test_simulator_config_and_start_are_validated():
    with pytest.raises(InputError) as info:
        SimConfig(physics_rate_hz=200.0)                # the brief asks for >= 500 Hz internal steps
    assert info.value.field == "physics_rate_hz"
    with pytest.raises(InputError):
        Simulator(np.array([0.0, 0.0, 0.0]), 0.0, hovering=True)
    with pytest.raises(InputError):
        Simulator(np.array([0.0, 0.0, 1.0]), float("nan"))
