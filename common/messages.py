"""Wire messages (docs/architecture.md): one frozen dataclass per message and the msgpack codec for all of them.

Wire form: a msgpack map with string keys — `schema` (= SCHEMA_VERSION), `type` (the class name), `stamp_ns`
(wall clock at creation, ns since the Unix epoch), `seq` (per-publisher counter), then the message's own fields.
Arrays travel as `[shape, bytes]`, the bytes little-endian float64, row-major (field codecs: `wire_codecs.py`).

Constructing a message validates it (shapes, finiteness, ranges, cross-field rules), so an invalid message can be
neither sent nor received. `decode` trusts nothing: whatever the bytes, it returns a valid message or raises
InputError naming the message type, the field and the value.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack
import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.wire_codecs import (Array, Bool, Float, Int, IntTuple, JsonObjectText, Map, Str, StrTuple, is_int,
                                      unit_rows, wire_field)

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 1 << 20      # no message comes near this; bigger payloads are refused before parsing
MAX_QUERY_POINTS = 4096          # bounds the work one direction query can ask of the field service
MAX_HORIZON_STAGES = 1000        # bounds a trajectory's jerk array
MAX_MAP_BOXES = 64               # boxes added while flying (MapUpdate)
LATEST_MAP = -1                  # FieldBuild.map_version: the newest map the field service holds

PLANNER_METHODS = ("hf", "dijkstra", "ipc")
X0_SOURCES = ("reference", "measured")      # where a candidate's initial state came from (docs/methods.md step 1)
SETPOINT_MODES = ("track", "brake", "hold", "land")    # a validated trajectory / its braking tail / at rest after it
#                                                         / the certified landing leg (docs/architecture.md, Landing)
SERVICE_STATES = ("starting", "ok", "degraded", "fault", "stopping")
FIELD_METHODS = ("harmonic", "dijkstra")


def wall_clock_ns() -> int:
    """The `stamp_ns` clock: wall time in ns since the Unix epoch (shared by processes on one host)."""
    return time.time_ns()


# ------------------------------------------------------------------------------------------------------------------
# Messages

@dataclass(frozen=True, eq=False)
class Message:
    """Fields every message carries (besides the wire-only `schema` and `type`)."""
    stamp_ns: int = wire_field(Int())     # wall clock at creation, ns since the Unix epoch
    seq: int = wire_field(Int())          # per-publisher sequence number

    def __post_init__(self) -> None:
        name = type(self).__name__
        for spec in dataclasses.fields(self):
            checked = spec.metadata["codec"].check(f"{name}.{spec.name}", getattr(self, spec.name))
            object.__setattr__(self, spec.name, checked)
        self._check_consistency(name)

    def _check_consistency(self, name: str) -> None:
        """Rules between fields; messages that have some override this."""

    @classmethod
    def _from_checked(cls: type[M], values: dict[str, Any]) -> M:
        """The message of field values each of which its codec has checked already (decoding): only the rules
        between fields are left, which is half the cost of constructing it anew."""
        msg = object.__new__(cls)
        for key, value in values.items():
            object.__setattr__(msg, key, value)
        msg._check_consistency(cls.__name__)
        return msg

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for spec in dataclasses.fields(self):
            mine, theirs = getattr(self, spec.name), getattr(other, spec.name)
            same = np.array_equal(mine, theirs) if isinstance(mine, np.ndarray) else mine == theirs
            if not same:
                return False
        return True


@dataclass(frozen=True, eq=False)
class Pose(Message):
    """Motion-capture measurement of the vehicle. A bridge without a velocity estimate differentiates positions."""
    capture_ns: int = wire_field(Int())                    # wall clock of the measurement (before any latency)
    position_m: np.ndarray = wire_field(Array((3,)))
    orientation_xyzw: np.ndarray = wire_field(Array((4,)))  # unit quaternion, world ← body
    velocity_mps: np.ndarray = wire_field(Array((3,)))

    def _check_consistency(self, name: str) -> None:
        unit_rows(f"{name}.orientation_xyzw", self.orientation_xyzw[None, :], allow_zero=False)


@dataclass(frozen=True, eq=False)
class Trajectory(Message):
    """A plan: constant-jerk stages of `dt_s` from state `x0` = [p (m), v (m/s), a (m/s²)] at time `t0_ns`.

    Time base: `epoch_ns` is the mission's time origin, shared by every plan of a mission; float seconds on that
    base (`t0_s`) keep sub-nanosecond resolution, which float seconds since 1970 would not.
    """
    plan_id: int = wire_field(Int())
    epoch_ns: int = wire_field(Int())
    t0_ns: int = wire_field(Int())
    dt_s: float = wire_field(Float(positive=True, hi=1.0))
    x0: np.ndarray = wire_field(Array((9,)))
    jerk_mps3: np.ndarray = wire_field(Array((None, 3), min_rows=1, max_rows=MAX_HORIZON_STAGES))
    committed_stages: int = wire_field(Int())
    method: str = wire_field(Str(choices=PLANNER_METHODS))
    solve_ms: float = wire_field(Float(lo=0.0))
    x0_source: str = wire_field(Str(choices=X0_SOURCES))
    map_version: int = wire_field(Int(), default=0)     # the map the plan was made on (MapUpdate; 0: the scene's)

    def _check_consistency(self, name: str) -> None:
        if self.t0_ns < self.epoch_ns:
            raise InputError(f"{name}.t0_ns", self.t0_ns, f"before epoch_ns={self.epoch_ns}")
        if self.committed_stages > len(self.jerk_mps3):
            raise InputError(f"{name}.committed_stages", self.committed_stages,
                             f"more than the {len(self.jerk_mps3)} stages of the plan")

    @property
    def t0_s(self) -> float:
        """Start time in seconds since `epoch_ns`."""
        return (self.t0_ns - self.epoch_ns) * 1e-9

    @property
    def stages(self) -> int:
        return len(self.jerk_mps3)


@dataclass(frozen=True, eq=False)
class Verdict(Message):
    """The validator's decision on one candidate. `worst` holds the worst value per check (finite values only)."""
    plan_id: int = wire_field(Int())
    accepted: bool = wire_field(Bool())
    failed: tuple[str, ...] = wire_field(StrTuple())
    worst: dict = wire_field(Map(Float()))
    check_ms: float = wire_field(Float(lo=0.0))

    def _check_consistency(self, name: str) -> None:
        if self.accepted == bool(self.failed):
            raise InputError(f"{name}.accepted", self.accepted, f"inconsistent with failed={list(self.failed)}")


