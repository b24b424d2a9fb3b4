"""The map while flying (docs/architecture.md, "Map changes"): the scene's boxes plus those a MapUpdate added, by
map version. No Zenoh: the field service, the planner and the validator each hold one.

A version is adopted only when it is newer than the one held (an older or repeated update changes nothing), and
each MapUpdate carries the whole set of added boxes, so a receiver that missed versions is right again with the
next one. Thread-safe: a Zenoh callback may adopt while a worker reads. The last KEPT_VERSIONS versions stay
known, so that a plan made on an older map can be checked against the union of its map and the newest
(`union_geometry`).
"""
from __future__ import annotations

import dataclasses
import threading
from collections import OrderedDict

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.messages import MAX_MAP_BOXES, MapUpdate, wall_clock_ns
from hfmpc.common.scene import Scene
from hfmpc.common.topics import validate_id
from hfmpc.common.validate import ValidatorGeometry

KEPT_VERSIONS = 64      # a few kB each: enough that the version in use is never forgotten while flying


@dataclasses.dataclass(frozen=True, eq=False)
class MapBoxes:
    """The boxes one map version added to the scene's (raw, before inflation)."""
    version: int
    names: tuple[str, ...]
    lo: np.ndarray      # (B, 3)
    hi: np.ndarray      # (B, 3)

    @classmethod
    def of(cls, update: MapUpdate) -> MapBoxes:
        return cls(update.map_version, update.names, update.min_m, update.max_m)


class MapState:
    """The scene's map and the versions of it adopted since (version 0: the scene as loaded)."""

    def __init__(self, scene: Scene):
        if not isinstance(scene, Scene):
            raise InputError("scene", type(scene).__name__, "must be a hfmpc.common.scene.Scene")
        self._scene = scene
        self._lock = threading.Lock()
        self._versions: OrderedDict[int, MapBoxes] = OrderedDict(
            {0: MapBoxes(0, (), np.zeros((0, 3)), np.zeros((0, 3)))})
        self.latest_update: MapUpdate = MapUpdate(stamp_ns=wall_clock_ns(), seq=0, map_version=0, names=(),
                                                  min_m=np.zeros((0, 3)), max_m=np.zeros((0, 3)), added=(),
                                                  removed=())

    @property
    def version(self) -> int:
        with self._lock:
            return next(reversed(self._versions))

    def knows(self, version: int) -> bool:
        with self._lock:
            return version in self._versions

    def apply(self, update: MapUpdate) -> bool:
        """Adopt `update` if it is newer than the version held; False (nothing changes) otherwise."""
        if not isinstance(update, MapUpdate):
            raise InputError("update", type(update).__name__, "must be a hfmpc.common.messages.MapUpdate")
        with self._lock:
            if update.map_version <= next(reversed(self._versions)):
                return False
            self._versions[update.map_version] = MapBoxes.of(update)
            while len(self._versions) > KEPT_VERSIONS:
                self._versions.popitem(last=False)
            self.latest_update = update
            return True

    def _boxes_of(self, version: int) -> MapBoxes:
        with self._lock:
            boxes = self._versions.get(version)
        if boxes is None:
            raise InputError("map_version", version, f"not a map version held here (held: {list(self._versions)})")
        return boxes

    def scene_at(self, *versions: int) -> Scene:
        """The scene with the boxes of every one of `versions` added (their union: what no plan may enter while
        any of them may still be flown)."""
        names, lo, hi = list(self._scene.obstacle_names), [self._scene.obstacles_lo], [self._scene.obstacles_hi]
        seen: set[str] = set()
        for version in dict.fromkeys(versions):
            boxes = self._boxes_of(version)
            for i, name in enumerate(boxes.names):
                key = (name, boxes.lo[i].tobytes(), boxes.hi[i].tobytes())
                if key in seen:
                    continue
                seen.add(key)
                names.append(f"{name}@m{version}")
                lo.append(boxes.lo[i:i + 1])
                hi.append(boxes.hi[i:i + 1])
        return dataclasses.replace(self._scene, obstacle_names=tuple(names), obstacles_lo=np.concatenate(lo),
                                   obstacles_hi=np.concatenate(hi))

    def union_geometry(self, *versions: int) -> ValidatorGeometry:
        return ValidatorGeometry.from_scene(self.scene_at(*versions))


def edited(current: MapUpdate, *, add: tuple[str, np.ndarray, np.ndarray] | None = None,
           remove: str | None = None) -> MapUpdate:
    """The next version after `current`: one box added (name, min, max) or one removed, by name; InputError for
    a name already there, one that is not, or a full map."""
    names, lo, hi = list(current.names), list(current.min_m), list(current.max_m)
    added: tuple[str, ...] = ()
    removed: tuple[str, ...] = ()
    if add is not None:
        name, box_min, box_max = add
        validate_id("box name", name)
        if name in names:
            raise InputError("box name", name, f"is on the map already (map version {current.map_version})")
        if len(names) >= MAX_MAP_BOXES:
            raise InputError("box name", name, f"the map holds {MAX_MAP_BOXES} added boxes already")
        names.append(name)
        lo.append(np.asarray(box_min, dtype=np.float64))
        hi.append(np.asarray(box_max, dtype=np.float64))
        added = (name,)
    if remove is not None:
        if remove not in names:
            raise InputError("box name", remove, f"no box of that name was added (added: {', '.join(names) or 'none'})")
        i = names.index(remove)
        del names[i], lo[i], hi[i]
        removed = (remove,)
    return MapUpdate(stamp_ns=wall_clock_ns(), seq=current.seq + 1, map_version=current.map_version + 1,
                     names=tuple(names), min_m=np.array(lo).reshape(-1, 3), max_m=np.array(hi).reshape(-1, 3),
                     added=added, removed=removed)
