"""Map changes mid-flight on the six-process stack (docs/architecture.md, "Map changes"), one arena flight:
1. a wall appears across the path 2.5 m ahead: the vehicle flies around it, on the field rebuilt for it (1.5 m
   ahead is the in-process test's, tests/test_episode_events.py: here the rebuild takes 2-3 s on a loaded 2-core
   machine, the vehicle can reach the wall before it, stop on its inflated boundary and stay there, which
   docs/architecture.md names as a known limit);
2. a box appears inside the braking distance: the validator brakes at once on the earliest braking plan, says
   that no braking clears the box, and the vehicle stops (never a silent collision);
3. the box is removed (`remove-box`): the planner flies the field rebuilt on the new map to the goal; a goal
   naming the field of an older map version is refused as stale meanwhile.
The boxes appear through the functions of `hfmpc map` on the test's own session (placed from the newest setpoint
a few milliseconds before they are sent); the removal runs the CLI itself, a real process.
Asserted from the CLI's output, the MCAP log (an independent reader) and the services' counters."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from hfmpc.common.braking import braking_tail
from hfmpc.common.dynamics import step
from hfmpc.common.geometry import box_distances
from hfmpc.common.map_brake import BRAKE_PLAN_ID_BASE
from hfmpc.common.messages import Goal, encode, wall_clock_ns
from hfmpc.common.topics import render
from hfmpc.common.scene import load_scene
from hfmpc.common.trajectory import Segments
from hfmpc.services.field.fieldfile import load_field
from hfmpc.common.map_state import edited
from hfmpc.services.map_cli import current_map, publish_map
from hfmpc.services.stack_config import operator_flags
from fault_rig import ARENA, Recording, fly

pytestmark = pytest.mark.process

INFLATION_M, BODY_M = 0.15, 0.10
# The close box's face beyond the predicted stop: well inside the inflation r = 0.15 m, so that no braking start
# clears it whatever the few centimetres the stop moves with the instant the validator takes the update.
CLOSE_GAP_M = 0.07
WALL_AHEAD_M = 2.5


def streamline(field, start: np.ndarray, length_m: float, step_m: float = 0.02) -> np.ndarray:
    """Points of the field's guidance path from `start`, `step_m` apart, up to `length_m` along it."""
    points = [np.asarray(start, dtype=float)]
    for _ in range(int(length_m / step_m)):
        direction = field.directions(points[-1][None, :])[0]
        if not np.any(direction):
            break
        points.append(points[-1] + step_m * direction)
    return np.array(points)


