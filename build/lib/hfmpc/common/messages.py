"""Wire messages (docs/architecture.md): one frozen dataclass per message and the msgpack codec for all of them.

Wire form: a msgpack map with string keys — `schema` (= SCHEMA_VERSION), `type` (the class name), `stamp_ns`
(wall clock at creation, ns since the Unix epoch), `seq` (per-publisher counter), then the message's own fields.
Arrays travel as `[shape, bytes]`, the bytes little-endian float64, row-major.

Constructing a message validates it (shapes, finiteness, ranges, cross-field rules), so an invalid message can be
neither sent nor received. `decode` trusts nothing: whatever the bytes, it returns a valid message or raises
InputError naming the message type, the field and the value.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, TypeVar

import msgpack
import numpy as np

from hfmpc.common.errors import InputError

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 1 << 20      # no message comes near this; bigger payloads are refused before parsing
MAX_QUERY_POINTS = 4096          # bounds the work one direction query can ask of the field service
MAX_HORIZON_STAGES = 1000        # bounds a trajectory's jerk array
_INT64_MAX = 2 ** 63 - 1
_UNIT_TOLERANCE = 1e-6           # |‖q‖ − 1| allowed for unit quaternions and unit directions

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
# Field codecs: each checks a Python value (construction) and converts to/from its wire form.

class _Codec(ABC):
    @abstractmethod
    def check(self, where: str, value: Any) -> Any:
        """Validated, normalised value; raises InputError naming `where`."""

    def to_wire(self, value: Any) -> Any:
        return value

    def from_wire(self, where: str, raw: Any) -> Any:
        return self.check(where, raw)


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_real(value: Any) -> bool:
    return _is_int(value) or (isinstance(value, (float, np.floating)))


@dataclass(frozen=True)
class _Int(_Codec):
    lo: int = 0
    hi: int = _INT64_MAX

    def check(self, where: str, value: Any) -> int:
        if not _is_int(value):
            raise InputError(where, value, "expected an integer")
        number = int(value)
        if not self.lo <= number <= self.hi:
            raise InputError(where, value, f"must lie in [{self.lo}, {self.hi}]")
        return number


@dataclass(frozen=True)
class _Float(_Codec):
    lo: float = -math.inf
    hi: float = math.inf
    positive: bool = False      # strictly greater than zero

    def check(self, where: str, value: Any) -> float:
        if not _is_real(value):
            raise InputError(where, value, "expected a number")
        try:
            number = float(value)
        except OverflowError:
            raise InputError(where, value, "too large for float64") from None
        if not math.isfinite(number):
            raise InputError(where, value, "must be finite")
        if self.positive and not number > 0.0:
            raise InputError(where, value, "must be > 0")
        if not self.lo <= number <= self.hi:
            raise InputError(where, value, f"must lie in [{self.lo}, {self.hi}]")
        return number


@dataclass(frozen=True)
class _Bool(_Codec):
    def check(self, where: str, value: Any) -> bool:
        if not isinstance(value, (bool, np.bool_)):
            raise InputError(where, value, "expected a boolean")
        return bool(value)


@dataclass(frozen=True)
class _Str(_Codec):
    max_len: int = 256
    choices: tuple[str, ...] = ()
    allow_empty: bool = False

    def check(self, where: str, value: Any) -> str:
        if not isinstance(value, str):
            raise InputError(where, value, "expected a string")
        if not value and not self.allow_empty:
            raise InputError(where, value, "must not be empty")
        if len(value) > self.max_len:
            raise InputError(where, value, f"longer than {self.max_len} characters")
        if self.choices and value not in self.choices:
            raise InputError(where, value, f"must be one of {', '.join(self.choices)}")
        return value


@dataclass(frozen=True)
class _JsonObjectText(_Codec):
    """A string holding a JSON object (free-form metadata)."""
    max_len: int = 65536

    def check(self, where: str, value: Any) -> str:
        text = _Str(max_len=self.max_len).check(where, value)
        try:
            parsed = json.loads(text)
        except ValueError as exc:
            raise InputError(where, value, f"not valid JSON ({exc})") from None
        if not isinstance(parsed, dict):
            raise InputError(where, value, "must be a JSON object")
        return text


@dataclass(frozen=True)
class _StrTuple(_Codec):
    max_items: int = 64

    def check(self, where: str, value: Any) -> tuple[str, ...]:
        if not isinstance(value, (list, tuple)):
            raise InputError(where, value, "expected a list of strings")
        if len(value) > self.max_items:
            raise InputError(where, value, f"more than {self.max_items} items")
        return tuple(_Str(max_len=64).check(f"{where}[{i}]", item) for i, item in enumerate(value))

    def to_wire(self, value: tuple[str, ...]) -> list[str]:
        return list(value)


@dataclass(frozen=True)
class _IntTuple(_Codec):
    length: int
    lo: int = 0

    def check(self, where: str, value: Any) -> tuple[int, ...]:
        if not isinstance(value, (list, tuple)) or len(value) != self.length:
            raise InputError(where, value, f"expected a list of {self.length} integers")
        return tuple(_Int(lo=self.lo).check(f"{where}[{i}]", item) for i, item in enumerate(value))

    def to_wire(self, value: tuple[int, ...]) -> list[int]:
        return list(value)


@dataclass(frozen=True)
class _Map(_Codec):
    """str → value map with a codec for the values (counters, worst values)."""
    value_codec: _Codec
    max_items: int = 256

    def check(self, where: str, value: Any) -> dict:
        if not isinstance(value, dict):
            raise InputError(where, value, "expected a map")
        if len(value) > self.max_items:
            raise InputError(where, value, f"more than {self.max_items} entries")
        out = {}
        for key, item in value.items():
            name = _Str(max_len=64).check(f"{where}.<key>", key)
            out[name] = self.value_codec.check(f"{where}[{name!r}]", item)
        return out


@dataclass(frozen=True)
class _Array(_Codec):
    """float64 array of a fixed shape; None marks the free leading dimension (rows), bounded by [min_rows, max_rows]."""
    shape: tuple[int | None, ...]
    min_rows: int = 0
    max_rows: int = 0

    def _check_shape(self, where: str, shape: tuple[int, ...], value: Any) -> None:
        if len(shape) != len(self.shape) or any(want is not None and got != want
                                                 for got, want in zip(shape, self.shape)):
            raise InputError(where, value, f"shape {list(shape)} != expected {_shape_text(self.shape)}")
        if self.shape[0] is None and not self.min_rows <= shape[0] <= self.max_rows:
            raise InputError(where, value, f"{shape[0]} rows, must lie in [{self.min_rows}, {self.max_rows}]")

    def check(self, where: str, value: Any) -> np.ndarray:
        try:
            raw = np.asarray(value)
        except (TypeError, ValueError) as exc:
            raise InputError(where, value, f"not an array ({exc})") from None
        if raw.dtype.kind not in "iuf":     # no strings, booleans, complex or objects posing as numbers
            raise InputError(where, value, f"not a real-valued numeric array (dtype {raw.dtype})")
        array = np.array(raw, dtype=np.float64)
        self._check_shape(where, array.shape, value)
        if not np.isfinite(array).all():
            raise InputError(where, value, "must be finite")
        array.setflags(write=False)
        return array

    def to_wire(self, value: np.ndarray) -> list:
        return [list(value.shape), value.astype("<f8", copy=False).tobytes()]

    def from_wire(self, where: str, raw: Any) -> np.ndarray:
        if not (isinstance(raw, (list, tuple)) and len(raw) == 2):
            raise InputError(where, raw, "expected [shape, bytes]")
        shape, data = raw
        if not (isinstance(shape, (list, tuple)) and all(_is_int(n) and n >= 0 for n in shape)):
            raise InputError(where, shape, "shape must be a list of non-negative integers")
        self._check_shape(where, tuple(shape), shape)
        if not isinstance(data, bytes):
            raise InputError(where, type(data).__name__, "array data must be msgpack bin (bytes)")
        count = math.prod(shape)
        if len(data) != 8 * count:
            raise InputError(where, len(data), f"{len(data)} bytes for {count} float64 values (need {8 * count})")
        # float64 from bytes, read-only already: only finiteness is left to check
        array = np.frombuffer(data, dtype=np.dtype("<f8")).astype(np.float64, copy=False).reshape(shape)
        if not np.isfinite(array).all():
            raise InputError(where, array, "must be finite")
        if array.flags.writeable:       # a byte-swapped copy (big-endian hosts)
            array.setflags(write=False)
        return array


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "[" + ", ".join("K" if n is None else str(n) for n in shape) + "]"


def _field(codec: _Codec) -> Any:
    return field(metadata={"codec": codec})


def _unit_rows(where: str, rows: np.ndarray, allow_zero: bool) -> None:
    norms = np.linalg.norm(rows, axis=-1)
    ok = np.abs(norms - 1.0) <= _UNIT_TOLERANCE
    if allow_zero:
        ok |= norms == 0.0
    if not ok.all():
        bad = int(np.argmin(ok))
        raise InputError(f"{where}[{bad}]", rows[bad].tolist(),
                         "must be a unit vector" + (" or zero" if allow_zero else ""))


# ------------------------------------------------------------------------------------------------------------------
# Messages

@dataclass(frozen=True, eq=False)
class Message:
    """Fields every message carries (besides the wire-only `schema` and `type`)."""
    stamp_ns: int = _field(_Int())     # wall clock at creation, ns since the Unix epoch
    seq: int = _field(_Int())          # per-publisher sequence number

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
    capture_ns: int = _field(_Int())                    # wall clock of the measurement (before any latency)
    position_m: np.ndarray = _field(_Array((3,)))
    orientation_xyzw: np.ndarray = _field(_Array((4,)))  # unit quaternion, world ← body
    velocity_mps: np.ndarray = _field(_Array((3,)))

    def _check_consistency(self, name: str) -> None:
        _unit_rows(f"{name}.orientation_xyzw", self.orientation_xyzw[None, :], allow_zero=False)


@dataclass(frozen=True, eq=False)
class Trajectory(Message):
    """A plan: constant-jerk stages of `dt_s` from state `x0` = [p (m), v (m/s), a (m/s²)] at time `t0_ns`.

    Time base: `epoch_ns` is the mission's time origin, shared by every plan of a mission; float seconds on that
    base (`t0_s`) keep sub-nanosecond resolution, which float seconds since 1970 would not.
    """
    plan_id: int = _field(_Int())
    epoch_ns: int = _field(_Int())
    t0_ns: int = _field(_Int())
    dt_s: float = _field(_Float(positive=True, hi=1.0))
    x0: np.ndarray = _field(_Array((9,)))
    jerk_mps3: np.ndarray = _field(_Array((None, 3), min_rows=1, max_rows=MAX_HORIZON_STAGES))
    committed_stages: int = _field(_Int())
    method: str = _field(_Str(choices=PLANNER_METHODS))
    solve_ms: float = _field(_Float(lo=0.0))
    x0_source: str = _field(_Str(choices=X0_SOURCES))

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
    plan_id: int = _field(_Int())
    accepted: bool = _field(_Bool())
    failed: tuple[str, ...] = _field(_StrTuple())
    worst: dict = _field(_Map(_Float()))
    check_ms: float = _field(_Float(lo=0.0))

    def _check_consistency(self, name: str) -> None:
        if self.accepted == bool(self.failed):
            raise InputError(f"{name}.accepted", self.accepted, f"inconsistent with failed={list(self.failed)}")


@dataclass(frozen=True, eq=False)
class Setpoint(Message):
    """Full-state setpoint the streamer sends, sampled at reference time `t_ns` from plan `plan_id` (−1: none)."""
    t_ns: int = _field(_Int())
    plan_id: int = _field(_Int(lo=-1))
    mode: str = _field(_Str(choices=SETPOINT_MODES))
    position_m: np.ndarray = _field(_Array((3,)))
    velocity_mps: np.ndarray = _field(_Array((3,)))
    acceleration_mps2: np.ndarray = _field(_Array((3,)))
    yaw_rad: float = _field(_Float())
    body_rate_radps: np.ndarray = _field(_Array((3,)))


@dataclass(frozen=True, eq=False)
class Goal(Message):
    """Operator command: fly to the ball (center, radius), guided by the field served as `field_id`."""
    center_m: np.ndarray = _field(_Array((3,)))
    radius_m: float = _field(_Float(positive=True))
    field_id: str = _field(_Str(max_len=64))


@dataclass(frozen=True, eq=False)
class Status(Message):
    """A service's health, 1 Hz and on change."""
    service: str = _field(_Str(max_len=64))
    state: str = _field(_Str(choices=SERVICE_STATES))
    counters: dict = _field(_Map(_Int()))
    fault: str = _field(_Str(max_len=2000, allow_empty=True))    # "" when healthy


