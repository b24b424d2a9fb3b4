"""Field codecs of the wire messages (`hfmpc.common.messages`): each checks a Python value when a message is
constructed and converts it to and from its msgpack wire form. Arrays travel as `[shape, bytes]`, the bytes
little-endian float64, row-major. Every check raises InputError naming `where` (message type and field).
"""
from __future__ import annotations

import json
import math
from abc import ABC, abstractmethod
from dataclasses import MISSING, dataclass, field
from typing import Any

import numpy as np

from hfmpc.common.errors import InputError

_INT64_MAX = 2 ** 63 - 1
_UNIT_TOLERANCE = 1e-6           # |‖q‖ − 1| allowed for unit quaternions and unit directions


class Codec(ABC):
    @abstractmethod
    def check(self, where: str, value: Any) -> Any:
        """Validated, normalised value; raises InputError naming `where`."""

    def to_wire(self, value: Any) -> Any:
        return value

    def from_wire(self, where: str, raw: Any) -> Any:
        return self.check(where, raw)


def is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_real(value: Any) -> bool:
    return is_int(value) or (isinstance(value, (float, np.floating)))


@dataclass(frozen=True)
class Int(Codec):
    lo: int = 0
    hi: int = _INT64_MAX

    def check(self, where: str, value: Any) -> int:
        if not is_int(value):
            raise InputError(where, value, "expected an integer")
        number = int(value)
        if not self.lo <= number <= self.hi:
            raise InputError(where, value, f"must lie in [{self.lo}, {self.hi}]")
        return number


@dataclass(frozen=True)
class Float(Codec):
    lo: float = -math.inf
    hi: float = math.inf
    positive: bool = False      # strictly greater than zero

    def check(self, where: str, value: Any) -> float:
        if not is_real(value):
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
class Bool(Codec):
    def check(self, where: str, value: Any) -> bool:
        if not isinstance(value, (bool, np.bool_)):
            raise InputError(where, value, "expected a boolean")
        return bool(value)


@dataclass(frozen=True)
class Str(Codec):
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
class JsonObjectText(Codec):
    """A string holding a JSON object (free-form metadata)."""
    max_len: int = 65536

    def check(self, where: str, value: Any) -> str:
        text = Str(max_len=self.max_len).check(where, value)
        try:
            parsed = json.loads(text)
        except ValueError as exc:
            raise InputError(where, value, f"not valid JSON ({exc})") from None
        if not isinstance(parsed, dict):
            raise InputError(where, value, "must be a JSON object")
        return text


@dataclass(frozen=True)
class StrTuple(Codec):
    max_items: int = 64

    def check(self, where: str, value: Any) -> tuple[str, ...]:
        if not isinstance(value, (list, tuple)):
            raise InputError(where, value, "expected a list of strings")
        if len(value) > self.max_items:
            raise InputError(where, value, f"more than {self.max_items} items")
        return tuple(Str(max_len=64).check(f"{where}[{i}]", item) for i, item in enumerate(value))

    def to_wire(self, value: tuple[str, ...]) -> list[str]:
        return list(value)


@dataclass(frozen=True)
class IntTuple(Codec):
    length: int
    lo: int = 0

    def check(self, where: str, value: Any) -> tuple[int, ...]:
        if not isinstance(value, (list, tuple)) or len(value) != self.length:
            raise InputError(where, value, f"expected a list of {self.length} integers")
        return tuple(Int(lo=self.lo).check(f"{where}[{i}]", item) for i, item in enumerate(value))

    def to_wire(self, value: tuple[int, ...]) -> list[int]:
        return list(value)


@dataclass(frozen=True)
class Map(Codec):
    """str → value map with a codec for the values (counters, worst values)."""
    value_codec: Codec
    max_items: int = 256

    def check(self, where: str, value: Any) -> dict:
        if not isinstance(value, dict):
            raise InputError(where, value, "expected a map")
        if len(value) > self.max_items:
            raise InputError(where, value, f"more than {self.max_items} entries")
        out = {}
        for key, item in value.items():
            name = Str(max_len=64).check(f"{where}.<key>", key)
            out[name] = self.value_codec.check(f"{where}[{name!r}]", item)
        return out


@dataclass(frozen=True)
class Array(Codec):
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
        if not (isinstance(shape, (list, tuple)) and all(is_int(n) and n >= 0 for n in shape)):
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


def wire_field(codec: Codec, default: Any = MISSING) -> Any:
    """A dataclass field of a message, checked and carried by `codec`. A field added to a message after its schema
    was first recorded takes a `default`: a payload without the key (an older log) decodes with that value."""
    if default is MISSING:
        return field(metadata={"codec": codec})
    return field(default=default, metadata={"codec": codec})


def unit_rows(where: str, rows: np.ndarray, allow_zero: bool) -> None:
    norms = np.linalg.norm(rows, axis=-1)
    ok = np.abs(norms - 1.0) <= _UNIT_TOLERANCE
    if allow_zero:
        ok |= norms == 0.0
    if not ok.all():
        bad = int(np.argmin(ok))
        raise InputError(f"{where}[{bad}]", rows[bad].tolist(),
                         "must be a unit vector" + (" or zero" if allow_zero else ""))