@dataclass(frozen=True, eq=False)
class Setpoint(Message):
    """Full-state setpoint the streamer sends, sampled at reference time `t_ns` from plan `plan_id` (−1: none)."""
    t_ns: int = wire_field(Int())
    plan_id: int = wire_field(Int(lo=-1))
    mode: str = wire_field(Str(choices=SETPOINT_MODES))
    position_m: np.ndarray = wire_field(Array((3,)))
    velocity_mps: np.ndarray = wire_field(Array((3,)))
    acceleration_mps2: np.ndarray = wire_field(Array((3,)))
    yaw_rad: float = wire_field(Float())
    body_rate_radps: np.ndarray = wire_field(Array((3,)))


@dataclass(frozen=True, eq=False)
class Goal(Message):
    """Operator command: fly to the ball (center, radius), guided by the field served as `field_id`."""
    center_m: np.ndarray = wire_field(Array((3,)))
    radius_m: float = wire_field(Float(positive=True))
    field_id: str = wire_field(Str(max_len=64))


@dataclass(frozen=True, eq=False)
class Status(Message):
    """A service's health, 1 Hz and on change."""
    service: str = wire_field(Str(max_len=64))
    state: str = wire_field(Str(choices=SERVICE_STATES))
    counters: dict = wire_field(Map(Int()))
    fault: str = wire_field(Str(max_len=2000, allow_empty=True))    # "" when healthy


# How the planner's Status.fault begins while it says why the last goal sent was refused (its state stays as it is).
GOAL_REFUSED_FAULT = "goal refused: "