@dataclass(frozen=True, eq=False)
class DirectionQuery(Message):
    field_id: str = _field(_Str(max_len=64))
    points_m: np.ndarray = _field(_Array((None, 3), min_rows=1, max_rows=MAX_QUERY_POINTS))


@dataclass(frozen=True, eq=False)
class DirectionReply(Message):
    """Answer to the DirectionQuery numbered `query_seq`: unit directions (zero rows: no guidance) or an error."""
    field_id: str = _field(_Str(max_len=64, allow_empty=True))    # "" only when the query was unreadable
    query_seq: int = _field(_Int())
    directions: np.ndarray = _field(_Array((None, 3), max_rows=MAX_QUERY_POINTS))
    error: str = _field(_Str(max_len=2000, allow_empty=True))     # "" on success

    def _check_consistency(self, name: str) -> None:
        if self.error and len(self.directions):
            raise InputError(f"{name}.directions", self.directions.shape, "an error reply carries no directions")
        if not self.error and not self.field_id:
            raise InputError(f"{name}.field_id", self.field_id, "must not be empty in a successful reply")
        _unit_rows(f"{name}.directions", self.directions, allow_zero=True)


@dataclass(frozen=True, eq=False)
class FieldInfo(Message):
    """What a served field covers; `meta_json` is the field file's full metadata as a JSON object."""
    field_id: str = _field(_Str(max_len=64))
    method: str = _field(_Str(choices=FIELD_METHODS))
    origin_m: np.ndarray = _field(_Array((3,)))
    resolution_m: float = _field(_Float(positive=True))
    shape: tuple[int, ...] = _field(_IntTuple(3, lo=1))
    meta_json: str = _field(_JsonObjectText())


MESSAGE_TYPES: tuple[type[Message], ...] = (
    Pose, Trajectory, Verdict, Setpoint, Goal, Status, DirectionQuery, DirectionReply, FieldInfo)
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
    if schema != SCHEMA_VERSION or not _is_int(schema):
        raise InputError(f"{name}.schema", schema, f"expected schema {SCHEMA_VERSION}")
    if wire.get("type") != name:
        raise InputError(f"{name}.type", wire.get("type"), f"expected message type {name}")
    specs = dataclasses.fields(expected_type)
    wanted = {spec.name for spec in specs}
    missing = sorted(wanted - wire.keys())
    if missing:
        raise InputError(f"{name}.{missing[0]}", None, f"required key missing (missing: {', '.join(missing)})")
    unknown = sorted(set(wire) - wanted - set(_ENVELOPE))
    if unknown:
        raise InputError(f"{name}.{unknown[0]}", wire[unknown[0]], f"unknown key (unknown: {', '.join(unknown)})")
    values = {spec.name: spec.metadata["codec"].from_wire(f"{name}.{spec.name}", wire[spec.name]) for spec in specs}
    return expected_type._from_checked(values)


def _names() -> list[str]:
    return [t.__name__ for t in MESSAGE_TYPES]
