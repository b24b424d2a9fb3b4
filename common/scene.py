"""Scene model (docs/reference.md): workspace, vehicle, grid, goal, obstacles, starts, passages, optional image map.

The data model comes first, then `load_scene`: TOML parsing with strict validation (unknown keys, types, shapes,
finiteness, positivity, box ordering, goal and start placement), each error an InputError naming the dotted key.
Image maps (`[image]`) contribute their obstacle pixels as merged boxes and their goal pixels as rectangles.
An optional `[episode] timeout_s` (default 60 s) extends the scene format (docs/reference.md).
"""
from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances
from hfmpc.common.image_map import image_goal_rectangles, image_obstacle_boxes
from hfmpc.common.png import decode_png, grey_levels

SCHEMA = 1
DEFAULT_TIMEOUT_S = 60.0    # episode timeout when [episode] timeout_s is absent (docs/reference.md: structured scenes)


@dataclass(frozen=True)
class Vehicle:
    body_radius: float          # m
    safety_margin: float        # m

    @property
    def inflation(self) -> float:
        """r = body_radius + safety_margin: obstacles grow and the workspace shrinks by this."""
        return self.body_radius + self.safety_margin


@dataclass(frozen=True, eq=False)   # arrays: compare fields explicitly
class GoalRegion:
    center: np.ndarray          # (3,) m
    radius: float               # m; the goal region is this ball


@dataclass(frozen=True, eq=False)   # arrays: compare fields explicitly
class Passage:
    name: str
    box_min: np.ndarray         # (3,)
    box_max: np.ndarray         # (3,)


@dataclass(frozen=True, eq=False)   # arrays: compare fields explicitly
class ImageMap:
    path: Path                  # resolved absolute path of the PNG
    meters_per_pixel: float
    origin: np.ndarray          # (2,) world xy of the image's bottom-left corner
    z: tuple[float, float]      # free slab
    pixels: np.ndarray          # (rows, cols) uint8 grey, row 0 = max y


@dataclass(frozen=True, eq=False)   # arrays: compare fields explicitly
class Scene:
    name: str
    workspace_min: np.ndarray   # (3,)
    workspace_max: np.ndarray   # (3,)
    vehicle: Vehicle
    resolution: float           # h, m
    goal: GoalRegion
    obstacle_names: tuple[str, ...]
    obstacles_lo: np.ndarray    # (B, 3) raw boxes, including those an image map contributes
    obstacles_hi: np.ndarray    # (B, 3)
    starts: np.ndarray          # (S, 3)
    passages: tuple[Passage, ...] = ()
    image: ImageMap | None = None
    timeout_s: float = DEFAULT_TIMEOUT_S   # episode timeout (docs/reference.md)
    goal_pixels_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))  # image goal pixels (G, lo/hi, xy)
    source: Path | None = None  # the TOML file it came from
    content_hash: str = ""      # sha256 of the TOML text (and image bytes), for field-file provenance


def reachable_goal(scene: Scene, center_m: np.ndarray, radius_m: float, field: str = "goal.center_m") -> GoalRegion:
    """The goal region (center_m, radius_m) of `scene`; InputError (naming `field`) when its center lies outside
    the workspace shrunk by the inflation or in an inflated box, where no plan may end."""
    center = np.array(center_m, dtype=np.float64)
    r = scene.vehicle.inflation
    lo, hi = scene.workspace_min + r, scene.workspace_max - r
    if np.any(center < lo) or np.any(center > hi):
        raise InputError(field, center.tolist(),
                         f"outside the workspace shrunk by the inflation ({lo.tolist()} .. {hi.tolist()})")
    if len(scene.obstacles_lo) and box_distances(center[None, :], scene.obstacles_lo,
                                                 scene.obstacles_hi).min() <= r:
        raise InputError(field, center.tolist(), "inside an inflated obstacle")
    return GoalRegion(center=center, radius=float(radius_m))


# ---------------------------------------------------------------------------------------------------------- loading

_TOP_KEYS = ("schema", "name", "workspace", "vehicle", "grid", "goal", "obstacle", "start", "passage", "image",
             "episode")


