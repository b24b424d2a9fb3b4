"""The inbound gate (hfmpc.common.inbound) and the pose gate (hfmpc.common.pose_gate): every hostile value of the safety
envelope is refused with its reason counted, and nothing refused latches the stream behind it."""
from __future__ import annotations

import itertools
import logging

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hfmpc.common.errors import InputError
from hfmpc.common.envelope import EnvelopeConfig, check_time, check_values
from hfmpc.common.inbound import InboundGate
from hfmpc.common.messages import MAX_PAYLOAD_BYTES, Goal, Pose, Setpoint, Trajectory, encode
from hfmpc.common.pose_gate import PoseGate, PoseGateConfig, measured_start_problem
from hfmpc.common.runtime import Counters

NOW_NS = 1_800_000_000_000_000_000
WS_MIN, WS_MAX = (-2.0, -2.0, 0.0), (2.0, 2.0, 2.0)
ENVELOPE = EnvelopeConfig(workspace_min_m=WS_MIN, workspace_max_m=WS_MAX)


def pose(capture_ns=NOW_NS, position=(0.0, 0.0, 1.0), velocity=(0.0, 0.0, 0.0), stamp_ns=None, seq=0) -> Pose:
    return Pose(stamp_ns=capture_ns if stamp_ns is None else stamp_ns, seq=seq, capture_ns=capture_ns,
                position_m=np.asarray(position, float), orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
                velocity_mps=np.asarray(velocity, float))


def plan(t0_ns=NOW_NS + 100_000_000, x0=None, jerks=None, dt_s=0.05, stamp_ns=NOW_NS, seq=0,
         source="reference") -> Trajectory:
    return Trajectory(stamp_ns=stamp_ns, seq=seq, plan_id=1, epoch_ns=min(t0_ns, NOW_NS - 10 ** 9), t0_ns=t0_ns, dt_s=dt_s,
                      x0=np.concatenate([[0.0, 0.0, 1.0], np.zeros(6)]) if x0 is None else np.asarray(x0, float),
                      jerk_mps3=np.zeros((12, 3)) if jerks is None else np.asarray(jerks, float),
                      committed_stages=2, method="hf", solve_ms=1.0, x0_source=source)


@pytest.fixture
def counters() -> Counters:
    return Counters(logging.getLogger("hfmpc.test-inbound"))


@pytest.fixture
def gate(counters) -> InboundGate:
    return InboundGate(ENVELOPE, counters, clock=lambda: NOW_NS, monotonic=unhurried())


def unhurried():
    """A monotonic clock a second further at every reading: no message here comes in a flood."""
    return map(float, itertools.count()).__next__


# ----------------------------------------------------------------------------------------------------- values

@pytest.mark.parametrize("hostile, fragment", [
    (plan(x0=[0, 0, 1, 1.7e308, 0, 0, 1.7e308, 0, 0], dt_s=1.0), "x0[3:6]"),     # finite on the wire, overflows
    (plan(dt_s=5e-324), "dt_s"),
    (plan(jerks=np.full((12, 3), 50.0)), "jerk_mps3"),
    (plan(jerks=np.zeros((65, 3))), "stages"),
    (plan(x0=[30.0, 0, 1, 0, 0, 0, 0, 0, 0]), "x0[0:3]"),
    (plan(x0=[1.9, 0, 1, 2.7, 0, 0, 0, 0, 0], jerks=np.zeros((64, 3))), "rollout position"),
    (plan(x0=[0, 0, 1, 2.7, 0, 0, 4.9, 0, 0]), "rollout"),
])
def test_hostile_plans_are_outside_the_envelope(hostile, fragment):
    assert fragment in check_values(hostile, ENVELOPE)


def test_a_plausible_plan_and_pose_pass():
    assert check_values(plan(jerks=np.full((12, 3), 1.0)), ENVELOPE) == ""
    assert check_values(pose(), ENVELOPE) == ""