@dataclass(frozen=True, eq=False)
class DirectionQuery(Message):
    field_id: str = wire_field(Str(max_len=64))
    points_m: np.ndarray = wire_field(Array((None, 3), min_rows=1, max_rows=MAX_QUERY_POINTS))


@dataclass(frozen=True, eq=False)
class DirectionReply(Message):
    """Answer to the DirectionQuery numbered `query_seq`: unit directions (zero rows: no guidance) or an error."""
    field_id: str = wire_field(Str(max_len=64, allow_empty=True))    # "" only when the query was unreadable
    query_seq: int = wire_field(Int())
    directions: np.ndarray = wire_field(Array((None, 3), max_rows=MAX_QUERY_POINTS))
    error: str = wire_field(Str(max_len=2000, allow_empty=True))     # "" on success

    def _check_consistency(self, name: str) -> None:
        if self.error and len(self.directions):
            raise InputError(f"{name}.directions", self.directions.shape, "an error reply carries no directions")
        if not self.error and not self.field_id:
            raise InputError(f"{name}.field_id", self.field_id, "must not be empty in a successful reply")
        unit_rows(f"{name}.directions", self.directions, allow_zero=True)


@dataclass(frozen=True, eq=False)
class FieldInfo(Message):
    """What a served field covers; `meta_json` is the field file's full metadata as a JSON object."""
    field_id: str = wire_field(Str(max_len=64))
    method: str = wire_field(Str(choices=FIELD_METHODS))
    origin_m: np.ndarray = wire_field(Array((3,)))
    resolution_m: float = wire_field(Float(positive=True))
    shape: tuple[int, ...] = wire_field(IntTuple(3, lo=1))
    meta_json: str = wire_field(JsonObjectText())


@dataclass(frozen=True, eq=False)
class FieldBuild(Message):
    """Operator or planner → field service: build the field of the served field's kind and grid that leads to this
    goal, on the map of `map_version` (LATEST_MAP: the newest the field service holds)."""
    center_m: np.ndarray = wire_field(Array((3,)))
    radius_m: float = wire_field(Float(positive=True))
    map_version: int = wire_field(Int(lo=LATEST_MAP), default=LATEST_MAP)


@dataclass(frozen=True, eq=False)
class FieldBuilt(Message):
    """The answer to the FieldBuild numbered `request_seq`: the id now served for that goal, or why there is none."""
    request_seq: int = wire_field(Int())
    field_id: str = wire_field(Str(max_len=64, allow_empty=True))    # "" when refused
    error: str = wire_field(Str(max_len=2000, allow_empty=True))     # "" when built (or already served)
    build_ms: float = wire_field(Float(lo=0.0))

    def _check_consistency(self, name: str) -> None:
        if bool(self.error) == bool(self.field_id):
            raise InputError(f"{name}.field_id", self.field_id, "a reply names either the field or the error")


@dataclass(frozen=True, eq=False)
class MapUpdate(Message):
    """The obstacles added to the scene's while flying, as of `map_version` (+1 per update; 0: none, the scene's own).

    It carries the whole set (`names`, `min_m`, `max_m`: raw boxes, before inflation), so that a receiver that
    missed a version adopts the newest as it is; `added` and `removed` name what this version changed."""
    map_version: int = wire_field(Int())
    names: tuple[str, ...] = wire_field(StrTuple(max_items=MAX_MAP_BOXES))
    min_m: np.ndarray = wire_field(Array((None, 3), max_rows=MAX_MAP_BOXES))
    max_m: np.ndarray = wire_field(Array((None, 3), max_rows=MAX_MAP_BOXES))
    added: tuple[str, ...] = wire_field(StrTuple(max_items=MAX_MAP_BOXES))
    removed: tuple[str, ...] = wire_field(StrTuple(max_items=MAX_MAP_BOXES))

    def _check_consistency(self, name: str) -> None:
        if not len(self.names) == len(self.min_m) == len(self.max_m):
            raise InputError(f"{name}.names", len(self.names),
                             f"{len(self.min_m)} min_m and {len(self.max_m)} max_m rows for as many names")
        for kind, names in (("names", self.names), ("added", self.added), ("removed", self.removed)):
            if len(set(names)) != len(names):
                raise InputError(f"{name}.{kind}", list(names), "names a box twice")
        flat = np.flatnonzero(~(self.min_m < self.max_m).all(axis=1))
        if len(flat):
            raise InputError(f"{name}.max_m[{flat[0]}]", self.max_m[flat[0]].tolist(),
                             f"must exceed min_m {self.min_m[flat[0]].tolist()} on every axis")
        unknown = sorted(set(self.added) - set(self.names))
        if unknown:
            raise InputError(f"{name}.added", unknown[0], "is not one of the map's boxes")
        kept = sorted(set(self.removed) & set(self.names))
        if kept:
            raise InputError(f"{name}.removed", kept[0], "is still one of the map's boxes")
        if self.map_version == 0 and (self.names or self.removed):
            raise InputError(f"{name}.map_version", 0, "version 0 is the scene's own map: no boxes added")


