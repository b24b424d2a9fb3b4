"""PlannerNode, first plans and inputs: time base and t0 alignment, the reference it continues, missing/late/rejected
verdicts, accepted records, stale mocap, the measured-deviation replan, field failures and goals (tests/planner_node_rig.py)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.reference import plan_tail
from hfmpc.common.field_client import FieldQueryError, FieldTimeout
from hfmpc.common.validate import ValidatorGeometry, validate

from planner_node_rig import (T_START_NS, PERIOD_NS, STAGE_NS, DT_S, scene, field, directions, counters, node, pose, verdict, answer, state_after, at_rest, first_plan, follow, field_info, goal)  # fixtures among them

# ---------------------------------------------------------------------------------------------------- first plan

def test_first_plan_starts_at_rest_at_the_pose_one_period_ahead(node, scene, directions, counters):
    start = scene.starts[0]
    candidate = first_plan(node, scene, directions)
    assert np.array_equal(candidate.x0, at_rest(start)) and candidate.x0_source == "measured"
    assert candidate.t0_ns == T_START_NS + PERIOD_NS == candidate.epoch_ns == node.epoch_ns
    assert candidate.t0_s == 0.0 and candidate.stamp_ns == T_START_NS
    assert candidate.dt_s == DT_S and candidate.stages == 12 and candidate.committed_stages == 2
    assert candidate.method == "hf" and node.awaiting_verdict == candidate.plan_id
    end = state_after(candidate, 12)
    assert np.linalg.norm(end[0:3] - scene.goal.center) < np.linalg.norm(start - scene.goal.center) - 0.1
    check = validate((candidate.x0, candidate.t0_s, candidate.dt_s, candidate.jerk_mps3),
                     ValidatorGeometry.from_scene(scene), reference_state_at_t0=None, now_s=-0.09)
    assert check.accepted, check
    assert node.health == ("ok", "") and counters.get("candidates") == 1 and counters.get("cycles") == 1


def test_t0_lies_on_the_stage_grid_one_period_ahead(node, scene, directions):
    executing = first_plan(node, scene, directions)
    answer(node, executing)
    # cycles late by 7 ms, 22 ms (jitter below half a stage), and after two skipped slots
    for cycle_ns, expected_stages in ((PERIOD_NS + 7_000_000, 2), (2 * PERIOD_NS + 22_000_000, 4),
                                      (5 * PERIOD_NS + 3_000_000, 10)):
        now = T_START_NS + cycle_ns
        follow(node, now)
        candidate = node.cycle(now, directions)
        assert candidate.t0_ns - candidate.epoch_ns == expected_stages * STAGE_NS
        assert abs(candidate.t0_ns - (now + PERIOD_NS)) <= STAGE_NS // 2
        assert candidate.epoch_ns == executing.epoch_ns
        answer(node, candidate)
        executing = candidate


def test_after_an_accepted_verdict_the_next_plan_continues_it(node, scene, directions, counters):
    first = first_plan(node, scene, directions)
    answer(node, first)
    assert counters.get("accepted") == 1 and node.awaiting_verdict is None
    now = T_START_NS + PERIOD_NS
    follow(node, now)
    second = node.cycle(now, directions)
    assert second.x0_source == "reference"
    assert np.allclose(second.x0, state_after(first, 2), rtol=0.0, atol=1e-12)
    assert np.linalg.norm(second.x0[3:6]) > 0.01                  # accelerating, no longer at rest
    check = validate((second.x0, second.t0_s, second.dt_s, second.jerk_mps3), ValidatorGeometry.from_scene(scene),
                     reference_state_at_t0=state_after(first, 2), now_s=second.t0_s - 0.09)
    assert check.accepted and check.worst["continuity"] <= 1e-12


def test_without_a_verdict_the_previous_plan_stays_the_reference(node, scene, directions, counters):
    first = first_plan(node, scene, directions)
    answer(node, first)
    now = T_START_NS + PERIOD_NS
    follow(node, now)
    unanswered = node.cycle(now, directions)
    now += PERIOD_NS
    follow(node, now)
    third = node.cycle(now, directions)
    assert counters.get("unanswered") == 1
    assert np.allclose(third.x0, state_after(first, 4), rtol=0.0, atol=1e-12)
    assert np.abs(state_after(unanswered, 2) - state_after(first, 4)).max() > 1e-6    # they are distinguishable
    answer(node, third, accepted=False)
    assert counters.get("rejected") == 1
    now += PERIOD_NS
    follow(node, now)
    fourth = node.cycle(now, directions)
    assert np.allclose(fourth.x0, state_after(first, 6), rtol=0.0, atol=1e-12)
    answer(node, fourth)
    # far beyond the accepted horizon, with no verdicts: the reference holds the end at rest, the nominal too
    for _ in range(2):
        now += PERIOD_NS
        follow(node, now)
        assert node.cycle(now, directions) is not None
    assert node.health == ("ok", "")                  # one unanswered candidate can be a slow verdict ...
    now += 16 * PERIOD_NS                              # past the horizon and its braking tail: the hold
    rest_m = plan_tail(fourth).rest_position_m
    node.on_pose(pose(now, rest_m))
    hover = node.cycle(now, directions)
    assert hover.x0_source == "reference" and np.array_equal(hover.x0, at_rest(rest_m))
    assert node.health[0] == "degraded" and "validator silent" in node.health[1]    # ... two: it is gone


def test_a_late_accepted_verdict_is_followed_from_its_start(node, scene, directions, counters):
    first = first_plan(node, scene, directions)
    answer(node, first)
    now = T_START_NS + PERIOD_NS
    follow(node, now)
    late = node.cycle(now, directions)
    now += PERIOD_NS
    follow(node, now)
    node.cycle(now, directions)                    # continues `first`: `late` has no verdict yet
    answer(node, late)                              # the validator did accept it, and published it to the streamer
    assert counters.get("late_verdicts") == 1 and counters.get("accepted") == 2
    now += PERIOD_NS
    follow(node, now)
    after = node.cycle(now, directions)
    assert np.allclose(after.x0, state_after(late, 4), rtol=0.0, atol=1e-12)
    node.on_verdict(verdict(first))                # twice, or never ours: ignored and counted
    assert counters.get("unknown_verdicts") == 1


def test_the_accepted_record_alone_makes_the_plan_executing(node, scene, directions, counters):
    """The validator killed between publishing `accepted` and the verdict: the streamer flies the plan, and so
    the planner continues it."""
    first = first_plan(node, scene, directions)
    node.on_accepted(first)                         # no verdict ever comes
    assert node.awaiting_verdict is None and counters.get("accepted") == 1
    now = T_START_NS + PERIOD_NS
    follow(node, now)
    second = node.cycle(now, directions)
    assert counters.get("unanswered") == 0
    assert second.x0_source == "reference" and np.allclose(second.x0, state_after(first, 2), rtol=0.0, atol=1e-12)
    node.on_verdict(verdict(first))                 # should it come after all: bookkeeping, not counted as late
    assert counters.get("late_verdicts") == 0 and counters.get("unknown_verdicts") == 0


def test_the_executing_plan_said_again_is_not_a_new_plan(node, scene, directions, counters):
    first = first_plan(node, scene, directions)
    answer(node, first)
    node.on_accepted(first)                         # the validator repeats it after a continuity refusal
    assert counters.get("accepted") == 1 and counters.get("repeated_accepted") == 1
    assert node.reference.latest is first


def test_an_accepted_verdict_without_its_plan_changes_nothing(node, scene, directions, counters):
    first = first_plan(node, scene, directions)
    answer(node, first)
    now = T_START_NS + PERIOD_NS
    follow(node, now)
    lost = node.cycle(now, directions)
    node.on_verdict(verdict(lost))                  # its accepted record never comes: the streamer lacks it too
    assert node.awaiting_verdict is None
    for k in range(node.config.candidates_kept):
        now += PERIOD_NS
        follow(node, now)
        later = node.cycle(now, directions)
        assert later is not None, (k, node.health, counters.snapshot())
        if k == 0:                                  # still the plan before it
            assert np.allclose(later.x0, state_after(first, 4), rtol=0.0, atol=1e-12)
        node.on_verdict(verdict(later, accepted=False))
    assert counters.get("accepted") == 1 and counters.get("unanswered") == 0
    assert counters.get("accepted_verdicts_without_plan") == 1      # counted once the candidate is forgotten


def test_verdict_and_plan_may_come_in_either_order(node, scene, directions, counters):
    first = first_plan(node, scene, directions)
    node.on_verdict(verdict(first))                 # the verdict's callback ran before the plan's
    assert node.awaiting_verdict is None and node.reference.latest is None
    node.on_accepted(first)
    assert node.reference.latest.plan_id == first.plan_id and counters.get("accepted") == 1
    now = T_START_NS + PERIOD_NS
    follow(node, now)
    second = node.cycle(now, directions)
    assert np.allclose(second.x0, state_after(first, 2), rtol=0.0, atol=1e-12)
    answer(node, second)
    node.on_verdict(verdict(second))                # a second verdict for it: not ours any more
    assert counters.get("late_verdicts") == 0 and counters.get("accepted_verdicts_without_plan") == 0
    assert counters.get("unknown_verdicts") == 1


def test_another_planners_accepted_plan_is_ignored(node, scene, directions, counters):
    first = first_plan(node, scene, directions)
    foreign = dataclasses.replace(first, epoch_ns=first.epoch_ns - STAGE_NS, plan_id=first.plan_id + 7)
    node.on_accepted(foreign)
    assert counters.get("foreign_accepted") == 1 and node.reference.latest is None
    assert node.awaiting_verdict == first.plan_id
    with pytest.raises(InputError) as info:
        node.on_accepted(verdict(first))
    assert info.value.field == "plan"


# ---------------------------------------------------------------------------------------------------- inputs

def test_stale_mocap_stops_candidates_until_poses_return(node, scene, directions, counters):
    assert node.cycle(T_START_NS, directions) is None
    assert node.health[0] == "degraded" and "no pose" in node.health[1]
    node.on_pose(pose(T_START_NS - 300_000_000, scene.starts[0]))
    assert node.cycle(T_START_NS, directions) is None
    assert node.health == ("degraded", "mocap stale: the latest pose is older than 0.25 s")
    node.on_pose(pose(T_START_NS - 240_000_000, scene.starts[0]))        # within the 0.25 s limit
    first = node.cycle(T_START_NS, directions)
    assert first is not None and node.health == ("ok", "")
    answer(node, first)
    # mid-flight: the pose stream stops
    assert node.cycle(T_START_NS + 3 * PERIOD_NS, directions) is None
    assert counters.get("mocap_stale_cycles") == 3 and counters.get("candidates") == 1
    node.on_pose(pose(T_START_NS - 250_000_000, scene.starts[0]))        # older than the latest: ignored
    assert counters.get("poses_refused_non_monotone") == 1


def test_a_measured_deviation_beyond_the_threshold_replans_from_the_measurement(node, scene, directions):
    first = first_plan(node, scene, directions)
    answer(node, first)
    now = T_START_NS + PERIOD_NS
    capture = now - 20_000_000
    reference = node.reference_state_at(capture)
    for k, (offset_m, source) in enumerate(((0.14, "reference"), (0.16, "measured"))):
        node.on_pose(pose(capture + k, reference[0:3] + [0.0, offset_m, 0.0], reference[3:6]))
        candidate = node.cycle(now, directions)
        assert candidate.x0_source == source
        if source == "reference":
            assert np.allclose(candidate.x0, state_after(first, 2), rtol=0.0, atol=1e-12)
        else:
            lead_s = (candidate.t0_ns - capture) * 1e-9
            expected_p = reference[0:3] + [0.0, offset_m, 0.0] + lead_s * reference[3:6]
            assert np.allclose(candidate.x0[0:3], expected_p, rtol=0.0, atol=1e-12)
            assert np.array_equal(candidate.x0[3:6], reference[3:6]) and np.all(candidate.x0[6:9] == 0.0)


def test_field_failures_cost_the_cycle_and_are_counted(node, scene, counters):
    node.on_pose(pose(T_START_NS, scene.starts[0]))

    def timing_out(points):
        raise FieldTimeout("no answer on hfmpc/field/arena-hf/query within 50 ms")

    def refusing(points):
        raise FieldQueryError("field 'arena-hf': unknown field")
    assert node.cycle(T_START_NS, timing_out) is None
    assert node.health[0] == "degraded" and "within 50 ms" in node.health[1]
    assert node.cycle(T_START_NS + PERIOD_NS, refusing) is None
    assert counters.get("field_timeouts") == 1 and counters.get("field_errors") == 1
    assert counters.get("candidates") == 0


def test_goals_are_checked_before_they_are_followed(node, scene, field, directions, counters):
    def info(center, radius, method="harmonic"):
        return field_info(field, center, radius, method)

    new_center = [1.4, -1.4, 1.0]
    cases = [(goal([1.4, 1.4, 1.95]), info([1.4, 1.4, 1.95], 0.25), "goal.center_m", "outside the workspace"),
             (goal([-0.6, -0.6, 0.5]), info([-0.6, -0.6, 0.5], 0.25), "goal.center_m", "inflated obstacle"),
             (goal(new_center), None, "goal.field_id", "no field service"),
             (goal(new_center, field_id="a/*"), None, "goal.field_id", "must not contain"),
             (goal(new_center), info(new_center, 0.25, method="dijkstra"), "goal.field_id", "dijkstra field"),
             (goal(new_center), info(scene.goal.center, 0.25), "goal.field_id", "guides to the goal")]
    for message, answer, name, fragment in cases:
        with pytest.raises(InputError) as raised:
            node.on_goal(message, answer)
        assert raised.value.field == name and fragment in str(raised.value), raised.value
        # the Status says why (what `hfmpc goal` prints), without changing the state
        assert node.status == (node.health[0], f"goal refused: {raised.value}")
    assert counters.get("goals_rejected") == len(cases) and node.field_id == "arena-hf"
    assert np.array_equal(node.goal.center, scene.goal.center)
    node.on_goal(goal(new_center), info(new_center, 0.25))
    assert np.array_equal(node.goal.center, new_center) and node.field_id == "arena-b"
    assert counters.get("goals") == 1 and node.status == node.health
