"""PlannerNode: the planner process's state machine, driven by a fake wall clock and the arena's harmonic field in
process (no Zenoh): time base and t0 alignment, the reference it continues, missing/late/rejected verdicts, stale
mocap, the measured-deviation replan, field failures, goals, mission completion, and replay determinism."""
from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import pytest

from hfmpc.common import dynamics
from hfmpc.common.errors import InputError
from hfmpc.common.messages import FieldInfo, Goal, Pose, Trajectory, Verdict
from hfmpc.common.reference import plan_tail
from hfmpc.common.runtime import Counters
from hfmpc.common.scene import load_scene
from hfmpc.services.field.build import build_field
from hfmpc.common.field_client import FieldQueryError, FieldTimeout
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.episode import run_episode
from hfmpc.services.planner.node import PlannerNode, PlannerNodeConfig
from hfmpc.services.validator.node import ValidatorNode
from hfmpc.common.validate import ValidatorGeometry, validate

ARENA = Path(__file__).resolve().parents[1] / "scenes" / "arena.toml"
T_START_NS = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000
STAGE_NS = 50_000_000
DT_S = 0.05
# The live planner's OSQP wall-clock cap (a real-time guard) would make these tests depend on the machine's load;
# the iteration cap, the same, bounds the solves.
UNHURRIED = PlannerNodeConfig(planner=PlannerConfig(osqp_time_limit_s=1.0))


@pytest.fixture(scope="module")
def scene():
    return load_scene(ARENA)


@pytest.fixture(scope="module")
def field(scene):
    return build_field(scene, "harmonic")


@pytest.fixture(scope="module")
def directions(field):
    return field.directions


@pytest.fixture
def counters() -> Counters:
    return Counters(logging.getLogger("hfmpc.test-planner-node"))


@pytest.fixture
def node(scene, counters) -> PlannerNode:
    return PlannerNode(scene, counters, field_id="arena-hf", config=UNHURRIED)


def pose(capture_ns: int, position, velocity=(0.0, 0.0, 0.0)) -> Pose:
    return Pose(stamp_ns=capture_ns, seq=0, capture_ns=capture_ns, position_m=np.asarray(position, dtype=float),
                orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]), velocity_mps=np.asarray(velocity, dtype=float))


def verdict(candidate: Trajectory, accepted: bool = True) -> Verdict:
    return Verdict(stamp_ns=candidate.stamp_ns, seq=0, plan_id=candidate.plan_id, accepted=accepted,
                   failed=() if accepted else ("continuity",), worst={}, check_ms=1.0)


def answer(node: PlannerNode, candidate: Trajectory, accepted: bool = True) -> None:
    """What the validator publishes for a candidate: the accepted plan (first), then the verdict."""
    if accepted:
        node.on_accepted(candidate)
    node.on_verdict(verdict(candidate, accepted))


def state_after(plan: Trajectory, stages: int) -> np.ndarray:
    """The plan's exact state `stages` stages after its start (an independent rollout)."""
    return dynamics.rollout(plan.x0, plan.jerk_mps3, plan.dt_s)[stages]


def at_rest(p) -> np.ndarray:
    return np.concatenate([np.asarray(p, dtype=float), np.zeros(6)])


def first_plan(node: PlannerNode, scene, directions, now_ns: int = T_START_NS) -> Trajectory:
    node.on_pose(pose(now_ns, scene.starts[0]))
    candidate = node.cycle(now_ns, directions)
    assert candidate is not None
    return candidate


def follow(node: PlannerNode, now_ns: int) -> None:
    """A pose exactly on the node's reference at now_ns (perfect tracking)."""
    state = node.reference_state_at(now_ns)
    node.on_pose(pose(now_ns, state[0:3], state[3:6]))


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


def field_info(field, center, radius, method="harmonic", field_id="arena-b") -> FieldInfo:
    """What the field service would answer for a field `field_id` built for the goal (center, radius)."""
    meta = dict(field.info(), goal_center=list(center), goal_radius=radius)
    return FieldInfo(stamp_ns=1, seq=0, field_id=field_id, method=method, origin_m=field.origin,
                     resolution_m=field.h, shape=field.shape, meta_json=json.dumps(meta))


