"""The recorder's visualization channels: the hand-written Foxglove schemas (against facts of the upstream files),
a structural jsonschema check of every JSON message a recorded flight holds, and the geometry they draw."""
from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest

from hfmpc.common import messages as m
from hfmpc.common.errors import InputError
from hfmpc.common.mcap_log import channels, read_messages
from hfmpc.common.scene import load_scene
from hfmpc.common import foxglove_schemas as fx
from hfmpc.common import viz_scene as viz
from hfmpc.services.recorder.recorder import McapRecorder
from scene_texts import UNIT_SCENE as SCENE
from test_recorder import T0_NS, flight_schedule, plan, pose

ROUNDING_M = 5.01e-5     # JSON coordinates are rounded to 4 decimals

# ------------------------------------------------------------------------------------------- a schema checker
# `jsonschema` is not a dependency: this checks the subset of JSON Schema the Foxglove schemas use, and is
# stricter in one way — properties the schema does not name are errors (a misspelt field would be ignored by
# Foxglove, silently).

_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool}


def schema_errors(value: Any, schema: dict, where: str = "$") -> list[str]:
    errors = []
    if "oneOf" in schema:
        matches = sum(not schema_errors(value, option, where) for option in schema["oneOf"])
        if matches != 1:
            errors.append(f"{where}: {value!r} matches {matches} of the oneOf options")
    if "const" in schema and (value != schema["const"] or isinstance(value, bool)):
        errors.append(f"{where}: {value!r} != const {schema['const']!r}")
    kind = schema.get("type")
    if kind in ("number", "integer"):
        numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not numeric or (kind == "integer" and not isinstance(value, int)) or not math.isfinite(value):
            return errors + [f"{where}: {value!r} is not a finite {kind}"]
        if "minimum" in schema and value < schema["minimum"]:
            errors.append(f"{where}: {value} < minimum {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            errors.append(f"{where}: {value} > maximum {schema['maximum']}")
    elif kind is not None:
        if not isinstance(value, _TYPES[kind]):
            return errors + [f"{where}: {type(value).__name__} is not {kind}"]
        if kind == "object":
            properties = schema.get("properties", {})
            errors += [f"{where}: missing {name!r}" for name in schema.get("required", []) if name not in value]
            errors += [f"{where}: unknown property {name!r}" for name in value if name not in properties]
            for name, item in value.items():
                if name in properties:
                    errors += schema_errors(item, properties[name], f"{where}.{name}")
        elif kind == "array":
            for i, item in enumerate(value):
                errors += schema_errors(item, schema["items"], f"{where}[{i}]")
    return errors


def good_pose_in_frame() -> dict:
    return viz.pose_in_frame(pose(3, T0_NS))


def good_scene_update() -> dict:
    return viz.scene_update([viz.planned_path_entity(plan(1, T0_NS), viz.VizConfig())])


@pytest.mark.parametrize("schema, make, damage, fragment", [
    (fx.POSE_IN_FRAME_SCHEMA, good_pose_in_frame, lambda d: d.pop("frame_id"), "missing 'frame_id'"),
    (fx.POSE_IN_FRAME_SCHEMA, good_pose_in_frame, lambda d: d["pose"]["position"].update(x="1"), "not a finite"),
    (fx.POSE_IN_FRAME_SCHEMA, good_pose_in_frame, lambda d: d["pose"]["orientation"].update(w=True), "not a finite"),
    (fx.POSE_IN_FRAME_SCHEMA, good_pose_in_frame, lambda d: d["pose"]["position"].update(z=math.nan),
     "not a finite"),
    (fx.POSE_IN_FRAME_SCHEMA, good_pose_in_frame, lambda d: d["timestamp"].update(nsec=10 ** 9), "maximum"),
    (fx.POSE_IN_FRAME_SCHEMA, good_pose_in_frame, lambda d: d["timestamp"].update(sec=1.5), "integer"),
    (fx.POSE_IN_FRAME_SCHEMA, good_pose_in_frame, lambda d: d.update(frame="world"), "unknown property"),
    (fx.SCENE_UPDATE_SCHEMA, good_scene_update, lambda d: d["entities"][0]["lines"][0].update(type=3), "oneOf"),
    (fx.SCENE_UPDATE_SCHEMA, good_scene_update, lambda d: d["entities"][0].pop("models"), "missing 'models'"),
    (fx.SCENE_UPDATE_SCHEMA, good_scene_update, lambda d: d["entities"][0]["lines"][0]["points"][2].pop("y"),
     "missing 'y'"),
    (fx.SCENE_UPDATE_SCHEMA, good_scene_update, lambda d: d.update(entities={}), "not array"),
])
def test_the_checker_catches_what_foxglove_would_misread(schema, make, damage, fragment):
    good = make()
    assert schema_errors(good, schema) == []
    damage(good)
    errors = schema_errors(good, schema)
    assert errors and any(fragment in e for e in errors), errors


# ------------------------------------------------------------------------------------------- upstream facts

def test_schemas_have_the_upstream_shape():
    pif = fx.POSE_IN_FRAME_SCHEMA
    assert pif["title"] == "foxglove.PoseInFrame" and pif["required"] == ["timestamp", "frame_id", "pose"]
    assert pif["properties"]["pose"]["title"] == "foxglove.Pose"
    assert pif["properties"]["pose"]["properties"]["orientation"]["required"] == ["x", "y", "z", "w"]
    assert pif["properties"]["timestamp"]["properties"]["nsec"] == {"type": "integer", "minimum": 0,
                                                                    "maximum": 999_999_999}
    su = fx.SCENE_UPDATE_SCHEMA
    assert su["title"] == "foxglove.SceneUpdate" and su["required"] == ["deletions", "entities"]
    deletion = su["properties"]["deletions"]["items"]
    assert deletion["required"] == ["timestamp", "type", "id"]
    assert [(o["title"], o["const"]) for o in deletion["properties"]["type"]["oneOf"]] == [
        ("MATCHING_ID", 0), ("ALL", 1)]
    item = su["properties"]["entities"]["items"]
    assert item["title"] == "foxglove.SceneEntity"
    assert item["required"] == ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows",
                                "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"]
    primitives = {name: item["properties"][name]["items"] for name in item["required"][6:]}
    assert {name: p["title"] for name, p in primitives.items()} == {
        "arrows": "foxglove.ArrowPrimitive", "cubes": "foxglove.CubePrimitive", "spheres": "foxglove.SpherePrimitive",
        "cylinders": "foxglove.CylinderPrimitive", "lines": "foxglove.LinePrimitive",
        "triangles": "foxglove.TriangleListPrimitive", "texts": "foxglove.TextPrimitive",
        "models": "foxglove.ModelPrimitive"}
    assert primitives["lines"]["required"] == ["type", "pose", "thickness", "scale_invariant", "points", "color",
                                               "colors", "indices"]
    assert [(o["title"], o["const"]) for o in primitives["lines"]["properties"]["type"]["oneOf"]] == [
        ("LINE_STRIP", 0), ("LINE_LOOP", 1), ("LINE_LIST", 2)]
    assert primitives["cubes"]["required"] == ["pose", "size", "color"]
    assert primitives["cylinders"]["required"] == ["pose", "size", "bottom_scale", "top_scale", "color"]
    assert primitives["models"]["required"] == ["pose", "scale", "color", "override_color", "url", "media_type",
                                                "data"]
    assert primitives["lines"]["properties"]["points"]["items"]["title"] == "foxglove.Point3"
    assert json.loads(fx.schema_text(fx.SCENE_UPDATE)) == su
    with pytest.raises(InputError) as info:
        fx.schema_text("foxglove.Grid")
    assert info.value.field == "schema"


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