def load_scene(path: str | Path) -> Scene:
    """Read and strictly validate a scene TOML file (docs/reference.md). Every problem is an InputError naming its key."""
    source = Path(path)
    toml_bytes = _read_bytes(source, "scene")
    try:
        doc = tomllib.loads(toml_bytes.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise InputError("scene", str(source), f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError("scene", str(source), f"malformed TOML: {exc}") from None
    _only_keys(doc, _TOP_KEYS, "")
    schema = doc.get("schema")
    if type(schema) is not int or schema != SCHEMA:
        raise InputError("schema", schema, f"must be the integer {SCHEMA}")
    name = _string(doc, "name", "")
    vehicle = _vehicle(_table(doc, "vehicle", required=True))
    grid = _table(doc, "grid", required=True)
    _only_keys(grid, ("resolution",), "grid")
    resolution = _number(grid, "resolution", "grid", positive=True)
    episode = _table(doc, "episode", required=False)
    _only_keys(episode, ("timeout_s",), "episode")
    timeout_s = _number(episode, "timeout_s", "episode", positive=True) if "timeout_s" in episode \
        else DEFAULT_TIMEOUT_S

    names, lo, hi = _obstacles(doc)
    image = None
    goal_rects = np.zeros((0, 2, 2))
    image_bytes = b""
    has_workspace = "workspace" in doc
    if has_workspace or "image" not in doc:
        workspace = _table(doc, "workspace", required=True)
        _only_keys(workspace, ("min", "max"), "workspace")
        ws_min, ws_max = _box(workspace, "min", "max", "workspace")
    if "image" in doc:
        image, image_bytes = _image(_table(doc, "image", required=True), source)
        img_lo, img_hi = image_obstacle_boxes(image.pixels, image.meters_per_pixel, image.origin, image.z)
        goal_rects = image_goal_rectangles(image.pixels, image.meters_per_pixel, image.origin)
        extent_min, extent_max = _image_extent(image)
        if has_workspace:
            ws_min, ws_max = np.maximum(ws_min, extent_min), np.minimum(ws_max, extent_max)
            if np.any(ws_min >= ws_max):
                raise InputError("workspace", (_listed(ws_min), _listed(ws_max)),
                                 f"does not overlap the image extent {_listed(extent_min)}..{_listed(extent_max)}")
        else:
            ws_min, ws_max = extent_min, extent_max
        names += tuple(f"image-box-{k}" for k in range(len(img_lo)))
        lo, hi = np.vstack([lo, img_lo]), np.vstack([hi, img_hi])

    goal = _goal(_table(doc, "goal", required=True), ws_min, ws_max, names, lo, hi, vehicle.inflation)
    starts = _starts(doc, ws_min, ws_max)
    passages = _passages(doc)
    return Scene(
        name=name, workspace_min=_frozen(ws_min), workspace_max=_frozen(ws_max), vehicle=vehicle,
        resolution=resolution, goal=goal, obstacle_names=names, obstacles_lo=_frozen(lo.reshape(-1, 3)),
        obstacles_hi=_frozen(hi.reshape(-1, 3)), starts=_frozen(starts), passages=passages, image=image,
        timeout_s=timeout_s, goal_pixels_xy=_frozen(goal_rects), source=source.resolve(),
        content_hash=hashlib.sha256(toml_bytes + image_bytes).hexdigest(),
    )


def _read_bytes(path: Path, field_name: str) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise InputError(field_name, str(path), f"cannot read: {exc.strerror or exc}") from None


def _vehicle(table: dict) -> Vehicle:
    _only_keys(table, ("body_radius", "safety_margin"), "vehicle")
    return Vehicle(body_radius=_number(table, "body_radius", "vehicle", positive=True),
                   safety_margin=_number(table, "safety_margin", "vehicle", nonnegative=True))


def _obstacles(doc: dict) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    names, lo, hi = [], [], []
    for i, table in enumerate(_array_of_tables(doc, "obstacle")):
        where = f"obstacle[{i}]"
        _only_keys(table, ("name", "min", "max"), where)
        names.append(_string(table, "name", where) if "name" in table else f"obstacle-{i}")
        box_lo, box_hi = _box(table, "min", "max", where)
        lo.append(box_lo)
        hi.append(box_hi)
    _unique(names, "obstacle")
    return tuple(names), np.array(lo, dtype=np.float64).reshape(-1, 3), np.array(hi, dtype=np.float64).reshape(-1, 3)


def _goal(table: dict, ws_min: np.ndarray, ws_max: np.ndarray, names: tuple[str, ...], lo: np.ndarray,
          hi: np.ndarray, inflation: float) -> GoalRegion:
    _only_keys(table, ("center", "radius"), "goal")
    center = _vector(table, "center", "goal", 3)
    radius = _number(table, "radius", "goal", positive=True)
    if np.any(center <= ws_min) or np.any(center >= ws_max):
        raise InputError("goal.center", _listed(center),
                         f"outside the workspace {_listed(ws_min)}..{_listed(ws_max)}")
    if len(lo):
        distances = box_distances(center, lo, hi)
        k = int(np.argmin(distances))
        if distances[k] <= inflation:
            raise InputError("goal.center", _listed(center),
                             f"inside inflated obstacle '{names[k]}' (distance {distances[k]:.3f} m <= "
                             f"inflation {inflation:.3f} m)")
    return GoalRegion(center=_frozen(center), radius=radius)


def _starts(doc: dict, ws_min: np.ndarray, ws_max: np.ndarray) -> np.ndarray:
    starts = []
    for i, table in enumerate(_array_of_tables(doc, "start")):
        where = f"start[{i}]"
        _only_keys(table, ("position",), where)
        p = _vector(table, "position", where, 3)
        if np.any(p <= ws_min) or np.any(p >= ws_max):
            raise InputError(f"{where}.position", _listed(p),
                             f"outside the workspace {_listed(ws_min)}..{_listed(ws_max)}")
        starts.append(p)
    return np.array(starts, dtype=np.float64).reshape(-1, 3)


def _passages(doc: dict) -> tuple[Passage, ...]:
    passages = []
    for i, table in enumerate(_array_of_tables(doc, "passage")):
        where = f"passage[{i}]"
        _only_keys(table, ("name", "box_min", "box_max"), where)
        name = _string(table, "name", where)
        box_lo, box_hi = _box(table, "box_min", "box_max", where)
        passages.append(Passage(name=name, box_min=_frozen(box_lo), box_max=_frozen(box_hi)))
    _unique([p.name for p in passages], "passage")
    return tuple(passages)


def _image(table: dict, source: Path) -> tuple[ImageMap, bytes]:
    _only_keys(table, ("path", "meters_per_pixel", "origin", "z"), "image")
    path = (source.parent / _string(table, "path", "image")).resolve()
    meters_per_pixel = _number(table, "meters_per_pixel", "image", positive=True)
    origin = _vector(table, "origin", "image", 2)
    z = _vector(table, "z", "image", 2)
    if not z[0] < z[1]:
        raise InputError("image.z", _listed(z), "must be [z_min, z_max] with z_min < z_max")
    data = _read_bytes(path, "image.path")
    grey = grey_levels(decode_png(data, str(path)))
    grey.flags.writeable = False
    return ImageMap(path=path, meters_per_pixel=meters_per_pixel, origin=_frozen(origin),
                    z=(float(z[0]), float(z[1])), pixels=grey), data


def _image_extent(image: ImageMap) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = image.pixels.shape
    m = image.meters_per_pixel
    lo = np.array([image.origin[0], image.origin[1], image.z[0]])
    hi = np.array([image.origin[0] + cols * m, image.origin[1] + rows * m, image.z[1]])
    return lo, hi


# ------------------------------------------------------------------------------------------- typed TOML accessors

def _dotted(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _only_keys(table: dict, allowed: tuple[str, ...], where: str) -> None:
    for key, value in table.items():
        if key not in allowed:
            raise InputError(_dotted(where, key), value, f"unknown key (allowed: {', '.join(allowed)})")


def _table(doc: dict, key: str, required: bool) -> dict:
    if key not in doc:
        if required:
            raise InputError(key, None, f"missing table [{key}]")
        return {}
    value = doc[key]
    if not isinstance(value, dict):
        raise InputError(key, value, f"must be a table [{key}]")
    return value


def _array_of_tables(doc: dict, key: str) -> list[dict]:
    value = doc.get(key, [])
    if not isinstance(value, list):
        raise InputError(key, value, f"must be an array of tables [[{key}]]")
    for i, item in enumerate(value):
        if not isinstance(item, dict):
            raise InputError(f"{key}[{i}]", item, f"must be a table (write [[{key}]] sections)")
    return value


def _required(table: dict, key: str, where: str) -> object:
    if key not in table:
        raise InputError(_dotted(where, key), None, "missing key")
    return table[key]


def _string(table: dict, key: str, where: str) -> str:
    value = _required(table, key, where)
    if not isinstance(value, str) or not value.strip():
        raise InputError(_dotted(where, key), value, "must be a non-empty string")
    return value


def _real(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(table: dict, key: str, where: str, positive: bool = False, nonnegative: bool = False) -> float:
    value = _required(table, key, where)
    name = _dotted(where, key)
    if not _real(value):
        raise InputError(name, value, "must be a number")
    x = float(value)
    if not math.isfinite(x):
        raise InputError(name, value, "must be finite")
    if positive and x <= 0:
        raise InputError(name, value, "must be > 0")
    if nonnegative and x < 0:
        raise InputError(name, value, "must be >= 0")
    return x


def _vector(table: dict, key: str, where: str, n: int) -> np.ndarray:
    value = _required(table, key, where)
    name = _dotted(where, key)
    if not isinstance(value, list) or len(value) != n or not all(_real(v) for v in value):
        raise InputError(name, value, f"must be a list of {n} numbers")
    x = np.array(value, dtype=np.float64)
    if not np.all(np.isfinite(x)):
        raise InputError(name, value, "must be finite")
    return x


def _box(table: dict, lo_key: str, hi_key: str, where: str) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = _vector(table, lo_key, where, 3), _vector(table, hi_key, where, 3)
    if np.any(lo >= hi):
        axis = "xyz"[int(np.argmax(lo >= hi))]
        raise InputError(_dotted(where, hi_key), _listed(hi), f"{lo_key} < {hi_key} is required on {axis} "
                         f"({lo_key} = {_listed(lo)})")
    return lo, hi


def _unique(names: list[str], kind: str) -> None:
    seen: set[str] = set()
    for i, name in enumerate(names):
        if name in seen:
            raise InputError(f"{kind}[{i}].name", name, "duplicate name")
        seen.add(name)


def _listed(x: np.ndarray) -> list[float]:
    return [float(v) for v in x]


def _frozen(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=np.float64)
    out.flags.writeable = False
    return out