def goal(center, radius=0.25, field_id="arena-b") -> Goal:
    return Goal(stamp_ns=1, seq=0, center_m=np.array(center, dtype=float), radius_m=radius, field_id=field_id)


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
    assert counters.get("goals_rejected") == len(cases) and node.field_id == "arena-hf"
    assert np.array_equal(node.goal.center, scene.goal.center)
    node.on_goal(goal(new_center), info(new_center, 0.25))
    assert np.array_equal(node.goal.center, new_center) and node.field_id == "arena-b"
    assert counters.get("goals") == 1


# ---------------------------------------------------------------------------------------------------- closed loop

def closed_loop(node: PlannerNode, scene, directions, cycles: int, *, lose_candidate_at: int | None = None,
                kick_at: int | None = None) -> list[Trajectory]:
    """Planner node + validator node, the vehicle exactly on the reference (pushed 0.2 m up at cycle `kick_at`);
    verdicts 5 ms after each candidate, except for the candidate of cycle `lose_candidate_at`, which the validator
    never sees."""
    validator = ValidatorNode(ValidatorGeometry.from_scene(scene), Counters(logging.getLogger("loop-validator")))
    candidates = []
    now = T_START_NS
    for k in range(cycles):
        if node.reference.latest is None:
            measured = pose(now, scene.starts[0])
        else:
            state = node.reference_state_at(now)
            offset = [0.0, 0.0, 0.2] if k == kick_at else [0.0, 0.0, 0.0]
            measured = pose(now, state[0:3] + offset, state[3:6])
        node.on_pose(measured)
        validator.on_pose(measured)
        candidate = node.cycle(now, directions)
        if candidate is not None:
            candidates.append(candidate)
            if k != lose_candidate_at:
                decision, accepted = validator.on_candidate(candidate, now + 5_000_000)
                if accepted is not None:
                    node.on_accepted(accepted)
                node.on_verdict(decision)
        if node.mission_complete:
            break
        now += PERIOD_NS
    return candidates


def test_the_distributed_loop_reproduces_the_in_process_episode(node, scene, field, directions, counters):
    candidates = closed_loop(node, scene, directions, 400)
    assert node.mission_complete and counters.get("missions_completed") == 1
    assert counters.get("rejected") == 0 and counters.get("accepted") == len(candidates)
    committed = np.concatenate([c.jerk_mps3[:2] for c in candidates])
    episode = run_episode(scene, directions, scene.starts[0], method="hf")
    assert episode.report["success"] and episode.report["cycles"] == len(candidates)
    assert np.array_equal(committed, episode.trajectory.jerk)        # the same plans, bit for bit
    later = T_START_NS + 500 * PERIOD_NS
    reached = node.reference_state_at(later)
    assert np.linalg.norm(reached[0:3] - scene.goal.center) <= scene.goal.radius and np.all(reached[3:] == 0.0)
    node.on_pose(pose(later, reached[0:3]))
    assert node.cycle(later, directions) is None                     # mission over: no more candidates
    assert counters.get("missions_completed") == 1
    # a new goal (its field served) starts a new mission from where the last one rests
    other = [1.4, -1.4, 1.0]
    node.on_goal(goal(other, field_id="arena-other"), field_info(field, other, 0.25, field_id="arena-other"))
    resumed = node.cycle(later + PERIOD_NS, directions)
    assert resumed is not None and not node.mission_complete and node.field_id == "arena-other"
    assert resumed.x0_source == "reference" and np.array_equal(resumed.x0, reached)


def test_same_inputs_give_the_same_candidates(scene, directions):
    def run() -> list[Trajectory]:
        node = PlannerNode(scene, Counters(logging.getLogger("replay")), field_id="arena-hf", config=UNHURRIED)
        return closed_loop(node, scene, directions, 30, lose_candidate_at=8, kick_at=15)
    first_run, second_run = run(), run()
    assert [c.x0_source for c in first_run].count("measured") == 2         # the first plan and the kick
    assert len(first_run) == len(second_run) == 30
    solve_time = {"solve_ms": 0.0}      # wall time spent solving: the one field that is not an input's function
    assert [dataclasses.replace(c, **solve_time) for c in first_run] == \
        [dataclasses.replace(c, **solve_time) for c in second_run]