@pytest.mark.parametrize("hostile", [
    pose(position=(9.0, 0.0, 1.0)), pose(position=(0.0, 0.0, -1.5)), pose(velocity=(3.0, 0.0, 0.0)),
    Setpoint(stamp_ns=NOW_NS, seq=0, t_ns=NOW_NS, plan_id=1, mode="track", position_m=np.array([0.0, 0.0, 40.0]),
             velocity_mps=np.zeros(3), acceleration_mps2=np.zeros(3), yaw_rad=0.0, body_rate_radps=np.zeros(3)),
    Goal(stamp_ns=NOW_NS, seq=0, center_m=np.array([0.0, 0.0, 30.0]), radius_m=0.3, field_id="f"),
    Goal(stamp_ns=NOW_NS, seq=0, center_m=np.array([0.0, 0.0, 1.0]), radius_m=1e300, field_id="f"),
])
def test_hostile_values_of_every_kind_are_refused(hostile):
    assert check_values(hostile, ENVELOPE)


# ------------------------------------------------------------------------------------------------------- time

@pytest.mark.parametrize("hostile, fragment", [
    (plan(t0_ns=NOW_NS + 3600 * 10 ** 9), "t0_ns"),
    (plan(t0_ns=NOW_NS - 3600 * 10 ** 9, stamp_ns=NOW_NS), "t0_ns"),
    (pose(capture_ns=NOW_NS + 3600 * 10 ** 9, stamp_ns=NOW_NS), "capture_ns"),
    (pose(capture_ns=NOW_NS - 3600 * 10 ** 9, stamp_ns=NOW_NS), "capture_ns"),
    (pose(stamp_ns=NOW_NS + 10 ** 9), "stamp_ns"),
    (pose(stamp_ns=NOW_NS - 10 ** 9), "stamp_ns"),
])
def test_far_future_and_far_past_stamps_are_refused(hostile, fragment):
    assert fragment in check_time(hostile, NOW_NS, ENVELOPE)
    assert check_time(pose(), NOW_NS, ENVELOPE) == "" and check_time(plan(), NOW_NS, ENVELOPE) == ""


# ------------------------------------------------------------------------------------------------------- gate

def test_the_gate_counts_each_refusal_by_reason(gate, counters):
    key = "hfmpc/cf1/mocap/pose"
    good = encode(pose())
    assert gate.admit_bytes(key, good, Pose) == pose()
    assert gate.admit_bytes(key, good, Pose) is None                                  # a replay
    assert gate.admit(key, MAX_PAYLOAD_BYTES + 1, lambda: pytest.fail("copied before the size check"), Pose) is None
    assert gate.admit_bytes(key, b"\x93junk", Pose) is None
    assert gate.admit_bytes(key, encode(pose(stamp_ns=NOW_NS + 10 ** 10)), Pose) is None
    assert gate.admit_bytes(key, encode(pose(position=(0.0, 9.0, 1.0), seq=1)), Pose) is None
    assert {name: counters.get(name) for name in ("refused_replay", "refused_oversize", "malformed",
                                                  "refused_time", "refused_values")} == dict.fromkeys(
        ("refused_replay", "refused_oversize", "malformed", "refused_time", "refused_values"), 1)


def test_a_restarted_publisher_passes_and_a_hostile_seq_blocks_nothing(gate):
    key = "hfmpc/cf1/mocap/pose"
    assert gate.admit_bytes(key, encode(pose(seq=2 ** 63 - 1)), Pose) is not None     # hostile: seq at its maximum
    for k in range(5):      # the real publisher, restarted at seq 0, with its own stamps
        assert gate.admit_bytes(key, encode(pose(capture_ns=NOW_NS + k + 1, seq=k)), Pose) is not None


def test_a_refused_message_never_claims_its_pair(gate):
    """A hostile message with the (stamp, seq) of a real one but out-of-envelope values does not make the real one
    look like a replay."""
    key = "hfmpc/cf1/mocap/pose"
    assert gate.admit_bytes(key, encode(pose(position=(0.0, 0.0, 9.0))), Pose) is None
    assert gate.admit_bytes(key, encode(pose()), Pose) is not None


def test_the_replay_window_is_bounded():
    counters = Counters(logging.getLogger("hfmpc.test-inbound"))
    gate = InboundGate(EnvelopeConfig(max_window_entries=10), counters, clock=lambda: NOW_NS, monotonic=unhurried())
    for seq in range(100):
        assert gate.admit_bytes("k", encode(pose(seq=seq)), Pose) is not None
    assert len(gate._windows["k"]._seen) <= 10


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["stamp_ns", "seq", "plan_id", "epoch_ns", "t0_ns", "dt_s", "x0",
                                        "jerk_mps3", "committed_stages", "method", "solve_ms", "x0_source"]),
                       st.one_of(st.integers(-2 ** 63, 2 ** 64 - 1), st.floats(allow_nan=True), st.text(max_size=5),
                                 st.binary(max_size=40), st.none()), max_size=12))
