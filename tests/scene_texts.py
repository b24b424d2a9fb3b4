"""Small scene files shared by the unit and process tests (the shipped scenes are in scenes/), and `scene_text`, which
writes a scene (or a variant of one) as TOML, so that a test states what it changes instead of patching a string.

A scene is a dict in file order: scalars (schema, name) and tables (workspace, vehicle, grid, goal, image, episode)
by their TOML key; `obstacles`, `starts`, `passages` are the arrays of tables [[obstacle]], [[start]], [[passage]]
(a start may be given as its position alone).
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping

ARRAYS = {"obstacles": "obstacle", "starts": "start", "passages": "passage"}

# 4 × 2 × 2 m, h = 0.1: a block and a low box between the start side and the goal, one passage box.
UNIT_BLOCK = {"name": "block", "min": [1.5, -1.0, 0.0], "max": [2.0, 0.2, 2.0]}
UNIT_LOW_BOX = {"min": [2.5, 0.4, 0.0], "max": [2.8, 1.0, 1.2]}
UNIT = {
    "schema": 1,
    "name": "unit",
    "workspace": {"min": [0.0, -1.0, 0.0], "max": [4.0, 1.0, 2.0]},
    "vehicle": {"body_radius": 0.1, "safety_margin": 0.05},
    "grid": {"resolution": 0.1},
    "goal": {"center": [3.5, 0.0, 1.0], "radius": 0.3},
    "obstacles": [UNIT_BLOCK, UNIT_LOW_BOX],
    "starts": [[0.5, 0.0, 1.0], [0.5, 0.5, 0.5]],
    "passages": [{"name": "gap", "box_min": [1.5, 0.2, 0.0], "box_max": [2.0, 1.0, 2.0]}],
}

# 1.6 × 1.2 × 0.8 m, h = 0.1: a wall across x = 0.7..0.9 leaves a gap at y > 0.7, so the route bends through +y
TINY = {
    "schema": 1,
    "name": "tiny",
    "workspace": {"min": [0.0, 0.0, 0.0], "max": [1.6, 1.2, 0.8]},
    "vehicle": {"body_radius": 0.05, "safety_margin": 0.02},
    "grid": {"resolution": 0.1},
    "goal": {"center": [1.3, 0.3, 0.4], "radius": 0.2},
    "obstacles": [{"name": "wall", "min": [0.7, 0.0, 0.0], "max": [0.9, 0.7, 0.8]}],
    "starts": [[0.3, 0.3, 0.4]],
}


def toml_value(value) -> str:
    """One TOML value: numbers (nan and ±inf too), booleans, strings, and arrays of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    return "[" + ", ".join(toml_value(v) for v in value) + "]"


def _table_lines(table: Mapping) -> list[str]:
    return [f"{key} = {toml_value(value)}" for key, value in table.items()]


def _is_array_of_tables(value) -> bool:
    return isinstance(value, (list, tuple)) and len(value) > 0 and all(isinstance(v, Mapping) for v in value)


def _merged(base: Mapping, changes: Mapping) -> dict:
    """`base` with `changes`: None drops a key, a dict given for a table changes only the keys it names (None drops
    one of those), anything else replaces the value."""
    scene = dict(base)
    for key, value in changes.items():
        if value is None:
            scene.pop(key, None)
        elif isinstance(value, Mapping) and isinstance(scene.get(key), Mapping):
            table = {**scene[key], **value}
            scene[key] = {k: v for k, v in table.items() if v is not None}
        else:
            scene[key] = value
    return scene


def scene_text(base: Mapping = UNIT, **changes) -> str:
    """The TOML text of `base` changed by `changes` (see `_merged`): top-level scalars first, then each table, then
    each array of tables, each group in the order of the keys. A key given a dict where the scene has an array
    (obstacles={...}) becomes a single table, as a wrong file would have it."""
    scene = _merged(base, changes)
    for key, toml_key in ARRAYS.items():
        if key in scene and isinstance(scene[key], (list, tuple)):
            scene[key] = [{"position": s} if key == "starts" and not isinstance(s, Mapping) else s
                          for s in scene[key]]
    names = {key: ARRAYS.get(key, key) for key in scene}
    scalars = {names[k]: v for k, v in scene.items() if not isinstance(v, Mapping) and not _is_array_of_tables(v)
               and not (k in ARRAYS and len(v) == 0)}
    lines = _table_lines(scalars)
    for key, value in scene.items():
        if isinstance(value, Mapping):
            lines += [f"[{names[key]}]", *_table_lines(value)]
    for key, value in scene.items():
        if _is_array_of_tables(value):
            for table in value:
                lines += [f"[[{names[key]}]]", *_table_lines(table)]
    return "\n".join(lines) + "\n"


UNIT_SCENE = scene_text(UNIT)
TINY_SCENE = scene_text(TINY)