# ---------------------------------------------------------------------------------------------------- pieces

def test_bad_configuration_is_refused(scene, counters):
    with pytest.raises(InputError) as raised:
        PlannerNode(scene, counters, field_id="arena-hf", method="ipc")
    assert raised.value.field == "method"
    with pytest.raises(InputError) as raised:
        PlannerNode(scene, counters, field_id="a/b")
    assert raised.value.field == "field_id"
    with pytest.raises(InputError) as raised:
        PlannerNodeConfig(history_s=0.3)
    assert raised.value.field == "history_s"
    with pytest.raises(InputError) as raised:
        PlannerNodeConfig(mocap_stale_s=float("nan"))
    assert raised.value.field == "mocap_stale_s"
    with pytest.raises(InputError) as raised:
        PlannerNodeConfig(planner=PlannerConfig(dt_s=1 / 30, committed_stages=3, rate_hz=10.0))
    assert raised.value.field == "planner.dt_s"


# ------------------------------------------------------------------------------------------------- preparation

def fly_cycles(node: PlannerNode, directions, *, prepare: bool, cycles: int = 8,
               deviate_at: int | None = None) -> list[Trajectory]:
    """A first plan, then `cycles` cycles on perfect tracking (each answered accepted), preparing each cycle once
    the previous answer is in when `prepare`; at cycle `deviate_at` the pose is 0.25 m off (a measured replan)."""
    scene = node._scene
    out = [first_plan(node, scene, directions)]
    answer(node, out[-1])
    for k in range(1, cycles + 1):
        now = T_START_NS + k * PERIOD_NS
        follow(node, now - 70_000_000)                   # the latest pose when the answer came
        if prepare:
            node.prepare(now, directions)
        follow(node, now)
        if k == deviate_at:
            state = node.reference_state_at(now)
            node.on_pose(pose(now + 1, state[0:3] + np.array([0.0, 0.25, 0.0]), state[3:6]))
        out.append(node.cycle(now, directions))
        answer(node, out[-1])
    return out


