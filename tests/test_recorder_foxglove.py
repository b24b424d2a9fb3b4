"""The recorder's visualization channels (foxglove-sdk messages in protobuf): every message of a recorded flight
read back with the schema the file holds, and the geometry they draw."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hfmpc.common import messages as m
from hfmpc.common.errors import InputError
from hfmpc.common.mcap_log import read_messages, read_raw_messages
from hfmpc.common.scene import load_scene
from hfmpc.common import viz_scene as viz
from hfmpc.services.recorder.recorder import McapRecorder
from foxglove_decode import decoded, meta, points, stamp_ns, xyz, xyzw
from scene_texts import UNIT_SCENE as SCENE
from test_recorder import T0_NS, flight_schedule, plan, pose

LINE_STRIP, LINE_LIST = 0, 2     # foxglove.LinePrimitive.Type


# ------------------------------------------------------------------------------------------- recorded flight

@pytest.fixture
def flight(tmp_path):
    scene_path = tmp_path / "scene.toml"
    scene_path.write_text(SCENE)
    path = tmp_path / "viz.mcap"
    with McapRecorder(path, load_scene(scene_path)) as rec:
        for t, key, msg in flight_schedule(2.0):
            rec.record(key, m.encode(msg), T0_NS + int(round(t * 1e9)))
    return path


def test_every_viz_message_of_a_flight_decodes_with_the_schema_the_file_holds(flight):
    raw = {(topic, log_ns): data for topic, log_ns, data in read_raw_messages(flight)}
    counts: dict[str, int] = {}
    for topic, log_ns, value in read_messages(flight):
        if topic.startswith("viz/"):
            expected = "foxglove.PoseInFrame" if topic.endswith("/vehicle") else "foxglove.SceneUpdate"
            assert not isinstance(value, bytes) and value.DESCRIPTOR.full_name == expected, topic
            # nothing the schema does not name: decoding keeps every byte
            assert value.SerializeToString() == raw[(topic, log_ns)], topic
            counts[topic] = counts.get(topic, 0) + 1
    assert counts == {"viz/scene": 1, "viz/cf1/vehicle": 200, "viz/cf1/executed_path": 4,
                      "viz/cf1/planned_path": 20, "viz/cf1/goal": 1}


def test_vehicle_pose_follows_the_raw_poses(flight):
    raw = [v for t, _l, v in read_messages(flight) if t == "hfmpc/cf1/mocap/pose"]
    drawn = [v for t, _l, v in read_messages(flight) if t == "viz/cf1/vehicle"]
    assert len(raw) == len(drawn) == 200
    for p, d in zip(raw, drawn):
        assert d.frame_id == "world" and stamp_ns(d.timestamp) == p.capture_ns
        assert xyz(d.pose.position) == list(p.position_m)
        assert xyzw(d.pose.orientation) == list(p.orientation_xyzw)


def test_planned_path_is_the_exact_rollout_of_the_accepted_plan(flight):
    plans = [v for t, _l, v in read_messages(flight) if t == "hfmpc/cf1/validator/accepted"]
    drawn = [v for t, _l, v in read_messages(flight) if t == "viz/cf1/planned_path"]
    assert len(plans) == len(drawn) == 20
    for p, d in zip(plans, drawn):
        (ent,) = d.entities
        (line,) = ent.lines
        assert ent.id == "planned" and line.type == LINE_STRIP
        assert meta(ent) == {"plan_id": str(p.plan_id), "method": p.method,
                             "committed_stages": str(p.committed_stages)}
        drawn_points = points(line)
        assert drawn_points.shape == (12 * 4 + 1, 3)
        assert drawn_points[0] == pytest.approx(p.x0[:3])
        # reference: integrate the constant-jerk stages by hand, 4 sub-steps per stage
        state, expected = p.x0.copy(), [p.x0[:3].copy()]
        for j in p.jerk_mps3:
            for _ in range(4):
                h = p.dt_s / 4
                pos, vel, acc = state[:3], state[3:6], state[6:]
                state = np.concatenate([pos + vel * h + acc * h ** 2 / 2 + j * h ** 3 / 6,
                                        vel + acc * h + j * h ** 2 / 2, acc + j * h])
                expected.append(state[:3].copy())
        assert drawn_points == pytest.approx(np.array(expected), abs=1e-9)


def test_executed_path_is_throttled_thinned_and_ends_at_the_latest_pose():
    config = viz.VizConfig(executed_period_s=0.5, executed_window_s=1.0, executed_spacing_s=0.1)
    path = viz.ExecutedPath(config)
    sent = []
    for k in range(300):                       # 3 s at 100 Hz
        log_ns = T0_NS + k * 10_000_000
        out = path.update(pose(k, log_ns), log_ns)
        if out is not None:
            sent.append((k, decoded(out)))
    assert [k for k, _ in sent] == [0, 50, 100, 150, 200, 250]
    for k, ent in sent:
        drawn_points = points(ent.lines[0])
        assert drawn_points[-1] == pytest.approx(pose(k, T0_NS).position_m)
        # thinned to one pose per 0.1 s (every 10th), the last second of them, plus the latest
        kept = [i for i in range(0, k + 1, 10) if k - i <= 100]
        expected = [pose(i, T0_NS).position_m for i in kept]
        if kept[-1] != k:
            expected.append(pose(k, T0_NS).position_m)
        assert drawn_points == pytest.approx(np.array(expected))


def test_scene_entities_draw_the_scene(tmp_path):
    scene_path = tmp_path / "scene.toml"
    scene_path.write_text(SCENE)
    scene = load_scene(scene_path)
    obstacles, workspace, goal = (decoded(e) for e in viz.scene_entities(scene, T0_NS))
    assert [e.id for e in (obstacles, workspace, goal)] == ["obstacles", "workspace", "goal"]
    assert all(e.frame_id == "world" and stamp_ns(e.timestamp) == T0_NS for e in (obstacles, workspace, goal))
    assert meta(obstacles) == {"scene": scene.name, "boxes": "2"} and len(obstacles.cubes) == 2
    (edges,) = workspace.lines
    assert edges.type == LINE_LIST
    pts = points(edges).reshape(12, 2, 3)
    lo, hi = scene.workspace_min, scene.workspace_max
    for a, b in pts:
        diff = b - a
        axis = int(np.argmax(np.abs(diff)))
        assert np.count_nonzero(diff) == 1 and diff[axis] == pytest.approx(hi[axis] - lo[axis])
        for p in (a, b):
            assert all(v == pytest.approx(lo[i]) or v == pytest.approx(hi[i]) for i, v in enumerate(p))
    assert len({tuple(p) for p in pts.reshape(-1, 3)}) == 8
    assert goal.spheres[0].size.x == pytest.approx(2 * scene.goal.radius)


def test_goal_message_draws_the_commanded_ball():
    g = m.Goal(stamp_ns=T0_NS + 7, seq=1, center_m=[1.0, 2.0, 0.5], radius_m=0.3, field_id="f")
    ent = decoded(viz.goal_entity(g))
    assert stamp_ns(ent.timestamp) == T0_NS + 7
    sphere = ent.spheres[0]
    assert xyz(sphere.pose.position) == [1.0, 2.0, 0.5] and sphere.size.z == 0.6
    assert meta(ent) == {"field_id": "f"}


def test_a_pose_stamped_beyond_foxglove_time_is_recorded_but_not_drawn(tmp_path):
    late = m.Pose(stamp_ns=T0_NS, seq=1, capture_ns=2 ** 63 - 1, position_m=[0.0, 0.0, 1.0],
                  orientation_xyzw=[0.0, 0.0, 0.0, 1.0], velocity_mps=[0.0, 0.0, 0.0])
    with McapRecorder(tmp_path / "late.mcap") as rec:
        rec.record("hfmpc/cf1/mocap/pose", m.encode(late), T0_NS)
        counts = rec.counts()
    assert counts["recorded"] == 1 and counts["not_drawn"] == 1 and "viz" not in counts
    with pytest.raises(InputError) as info:
        viz.timestamp(2 ** 32 * 10 ** 9)
    assert info.value.field == "stamp_ns"


@pytest.mark.parametrize("field, value", [("executed_period_s", 0), ("executed_window_s", math.inf),
                                          ("executed_spacing_s", True), ("planned_samples_per_stage", 0),
                                          ("planned_samples_per_stage", 2.0)])
def test_viz_config_is_validated(field, value):
    with pytest.raises(InputError) as info:
        viz.VizConfig(**{field: value})
    assert info.value.field == f"VizConfig.{field}"