def test_every_json_message_of_a_flight_validates_against_its_schema(flight):
    schemas = {topic: json.loads(info.schema_data) for topic, info in channels(flight).items()
               if info.message_encoding == "json"}
    counts: dict[str, int] = {}
    for topic, _log_ns, value in read_messages(flight):
        if topic in schemas:
            assert schema_errors(value, schemas[topic]) == [], topic
            counts[topic] = counts.get(topic, 0) + 1
    assert counts == {"viz/scene": 1, "viz/cf1/vehicle": 200, "viz/cf1/executed_path": 4,
                      "viz/cf1/planned_path": 20, "viz/cf1/goal": 1}


def test_vehicle_pose_follows_the_raw_poses(flight):
    raw = [v for t, _l, v in read_messages(flight) if t == "hfmpc/cf1/mocap/pose"]
    drawn = [v for t, _l, v in read_messages(flight) if t == "viz/cf1/vehicle"]
    assert len(raw) == len(drawn) == 200
    for p, d in zip(raw, drawn):
        assert d["frame_id"] == "world"
        assert d["timestamp"]["sec"] * 10 ** 9 + d["timestamp"]["nsec"] == p.capture_ns
        assert [d["pose"]["position"][a] for a in "xyz"] == pytest.approx(p.position_m, abs=ROUNDING_M)
        assert [d["pose"]["orientation"][a] for a in "xyzw"] == list(p.orientation_xyzw)