def assert_same_candidates(a: list[Trajectory], b: list[Trajectory]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert (x.t0_ns, x.x0_source, x.plan_id) == (y.t0_ns, y.x0_source, y.plan_id)
        assert np.array_equal(x.x0, y.x0) and np.array_equal(x.jerk_mps3, y.jerk_mps3)


def test_a_prepared_cycle_publishes_the_plan_the_cycle_would_make(scene, directions):
    """Bit for bit the candidates of a node that plans in its cycles; the prepared cycles ask the field nothing."""
    asked: list[str] = []

    def counting(points):
        asked.append("query")
        return directions(points)

    plain = fly_cycles(PlannerNode(scene, Counters(logging.getLogger("plain")), field_id="arena-hf", config=UNHURRIED), directions,
                       prepare=False)
    counters = Counters(logging.getLogger("prepared"))
    node = PlannerNode(scene, counters, field_id="arena-hf", config=UNHURRIED)
    original_cycle = node.cycle
    node.cycle = lambda now, fn: original_cycle(now, counting)     # what the cycles themselves ask the field
    prepared = fly_cycles(node, directions, prepare=True)
    assert_same_candidates(prepared, plain)
    assert counters.get("prepared_hits") == 8 and counters.get("prepared_misses") == 0
    assert asked == ["query"]               # the first plan only: nothing to prepare it from


def test_a_cycle_whose_inputs_changed_plans_itself(scene, directions):
    """A pose beyond the replan threshold after the preparation: the cycle plans from the measurement, exactly as
    without preparation, and the preparation after it is used again."""
    plain = fly_cycles(PlannerNode(scene, Counters(logging.getLogger("plain")), field_id="arena-hf", config=UNHURRIED), directions,
                       prepare=False, deviate_at=4)
    counters = Counters(logging.getLogger("prepared"))
    prepared = fly_cycles(PlannerNode(scene, counters, field_id="arena-hf", config=UNHURRIED), directions, prepare=True,
                          deviate_at=4)
    assert prepared[4].x0_source == "measured"
    assert_same_candidates(prepared, plain)
    assert counters.get("prepared_misses") == 1 and counters.get("prepared_hits") == 7


def test_a_plan_accepted_after_the_preparation_makes_it_stale(node, scene, directions, counters):
    first = first_plan(node, scene, directions)
    now = T_START_NS + PERIOD_NS
    assert not node.prepare(now, directions)        # no plan accepted yet: the start is the measurement's
    answer(node, first)
    follow(node, now)
    assert node.prepare(now, directions)
    second = node.cycle(now, directions)
    assert counters.get("prepared_hits") == 1
    answer(node, second)
    later = T_START_NS + 2 * PERIOD_NS
    assert node.prepare(later, directions)
    follow(node, later)
    late = dataclasses.replace(second, plan_id=second.plan_id + 100, t0_ns=second.t0_ns + STAGE_NS,
                               x0=node.reference_state_at(second.t0_ns + STAGE_NS))
    node._ledger.add(late, index=node._plans_made)     # as if it had been one of ours: its record comes late
    node.on_accepted(late)
    node.cycle(later, directions)
    assert counters.get("prepared_misses") == 1


def test_an_accepted_record_that_is_not_our_candidate_is_refused(node, scene, directions, counters):
    """A record on the validator's key under one of our plan ids but with other content (a faulty insider's
    variant, which a flood can make the only one to arrive), or under an id we never sent: taking it would make
    our reference differ from the validator's, and every later candidate discontinuous."""
    first = first_plan(node, scene, directions)
    altered_jerk = first.jerk_mps3.copy()
    altered_jerk[3, 0] += 0.5
    node.on_accepted(dataclasses.replace(first, jerk_mps3=altered_jerk, seq=first.seq + 1000))
    node.on_accepted(dataclasses.replace(first, plan_id=first.plan_id + 7))
    assert node.reference.latest is None and counters.get("foreign_accepted") == 2
    node.on_accepted(first)
    assert node.reference.latest.plan_id == first.plan_id and counters.get("accepted") == 1


def test_nothing_is_prepared_when_the_next_start_is_not_foreseeable(node, scene, directions, counters):
    first = first_plan(node, scene, directions)
    answer(node, first)
    now = T_START_NS + PERIOD_NS
    state = node.reference_state_at(now)
    node.on_pose(pose(now - 1, state[0:3] + np.array([0.0, 0.25, 0.0]), state[3:6]))
    assert not node.prepare(now, directions)        # the latest pose already asks for a measured replan

    def failing(points):
        raise FieldTimeout("no answer")

    follow(node, now)
    with pytest.raises(FieldTimeout):
        node.prepare(now, failing)
    assert node.cycle(now, directions) is not None
    assert counters.get("prepared_hits") == 0 and counters.get("prepared_misses") == 0
    with pytest.raises(InputError) as raised:
        node.prepare(-1, directions)
    assert raised.value.field == "cycle_ns"


def test_candidates_refused_as_discontinuous_twice_make_the_next_start_measured(node, scene, directions, counters):
    """The validator holds a plan that is not ours (a record we refused as not ours, a restarted validator): our
    reference cannot continue it, so after two continuity refusals the next candidate starts from the measured
    state, which needs no continuity with it."""
    first = first_plan(node, scene, directions)
    answer(node, first)
    now = T_START_NS
    for _ in range(2):
        now += PERIOD_NS
        follow(node, now)
        refused = node.cycle(now, directions)
        assert refused.x0_source == "reference"
        answer(node, refused, accepted=False)            # ("continuity",)
    now += PERIOD_NS
    follow(node, now)
    resync = node.cycle(now, directions)
    assert resync.x0_source == "measured" and counters.get("measured_resyncs") == 1
    answer(node, resync)
    now += PERIOD_NS
    follow(node, now)
    assert node.cycle(now, directions).x0_source == "reference"