def test_the_gate_never_raises_on_hostile_fields(fields):
    gate = InboundGate(ENVELOPE, Counters(logging.getLogger("hfmpc.test-inbound")), clock=lambda: NOW_NS,
                       monotonic=unhurried())
    wire = msgpack.unpackb(encode(plan()), raw=False)
    wire.update(fields)
    result = gate.admit_bytes("k", msgpack.packb(wire, use_bin_type=True), Trajectory)   # never raises
    assert result is None or check_values(result, ENVELOPE) == ""


# ------------------------------------------------------------------------------------------------- pose gate

def test_the_pose_gate_refuses_teleports_replays_and_poses_outside():
    gate = PoseGate(PoseGateConfig(WS_MIN, WS_MAX))
    assert gate.judge(pose(NOW_NS, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0))) == ""
    assert gate.judge(pose(NOW_NS)) == "non_monotone"
    assert gate.judge(pose(NOW_NS + 10 ** 8, (0.5, 0.0, 1.0))) == "teleport"       # 0.4 m off the prediction
    assert gate.judge(pose(NOW_NS + 10 ** 8, (0.3, 0.0, 1.0))) == ""               # 0.2 m off
    assert gate.judge(pose(NOW_NS + 2 * 10 ** 8, (0.0, 3.0, 1.0))) == "outside_workspace"
    assert gate.judge(pose(NOW_NS + 2 * 10 ** 8, (0.0, 0.0, -0.004))) == "teleport"
    assert gate.judge(pose(NOW_NS + 3 * 10 ** 9, (0.0, 0.0, -0.004))) == ""       # re-acquired: no latch
    assert gate.reacquired == 1


def test_a_measured_start_is_bounded_by_the_latest_pose():
    latest = pose(NOW_NS, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0))
    here = plan(t0_ns=NOW_NS + 10 ** 8, x0=[0.1, 0.0, 1.0, 1.0, 0, 0, 0, 0, 0], source="measured")
    assert measured_start_problem(here, latest, NOW_NS, tolerance_m=0.15, max_pose_age_s=0.5) == ("", 0.0)
    far = plan(t0_ns=NOW_NS + 10 ** 8, x0=[0.4, 0.0, 1.0, 1.0, 0, 0, 0, 0, 0], source="measured")
    problem, distance = measured_start_problem(far, latest, NOW_NS, tolerance_m=0.15, max_pose_age_s=0.5)
    assert "0.300 m" in problem and distance == pytest.approx(0.3)
    assert measured_start_problem(here, None, NOW_NS, tolerance_m=0.15, max_pose_age_s=0.5)[0]
    assert measured_start_problem(here, latest, NOW_NS + 10 ** 9, tolerance_m=0.15, max_pose_age_s=0.5)[0]


def test_bad_gate_configs_name_the_field():
    with pytest.raises(InputError) as info:
        EnvelopeConfig(clock_skew_s=float("nan"))
    assert info.value.field == "clock_skew_s"
    with pytest.raises(InputError) as info:
        PoseGateConfig(WS_MAX, WS_MIN)
    assert info.value.field.startswith("workspace")


def test_a_flood_beyond_ten_times_the_nominal_rate_is_refused_before_decoding(counters):
    t = [0.0]
    gate = InboundGate(ENVELOPE, counters, clock=lambda: NOW_NS, monotonic=lambda: t[0])
    key = "hfmpc/cf1/mocap/pose"            # 120 Hz nominal: 1200 a second, half a second in hand
    admitted = sum(gate.admit(key, 10, lambda: encode(pose(seq=k)), Pose) is not None for k in range(1000))
    assert admitted == 600 and counters.get("refused_flood") == 400
    t[0] = 0.1                               # 0.1 s later: 120 more
    assert sum(gate.admit(key, 10, lambda: encode(pose(seq=k)), Pose) is not None
               for k in range(1000, 1200)) == 120
    assert gate.admit_bytes("hfmpc/cf1/validator/accepted", encode(plan()), Trajectory) is not None