def test_planned_path_is_the_exact_rollout_of_the_accepted_plan(flight):
    plans = [v for t, _l, v in read_messages(flight) if t == "hfmpc/cf1/validator/accepted"]
    drawn = [v for t, _l, v in read_messages(flight) if t == "viz/cf1/planned_path"]
    assert len(plans) == len(drawn) == 20
    for p, d in zip(plans, drawn):
        (ent,) = d["entities"]
        (line,) = ent["lines"]
        assert ent["id"] == "planned" and line["type"] == fx.LINE_STRIP
        points = np.array([[q[a] for a in "xyz"] for q in line["points"]])
        assert points.shape == (12 * 4 + 1, 3)
        assert points[0] == pytest.approx(p.x0[:3], abs=ROUNDING_M)
        # reference: integrate the constant-jerk stages by hand, 4 sub-steps per stage
        state, expected = p.x0.copy(), [p.x0[:3].copy()]
        for j in p.jerk_mps3:
            for _ in range(4):
                h = p.dt_s / 4
                pos, vel, acc = state[:3], state[3:6], state[6:]
                state = np.concatenate([pos + vel * h + acc * h ** 2 / 2 + j * h ** 3 / 6,
                                        vel + acc * h + j * h ** 2 / 2, acc + j * h])
                expected.append(state[:3].copy())
        assert points == pytest.approx(np.array(expected), abs=ROUNDING_M)


def test_executed_path_is_throttled_thinned_and_ends_at_the_latest_pose():
    config = viz.VizConfig(executed_period_s=0.5, executed_window_s=1.0, executed_spacing_s=0.1)
    path = viz.ExecutedPath(config)
    sent = []
    for k in range(300):                       # 3 s at 100 Hz
        log_ns = T0_NS + k * 10_000_000
        out = path.update(pose(k, log_ns), log_ns)
        if out is not None:
            sent.append((k, out))
    assert [k for k, _ in sent] == [0, 50, 100, 150, 200, 250]
    for k, ent in sent:
        points = np.array([[q[a] for a in "xyz"] for q in ent["lines"][0]["points"]])
        assert points[-1] == pytest.approx(pose(k, T0_NS).position_m, abs=ROUNDING_M)
        # thinned to one pose per 0.1 s (every 10th), the last second of them, plus the latest
        kept = [i for i in range(0, k + 1, 10) if k - i <= 100]
        expected = [pose(i, T0_NS).position_m for i in kept]
        if kept[-1] != k:
            expected.append(pose(k, T0_NS).position_m)
        assert points == pytest.approx(np.array(expected), abs=ROUNDING_M)


def test_scene_entities_draw_the_scene(tmp_path):
    scene_path = tmp_path / "scene.toml"
    scene_path.write_text(SCENE)
    scene = load_scene(scene_path)
    obstacles, workspace, goal = viz.scene_entities(scene, T0_NS)
    assert schema_errors(viz.scene_update([obstacles, workspace, goal]), fx.SCENE_UPDATE_SCHEMA) == []
    (edges,) = workspace["lines"]
    assert edges["type"] == fx.LINE_LIST
    pts = np.array([[q[a] for a in "xyz"] for q in edges["points"]]).reshape(12, 2, 3)
    lo, hi = scene.workspace_min, scene.workspace_max
    for a, b in pts:
        diff = b - a
        axis = int(np.argmax(np.abs(diff)))
        assert np.count_nonzero(diff) == 1 and diff[axis] == pytest.approx(hi[axis] - lo[axis])
        for p in (a, b):
            assert all(v == pytest.approx(lo[i]) or v == pytest.approx(hi[i]) for i, v in enumerate(p))
    assert len({tuple(p) for p in pts.reshape(-1, 3)}) == 8
    assert goal["spheres"][0]["size"]["x"] == pytest.approx(2 * scene.goal.radius)


def test_goal_message_draws_the_commanded_ball():
    g = m.Goal(stamp_ns=T0_NS + 7, seq=1, center_m=[1.0, 2.0, 0.5], radius_m=0.3, field_id="f")
    ent = viz.goal_entity(g)
    assert ent["timestamp"] == {"sec": (T0_NS + 7) // 10 ** 9, "nsec": (T0_NS + 7) % 10 ** 9}
    sphere = ent["spheres"][0]
    assert sphere["pose"]["position"] == {"x": 1.0, "y": 2.0, "z": 0.5} and sphere["size"]["z"] == 0.6
    assert ent["metadata"] == [{"key": "field_id", "value": "f"}]


@pytest.mark.parametrize("field, value", [("executed_period_s", 0), ("executed_window_s", math.inf),
                                          ("executed_spacing_s", True), ("planned_samples_per_stage", 0),
                                          ("decimals", 2.0)])
def test_viz_config_is_validated(field, value):
    with pytest.raises(InputError) as info:
        viz.VizConfig(**{field: value})
    assert info.value.field == f"VizConfig.{field}"