def thin_wall(center: np.ndarray, along: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned wall through `center`, thin along the dominant axis of `along`, 0.8 m wide, from the floor
    to 0.25 m above `center`: there is room around it and over it."""
    half = np.array([0.4, 0.4, 0.0])
    half[int(np.argmax(np.abs(along[:2])))] = 0.05
    lo, hi = center - half, center + half
    lo[2], hi[2] = 0.0, center[2] + 0.25
    return lo, hi


def close_box(setpoint) -> tuple[np.ndarray, np.ndarray]:
    """A box whose near face lies CLOSE_GAP_M beyond where braking from the vehicle's state stops."""
    state = step(np.concatenate([setpoint.position_m, setpoint.velocity_mps, setpoint.acceleration_mps2]),
                 np.zeros(3), 0.06)
    stop = braking_tail(state).rest_position_m
    heading = setpoint.velocity_mps / np.linalg.norm(setpoint.velocity_mps)
    axis = int(np.argmax(np.abs(heading[:2])))
    sign = np.sign(heading[axis])
    lo, hi = stop - 0.4, stop + 0.4
    lo[2], hi[2] = max(stop[2] - 0.4, 0.0), stop[2] + 0.4
    face = stop[axis] + sign * CLOSE_GAP_M
    if sign > 0:
        lo[axis], hi[axis] = face, face + 0.2
    else:
        lo[axis], hi[axis] = face - 0.2, face
    return lo, hi


def speed(setpoint) -> float:
    return float(np.linalg.norm(setpoint.velocity_mps))


def add_box(watch, name: str, place) -> tuple[np.ndarray, np.ndarray, int]:
    """Add the box `place(setpoint)` makes from the newest setpoint: (min, max, when it was sent)."""
    current = current_map(watch.session, 10.0)
    lo, hi = place(watch.setpoint)
    update = edited(current, add=(name, lo, hi))
    sent_ns = wall_clock_ns()
    assert publish_map(watch.session, update, 10.0)
    return lo, hi, sent_ns


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("map")

    def map_changes(stack, watch, log) -> None:
        field = load_field(stack.config.field_path)
        field.directions(np.array([[0.0, 0.0, 1.0]]))
        braking_tail(np.concatenate([np.zeros(3), np.ones(3), np.zeros(3)]))    # kernels loaded before they count
        watch.flying_on_plans(0, 3)
        watch.wait(lambda: speed(watch.setpoint) > 0.5, "cruise")

        def wall_ahead(setpoint):
            path = streamline(field, setpoint.position_m, WALL_AHEAD_M + 0.1)
            log.notes["path"] = path
            center = path[min(int(WALL_AHEAD_M / 0.02), len(path) - 1)]
            return thin_wall(center, path[-1] - path[-5])

        log.notes["wall"] = add_box(watch, "wall", wall_ahead)
        watch.wait(lambda: watch.counter("planner", "field_switches") >= 1, "the field around the wall")
        # Past the wall, in the open corridor along the arena's north side (a box that traps the vehicle between
        # others leaves it in a pocket no certified plan leaves: docs/architecture.md, "Map changes").
        watch.wait(lambda: watch.setpoint.position_m[1] > 1.2 and watch.setpoint.velocity_mps[0] > 0.5,
                   "cruise along the north corridor")
        log.notes["close"] = add_box(watch, "close", close_box)
        watch.wait(lambda: watch.counter("validator", "map_brakes") >= 1, "the validator's braking")
        watch.wait(lambda: speed(watch.setpoint) < 0.05, "the vehicle at rest")
        log.notes["removed_ns"] = wall_clock_ns()
        command = [sys.executable, "-m", "hfmpc.services.cli", "map", "remove-box", "close",
                   *operator_flags(stack.config)]
        log.notes["cli"] = subprocess.run(command, capture_output=True, text=True, timeout=60)
        watch.wait(lambda: watch.counter("planner", "field_switches") >= 3, "the field without the box")
        # A goal naming the field of map version 1 while version 3 is in use: refused as stale.
        publisher = watch.session.declare_publisher(render("goal", vehicle=stack.config.vehicle))
        scene = load_scene(ARENA)
        publisher.put(encode(Goal(stamp_ns=wall_clock_ns(), seq=1, center_m=scene.goal.center,
                                  radius_m=scene.goal.radius, field_id="main-g1-m1")))
        watch.wait(lambda: watch.counter("planner", "goals_rejected") >= 1, "the stale goal refused")
        publisher.undeclare()

    return fly(log_dir, map_changes)


def test_the_vehicle_flies_around_the_wall_to_the_goal(flight):
    summary = flight.summary
    assert summary["missions_completed"] == 1, flight.describe()
    assert summary["goals"][-1]["reached_s"] is not None, flight.describe()
    versions = summary["map_versions"]
    assert [v["map_version"] for v in versions] == [1, 2, 3]
    assert list(versions[0]["boxes"]) == ["wall"] and list(versions[1]["boxes"]) == ["wall", "close"]
    assert versions[2]["removed"] == ["close"] and list(versions[2]["boxes"]) == ["wall"]
    lo, hi, sent_ns = flight.notes["wall"]
    path = flight.notes["path"]
    assert (box_distances(path, lo[None], hi[None]).min(axis=-1) < INFLATION_M).any(), "the wall is on the path"
    rec = Recording(flight.mcap)
    times, positions = rec.pose_array(sent_ns)
    clearance = box_distances(positions, lo[None], hi[None]).min(axis=-1) - BODY_M
    assert clearance.min() > 0.0, f"the vehicle met the wall: {clearance.min():.3f} m"


def test_plans_after_the_wall_avoid_it_and_are_made_on_its_map(flight):
    lo, hi, sent_ns = flight.notes["wall"]
    rec = Recording(flight.mcap)
    after = [p for t, p in rec.accepted if t > sent_ns]
    # made on the wall's map and later ones (the goal may be reached before the last field is in use)
    assert after and after[-1].map_version >= 2
    for plan in after:
        seg = Segments.from_plan(plan.x0, 0.0, plan.dt_s, plan.jerk_mps3)
        points = seg.sample(np.linspace(0.0, seg.end_s, 8 * plan.stages))[0]
        assert box_distances(points, lo[None], hi[None]).min() >= INFLATION_M - 1e-6, plan.plan_id
    counters = rec.statuses("planner")[-1].counters
    assert counters["map_updates"] == 3 and counters["field_switches"] == 3
    assert counters["fields_stale"] == 1 and counters["goals_rejected"] == 1 and counters["goals"] == 0
    validator = rec.statuses("validator")[-1].counters
    assert validator["map_updates"] == 3 and validator["map_brakes"] == 1     # only for the close box


def test_remove_box_runs_as_the_operator_and_says_the_version(flight):
    cli = flight.notes["cli"]
    assert cli.returncode == 0, cli
    assert "map: version 3 (box 'close' removed; 1 boxes added in all)" in cli.stderr


def test_a_box_inside_the_braking_distance_is_braked_for_and_reported(flight):
    lo, hi, sent_ns = flight.notes["close"]
    rec = Recording(flight.mcap)
    brakes = [p for t, p in rec.accepted if p.plan_id >= BRAKE_PLAN_ID_BASE and t > sent_ns]
    assert brakes and brakes[0].map_version == 2
    assert (brakes[0].t0_ns - sent_ns) * 1e-9 < 0.3, "braking started at once"
    flown = {s.plan_id for _t, s in rec.setpoints}
    assert brakes[0].plan_id in flown, "the streamer flew the braking plan"
    faults = [s.fault for s in rec.statuses("validator", sent_ns) if s.state == "degraded"]
    assert any("no certified braking clears the new obstacles" in f for f in faults)
    assert rec.statuses("validator")[-1].counters["map_brakes_uncertified"] >= 1
    times, positions = rec.pose_array(sent_ns, flight.notes["removed_ns"])
    measured = box_distances(positions, lo[None], hi[None]).min(axis=-1) - BODY_M
    if measured.min() < 0.0:        # a collision, if any, is the one the validator reported
        assert faults


def test_the_log_draws_the_boxes_that_appeared_and_plot_finds_them(flight, tmp_path):
    from hfmpc.common.mcap_log import read_messages
    from hfmpc.services.viz.plot import added_boxes, load_flight, plot_flight

    drawn = [v for topic, _t, v in read_messages(flight.mcap) if topic == "viz/scene"]
    added = [e for update in drawn for e in update.entities if e.id == "added_boxes"]
    assert [len(e.cubes) for e in added] == [1, 2, 1]        # wall, wall and close, wall
    lo, hi, _sent = flight.notes["wall"]
    center = [added[0].cubes[0].pose.position.x, added[0].cubes[0].pose.position.y,
              added[0].cubes[0].pose.position.z]
    assert np.allclose(center, (lo + hi) / 2)
    assert [(name, version) for name, _lo, _hi, version in added_boxes(flight.mcap)] == [("wall", 1), ("close", 2)]
    figures = plot_flight(load_flight(flight.mcap), tmp_path)
    assert all(path.stat().st_size > 10_000 for path in figures)