MESSAGE_TYPES: tuple[type[Message], ...] = (
    Pose, Trajectory, Verdict, Setpoint, Goal, Status, DirectionQuery, DirectionReply, FieldInfo, FieldBuild,
    FieldBuilt, MapUpdate)
_ENVELOPE = ("schema", "type")

M = TypeVar("M", bound=Message)


# ------------------------------------------------------------------------------------------------------------------
# Codec

def encode(msg: Message) -> bytes:
    """msgpack bytes of a (constructed, hence valid) message."""
    if type(msg) not in MESSAGE_TYPES:
        raise InputError("msg", type(msg).__name__, f"not a message type ({', '.join(_names())})")
    wire: dict[str, Any] = {"schema": SCHEMA_VERSION, "type": type(msg).__name__}
    for spec in dataclasses.fields(msg):
        wire[spec.name] = spec.metadata["codec"].to_wire(getattr(msg, spec.name))
    return msgpack.packb(wire, use_bin_type=True)


def decode(payload: bytes, expected_type: type[M]) -> M:
    """The message of type `expected_type` in `payload`; InputError (never anything else) for any bad payload."""
    if expected_type not in MESSAGE_TYPES:
        raise InputError("expected_type", expected_type, f"not a message type ({', '.join(_names())})")
    name = expected_type.__name__
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise InputError(f"{name}.payload", type(payload).__name__, "expected bytes")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise InputError(f"{name}.payload", len(payload), f"larger than {MAX_PAYLOAD_BYTES} bytes")
    try:
        wire = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, msgpack.UnpackException) as exc:  # ExtraData, FormatError, StackError, bad UTF-8, ...
        raise InputError(f"{name}.payload", bytes(payload[:32]),
                         f"not well-formed msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(wire, dict):
        raise InputError(f"{name}.payload", type(wire).__name__, "expected a msgpack map")
    odd_key = next((key for key in wire if not isinstance(key, str)), None)
    if odd_key is not None:
        raise InputError(f"{name}.<key>", odd_key, "map keys must be strings")
    schema = wire.get("schema")
    if schema != SCHEMA_VERSION or not is_int(schema):
        raise InputError(f"{name}.schema", schema, f"expected schema {SCHEMA_VERSION}")
    if wire.get("type") != name:
        raise InputError(f"{name}.type", wire.get("type"), f"expected message type {name}")
    specs = dataclasses.fields(expected_type)
    wanted = {spec.name for spec in specs}
    missing = sorted(spec.name for spec in specs
                     if spec.name not in wire and spec.default is dataclasses.MISSING)
    if missing:
        raise InputError(f"{name}.{missing[0]}", None, f"required key missing (missing: {', '.join(missing)})")
    unknown = sorted(set(wire) - wanted - set(_ENVELOPE))
    if unknown:
        raise InputError(f"{name}.{unknown[0]}", wire[unknown[0]], f"unknown key (unknown: {', '.join(unknown)})")
    values = {spec.name: spec.metadata["codec"].from_wire(f"{name}.{spec.name}", wire[spec.name]) if spec.name in wire
              else spec.default for spec in specs}
    return expected_type._from_checked(values)


def _names() -> list[str]:
    return [t.__name__ for t in MESSAGE_TYPES]
