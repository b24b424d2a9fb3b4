"""ValidatorNode: the validator process's state machine (explicit clock, no Zenoh), checking continuity against
its own executing reference (`hfmpc.common.reference.plan_state_at`, tested in test_reference.py)."""
from __future__ import annotations

import logging
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from hfmpc.common.messages import Pose, Status, Trajectory, Verdict, decode, encode
from hfmpc.common.runtime import Counters
from hfmpc.common.scene import load_scene
from hfmpc.common.reference import plan_state_at, plan_tail
from hfmpc.services.validator.node import OUT_OF_ORDER, PLAN_ID_REUSED, ValidatorNode, readable_plan_id
from hfmpc.common.validate import ValidatorGeometry
from test_reference import analytic_state, gentle_jerks

ARENA = Path(__file__).resolve().parents[1] / "scenes" / "arena.toml"
EPOCH_NS = 1_700_000_000_000_000_000
DT_S = 0.05
STAGE_NS = 50_000_000
START = np.array([-1.5, -1.5, 0.5])         # the arena's start: free space around it


def plan(plan_id: int, t0_ns: int, x0: np.ndarray, jerks: np.ndarray | None = None, source: str = "reference",
         epoch_ns: int = EPOCH_NS) -> Trajectory:
    return Trajectory(stamp_ns=t0_ns, seq=plan_id, plan_id=plan_id, epoch_ns=epoch_ns, t0_ns=t0_ns, dt_s=DT_S,
                      x0=x0, jerk_mps3=gentle_jerks() if jerks is None else jerks, committed_stages=2, method="hf",
                      solve_ms=0.5, x0_source=source)


def at_rest(p: np.ndarray) -> np.ndarray:
    return np.concatenate([p, np.zeros(6)])


@pytest.fixture(scope="module")
def geometry() -> ValidatorGeometry:
    return ValidatorGeometry.from_scene(load_scene(ARENA))


@pytest.fixture
def counters() -> Counters:
    return Counters(logging.getLogger("hfmpc.test-validator-node"))


def hover_pose(capture_ns: int, position=START) -> Pose:
    return Pose(stamp_ns=capture_ns, seq=0, capture_ns=capture_ns, position_m=np.asarray(position, float),
                orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]), velocity_mps=np.zeros(3))


@pytest.fixture
def node(geometry, counters) -> ValidatorNode:
    """A validator that has seen the vehicle hover at START (replans from the measured state start there)."""
    node = ValidatorNode(geometry, counters)
    node.on_pose(hover_pose(EPOCH_NS + 10 * STAGE_NS))
    return node


# ---------------------------------------------------------------------------------------------------- verdicts

def test_a_good_first_candidate_is_accepted_and_republished(node, counters):
    first = plan(7, EPOCH_NS + 100_000_000, at_rest(START), source="measured")
    verdict, accepted = node.on_candidate(first, EPOCH_NS + 10_000_000)
    assert verdict.accepted and verdict.failed == () and verdict.plan_id == 7
    assert accepted is first and node.executing is first
    assert 0.0 < verdict.worst["speed"] <= 1.4 and verdict.worst["obstacles"] > 0.0
    assert counters.get("accepted") == 1 and counters.get("rejected") == 0


def test_continuation_is_checked_against_the_last_accepted_plan(node, counters):
    t0 = EPOCH_NS
    first = plan(1, t0, at_rest(START), source="measured")
    assert node.on_candidate(first, t0)[0].accepted
    continued = analytic_state(first.x0, first.jerk_mps3, 0.1)
    good = plan(2, t0 + 2 * STAGE_NS, continued)
    verdict, accepted = node.on_candidate(good, t0 + 2 * STAGE_NS - 30_000_000)
    assert verdict.accepted and accepted is good and verdict.worst["continuity"] < 1e-12

    jumped = continued.copy()
    jumped[0] += 1e-3
    verdict, accepted = node.on_candidate(plan(3, t0 + 4 * STAGE_NS, jumped), t0 + 4 * STAGE_NS)
    assert not verdict.accepted and verdict.failed == ("continuity",) and accepted is None
    assert verdict.worst["continuity"] > 1e-3             # against plan 2's state at t0, not plan 1's
    assert node.executing is good                          # the rejected one does not become the reference
    # the same jump declared as a replan from the measured state is not a continuity failure
    verdict, accepted = node.on_candidate(plan(4, t0 + 4 * STAGE_NS, jumped, source="measured"), t0 + 4 * STAGE_NS)
    assert verdict.accepted and "continuity" not in verdict.worst and node.executing is accepted
    assert counters.get("failed_continuity") == 1 and counters.get("accepted") == 3


