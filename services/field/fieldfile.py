"""Field objects and field files (docs/reference.md).

A field file is an `.npz` (read without pickle) holding the arrays that answer queries — `u` (log H, float64, −inf
outside Ω) for a harmonic field; `direction` and `cost` for a Dijkstra field — plus `meta` (UTF-8 canonical JSON)
and `checksum` (sha256 hex over the metadata bytes and every array's name, dtype, shape and bytes). Loading checks
the container, the schema version, the checksum and the arrays, and raises InputError naming the file otherwise.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.services.field import _query_kernels as kernels
from hfmpc.common.errors import describe
from hfmpc.services.field.query import check_direction_field, check_grid, check_log_field, check_points

FIELD_SCHEMA = 1
ARRAYS = {"harmonic": ("u",), "dijkstra": ("direction", "cost")}
# Keys of info() that come from the Field's own attributes rather than from `meta`.
GRID_KEYS = ("schema", "method", "origin", "h", "shape")
# Provenance every field carries (docs/reference.md); null where a key does not apply (e.g. tol of a Dijkstra field).
REQUIRED_META = ("scene_name", "scene_hash", "goal_center", "goal_radius", "solver", "tol", "sweeps", "residual",
                 "build_seconds")
ZIP_MAGIC = b"PK\x03\x04"


@dataclass(frozen=True, eq=False)
class Field:
    """A guidance field ready for queries. Arrays are read-only copies; `meta` is a read-only JSON mapping."""
    method: str                         # "harmonic" | "dijkstra"
    meta: Mapping[str, object]          # provenance: REQUIRED_META plus any further JSON-able keys
    origin: np.ndarray                  # (3,) m, world position of the grid's min corner
    h: float                            # m, voxel edge
    shape: tuple[int, int, int]         # voxels per axis
    u: np.ndarray | None = None         # harmonic: (nx, ny, nz) log H, −inf where H = 0
    direction: np.ndarray | None = None  # dijkstra: (nx, ny, nz, 3) unit successor directions, zero at goal/unsafe
    cost: np.ndarray | None = None      # dijkstra: (nx, ny, nz) cost-to-goal in m, inf where unreachable

    def __post_init__(self) -> None:
        if self.method not in ARRAYS:
            raise InputError("method", self.method, f"must be one of {sorted(ARRAYS)}")
        origin, h = check_grid(self.origin, self.h)
        shape = _check_shape(self.shape)
        given = {name: getattr(self, name) for name in ("u", "direction", "cost") if getattr(self, name) is not None}
        if set(given) != set(ARRAYS[self.method]):
            raise InputError("arrays", sorted(given), f"a {self.method} field holds exactly {ARRAYS[self.method]}")
        if self.method == "harmonic":
            _check_array_shape("u", check_log_field(self.u), shape)
        else:
            _check_array_shape("direction", check_direction_field(self.direction), shape + (3,))
            _check_array_shape("cost", _check_cost(self.cost), shape)
        meta = _check_meta(self.meta)
        object.__setattr__(self, "origin", _frozen(origin))
        object.__setattr__(self, "h", h)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "meta", MappingProxyType(meta))
        for name, array in given.items():
            object.__setattr__(self, name, _frozen(array))

    def directions(self, points: np.ndarray) -> np.ndarray:
        """(K, 3) unit guidance directions at (K, 3) points in the grid box; zero rows where guidance vanishes."""
        p = check_points(points, self.origin, self.h, self.shape)
        if self.method == "harmonic":
            return kernels._harmonic_directions(self.u, self.origin, self.h, p)
        return kernels._dijkstra_directions(self.direction, self.origin, self.h, p)

    def arrays(self) -> dict[str, np.ndarray]:
        """The stored arrays by file name."""
        return {name: getattr(self, name) for name in ARRAYS[self.method]}

    def info(self) -> dict:
        """JSON-able metadata: schema, method, grid (origin, h, shape) and the provenance in `meta`."""
        return {"schema": FIELD_SCHEMA, "method": self.method, "origin": self.origin.tolist(), "h": self.h,
                "shape": list(self.shape), **json.loads(json.dumps(dict(self.meta)))}


def save_field(path: str | os.PathLike, field: Field) -> None:
    """Write `field` to `path` exactly (no suffix is added), atomically via a temporary file beside it."""
    path = Path(path)
    meta_bytes = _canonical_json(field.info())
    arrays = field.arrays()
    checksum = _checksum(meta_bytes, arrays).encode("ascii")
    partial = path.with_name(path.name + ".partial")
    try:
        with open(partial, "wb") as f:
            np.savez_compressed(f, meta=np.frombuffer(meta_bytes, dtype=np.uint8),
                                checksum=np.frombuffer(checksum, dtype=np.uint8), **arrays)
        os.replace(partial, path)
    except OSError as exc:
        raise InputError("field file", str(path), f"cannot write: {exc.strerror or exc}") from None


def load_field(path: str | os.PathLike) -> Field:
    """Read and verify a field file; any defect raises InputError naming the file."""
    path = Path(path)
    stored = _read_npz(path)
    for name in ("meta", "checksum"):
        if name not in stored:
            raise InputError("field file", str(path), f"missing array {name!r}")
    meta_bytes = stored.pop("meta").tobytes()
    checksum = stored.pop("checksum").tobytes()
    try:
        info = json.loads(meta_bytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError("field file", str(path), f"metadata is not JSON ({exc})") from None
    if not isinstance(info, dict):
        raise InputError("field file", str(path), "metadata is not a JSON object")
    if info.get("schema") != FIELD_SCHEMA:
        raise InputError("field file", str(path), f"schema {info.get('schema')!r} is not {FIELD_SCHEMA}")
    method = info.get("method")
    if method not in ARRAYS:
        raise InputError("field file", str(path), f"unknown method {method!r}")
    missing = [name for name in ARRAYS[method] if name not in stored]
    if missing:
        raise InputError("field file", str(path), f"missing array {missing[0]!r}")
    if checksum.decode("ascii", errors="replace") != _checksum(meta_bytes, stored):
        raise InputError("field file", str(path), "checksum mismatch: the file is corrupted or was edited")
    unexpected = sorted(set(stored) - set(ARRAYS[method]))
    if unexpected:
        raise InputError("field file", str(path), f"unexpected arrays {unexpected}")
    try:
        return Field(method=method, meta={k: v for k, v in info.items() if k not in GRID_KEYS},
                     origin=np.asarray(info.get("origin"), dtype=np.float64), h=info.get("h"),
                     shape=tuple(info.get("shape") or ()), **stored)
    except (InputError, TypeError, ValueError) as exc:
        raise InputError("field file", str(path), f"invalid content ({exc})") from None


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with open(path, "rb") as f:
            magic = f.read(len(ZIP_MAGIC))
    except OSError as exc:
        raise InputError("field file", str(path), f"cannot read: {exc.strerror or exc}") from None
    if magic != ZIP_MAGIC:
        raise InputError("field file", str(path), "not an npz file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {name: npz[name] for name in npz.files}
    # A damaged zip can fail inside zipfile, zlib or numpy's header parser with many exception types; every one
    # of them means the same thing here.
    except Exception as exc:  # noqa: BLE001
        raise InputError("field file", str(path), f"not a readable npz file ({type(exc).__name__}: {exc})") from None


def _checksum(meta_bytes: bytes, arrays: Mapping[str, np.ndarray]) -> str:
    digest = hashlib.sha256()
    digest.update(len(meta_bytes).to_bytes(8, "little"))
    digest.update(meta_bytes)
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        header = f"{name}|{a.dtype.str}|{a.shape}|".encode()
        digest.update(len(header).to_bytes(8, "little"))
        digest.update(header)
        digest.update(a.tobytes())
    return digest.hexdigest()


def _canonical_json(obj: object) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _check_meta(meta: Mapping[str, object]) -> dict:
    if not isinstance(meta, Mapping):
        raise InputError("meta", describe(meta), "must be a mapping")
    clash = [k for k in meta if k in GRID_KEYS]
    if clash:
        raise InputError(f"meta[{clash[0]!r}]", meta[clash[0]], "is set from the field's own attributes")
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise InputError(f"meta[{missing[0]!r}]", None, "required field-file metadata is missing")
    try:
        return json.loads(_canonical_json(dict(meta)))
    except (TypeError, ValueError) as exc:
        raise InputError("meta", describe(meta), f"must be JSON-able without NaN/inf ({exc})") from None


def _check_shape(shape: object) -> tuple[int, int, int]:
    if not isinstance(shape, tuple) or len(shape) != 3 \
            or not all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n > 0 for n in shape):
        raise InputError("shape", shape, "must be a tuple of 3 positive ints")
    return tuple(int(n) for n in shape)


def _check_array_shape(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if array.shape != shape:
        raise InputError(name, describe(array), f"shape must be {shape}")


def _check_cost(cost: np.ndarray) -> np.ndarray:
    if not isinstance(cost, np.ndarray) or cost.dtype != np.float64 or cost.ndim != 3:
        raise InputError("cost", describe(cost), "must be a 3-D float64 array")
    bad = np.argwhere(~(cost >= 0.0))     # NaN fails the comparison too
    if len(bad):
        idx = tuple(int(i) for i in bad[0])
        raise InputError(f"cost{list(idx)}", float(cost[idx]), "costs must be >= 0 or inf")
    return cost


def _frozen(array: np.ndarray) -> np.ndarray:
    copy = np.array(array, dtype=np.float64, order="C")
    copy.flags.writeable = False
    return copy
