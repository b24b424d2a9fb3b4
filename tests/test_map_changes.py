"""Map changes without a network: the MapUpdate message, MapState's versions and unions, the recheck of the
executing reference (`hfmpc.common.map_brake`), and how the validator and the planner nodes take a new map."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import msgpack
import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances
from hfmpc.common.map_brake import BRAKE_PLAN_ID_BASE, is_braking_plan, recheck
from hfmpc.common.map_state import KEPT_VERSIONS, MapState, edited
from hfmpc.common.messages import FieldInfo, MapUpdate, Pose, Trajectory, decode, encode
from hfmpc.common.reference import ExecutingReference
from hfmpc.common.runtime import Counters
from hfmpc.common.scene import load_scene
from hfmpc.common.trajectory import Segments
from hfmpc.common.validate import ValidatorGeometry
from hfmpc.services.planner.node import PlannerNode
from hfmpc.services.validator.node import MAP_VERSION, ValidatorNode

ARENA = Path(__file__).resolve().parents[1] / "scenes" / "arena.toml"
EPOCH_NS = 1_700_000_000_000_000_000
DT_S = 0.05
START = np.array([-1.5, -1.5, 0.5])
CRUISE = np.array([0.8, 0.0, 0.0])         # along y = -1.5, free of the arena's boxes up to x = 0.25
BOX_FAR = ((0.0, -1.7, 0.0), (0.2, -1.3, 1.0))       # 1.5 m ahead: the reference comes to rest well before it
BOX_AHEAD = ((-0.95, -1.7, 0.0), (-0.85, -1.3, 1.0))     # in the reference's path, beyond the braking distance
BOX_CLOSE = ((-1.35, -1.7, 0.0), (-1.25, -1.3, 1.0))     # inside the braking distance


@pytest.fixture(scope="module")
def scene():
    return load_scene(ARENA)


@pytest.fixture
def counters() -> Counters:
    return Counters(logging.getLogger("hfmpc.test-map-changes"))


def update(version: int, boxes: dict[str, tuple], added=(), removed=()) -> MapUpdate:
    names = tuple(boxes)
    return MapUpdate(stamp_ns=EPOCH_NS, seq=version, map_version=version, names=names,
                     min_m=np.array([boxes[n][0] for n in names], float).reshape(-1, 3),
                     max_m=np.array([boxes[n][1] for n in names], float).reshape(-1, 3), added=tuple(added),
                     removed=tuple(removed))


def cruise_plan(plan_id: int = 1, t0_ns: int = EPOCH_NS, map_version: int = 0) -> Trajectory:
    return Trajectory(stamp_ns=t0_ns, seq=plan_id, plan_id=plan_id, epoch_ns=EPOCH_NS, t0_ns=t0_ns, dt_s=DT_S,
                      x0=np.concatenate([START, CRUISE, np.zeros(3)]), jerk_mps3=np.zeros((12, 3)),
                      committed_stages=2, method="hf", solve_ms=0.1, x0_source="measured", map_version=map_version)


# ---------------------------------------------------------------------------------------------------- messages

def test_a_map_update_round_trips_and_an_old_trajectory_decodes_as_map_version_0():
    message = update(2, {"crate": BOX_AHEAD}, added=("crate",), removed=("old",))
    assert decode(encode(message), MapUpdate) == message
    wire = msgpack.unpackb(encode(cruise_plan(map_version=3)))
    assert wire["map_version"] == 3
    del wire["map_version"]             # a log recorded before the field existed
    assert decode(msgpack.packb(wire), Trajectory).map_version == 0


@pytest.mark.parametrize("change, field", [
    (dict(names=("a", "a")), "names"),
    (dict(max_m=np.array([[0.0, 1.0, 1.0], [1.0, 1.0, 1.0]])), "max_m[0]"),
    (dict(added=("z",)), "added"),
    (dict(removed=("a",)), "removed"),
    (dict(map_version=0), "map_version"),
])
def test_an_inconsistent_map_update_is_refused_by_name(change, field):
    fields = dict(stamp_ns=1, seq=0, map_version=1, names=("a", "b"), min_m=np.zeros((2, 3)),
                  max_m=np.ones((2, 3)), added=("a",), removed=())
    fields.update(change)
    with pytest.raises(InputError) as exc:
        MapUpdate(**fields)
    assert exc.value.field == f"MapUpdate.{field}"


# ---------------------------------------------------------------------------------------------------- MapState

def test_newer_versions_are_adopted_and_older_ones_change_nothing(scene):
    state = MapState(scene)
    assert state.version == 0 and state.scene_at(0).obstacles_lo.shape == scene.obstacles_lo.shape
    assert state.apply(update(2, {"crate": BOX_AHEAD}))
    assert not state.apply(update(1, {"other": BOX_FAR})) and not state.apply(update(2, {}))
    assert state.version == 2 and not state.knows(1)
    assert state.scene_at(2).obstacle_names[-1] == "crate@m2"


def test_the_union_keeps_a_removed_box_until_its_version_is_left(scene):
    state = MapState(scene)
    state.apply(update(1, {"crate": BOX_AHEAD, "shelf": BOX_FAR}))
    state.apply(update(2, {"shelf": BOX_FAR}, removed=("crate",)))
    n = len(scene.obstacle_names)
    assert len(state.scene_at(2).obstacle_names) == n + 1
    both = state.scene_at(1, 2)
    assert len(both.obstacle_names) == n + 2        # the shelf once, the crate still
    assert isinstance(state.union_geometry(1, 2), ValidatorGeometry)
    with pytest.raises(InputError, match="map_version"):
        state.scene_at(7)


def test_only_the_last_versions_are_kept(scene):
    state = MapState(scene)
    for version in range(1, KEPT_VERSIONS + 3):
        state.apply(update(version, {}))
    assert not state.knows(0) and not state.knows(2) and state.knows(KEPT_VERSIONS + 2)


def test_edits_name_their_box_and_refuse_what_cannot_be(scene):
    current = MapState(scene).latest_update
    one = edited(current, add=("crate", np.array(BOX_AHEAD[0]), np.array(BOX_AHEAD[1])))
    assert (one.map_version, one.names, one.added) == (1, ("crate",), ("crate",))
    two = edited(one, remove="crate")
    assert (two.map_version, two.names, two.removed) == (2, (), ("crate",))
    with pytest.raises(InputError, match="on the map already"):
        edited(one, add=("crate", np.zeros(3), np.ones(3)))
    with pytest.raises(InputError, match="no box of that name"):
        edited(two, remove="crate")
    with pytest.raises(InputError, match="must exceed min_m"):
        edited(current, add=("flat", np.zeros(3), np.array([1.0, 1.0, 0.0])))
    with pytest.raises(InputError, match="box name"):
        edited(current, add=("a/b", np.zeros(3), np.ones(3)))


# ---------------------------------------------------------------------------------------------------- recheck

def flying_reference() -> ExecutingReference:
    reference = ExecutingReference()
    reference.accept(cruise_plan())
    return reference


def geometry_with(scene, box) -> ValidatorGeometry:
    state = MapState(scene)
    state.apply(update(1, {"box": box}))
    return state.union_geometry(1)


def clearance_of(brake: Trajectory, geometry: ValidatorGeometry) -> float:
    """The sampled clearance of a braking plan to the inflated boxes (m; < 0 inside one)."""
    seg = Segments.from_plan(brake.x0, brake.t0_s, brake.dt_s, brake.jerk_mps3)
    points = seg.sample(np.linspace(seg.start_s, seg.end_s, 400))[0]
    return float(box_distances(points, geometry.obstacles_lo, geometry.obstacles_hi).min()) - geometry.inflation_m


def test_a_box_beyond_where_the_reference_rests_changes_nothing(scene):
    result = recheck(flying_reference(), EPOCH_NS + 10_000_000, geometry_with(scene, BOX_FAR), map_version=1)
    assert result.safe and result.brake is None and result.margin_m > 0.3     # the wall at y = -2


def test_a_box_across_the_reference_brakes_at_once_and_certified(scene):
    geometry = geometry_with(scene, BOX_AHEAD)
    now_ns = EPOCH_NS + 10_000_000
    result = recheck(flying_reference(), now_ns, geometry, map_version=1)
    assert not result.safe and result.certified and result.tried == 1
    brake = result.brake
    assert brake.plan_id >= BRAKE_PLAN_ID_BASE and brake.map_version == 1 and brake.x0_source == "reference"
    assert 0.03 <= (brake.t0_ns - now_ns) * 1e-9 <= 0.03 + DT_S     # the first grid start after the lead
    end = Segments.from_plan(brake.x0, brake.t0_s, brake.dt_s, brake.jerk_mps3).end_state()
    assert np.abs(end[3:]).max() < 1e-9        # at rest
    assert clearance_of(brake, geometry) > 0.0
    assert result.margin_m >= 0.0


def test_a_box_inside_the_braking_distance_is_reported_and_the_earliest_brake_flown(scene):
    geometry = geometry_with(scene, BOX_CLOSE)
    now_ns = EPOCH_NS + 10_000_000
    result = recheck(flying_reference(), now_ns, geometry, map_version=1)
    assert not result.safe and not result.certified and result.margin_m < 0.0
    assert (result.brake.t0_ns - now_ns) * 1e-9 <= 0.03 + DT_S
    assert clearance_of(result.brake, geometry) < 0.0


def test_the_planner_recognises_the_validators_braking_plan_and_nothing_else(scene):
    reference = flying_reference()
    brake = recheck(reference, EPOCH_NS + 10_000_000, geometry_with(scene, BOX_AHEAD), map_version=1).brake
    assert is_braking_plan(brake, reference)
    forged = Trajectory(**{**{f: getattr(brake, f) for f in brake.__dataclass_fields__},
                           "jerk_mps3": brake.jerk_mps3 * 0.5})
    assert not is_braking_plan(forged, reference)
    assert not is_braking_plan(cruise_plan(plan_id=5), reference)


# ---------------------------------------------------------------------------------------------------- validator

def mapped_validator(scene, counters) -> ValidatorNode:
    """A validator with a map that has seen the vehicle at START, cruising (the first plan starts there)."""
    node = ValidatorNode(ValidatorGeometry.from_scene(scene), counters, map_state=MapState(scene))
    node.on_pose(Pose(stamp_ns=EPOCH_NS, seq=0, capture_ns=EPOCH_NS, position_m=START,
                      orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]), velocity_mps=CRUISE))
    return node


def test_the_validator_enforces_the_union_and_brakes_when_the_map_changes(scene, counters):
    node = mapped_validator(scene, counters)
    first = cruise_plan()
    assert node.on_candidate(first, EPOCH_NS)[0].accepted
    brake = node.on_map(update(1, {"box": BOX_AHEAD}, added=("box",)), EPOCH_NS + 10_000_000)
    assert brake is not None and node.executing is brake and node.fault == ""
    assert counters.get("map_brakes") == 1 and counters.get("map_updates") == 1
    assert node.on_map(update(1, {"box": BOX_AHEAD}), EPOCH_NS + 20_000_000) is None
    assert counters.get("map_updates_old") == 1
    # the old plan again, after the brake: made on map 0, it is checked against map 0 and map 1 together
    again = cruise_plan(plan_id=2, t0_ns=brake.t0_ns, map_version=0)
    verdict, _ = node.on_candidate(again, brake.t0_ns)
    assert not verdict.accepted and "obstacles" in verdict.failed + ("braking_tail",)
    unknown = cruise_plan(plan_id=3, t0_ns=brake.t0_ns, map_version=4)
    verdict, _ = node.on_candidate(unknown, brake.t0_ns)
    assert verdict.failed == (MAP_VERSION,) and verdict.worst[MAP_VERSION] == 1.0


def test_a_box_inside_the_braking_distance_degrades_the_validator_until_a_plan_is_accepted(scene, counters):
    node = mapped_validator(scene, counters)
    assert node.on_candidate(cruise_plan(), EPOCH_NS)[0].accepted
    brake = node.on_map(update(1, {"box": BOX_CLOSE}), EPOCH_NS + 10_000_000)
    assert brake is not None and "no certified braking" in node.fault
    assert counters.get("map_brakes_uncertified") == 1


def test_a_validator_without_a_map_takes_only_plans_of_the_scenes_map(scene, counters):
    node = ValidatorNode(ValidatorGeometry.from_scene(scene), counters)
    verdict, _ = node.on_candidate(cruise_plan(map_version=1), EPOCH_NS)
    assert verdict.failed == (MAP_VERSION,)


# ---------------------------------------------------------------------------------------------------- planner

def field_info(field_id: str, scene, map_version: int | None, center=None) -> FieldInfo:
    meta = {"goal_center": (scene.goal.center if center is None else center).tolist(),
            "goal_radius": scene.goal.radius, "base_field": "main"}
    if map_version is not None:
        meta["map_version"] = map_version
    return FieldInfo(stamp_ns=1, seq=0, field_id=field_id, method="harmonic", origin_m=scene.workspace_min,
                     resolution_m=scene.resolution, shape=(10, 10, 5), meta_json=json.dumps(meta))


def test_the_planner_asks_for_the_field_of_the_new_map_and_refuses_older_ones(scene, counters):
    node = PlannerNode(scene, counters, field_id="main")
    assert node.wanted_field() is None
    boxes_before = len(node.planning_scene.obstacle_names)
    assert node.on_map(update(1, {"box": BOX_FAR}))
    assert len(node.planning_scene.obstacle_names) == boxes_before + 1
    base, request = node.wanted_field()
    assert base == "main" and request.map_version == 1
    assert np.allclose(request.center_m, scene.goal.center)
    node.on_field_version("main-g1-m1", field_info("main-g1-m1", scene, 1))
    assert (node.field_id, node.map_version, node.wanted_field()) == ("main-g1-m1", 1, None)
    assert counters.get("field_switches") == 1
    with pytest.raises(InputError, match="map version 0"):
        node.on_field_version("main", field_info("main", scene, None))
    assert counters.get("fields_stale") == 1 and node.field_id == "main-g1-m1"


def test_a_goal_whose_field_is_of_an_older_map_is_refused(scene, counters):
    from hfmpc.common.messages import Goal
    node = PlannerNode(scene, counters, field_id="main")
    node.on_map(update(1, {"box": BOX_FAR}))
    node.on_field_version("main-g1-m1", field_info("main-g1-m1", scene, 1))
    center = np.array([1.4, -1.4, 1.0])
    goal = Goal(stamp_ns=1, seq=0, center_m=center, radius_m=scene.goal.radius, field_id="main-g2")
    with pytest.raises(InputError, match="map version 0"):
        node.on_goal(goal, field_info("main-g2", scene, 0, center=center))
    assert counters.get("goals_rejected") == 1


def test_a_reference_at_rest_is_not_braked_again_and_a_hold_inside_a_new_box_is_reported(scene, counters):
    node = mapped_validator(scene, counters)
    assert node.on_candidate(cruise_plan(), EPOCH_NS)[0].accepted
    rest_ns = EPOCH_NS + 3_000_000_000          # the plan and its braking tail are over
    assert node.on_map(update(1, {"far": BOX_FAR}), rest_ns) is None and node.fault == ""
    hold = node._reference.hold_position_m
    around = (tuple(hold - 0.05), tuple(hold + 0.05))
    assert node.on_map(update(2, {"far": BOX_FAR, "here": around}), rest_ns) is None
    assert "holds inside the new obstacles" in node.fault and counters.get("map_holds_inside") == 1
    assert counters.get("map_brakes") == 0


def test_the_live_view_draws_the_newest_maps_boxes():
    from hfmpc.services.viz.live import LiveView

    view = LiveView("cf1", "main")
    [out] = view.on_message("map_update", None, update(2, {"crate": BOX_AHEAD, "shelf": BOX_FAR}), EPOCH_NS)
    assert (out.stream, out.key, out.latched) == ("scene", "added_boxes", True)
    assert view.on_message("map_update", None, update(1, {"old": BOX_FAR}), EPOCH_NS) == []


def test_an_edit_counts_as_held_only_with_its_own_change():
    from hfmpc.services.map_cli import holds

    ours = update(3, {"crate": BOX_AHEAD}, added=("crate",))
    theirs = update(3, {"shelf": BOX_FAR}, added=("shelf",))
    assert holds(ours, ours) and not holds(theirs, ours)
    later = update(4, {"crate": BOX_AHEAD, "shelf": BOX_FAR}, added=("shelf",))
    assert holds(later, ours)
    gone = update(5, {"shelf": BOX_FAR}, removed=("crate",))
    assert holds(gone, gone) and not holds(later, gone) and not holds(ours, later)


def test_the_braking_plan_is_on_the_latest_plans_mission_after_a_planner_restart(scene):
    from hfmpc.common.reference import plan_state_at

    reference = flying_reference()
    restart_ns = EPOCH_NS + 700_000_000 + 13_000_000         # a new mission epoch, off the old stage grid
    state = reference.state_at(reference.seconds(restart_ns))
    restarted = Trajectory(stamp_ns=restart_ns, seq=0, plan_id=restart_ns, epoch_ns=restart_ns, t0_ns=restart_ns,
                           dt_s=DT_S, x0=state, jerk_mps3=np.zeros((12, 3)), committed_stages=2, method="hf",
                           solve_ms=0.1, x0_source="measured")
    reference.accept(restarted)
    shifted = (tuple(np.add(BOX_AHEAD[0], (0.35, 0, 0))), tuple(np.add(BOX_AHEAD[1], (0.35, 0, 0))))
    geometry = geometry_with(scene, shifted)
    now_ns = restart_ns + 10_000_000
    result = recheck(reference, now_ns, geometry, map_version=1)
    brake = result.brake
    assert brake is not None and brake.epoch_ns == restarted.epoch_ns
    assert 0.03 <= (brake.t0_ns - now_ns) * 1e-9 <= 0.03 + DT_S
    assert (brake.t0_ns - restarted.t0_ns) % 50_000_000 == 0          # on the restarted plan's stage grid
    assert np.abs(brake.x0 - plan_state_at(restarted, brake.t0_ns)).max() < 1e-9


@pytest.mark.parametrize("argv, says", [
    (["add-box", "b", "--min", "1,2", "--max", "1,2,3"], "argument --min: --min '1,2': expected X,Y,Z"),
    (["add-box", "b", "--min", "0,0,0", "--max", "1,1,1", "--timeout", "0.3"], "no service holding the map"),
    (["remove-box", "b", "--timeout", "-1"], "--timeout=-1.0: must be a positive number of s"),
])
def test_the_map_cli_refuses_bad_input_in_one_line(argv, says):
    import subprocess
    import sys

    from hfmpc.services.stack_config import endpoint, free_tcp_port

    done = subprocess.run([sys.executable, "-m", "hfmpc.services.cli", "map", *argv,
                           "--connect", endpoint(free_tcp_port())], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and says in done.stderr and "Traceback" not in done.stderr, done.stderr
