"""Goal and map changes in the in-process episode (`hfmpc sim --events`, services/planner/episode_updates.py):
the events file's checks, and arena episodes where a wall appears across the path 1.5 m ahead, a box inside the
braking distance, and a goal and a box together. Deterministic: the same file gives the same report."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances
from hfmpc.common.resources import shipped_scene
from hfmpc.common.scene import load_scene
from hfmpc.services.field.build import build_field
from hfmpc.services.planner.episode import run_episode
from hfmpc.services.planner.events import load_events

START = np.array([-1.5, -1.5, 0.5])
WALL = ([-1.8, 0.95, 0.0], [-0.9, 1.05, 1.2])       # across the path, ~1.5 m ahead at t = 1.5 s
CLOSE = ([-1.8, 0.1, 0.0], [-0.9, 0.3, 2.0])        # 0.23 m ahead at t = 2 s, inside the braking distance
AHEAD = ([-1.8, 0.55, 0.0], [-0.9, 0.65, 2.0])      # inside the executing reference, beyond the braking distance
NEW_GOAL = [1.4, -1.2, 1.2]


@pytest.fixture(scope="module")
def scene():
    return load_scene(shipped_scene("arena"))


@pytest.fixture(scope="module")
def field(scene):
    return build_field(scene, "harmonic")


def events_file(tmp_path, body: str):
    path = tmp_path / "events.toml"
    path.write_text("schema = 1\n" + body)
    return path


def box_event(t_s: float, name: str, box) -> str:
    return f"[[event]]\nt_s = {t_s}\nadd_box = \"{name}\"\nmin = {box[0]}\nmax = {box[1]}\n"


def fly(scene, field, events):
    return run_episode(scene, field.directions, START, method="hf", events=events,
                       build=lambda changed: build_field(changed, field.method, resolution=field.h).directions)


@pytest.mark.parametrize("body, field_name, reason", [
    ("[[event]]\nt_s = 1.0\n", "event[0]", "exactly one of"),
    ("[[event]]\nt_s = 1.0\ngoal = [1, 2]\n", "event[0].goal", "three numbers"),
    ("[[event]]\nt_s = -1.0\nremove_box = \"a\"\n", "event[0].t_s", ">= 0"),
    ("[[event]]\nt_s = 1.0\nadd_box = \"a\"\nmin = [0, 0, 0]\nmax = [1, 0, 1]\n", "event[0].max", "exceed min"),
    ("[[event]]\nt_s = 1.0\nadd_box = \"a\"\nmin = [0, 0, 0]\n", "event[0].max", "required"),
    ("[[event]]\nt_s = 1.0\nremove_box = \"a\"\nradius = 2\n", "event[0].radius", "unknown key"),
    ("field_delay_s = -1\n", "field_delay_s", ">= 0"),
])
def test_a_bad_events_file_names_the_key(tmp_path, body, field_name, reason):
    with pytest.raises(InputError) as exc:
        load_events(events_file(tmp_path, body))
    assert exc.value.field == field_name and reason in exc.value.reason


def test_a_wall_appearing_across_the_path_is_flown_around_to_the_goal(tmp_path, scene, field):
    plain = run_episode(scene, field.directions, START, method="hf")
    t = np.linspace(1.5, plain.trajectory.end_s, 400)
    crossing = box_distances(plain.trajectory.sample(t)[0], np.array([WALL[0]]), np.array([WALL[1]]))[:, 0]
    assert crossing.min() < scene.vehicle.inflation, "without the event the path crosses the wall"
    ahead = np.linalg.norm(plain.trajectory.sample(t)[0] - plain.trajectory.sample(1.5)[0], axis=1)
    assert 1.2 < ahead[np.argmax(crossing < scene.vehicle.inflation)] < 1.6, "about 1.5 m ahead"
    result = fly(scene, field, load_events(events_file(tmp_path, box_event(1.5, "wall", WALL))))
    report = result.report
    assert report["success"] and not report["collision"], report
    assert report["map_versions"] == [1]
    event = report["events"][0]
    assert event["outcome"] == "taken" and "brake" not in event
    assert event["field"] == {"in_use_s": pytest.approx(2.5), "map_version": 1}
    after = result.trajectory.sample(np.linspace(1.5, result.trajectory.end_s, 2000))[0]
    gaps = box_distances(after, np.array([WALL[0]]), np.array([WALL[1]]))[:, 0]
    assert gaps.min() > scene.vehicle.body_radius


def test_a_box_inside_the_braking_distance_brakes_at_once_and_reports_it(tmp_path, scene, field):
    report = fly(scene, field, load_events(events_file(tmp_path, box_event(2.0, "close", CLOSE)))).report
    brake = report["events"][0]["brake"]
    assert brake["certified"] is False and brake["clearance_m"] < 0.0
    assert 2.0 < brake["t_s"] <= 2.0 + 0.03 + 0.05         # the first stage start after the lead
    assert report["outcome"] == "collision" and report["collision"] and not report["success"]


def test_a_box_across_the_executing_reference_is_braked_for_certified_and_flown_around(tmp_path, scene, field):
    report = fly(scene, field, load_events(events_file(tmp_path, box_event(2.0, "mid", AHEAD)))).report
    brake = report["events"][0]["brake"]
    assert brake["certified"] is True and brake["clearance_m"] > 0.0
    assert report["success"] and not report["collision"], report


def test_a_goal_and_a_box_together_reach_the_new_goal(tmp_path, scene, field):
    body = f"[[event]]\nt_s = 2.0\ngoal = {NEW_GOAL}\n" + box_event(2.0, "crate", ([0.0, -1.6, 0.0], [0.3, -1.0, 1.8]))
    result = fly(scene, field, load_events(events_file(tmp_path, body)))
    report = result.report
    assert report["success"] and report["goal"] == NEW_GOAL, report
    goal_event, box_event_ = report["events"]
    assert goal_event["field"]["map_version"] == 0 and box_event_["field"]["map_version"] == 1
    end = result.trajectory.end_state()[0:3]
    assert np.linalg.norm(end - np.array(NEW_GOAL)) < 0.3


def test_a_goal_no_plan_may_end_in_is_refused_with_the_reason(tmp_path, scene, field):
    report = fly(scene, field, load_events(events_file(tmp_path, "[[event]]\nt_s = 1.0\ngoal = [5.0, 5.0, 5.0]\n"))
                 ).report
    assert report["events"][0]["outcome"].startswith("refused: goal=[5.0, 5.0, 5.0]: outside the workspace")
    assert report["success"] and report["goal"] == scene.goal.center.tolist()


def test_the_cli_reports_each_event_and_is_deterministic(tmp_path):
    path = events_file(tmp_path, box_event(1.5, "wall", WALL))
    outs = []
    for k in range(2):
        out = tmp_path / f"run{k}.json"
        done = subprocess.run([sys.executable, "-m", "hfmpc.services.cli", "sim", "arena", "--method", "hf",
                               "--json", str(out), "--events", str(path)], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        assert "event at 1.50 s: add_box wall: taken; field of map 1 in use at 2.50 s" in done.stdout
        report = json.loads(out.read_text())
        outs.append({k: report[k] for k in ("duration_s", "path_length_m", "events", "map_versions")})
    assert outs[0] == outs[1]
