"""Timed goal and map changes for an in-process episode (`hfmpc sim SCENE --events EVENTS.toml`, docs/reference.md).

    schema = 1
    field_delay_s = 1.0             # optional: how long after an event its field is in use (the build, online)

    [[event]]
    t_s = 2.0
    goal = [1.4, -1.2, 1.2]         # a new goal; `radius` optional (default 0.3 m)

    [[event]]
    t_s = 3.0
    add_box = "wall"                # a box appears (raw extent, as the scene's)
    min = [0.0, -1.0, 0.0]
    max = [0.2, 1.0, 2.0]

    [[event]]
    t_s = 6.0
    remove_box = "wall"

Each event is exactly one of `goal`, `add_box`, `remove_box`, at t_s ≥ 0 seconds of episode time; events are taken
in time order (the file's order among equal times). Every problem is an InputError naming `event[i].<key>`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.toml_files import read_toml

SCHEMA = 1
DEFAULT_FIELD_DELAY_S = 1.0
DEFAULT_GOAL_RADIUS_M = 0.3
_KINDS = ("goal", "add_box", "remove_box")
_KEYS = {"goal": ("t_s", "goal", "radius"), "add_box": ("t_s", "add_box", "min", "max"),
         "remove_box": ("t_s", "remove_box")}


@dataclass(frozen=True, eq=False)
class Event:
    t_s: float
    kind: str                           # "goal" | "add_box" | "remove_box"
    name: str = ""                      # the box's (add_box, remove_box)
    center_m: np.ndarray | None = None  # goal
    radius_m: float = DEFAULT_GOAL_RADIUS_M
    box_min_m: np.ndarray | None = None
    box_max_m: np.ndarray | None = None

    def describe(self) -> dict:
        out: dict = {"t_s": self.t_s, "kind": self.kind}
        if self.kind == "goal":
            out.update(center_m=self.center_m.tolist(), radius_m=self.radius_m)
        else:
            out["name"] = self.name
        if self.kind == "add_box":
            out.update(min_m=self.box_min_m.tolist(), max_m=self.box_max_m.tolist())
        return out


@dataclass(frozen=True)
class Events:
    events: tuple[Event, ...]
    field_delay_s: float = DEFAULT_FIELD_DELAY_S


def load_events(path: str | Path) -> Events:
    source = Path(path)
    doc = read_toml(source, "--events")
    unknown = sorted(set(doc) - {"schema", "field_delay_s", "event"})
    if unknown:
        raise InputError(unknown[0], doc[unknown[0]], "unknown key (known: schema, field_delay_s, event)")
    if type(doc.get("schema")) is not int or doc["schema"] != SCHEMA:
        raise InputError("schema", doc.get("schema"), f"must be the integer {SCHEMA}")
    delay = _number(doc.get("field_delay_s", DEFAULT_FIELD_DELAY_S), "field_delay_s", minimum=0.0)
    entries = doc.get("event", [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise InputError("event", entries, "must be an array of tables ([[event]])")
    events = [_event(entry, f"event[{i}]") for i, entry in enumerate(entries)]
    return Events(tuple(sorted(events, key=lambda e: e.t_s)), delay)


def _event(entry: dict, where: str) -> Event:
    kinds = [k for k in _KINDS if k in entry]
    if len(kinds) != 1:
        raise InputError(where, sorted(entry), f"must hold exactly one of {', '.join(_KINDS)}")
    kind = kinds[0]
    unknown = sorted(set(entry) - set(_KEYS[kind]))
    if unknown:
        raise InputError(f"{where}.{unknown[0]}", entry[unknown[0]],
                         f"unknown key for a {kind} event (known: {', '.join(_KEYS[kind])})")
    if "t_s" not in entry:
        raise InputError(f"{where}.t_s", None, "required")
    t_s = _number(entry["t_s"], f"{where}.t_s", minimum=0.0)
    if kind == "goal":
        return Event(t_s, kind, center_m=_point(entry["goal"], f"{where}.goal"),
                     radius_m=_number(entry.get("radius", DEFAULT_GOAL_RADIUS_M), f"{where}.radius", positive=True))
    name = entry[kind]
    if not isinstance(name, str) or not name:
        raise InputError(f"{where}.{kind}", name, "must be a box name (a non-empty string)")
    if kind == "remove_box":
        return Event(t_s, kind, name=name)
    for key in ("min", "max"):
        if key not in entry:
            raise InputError(f"{where}.{key}", None, "required for add_box")
    lo, hi = _point(entry["min"], f"{where}.min"), _point(entry["max"], f"{where}.max")
    if not (lo < hi).all():
        raise InputError(f"{where}.max", hi.tolist(), f"must exceed min {lo.tolist()} on every axis")
    return Event(t_s, kind, name=name, box_min_m=lo, box_max_m=hi)


def _number(value: object, where: str, *, minimum: float | None = None, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(where, value, "must be a finite number")
    try:
        finite = math.isfinite(value)
    except OverflowError:       # an integer beyond float64
        finite = False
    if not finite:
        raise InputError(where, value, "must be a finite number")
    if positive and value <= 0:
        raise InputError(where, value, "must be > 0")
    if minimum is not None and value < minimum:
        raise InputError(where, value, f"must be >= {minimum}")
    return float(value)


def _point(value: object, where: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 3:
        raise InputError(where, value, "must be three numbers [x, y, z]")
    return np.array([_number(v, f"{where}[{i}]") for i, v in enumerate(value)])
