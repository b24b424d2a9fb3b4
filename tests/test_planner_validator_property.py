"""docs/methods.md property: every trajectory the QP reports as solved passes the continuous-time validator — its limit
checks and its geometry checks — from random states in the free space of a real scene, guided by a real field."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from hfmpc.common.geometry import clearance
from hfmpc.common.grid import build_domain
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.scene import load_scene
from hfmpc.services.field.build import build_field
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.core import PlannerCore
from hfmpc.common.validate import ValidatorConfig, ValidatorGeometry, validate

SCENE = load_scene(Path(__file__).resolve().parents[1] / "scenes" / "structured3d.toml")
FIELD = build_field(SCENE, "harmonic")
DOMAIN = build_domain(SCENE)
# A time limit makes outcomes depend on machine load; the iteration cap alone bounds the work deterministically.
CORE = PlannerCore(PlannerConfig(osqp_time_limit_s=1.0), VehicleLimits(), SCENE)
GEOMETRY = ValidatorGeometry.from_scene(SCENE)
# The braking-tail certificate is not a constraint of the QP (the tail of a plan's end state may run into an
# obstacle, and then rejecting the plan is the design), so the property is about the candidate's own checks.
CANDIDATE_CHECKS = ValidatorConfig(braking_tail=False)
FREE = DOMAIN.grid.centers()[DOMAIN.omega & ~DOMAIN.goal]
R = SCENE.vehicle.inflation


def _ball(radius: float):
    return st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(
        lambda v: np.array(v) * radius / max(1.0, float(np.linalg.norm(v))))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(index=st.integers(0, len(FREE) - 1), velocity=_ball(0.9), acceleration=_ball(1.5),
       prev=st.integers(0, 2 ** 32 - 1), guided=st.booleans())
def test_every_solved_plan_is_accepted_by_the_validator(index, velocity, acceleration, prev, guided):
    position = FREE[index]
    if clearance(position, SCENE.obstacles_lo, SCENE.obstacles_hi, SCENE.workspace_min,
                 SCENE.workspace_max) < R + 0.05:
        event("too close to start")
        return
    rng = np.random.default_rng(prev)
    previous = rng.normal(size=(12, 3))
    previous *= rng.uniform(0.0, 3.0) / np.maximum(np.linalg.norm(previous, axis=1, keepdims=True), 1.0)
    directions = FIELD.directions if guided else (lambda points: np.zeros_like(points))
    x0 = np.concatenate([position, velocity, acceleration])
    result = CORE.plan(x0, previous, previous[1], directions)
    event(result.status)
    if not result.ok:
        return
    verdict = validate((x0, 0.0, 0.05, result.jerks), GEOMETRY, reference_state_at_t0=x0, now_s=0.0,
                       config=CANDIDATE_CHECKS)
    assert verdict.accepted, (verdict.failed, verdict.worst)


def test_the_property_is_not_vacuous():
    """From rest at a start, guided by the field, the plan is solved (so the property above is exercised)."""
    x0 = np.concatenate([SCENE.starts[0], np.zeros(6)])
    result = CORE.plan(x0, None, None, FIELD.directions)
    assert result.ok
    assert validate((x0, 0.0, 0.05, result.jerks), GEOMETRY, reference_state_at_t0=x0, now_s=0.0).accepted
