"""The planner's goals (`hfmpc.services.planner.node`): whether a goal may be flown to, whether a field guides to
it, and whether the executing reference has completed the goal dwell there."""
from __future__ import annotations

import json

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.messages import FieldInfo, Goal
from hfmpc.common.metrics import SuccessRule, goal_dwell_end_s
from hfmpc.common.reference import ExecutingReference
from hfmpc.common.scene import GoalRegion, Scene, reachable_goal
from hfmpc.common.topics import validate_id

FIELD_METHOD = {"hf": "harmonic", "dijkstra": "dijkstra"}   # planner method -> the field it is guided by
_GOAL_MATCH_TOL_M = 1e-9


def checked_goal(scene: Scene, goal: Goal) -> GoalRegion:
    """The goal region of `goal`; InputError when it lies outside the inflated workspace or in an inflated box."""
    if not isinstance(goal, Goal):
        raise InputError("goal", type(goal).__name__, "must be a hfmpc.common.messages.Goal")
    validate_id("goal.field_id", goal.field_id)
    return reachable_goal(scene, goal.center_m, goal.radius_m)


def check_field_info(name: str, field_id: str, field_info: FieldInfo | None, method: str, goal: GoalRegion) -> None:
    """InputError (naming `name`) unless `field_info` is the served field `field_id`, of `method`'s kind, leading
    to `goal`."""
    if field_info is None or field_info.field_id != field_id:
        raise InputError(name, field_id, "no field service serves this field")
    wanted = FIELD_METHOD[method]
    if field_info.method != wanted:
        raise InputError(name, field_id, f"is a {field_info.method} field; --method {method} needs {wanted}")
    center, radius_m = np.asarray(goal.center), float(goal.radius)
    meta = json.loads(field_info.meta_json)
    field_center, field_radius = meta.get("goal_center"), meta.get("goal_radius")
    if field_center is None or field_radius is None \
            or not np.allclose(field_center, center, rtol=0.0, atol=_GOAL_MATCH_TOL_M) \
            or abs(field_radius - radius_m) > _GOAL_MATCH_TOL_M:
        raise InputError(name, field_id, f"guides to the goal {field_center} r={field_radius}, not to "
                                         f"{center.tolist()} r={radius_m}")


def field_map_version(field_info: FieldInfo) -> int:
    """The map version a served field was built on (0: the scene's own, a field loaded from its file)."""
    version = json.loads(field_info.meta_json).get("map_version", 0)
    if isinstance(version, bool) or not isinstance(version, int) or version < 0:
        raise InputError("field map_version", version, f"of field {field_info.field_id!r} is no integer >= 0")
    return version


def dwell_complete(reference: ExecutingReference, t0_s: float, goal: GoalRegion, rule: SuccessRule) -> bool:
    """The success rule on the reference up to `t0_s`: in the goal and slow at t0, and the dwell completed."""
    state = reference.state_at(t0_s)
    if np.linalg.norm(state[0:3] - goal.center) > goal.radius or np.linalg.norm(state[3:6]) > rule.speed_max_mps \
            or np.linalg.norm(state[6:9]) > rule.accel_max_mps2:
        return False
    start_s = max(reference.start_s, t0_s - (rule.dwell_s + 0.5))
    if start_s >= t0_s:
        return False
    recent = reference.segments(start_s, t0_s)
    return goal_dwell_end_s(recent, goal_center=goal.center, goal_radius_m=goal.radius, rule=rule) is not None
