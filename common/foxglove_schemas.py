"""The Foxglove JSON schemas the recorder's visualization channels use: `foxglove.PoseInFrame`, `foxglove.SceneUpdate`.

Written by hand (the `foxglove-sdk` package is not a dependency) after the generated jsonschema files of
foxglove/foxglove-sdk (`schemas/jsonschema/PoseInFrame.json`, `SceneUpdate.json`): the same titles, property names,
types, enumerations (`oneOf` of `const`) and `required` lists. Built from the shared pieces (time, Vector3, Pose,
Color, ...) the way the generator composes them, so each piece is written once. Left out: the optional
`message_id` / `lineage` properties recent versions added (nothing here sets them) and the per-field descriptions.
"""
from __future__ import annotations

import json
from typing import Any

from hfmpc.common.errors import InputError

POSE_IN_FRAME = "foxglove.PoseInFrame"
SCENE_UPDATE = "foxglove.SceneUpdate"
SCHEMA_ENCODING = "jsonschema"

LINE_STRIP, LINE_LOOP, LINE_LIST = 0, 1, 2
DELETE_MATCHING_ID, DELETE_ALL = 0, 1


def _object(title: str | None, properties: dict[str, Any], required: bool = True) -> dict[str, Any]:
    schema: dict[str, Any] = {"type": "object"}
    if title is not None:
        schema["title"] = title
    schema["properties"] = properties
    if required:
        schema["required"] = list(properties)
    return schema


def _number() -> dict[str, str]:
    return {"type": "number"}


def _array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


def _enum(title: str, names: tuple[str, ...]) -> dict[str, Any]:
    return {"title": title, "oneOf": [{"title": name, "const": value} for value, name in enumerate(names)]}


def _time() -> dict[str, Any]:
    # Generated as {"type": "object", "title": "time", ...} without a required list.
    return _object("time", {"sec": {"type": "integer", "minimum": 0},
                            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}, required=False)


def _duration() -> dict[str, Any]:
    return _object("duration", {"sec": {"type": "integer"},
                                "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}, required=False)


def _vector3() -> dict[str, Any]:
    return _object("foxglove.Vector3", {axis: _number() for axis in "xyz"})


def _point3() -> dict[str, Any]:
    return _object("foxglove.Point3", {axis: _number() for axis in "xyz"})


def _quaternion() -> dict[str, Any]:
    return _object("foxglove.Quaternion", {axis: _number() for axis in "xyzw"})


def _pose() -> dict[str, Any]:
    return _object("foxglove.Pose", {"position": _vector3(), "orientation": _quaternion()})


def _color() -> dict[str, Any]:
    return _object("foxglove.Color", {channel: _number() for channel in "rgba"})


def _indices() -> dict[str, Any]:
    return _array({"type": "integer", "minimum": 0})


def _arrow() -> dict[str, Any]:
    return _object("foxglove.ArrowPrimitive", {
        "pose": _pose(), "shaft_length": _number(), "shaft_diameter": _number(), "head_length": _number(),
        "head_diameter": _number(), "color": _color()})


def _cube() -> dict[str, Any]:
    return _object("foxglove.CubePrimitive", {"pose": _pose(), "size": _vector3(), "color": _color()})


def _sphere() -> dict[str, Any]:
    return _object("foxglove.SpherePrimitive", {"pose": _pose(), "size": _vector3(), "color": _color()})


def _cylinder() -> dict[str, Any]:
    return _object("foxglove.CylinderPrimitive", {
        "pose": _pose(), "size": _vector3(), "bottom_scale": _number(), "top_scale": _number(), "color": _color()})


def _line() -> dict[str, Any]:
    return _object("foxglove.LinePrimitive", {
        "type": _enum("foxglove.LineType", ("LINE_STRIP", "LINE_LOOP", "LINE_LIST")),
        "pose": _pose(), "thickness": _number(), "scale_invariant": {"type": "boolean"},
        "points": _array(_point3()), "color": _color(), "colors": _array(_color()), "indices": _indices()})


def _triangles() -> dict[str, Any]:
    return _object("foxglove.TriangleListPrimitive", {
        "pose": _pose(), "points": _array(_point3()), "color": _color(), "colors": _array(_color()),
        "indices": _indices()})


def _text() -> dict[str, Any]:
    return _object("foxglove.TextPrimitive", {
        "pose": _pose(), "billboard": {"type": "boolean"}, "font_size": _number(),
        "scale_invariant": {"type": "boolean"}, "color": _color(), "text": {"type": "string"}})


def _model() -> dict[str, Any]:
    return _object("foxglove.ModelPrimitive", {
        "pose": _pose(), "scale": _vector3(), "color": _color(), "override_color": {"type": "boolean"},
        "url": {"type": "string"}, "media_type": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"}})


def _scene_entity() -> dict[str, Any]:
    return _object("foxglove.SceneEntity", {
        "timestamp": _time(), "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _duration(),
        "frame_locked": {"type": "boolean"},
        "metadata": _array(_object("foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}})),
        "arrows": _array(_arrow()), "cubes": _array(_cube()), "spheres": _array(_sphere()),
        "cylinders": _array(_cylinder()), "lines": _array(_line()), "triangles": _array(_triangles()),
        "texts": _array(_text()), "models": _array(_model())})


def _entity_deletion() -> dict[str, Any]:
    return _object("foxglove.SceneEntityDeletion", {
        "timestamp": _time(), "type": _enum("foxglove.SceneEntityDeletionType", ("MATCHING_ID", "ALL")),
        "id": {"type": "string"}})


def _root(title: str, description: str, body: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": description, "$comment": "Written after foxglove/foxglove-sdk",
            "type": body["type"], "properties": body["properties"], "required": body["required"]}


POSE_IN_FRAME_SCHEMA: dict[str, Any] = _root(
    POSE_IN_FRAME, "A timestamped pose for an object or reference frame in 3D space",
    _object(None, {"timestamp": _time(), "frame_id": {"type": "string"}, "pose": _pose()}))

SCENE_UPDATE_SCHEMA: dict[str, Any] = _root(
    SCENE_UPDATE, "An update to the entities displayed in a 3D scene",
    _object(None, {"deletions": _array(_entity_deletion()), "entities": _array(_scene_entity())}))

SCHEMAS: dict[str, dict[str, Any]] = {POSE_IN_FRAME: POSE_IN_FRAME_SCHEMA, SCENE_UPDATE: SCENE_UPDATE_SCHEMA}


def schema_text(name: str) -> bytes:
    """The jsonschema text registered for the schema `name` in the MCAP file."""
    if name not in SCHEMAS:
        raise InputError("schema", name, f"not a Foxglove schema written here ({', '.join(SCHEMAS)})")
    return json.dumps(SCHEMAS[name], separators=(",", ":")).encode()    # compact: it sits in the first chunk