def test_past_the_horizon_a_candidate_continues_the_braking_tail(node):
    first = plan(1, EPOCH_NS, at_rest(START), source="measured")
    node.on_candidate(first, EPOCH_NS)
    end = analytic_state(first.x0, first.jerk_mps3, 0.6)
    later = EPOCH_NS + 16 * STAGE_NS                       # 0.2 s after the horizon
    moving = node.on_candidate(plan(2, later, end), later)[0]
    assert not moving.accepted and moving.failed == ("continuity",)
    old_hover = node.on_candidate(plan(3, later, at_rest(end[0:3])), later)[0]      # no longer what is flown
    assert not old_hover.accepted and old_hover.failed == ("continuity",)
    tail = plan_tail(first)
    braking = tail.trajectory(0.6).sample(0.8)
    assert 0.8 < 0.6 + tail.duration_s                     # still braking then
    braking_state = np.concatenate(braking[0:3])
    assert node.on_candidate(plan(4, later, braking_state), later)[0].accepted


def test_stale_and_future_candidates(node):
    t0 = EPOCH_NS + 10 * STAGE_NS
    stale = node.on_candidate(plan(1, t0, at_rest(START), source="measured"), t0 + 60_000_000)[0]
    assert not stale.accepted and stale.failed == ("stale",)
    assert stale.worst["stale"] == pytest.approx(0.06, abs=1e-9)
    assert node.on_candidate(plan(2, t0, at_rest(START), source="measured"), t0 + 40_000_000)[0].accepted
    ahead = node.on_candidate(plan(3, t0 + 3 * STAGE_NS, at_rest(START), source="measured"), t0)[0]
    assert ahead.accepted and ahead.worst["future"] == pytest.approx(0.15, abs=1e-9)
    future = node.on_candidate(plan(4, t0 + 3600 * 10 ** 9, at_rest(START), source="measured"), t0)[0]
    assert not future.accepted and future.failed == ("future",)


def test_a_measured_start_must_lie_at_the_latest_pose(node, counters):
    t0 = EPOCH_NS + 10 * STAGE_NS
    far = plan(1, t0, at_rest(START + [0.2, 0.0, 0.0]), source="measured")
    verdict, accepted = node.on_candidate(far, t0)
    assert not verdict.accepted and verdict.failed == ("measured_start",) and accepted is None
    assert verdict.worst["measured_start"] == pytest.approx(0.2, abs=1e-9)
    near = plan(2, t0, at_rest(START + [0.1, 0.0, 0.0]), source="measured")
    assert node.on_candidate(near, t0)[0].accepted
    blind = ValidatorNode(node.geometry, counters)           # no pose yet: nothing to compare a measured start with
    assert blind.on_candidate(near, t0)[0].failed == ("measured_start",)
    old = plan(3, t0 + 20 * STAGE_NS, at_rest(START), source="measured")
    assert node.on_candidate(old, t0 + 20 * STAGE_NS)[0].failed == ("measured_start",)   # the pose is 1 s old


def test_teleported_and_replayed_poses_are_refused(node, counters):
    node.on_pose(hover_pose(EPOCH_NS + 10 * STAGE_NS))                       # a replay
    node.on_pose(hover_pose(EPOCH_NS + 11 * STAGE_NS, START + [1.0, 0, 0]))  # a teleport
    node.on_pose(hover_pose(EPOCH_NS + 11 * STAGE_NS, [9.0, 0.0, 0.5]))      # outside the arena
    assert counters.get("poses_refused_non_monotone") == 1
    assert counters.get("poses_refused_teleport") == 1
    assert counters.get("poses_refused_outside_workspace") == 1


def test_a_candidate_starting_before_the_executing_plan_is_out_of_order(node, counters):
    t0 = EPOCH_NS + 10 * STAGE_NS
    node.on_candidate(plan(1, t0, at_rest(START), source="measured"), t0)
    verdict, accepted = node.on_candidate(plan(2, t0 - STAGE_NS, at_rest(START), source="measured"), t0)
    assert not verdict.accepted and verdict.failed == (OUT_OF_ORDER,) and accepted is None
    assert verdict.worst[OUT_OF_ORDER] == pytest.approx(0.05, abs=1e-12)
    assert counters.get(f"failed_{OUT_OF_ORDER}") == 1


def test_a_candidate_reusing_the_executing_plans_id_is_refused(node, counters):
    """Another trajectory under the executing plan's id (a faulty insider's variant of the real candidate): taken,
    the validator's reference would differ from what the planner and the streamer hold under that id."""
    t0 = EPOCH_NS + 10 * STAGE_NS
    assert node.on_candidate(plan(1, t0, at_rest(START), source="measured"), t0)[0].accepted
    later = t0 + 2 * STAGE_NS
    variant = plan(1, later, plan_state_at(node.executing, later))
    verdict, accepted = node.on_candidate(variant, later)
    assert not verdict.accepted and verdict.failed == (PLAN_ID_REUSED,) and accepted is None
    assert counters.get(f"failed_{PLAN_ID_REUSED}") == 1
    assert node.on_candidate(plan(2, later, plan_state_at(node.executing, later)), later)[0].accepted


