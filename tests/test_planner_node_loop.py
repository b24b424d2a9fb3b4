"""PlannerNode, closed loop and preparation: the distributed loop against the in-process episode, replay determinism,
configuration, plans prepared ahead and when they go stale (tests/planner_node_rig.py)."""
from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.messages import Trajectory
from hfmpc.common.runtime import Counters
from hfmpc.common.field_client import FieldTimeout
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.episode import run_episode
from hfmpc.services.planner.node import PlannerNode, PlannerNodeConfig
from hfmpc.services.validator.node import ValidatorNode
from hfmpc.common.validate import ValidatorGeometry

from planner_node_rig import (T_START_NS, PERIOD_NS, STAGE_NS, UNHURRIED, scene, field, directions, counters, node, pose, answer, first_plan, follow, field_info, goal)  # fixtures among them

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
