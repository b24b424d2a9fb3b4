"""The live view's payloads (hfmpc.services.viz.payloads, read back as a Foxglove client decodes them) and state
(hfmpc.services.viz.live): shapes, frames, units, schemas, the arrow geometry against an independent rotation, the
slice grid, and which outputs are latched."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hfmpc.common import messages as m
from hfmpc.common.errors import InputError
from hfmpc.common.scene import load_scene
from hfmpc.common import viz_scene as viz
from hfmpc.services.viz import payloads
from hfmpc.services.viz.live import LiveView, Problem
from foxglove_decode import decoded, meta, points, stamp_ns, xyz, xyzw
from scene_texts import UNIT_SCENE

T0_NS = 1_800_000_000_123_456_789


def pose(i: int, z: float = 1.0) -> m.Pose:
    return m.Pose(stamp_ns=T0_NS + i * 10**7, seq=i, capture_ns=T0_NS + i * 10**7 - 2_000_000,
                  position_m=[0.5 + 0.01 * i, -0.25, z], orientation_xyzw=[0.0, 0.0, 0.6, 0.8],
                  velocity_mps=[1.0, 0.0, 0.0])


def plan(plan_id: int) -> m.Trajectory:
    jerk = np.column_stack([np.full(12, 1.0), np.zeros(12), np.zeros(12)])
    return m.Trajectory(stamp_ns=T0_NS, seq=plan_id, plan_id=plan_id, epoch_ns=T0_NS, t0_ns=T0_NS, dt_s=0.05,
                        x0=np.array([0.5, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), jerk_mps3=jerk,
                        committed_stages=2, method="hf", solve_ms=0.7, x0_source="measured")


def verdict(plan_id: int, accepted: bool) -> m.Verdict:
    return m.Verdict(stamp_ns=T0_NS, seq=plan_id, plan_id=plan_id, accepted=accepted,
                     failed=() if accepted else ("speed", "obstacles"), worst={"speed": 1.5}, check_ms=0.1)


def status(state: str, fault: str = "") -> m.Status:
    return m.Status(stamp_ns=T0_NS, seq=4, service="planner", state=state, counters={"cycles": 12}, fault=fault)


def field_info(field_id: str = "main") -> m.FieldInfo:
    return m.FieldInfo(stamp_ns=T0_NS, seq=0, field_id=field_id, method="harmonic", origin_m=[0.0, -1.0, 0.0],
                       resolution_m=0.1, shape=(40, 20, 20), meta_json="{}")


@pytest.fixture
def scene(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(UNIT_SCENE)
    return load_scene(path)


# ------------------------------------------------------------------------------------------------ channels

def test_topics_match_the_log_and_every_stream_has_a_schema():
    assert payloads.topic("cf1", "vehicle") == "viz/cf1/vehicle"          # the recorder's names
    assert payloads.topic("cf1", "planned_path") == "viz/cf1/planned_path"
    assert payloads.topic("cf2", "scene") == "viz/scene"
    assert payloads.topic("cf2", "field_slice") == "viz/cf2/field_slice"
    assert {s: payloads.schema_name(s) for s in ("vehicle", "setpoint", "scene", "field_slice", "status")} == {
        "vehicle": "foxglove.PoseInFrame", "setpoint": "foxglove.PoseInFrame", "scene": "foxglove.SceneUpdate",
        "field_slice": "foxglove.SceneUpdate", "status": payloads.STATUS_SCHEMA_NAME}
    assert payloads.STATUS_SCHEMA["title"] == payloads.STATUS_SCHEMA_NAME
    for bad, field in ((("cf1", "lidar"), "stream"), (("a/b", "candidate"), "vehicle")):
        with pytest.raises(InputError) as info:
            payloads.topic(*bad)
        assert info.value.field == field
    with pytest.raises(InputError):
        payloads.schema_name("lidar")


# --------------------------------------------------------------------------------------------- candidate

@pytest.mark.parametrize("judged, rgba, state", [
    (None, payloads.PENDING_RGBA, "pending"),
    (True, payloads.ACCEPTED_RGBA, "accepted"),
    (False, payloads.REJECTED_RGBA, "rejected"),
])
def test_a_candidate_is_the_planned_line_coloured_by_its_verdict(judged, rgba, state):
    p = plan(7)
    v = None if judged is None else verdict(7, judged)
    entity = decoded(payloads.candidate_entity(p, v, viz.VizConfig()))
    accepted_line = decoded(viz.planned_path_entity(p, viz.VizConfig())).lines[0]
    (line,) = entity.lines
    assert entity.id == "candidate" and entity.frame_id == "world"
    assert line.points == accepted_line.points and len(line.points) == 12 * 4 + 1
    assert [line.color.r, line.color.g, line.color.b, line.color.a] == pytest.approx(rgba)
    info = meta(entity)
    assert info["verdict"] == state and info["plan_id"] == "7" and info["x0_source"] == "measured"
    assert info.get("failed") == (None if judged is not False else "speed,obstacles")
    # constant jerk 1 m/s³ along x from rest: x(t) = x0 + t³/6, exactly sampled
    end = xyz(line.points[-1])
    assert end[0] == pytest.approx(0.5 + 0.6 ** 3 / 6, abs=1e-12) and end[2] == 1.0
    with pytest.raises(InputError) as info_err:
        payloads.candidate_entity(p, verdict(8, True), viz.VizConfig())
    assert info_err.value.field == "verdict.plan_id"


# ---------------------------------------------------------------------------------------------- setpoint

def test_setpoint_pose_carries_position_and_yaw_at_its_reference_time():
    sp = m.Setpoint(stamp_ns=T0_NS, seq=1, t_ns=T0_NS + 5, plan_id=3, mode="track", position_m=[1.0, 2.0, 0.5],
                    velocity_mps=[0.0, 0.0, 0.0], acceleration_mps2=[0.0, 0.0, 0.0], yaw_rad=np.pi / 2,
                    body_rate_radps=[0.0, 0.0, 0.0])
    out = decoded(payloads.setpoint_pose(sp))
    assert out.DESCRIPTOR.full_name == "foxglove.PoseInFrame" and stamp_ns(out.timestamp) == T0_NS + 5
    assert out.frame_id == "world" and xyz(out.pose.position) == [1.0, 2.0, 0.5]
    q = xyzw(out.pose.orientation)
    np.testing.assert_allclose(Rotation.from_quat(q).apply([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-12)


# ------------------------------------------------------------------------------------------- field slice

def test_arrow_quaternions_turn_x_onto_the_direction():
    rng = np.random.default_rng(4)
    d = rng.normal(size=(200, 3))
    d = np.vstack([d / np.linalg.norm(d, axis=1, keepdims=True), [[1, 0, 0], [-1, 0, 0], [0, 0, 1], [0, -1, 0]]])
    q = payloads.x_axis_to_xyzw(d)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(q).apply([1.0, 0.0, 0.0]), d, atol=1e-9)


def test_climb_colours_run_from_down_through_level_to_up():
    c = payloads.climb_rgba(np.array([-1.0, 0.0, 1.0, 0.5]))
    np.testing.assert_allclose(c[0], payloads.DOWN_RGBA)
    np.testing.assert_allclose(c[1], payloads.LEVEL_RGBA)
    np.testing.assert_allclose(c[2], payloads.UP_RGBA)
    np.testing.assert_allclose(c[3], (np.array(payloads.LEVEL_RGBA) + payloads.UP_RGBA) / 2)


def test_slice_grid_covers_the_domain_evenly_at_the_vehicle_height():
    grid = payloads.slice_grid([0.0, -1.0, 0.0], [4.0, 1.0, 2.0], 1.3, payloads.SliceConfig(spacing_m=0.25))
    assert grid.points_m.shape == (16 * 8, 3) and grid.spacing_m == (0.25, 0.25)
    np.testing.assert_allclose(grid.points_m[:, 2], 1.3)
    assert grid.points_m[:, 0].min() == pytest.approx(0.125) and grid.points_m[:, 0].max() == pytest.approx(3.875)
    assert grid.points_m[:, 1].min() == pytest.approx(-0.875) and grid.points_m[:, 1].max() == pytest.approx(0.875)
    # heights outside the domain are clamped half a cell inside it; a cap on points coarsens the grid
    low = payloads.slice_grid([0.0, -1.0, 0.0], [4.0, 1.0, 2.0], -5.0, payloads.SliceConfig(spacing_m=0.25))
    np.testing.assert_allclose(low.points_m[:, 2], 0.125)
    capped = payloads.slice_grid([0, 0, 0], [10, 10, 1], 0.5, payloads.SliceConfig(spacing_m=0.1, max_points=100))
    assert len(capped.points_m) <= 100 and min(capped.spacing_m) > 0.9
    with pytest.raises(InputError) as info:
        payloads.slice_grid([0, 0, 0], [1, 0, 1], 0.5, payloads.SliceConfig())
    assert info.value.field == "domain_max_m"
    with pytest.raises(InputError) as info:
        payloads.SliceConfig(spacing_m=float("nan"))
    assert info.value.field == "SliceConfig.spacing_m"


def test_field_slice_entity_draws_an_arrow_per_guided_point():
    tails = np.array([[0.5, 0.5, 1.0], [1.0, 0.5, 1.0], [1.5, 0.5, 1.0]])
    directions = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.6, 0.8]])
    entity = decoded(payloads.field_slice_entity(tails, directions, 0.2, T0_NS, "main"))
    assert entity.id == "field_slice" and entity.frame_id == "world"
    assert meta(entity) == {"field_id": "main", "z_m": "1.000", "points": "3", "unguided": "1"}
    first, second = entity.arrows
    assert xyz(first.pose.position) == [0.5, 0.5, 1.0]
    assert first.shaft_length + first.head_length == pytest.approx(0.2)
    q = xyzw(second.pose.orientation)
    np.testing.assert_allclose(Rotation.from_quat(q).apply([1.0, 0.0, 0.0]), [0.0, 0.6, 0.8], atol=1e-12)
    assert second.color.r > second.color.b        # climbing
    with pytest.raises(InputError) as info:
        payloads.field_slice_entity(tails, directions[:2], 0.2, T0_NS, "main")
    assert info.value.field == "directions"


def test_status_json_names_the_publishing_service():
    out = payloads.status_json(status("fault", "planner stalled"), "planner")
    assert out == {"timestamp": {"sec": T0_NS // 10**9, "nsec": T0_NS % 10**9}, "service": "planner",
                   "state": "fault", "fault": "planner stalled", "seq": 4, "counters": {"cycles": 12}}
    json.dumps(out)


# -------------------------------------------------------------------------------------------------- state

def test_live_view_latches_the_picture_and_streams_the_pose(scene):
    view = LiveView("cf1", "main", scene)
    (scene_out,) = view.scene_outputs(T0_NS)
    assert scene_out.latched and [e.id for e in decoded(scene_out.payload).entities] == ["obstacles", "workspace",
                                                                                          "goal"]
    outs = view.on_message("pose", None, pose(0), T0_NS)
    assert [(o.stream, o.latched) for o in outs] == [("vehicle", False), ("executed_path", True)]
    assert decoded(outs[0].payload) == decoded(viz.pose_in_frame(pose(0))) and outs[0].log_time_ns == T0_NS
    # the executed path is re-sent at most every executed_period_s (0.5 s)
    assert [o.stream for o in view.on_message("pose", None, pose(1), T0_NS + 10**8)] == ["vehicle"]
    later = view.on_message("pose", None, pose(60), T0_NS + 6 * 10**8)
    assert [o.stream for o in later] == ["vehicle", "executed_path"]
    assert points(decoded(later[1].payload).entities[0].lines[0])[:, 0] == pytest.approx([0.5, 0.51, 1.1])
    (accepted,) = view.on_message("accepted", None, plan(3), T0_NS)
    assert accepted.stream == "planned_path" and accepted.latched and accepted.key == "planned"
    assert LiveView("cf1", "main").scene_outputs(T0_NS) == []


def test_a_verdict_recolours_its_candidate_even_when_it_came_first():
    view = LiveView("cf1", "main")
    (pending,) = view.on_message("candidate", None, plan(5), T0_NS)
    assert meta(decoded(pending.payload).entities[0])["verdict"] == "pending"
    (judged,) = view.on_message("verdict", None, verdict(5, False), T0_NS + 1)
    assert meta(decoded(judged.payload).entities[0])["verdict"] == "rejected" and judged.key == "candidate"
    assert view.on_message("verdict", None, verdict(9, True), T0_NS + 2) == []     # overtakes its candidate
    (arrived,) = view.on_message("candidate", None, plan(9), T0_NS + 3)
    assert meta(decoded(arrived.payload).entities[0])["verdict"] == "accepted"


def test_status_outputs_and_problems():
    view = LiveView("cf1", "main")
    out, problem = view.on_message("status", "planner", status("fault", "stalled"), T0_NS)
    assert out.stream == "status" and out.key == "planner" and out.latched
    assert problem == Problem("planner", "error", "planner: fault: stalled")
    _out, cleared = view.on_message("status", "planner", status("ok"), T0_NS)
    assert cleared.level is None
    own = view.own_status("ok", {"malformed": 2}, T0_NS)
    assert own.key == "viz" and own.payload["counters"] == {"malformed": 2} and own.payload["service"] == "viz"
    with pytest.raises(InputError):
        view.on_message("field_query", None, status("ok"), T0_NS)


def test_the_slice_needs_a_pose_and_the_fields_extent_and_follows_the_goals_field():
    view = LiveView("cf1", "main", slice_config=payloads.SliceConfig(spacing_m=0.5))
    assert view.needs_field_info and view.slice_request() is None
    view.set_field_info(field_info())
    assert view.slice_request() is None                     # no pose yet
    view.on_message("pose", None, pose(0, z=0.7), T0_NS)
    request = view.slice_request()
    assert request.field_id == "main" and request.points_m.shape == (8 * 4, 3)
    np.testing.assert_allclose(request.points_m[:, 2], 0.7)
    assert request.arrow_length_m == pytest.approx(0.4)
    directions = np.tile([1.0, 0.0, 0.0], (len(request.points_m), 1))
    out = view.on_slice(request, directions, T0_NS)
    assert out.stream == "field_slice" and len(decoded(out.payload).entities[0].arrows) == 32
    goal = m.Goal(stamp_ns=T0_NS, seq=0, center_m=[3.0, 0.0, 1.0], radius_m=0.3, field_id="other")
    (goal_out,) = view.on_message("goal", None, goal, T0_NS)
    assert goal_out.stream == "goal" and goal_out.latched
    assert view.field_id == "other" and view.needs_field_info and view.slice_request() is None
    with pytest.raises(InputError) as info:
        view.set_field_info(field_info("main"))
    assert info.value.field == "info.field_id"
    # a goal whose field id cannot name a key is still drawn, but the slice stays on the current field
    hostile = m.Goal(stamp_ns=T0_NS, seq=1, center_m=[3.0, 0.0, 1.0], radius_m=0.3, field_id="**/x")
    (drawn,) = view.on_message("goal", None, hostile, T0_NS)
    assert meta(decoded(drawn.payload).entities[0]) == {"field_id": "**/x"}
    assert view.field_id == "other"
