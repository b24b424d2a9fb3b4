"""The one table of Zenoh key expressions (docs/architecture.md): template, payload type, nominal rate, recorded or not.

Templates use `{vehicle}`, `{service}` and `{field}` placeholders. Ids are validated before rendering so that no
id can widen a key into a wildcard or split it into more chunks.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from hfmpc.common.errors import InputError
from hfmpc.common.messages import (DirectionQuery, DirectionReply, FieldBuild, FieldBuilt, FieldInfo, Goal, MapUpdate,
                                   Message, Pose, Setpoint, Status, Trajectory, Verdict)

DEFAULT_VEHICLE = "cf1"
RECORD_ALL = "hfmpc/**"         # what the recorder subscribes to
# Every process of docs/architecture.md, plus `mocap` (a real motion-capture bridge) and `operator` (who sends goals).
SERVICES = ("field", "planner", "validator", "crazyflie", "mocap_sim", "mocap", "recorder", "viz", "operator")
# `/` would split a chunk, `*` `$` widen it, `#` `?` are forbidden by Zenoh; whitespace and control characters
# are refused too (they make keys unreadable in logs and shells).
_BAD_ID_CHARS = re.compile(r"[/*$#?\s\x00-\x1f\x7f]")
_PLACEHOLDER = re.compile(r"\{(\w+)\}")


@dataclass(frozen=True)
class Topic:
    name: str
    key_template: str
    kind: str                           # "publish" | "query" | "liveliness"
    message: type[Message] | None       # payload published, or the query's payload (None: payload ignored)
    reply: type[Message] | None         # queryables: the reply payload
    rate_hz: float | None               # nominal rate; None: on event / on demand
    logged: bool                        # written to the MCAP log by the recorder

    @property
    def placeholders(self) -> tuple[str, ...]:
        return tuple(_PLACEHOLDER.findall(self.key_template))


TOPICS: dict[str, Topic] = {t.name: t for t in (
    Topic("pose", "hfmpc/{vehicle}/mocap/pose", "publish", Pose, None, 120.0, True),
    Topic("candidate", "hfmpc/{vehicle}/planner/candidate", "publish", Trajectory, None, 10.0, True),
    Topic("verdict", "hfmpc/{vehicle}/validator/verdict", "publish", Verdict, None, 10.0, True),
    Topic("accepted", "hfmpc/{vehicle}/validator/accepted", "publish", Trajectory, None, 10.0, True),
    Topic("setpoint", "hfmpc/{vehicle}/crazyflie/setpoint", "publish", Setpoint, None, 100.0, True),
    Topic("goal", "hfmpc/{vehicle}/mission/goal", "publish", Goal, None, None, True),
    Topic("status", "hfmpc/{vehicle}/{service}/status", "publish", Status, None, 1.0, True),
    # Queries are request/reply, not samples: a `hfmpc/**` subscriber never sees them.
    Topic("field_query", "hfmpc/field/{field}/query", "query", DirectionQuery, DirectionReply, 10.0, False),
    Topic("field_info", "hfmpc/field/{field}/info", "query", None, FieldInfo, None, False),
    # A field for a new goal, of the kind and grid of the served field {field} (`hfmpc goal`).
    Topic("field_build", "hfmpc/field/{field}/build", "query", FieldBuild, FieldBuilt, None, False),
    # Obstacles added while flying (`hfmpc map`), and the newest map version the field service holds.
    Topic("map_update", "hfmpc/map/update", "publish", MapUpdate, None, None, True),
    Topic("map_current", "hfmpc/map/current", "query", None, MapUpdate, None, False),
    Topic("alive", "hfmpc/{vehicle}/{service}/alive", "liveliness", None, None, None, False),
)}


def validate_id(kind: str, value: object) -> str:
    """`value` as an id usable in one key chunk; InputError naming `kind` otherwise."""
    if not isinstance(value, str) or not value:
        raise InputError(kind, value, "must be a non-empty string")
    bad = _BAD_ID_CHARS.search(value)
    if bad:
        raise InputError(kind, value, f"must not contain {bad.group()!r} (no '/', '*', '$', '#', '?', whitespace)")
    return value


def validate_vehicle(value: object) -> str:
    vehicle = validate_id("vehicle", value)
    if vehicle in ("field", "map"):
        raise InputError("vehicle", value, f"reserved: `hfmpc/{vehicle}/...` holds keys of the whole fleet")
    return vehicle


def validate_service(value: object) -> str:
    service = validate_id("service", value)
    if service not in SERVICES:
        raise InputError("service", value, f"unknown service (known: {', '.join(SERVICES)})")
    return service


def render(name: str, *, vehicle: str | None = None, service: str | None = None, field: str | None = None) -> str:
    """The concrete key of topic `name`; exactly the ids its template uses must be given."""
    topic = TOPICS.get(name)
    if topic is None:
        raise InputError("topic", name, f"unknown topic (known: {', '.join(TOPICS)})")
    given = {k: v for k, v in (("vehicle", vehicle), ("service", service), ("field", field)) if v is not None}
    needed = set(topic.placeholders)
    if set(given) != needed:
        raise InputError("topic", name, f"needs ids {sorted(needed)}, got {sorted(given)}")
    validators = {"vehicle": validate_vehicle, "service": validate_service, "field": lambda v: validate_id("field", v)}
    checked = {k: validators[k](v) for k, v in given.items()}
    return topic.key_template.format(**checked)


def status_key(vehicle: str, service: str) -> str:
    return render("status", vehicle=vehicle, service=service)


def alive_key(vehicle: str, service: str) -> str:
    return render("alive", vehicle=vehicle, service=service)


def field_query_key(field_id: str) -> str:
    return render("field_query", field=field_id)


def field_info_key(field_id: str) -> str:
    return render("field_info", field=field_id)


def field_build_key(field_id: str) -> str:
    return render("field_build", field=field_id)


MAP_UPDATE_KEY = render("map_update")
MAP_CURRENT_KEY = render("map_current")


def parse(key: str) -> tuple[Topic, dict[str, str]]:
    """Which topic a concrete key belongs to, and its ids; InputError for a key outside the table.

    Fixed chunks win over placeholders, so `hfmpc/cf1/mocap/pose` is the pose topic, not a service's key.
    """
    chunks = key.split("/") if isinstance(key, str) else []
    for topic in sorted(TOPICS.values(), key=lambda t: t.key_template.count("{")):
        pattern = topic.key_template.split("/")
        if len(pattern) != len(chunks):
            continue
        ids: dict[str, str] = {}
        for want, got in zip(pattern, chunks):
            placeholder = _PLACEHOLDER.fullmatch(want)
            if placeholder:
                ids[placeholder.group(1)] = got
            elif want != got:
                break
        else:
            try:
                render(topic.name, **ids)
            except InputError:
                continue
            return topic, ids
    raise InputError("key", key, "not a key of the topic table")