def test_limits_and_obstacles_are_checked(node):
    too_hard = gentle_jerks()
    too_hard[0] = [7.0, 0.0, 0.0]                          # j_max is 6
    verdict = node.on_candidate(plan(1, EPOCH_NS, at_rest(START), too_hard, "measured"), EPOCH_NS)[0]
    assert not verdict.accepted and "jerk" in verdict.failed and verdict.worst["jerk"] == pytest.approx(7.0)
    in_box = at_rest(np.array([-0.6, -0.6, 0.5]))          # inside straw-box-1
    node = seen_at(node.geometry, in_box[0:3])
    verdict = node.on_candidate(plan(2, EPOCH_NS, in_box, source="measured"), EPOCH_NS)[0]
    assert not verdict.accepted and "obstacles" in verdict.failed and verdict.worst["obstacles"] < 0.0


# ---------------------------------------------------------------------------------------------------- payloads

def seen_at(geometry: ValidatorGeometry, position=START, capture_ns: int = EPOCH_NS) -> ValidatorNode:
    """A fresh validator whose latest pose is a hover at `position`."""
    node = ValidatorNode(geometry, Counters(logging.getLogger("hfmpc.test-validator-node")))
    node.on_pose(hover_pose(capture_ns, position))
    return node


def test_payloads_decode_to_the_same_verdicts(geometry):
    first = plan(1, EPOCH_NS, at_rest(START), source="measured")
    by_message = seen_at(geometry).on_candidate(first, EPOCH_NS)
    by_payload = seen_at(geometry).on_payload(encode(first), EPOCH_NS)
    assert by_payload[0].accepted and by_payload[1] == first
    assert by_payload[0].worst == by_message[0].worst


def test_malformed_payloads_are_counted_and_answered_when_their_plan_id_is_readable(node, counters):
    for garbage in (b"", b"\xc1", b"\x93\x01\x02\x03", msgpack.packb({"plan_id": -3})):
        assert node.on_payload(garbage, EPOCH_NS) == (None, None)
    wire = msgpack.unpackb(encode(plan(41, EPOCH_NS, at_rest(START))), raw=False)
    wire["dt_s"] = -1.0
    verdict, accepted = node.on_payload(msgpack.packb(wire, use_bin_type=True), EPOCH_NS)
    assert accepted is None and verdict.plan_id == 41
    assert not verdict.accepted and verdict.failed == ("well_formed",)
    status = encode(Status(stamp_ns=1, seq=1, service="planner", state="ok", counters={}, fault=""))
    assert node.on_payload(status, EPOCH_NS) == (None, None)       # not a candidate, and no plan_id in it
    assert counters.get("malformed") == 6 and counters.get("rejected") == 1 and counters.get("candidates") == 0
    assert node.executing is None
    assert readable_plan_id(msgpack.packb({"plan_id": True})) is None
    # a decodable verdict survives the wire
    assert decode(encode(verdict), type(verdict)).failed == ("well_formed",)


def test_same_inputs_give_the_same_verdicts(geometry):
    first = plan(1, EPOCH_NS, at_rest(START), source="measured")
    inputs = [(encode(first), EPOCH_NS),
              (encode(plan(2, EPOCH_NS + 2 * STAGE_NS, analytic_state(first.x0, first.jerk_mps3, 0.1))),
               EPOCH_NS + 2 * STAGE_NS),
              (b"\xc1", EPOCH_NS + 3 * STAGE_NS),
              (encode(plan(3, EPOCH_NS + 4 * STAGE_NS, at_rest(START))), EPOCH_NS + 4 * STAGE_NS)]

    def replay():
        node = seen_at(geometry)
        out = []
        for payload, now_ns in inputs:
            verdict, accepted = node.on_payload(payload, now_ns)
            if verdict is not None:
                out.append((verdict.plan_id, verdict.accepted, verdict.failed, verdict.worst, verdict.seq,
                            verdict.stamp_ns, accepted))
        return out
    first_run, second_run = replay(), replay()
    assert [v[1] for v in first_run] == [True, True, False]
    assert first_run == second_run


def test_a_continuity_refusal_repeats_the_accepted_record(node):
    """The process answers a candidate that continues another reference than the validator's by saying again
    which plan it holds, so that a planner that missed that record (a link back after a stall) learns it."""
    from hfmpc.services.validator.__main__ import _answer

    class Recording:
        def __init__(self):
            self.payloads = []

        def put(self, payload):
            self.payloads.append(payload)

    class Context:
        counters = node._counters
        log = logging.getLogger("hfmpc.test-validator-answer")

    verdicts, accepted = Recording(), Recording()
    now = time.time_ns()
    node.on_pose(hover_pose(now))
    first = plan(1, now + 100_000_000, at_rest(START), source="measured")
    _answer(Context(), node, first, verdicts, accepted)
    assert [decode(p, Trajectory).plan_id for p in accepted.payloads] == [1]
    jumped = plan(2, now + 200_000_000, at_rest(START + [0.3, 0.0, 0.0]))
    _answer(Context(), node, jumped, verdicts, accepted)
    assert decode(verdicts.payloads[-1], Verdict).failed == ("continuity",)
    assert [decode(p, Trajectory).plan_id for p in accepted.payloads] == [1, 1]
