"""The vehicles file (docs/hardware.md, deploy/vehicles.toml, schema 1): per vehicle id, how it is flown and seen.

    schema = 1
    [vehicles.cf1]
    backend = "sim"                         # sim | radio
    uri = "udp://127.0.0.1:19850"           # sim: udp://, radio: radio://0/80/2M/E7E7E7E7E7
    rigid_body = "cf1"                      # its name in the motion-capture system
    start_m = [0.3, 0.3, 1.0]               # optional: the scene's first start
    yaw_deg = 0.0                           # optional, the heading held throughout
    [vehicles.cf1.mocap_to_scene]           # optional: identity
    translation_m = [0.0, 0.0, 0.0]
    rotation_xyzw = [0.0, 0.0, 0.0, 1.0]

`mocap_to_scene` maps motion-capture coordinates into the scene's: p_scene = R p_mocap + t, q_scene = R q_mocap.
Every error is an InputError naming the dotted key (`vehicles.cf1.uri`) and the value.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from hfmpc.common.errors import InputError
from hfmpc.common.toml_files import read_toml
from hfmpc.common.topics import validate_vehicle

SCHEMA = 1
BACKENDS = ("sim", "radio")
URI_SCHEMES = {"sim": "udp://", "radio": "radio://"}
_VEHICLE_KEYS = ("backend", "uri", "rigid_body", "start_m", "yaw_deg", "mocap_to_scene")
_TRANSFORM_KEYS = ("translation_m", "rotation_xyzw")
_UNIT_TOLERANCE = 1e-3


def quaternion_product(a_xyzw: np.ndarray, b_xyzw: np.ndarray) -> np.ndarray:
    """a ⊗ b (x, y, z, w): the rotation b, then a."""
    ax, ay, az, aw = a_xyzw
    bx, by, bz, bw = b_xyzw
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


@dataclass(frozen=True, eq=False)
class FrameTransform:
    """Motion-capture frame → scene frame: p ↦ R p + t, orientation q ↦ R q."""
    translation_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation_xyzw: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))

    def __post_init__(self) -> None:
        t = _vector("translation_m", self.translation_m, 3)
        q = _vector("rotation_xyzw", self.rotation_xyzw, 4)
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > _UNIT_TOLERANCE:
            raise InputError("rotation_xyzw", q.tolist(), f"must be a unit quaternion (norm {norm:.4f})")
        object.__setattr__(self, "translation_m", t)
        object.__setattr__(self, "rotation_xyzw", q / norm)
        object.__setattr__(self, "_matrix", Rotation.from_quat(q / norm).as_matrix())
        object.__setattr__(self, "_identity", not t.any() and bool(np.allclose(q / norm, [0.0, 0.0, 0.0, 1.0],
                                                                              rtol=0.0, atol=1e-12)))

    @property
    def is_identity(self) -> bool:
        return self._identity

    def position(self, p_mocap: np.ndarray) -> np.ndarray:
        if self._identity:
            return p_mocap
        return self._matrix @ p_mocap + self.translation_m

    def orientation(self, q_mocap_xyzw: np.ndarray) -> np.ndarray:
        """R q as a unit quaternion (x, y, z, w): the Hamilton product written out, since the bridge does it for
        every frame and scipy's Rotation costs ~50 µs a call (bench/mocap.py); tests compare it with scipy's."""
        if self._identity:
            return q_mocap_xyzw
        return quaternion_product(self.rotation_xyzw, np.asarray(q_mocap_xyzw, dtype=np.float64))

    def position_in_mocap(self, p_scene: np.ndarray) -> np.ndarray:
        """The inverse map: where the motion-capture system sees a scene point."""
        return self._matrix.T @ (np.asarray(p_scene, dtype=np.float64) - self.translation_m)

    def orientation_in_mocap(self, q_scene_xyzw: np.ndarray) -> np.ndarray:
        x, y, z, w = self.rotation_xyzw
        return quaternion_product(np.array([-x, -y, -z, w]), np.asarray(q_scene_xyzw, dtype=np.float64))


@dataclass(frozen=True, eq=False)
class VehicleSpec:
    vehicle: str
    backend: str
    uri: str
    rigid_body: str
    start_m: np.ndarray | None          # None: the scene's first start
    yaw_deg: float
    mocap_to_scene: FrameTransform


@dataclass(frozen=True)
class VehiclesFile:
    path: Path
    vehicles: dict[str, VehicleSpec]

    def get(self, vehicle: str) -> VehicleSpec:
        if vehicle not in self.vehicles:
            raise InputError("--vehicle", vehicle, f"not in {self.path} (it describes {', '.join(self.vehicles)})")
        return self.vehicles[vehicle]


def load_vehicles(path: str | Path) -> VehiclesFile:
    source = Path(path)
    data = read_toml(source, "vehicles")
    _only(data, ("schema", "vehicles"), "")
    schema = data.get("schema")
    if isinstance(schema, bool) or schema != SCHEMA:
        raise InputError("schema", schema, f"must be the integer {SCHEMA}")
    table = data.get("vehicles")
    if not isinstance(table, dict) or not table:
        raise InputError("vehicles", table, "must be a table with one [vehicles.<id>] section per vehicle")
    vehicles = {vid: _vehicle(vid, spec) for vid, spec in table.items()}
    bodies = [v.rigid_body for v in vehicles.values()]
    for v in vehicles.values():
        if bodies.count(v.rigid_body) > 1:
            raise InputError(f"vehicles.{v.vehicle}.rigid_body", v.rigid_body, "names the body of another vehicle")
    uris = [v.uri for v in vehicles.values()]
    for v in vehicles.values():
        if uris.count(v.uri) > 1:
            raise InputError(f"vehicles.{v.vehicle}.uri", v.uri, "is the link of another vehicle")
    return VehiclesFile(source, vehicles)


def _vehicle(vid: object, spec: object) -> VehicleSpec:
    where = f"vehicles.{vid}"
    try:
        validate_vehicle(vid)
    except InputError as exc:
        raise InputError(where, vid, f"vehicle id: {exc.reason}") from None
    if not isinstance(spec, dict):
        raise InputError(where, spec, f"must be a table [{where}]")
    _only(spec, _VEHICLE_KEYS, where)
    backend = _required(spec, "backend", where)
    if backend not in BACKENDS:
        raise InputError(f"{where}.backend", backend, f"must be one of {', '.join(BACKENDS)}")
    uri = _required(spec, "uri", where)
    if not isinstance(uri, str) or not uri.startswith(URI_SCHEMES[backend]) or len(uri) <= len(URI_SCHEMES[backend]):
        raise InputError(f"{where}.uri", uri, f"the {backend} backend needs a {URI_SCHEMES[backend]}... URI")
    body = _required(spec, "rigid_body", where)
    if not isinstance(body, str) or not body.strip() or body != body.strip() or any(c in body for c in "();,"):
        raise InputError(f"{where}.rigid_body", body, "must be a non-empty name without spaces at its ends or ();,")
    start = None
    if "start_m" in spec:
        try:
            start = _vector("start_m", spec["start_m"], 3)
        except InputError as exc:
            raise InputError(f"{where}.start_m", exc.value, exc.reason) from None
    yaw = spec.get("yaw_deg", 0.0)
    if isinstance(yaw, bool) or not isinstance(yaw, (int, float)) or not math.isfinite(yaw) or abs(yaw) > 180.0:
        raise InputError(f"{where}.yaw_deg", yaw, "must be a number in [-180, 180]")
    transform_spec = spec.get("mocap_to_scene", {})
    if not isinstance(transform_spec, dict):
        raise InputError(f"{where}.mocap_to_scene", transform_spec, f"must be a table [{where}.mocap_to_scene]")
    _only(transform_spec, _TRANSFORM_KEYS, f"{where}.mocap_to_scene")
    try:
        transform = FrameTransform(**{k: transform_spec[k] for k in _TRANSFORM_KEYS if k in transform_spec})
    except InputError as exc:
        raise InputError(f"{where}.mocap_to_scene.{exc.field}", exc.value, exc.reason) from None
    return VehicleSpec(vid, backend, uri, body, start, float(yaw), transform)


def _only(table: dict, allowed: tuple[str, ...], where: str) -> None:
    for key in table:
        if key not in allowed:
            name = f"{where}.{key}" if where else key
            raise InputError(name, table[key], f"unknown key (allowed: {', '.join(allowed)})")


def _required(table: dict, key: str, where: str) -> object:
    if key not in table:
        raise InputError(f"{where}.{key}", None, "missing key")
    return table[key]


def _vector(name: str, value: object, n: int) -> np.ndarray:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or len(value) != n \
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in value):
        raise InputError(name, value, f"must be {n} finite numbers")
    return np.asarray(value, dtype=np.float64)
