"""Shared by the PlannerNode tests: a fake wall clock on the stage grid, the arena and its harmonic field in process,
and the poses, verdicts and answers a planner process would receive (no Zenoh)."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from hfmpc.common import dynamics
from hfmpc.common.messages import FieldInfo, Goal, Pose, Trajectory, Verdict
from hfmpc.common.runtime import Counters
from hfmpc.common.scene import load_scene
from hfmpc.services.field.build import build_field
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.node import PlannerNode, PlannerNodeConfig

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


def field_info(field, center, radius, method="harmonic", field_id="arena-b") -> FieldInfo:
    """What the field service would answer for a field `field_id` built for the goal (center, radius)."""
    meta = dict(field.info(), goal_center=list(center), goal_radius=radius)
    return FieldInfo(stamp_ns=1, seq=0, field_id=field_id, method=method, origin_m=field.origin,
                     resolution_m=field.h, shape=field.shape, meta_json=json.dumps(meta))


def goal(center, radius=0.25, field_id="arena-b") -> Goal:
    return Goal(stamp_ns=1, seq=0, center_m=np.array(center, dtype=float), radius_m=radius, field_id=field_id)
