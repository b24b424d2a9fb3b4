"""McapRecorder: writes what the recorder receives into an MCAP log (layout: `hfmpc.common.mcap_log`). No Zenoh here.

Durability against kill -9 (docs/architecture.md: at most ~1 s lost). A chunk only becomes readable once it is written
whole, and `mcap.writer.Writer` on its own closes a chunk when it outgrows `chunk_size`, then leaves the bytes in
the file object's buffer. The recorder therefore closes chunks itself through `Writer.flush()` (public in mcap
1.6: finishes the open chunk, writes everything buffered, flushes the file object), on two triggers:
- size: the payload bytes added since the last flush reach `chunk_size` (16–64 KiB is typical);
- time: the oldest message not yet flushed has waited `flush_period_s` (default 0.5 s). Checked before each
  message is added, and by the caller's loop when idle (`seconds_until_flush()` says when to call
  `flush_if_due()`), so a quiet stream is flushed on time as well.
The Writer's own size limit is set well above ours so that it never closes a chunk behind our back. After a
flush the bytes are in the kernel, which is all a killed process needs (no fsync: a power cut is another matter).
"""
from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from hfmpc.common.envelope import EnvelopeConfig, check_values, warm_up_value_checks
from hfmpc.common.errors import InputError
from hfmpc.common.mcap_log import (JSON_ENCODING, JSON_SCHEMA_ENCODING, LIVELINESS_SCHEMA, LIVELINESS_TOPIC,
                                   PROTOBUF_ENCODING, RAW_ENCODING, VIZ_SCENE_TOPIC, schema_name, viz_topic)
from hfmpc.common.messages import Goal, MapUpdate, Message, Pose, Trajectory, decode
from hfmpc.common.scene import Scene
from hfmpc.common.topics import Topic, parse
from hfmpc.common import viz_scene as viz

DEFAULT_CHUNK_BYTES = 32 * 1024
DEFAULT_FLUSH_PERIOD_S = 0.5
CHUNK_BYTES_RANGE = (1024, 16 * 1024 * 1024)
MAX_RAW_CHANNELS = 1024         # distinct keys; beyond it a flood of made-up keys is counted, not recorded
MAX_KEYED_COUNTERS = 128        # per-key counts published in Status (its map holds at most 256 entries) ...
MAX_COUNTER_NAME = 64           # ... with names of at most 64 characters; other keys are summed in `other_keys`
_RECORD_OVERHEAD_BYTES = 31     # a message record's header in a chunk (opcode, length, ids, times)
_SEQUENCE_MASK = 0xFFFF_FFFF    # MCAP's message sequence field is uint32
_LOG_FIRST_MALFORMED = 5        # log the first few malformed payloads in full, then every n-th, so that a flood
_LOG_EVERY_MALFORMED = 1000     # of them cannot flood the log

LIVELINESS_SCHEMA_JSON = {
    "title": LIVELINESS_SCHEMA, "description": "A liveliness token of the hfmpc system appeared or vanished",
    "type": "object",
    "properties": {"key": {"type": "string"}, "alive": {"type": "boolean"},
                   "stamp_ns": {"type": "integer", "minimum": 0}},
    "required": ["key", "alive", "stamp_ns"],
}


def _json_bytes(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


_LIVELINESS_SCHEMA_TEXT = _json_bytes(LIVELINESS_SCHEMA_JSON)


def warm_up() -> None:
    """Load the kernels the recorder's value checks use (a spare recorder runs this before it is needed)."""
    warm_up_value_checks(EnvelopeConfig())


class McapRecorder:
    """Records raw Zenoh payloads per key plus Foxglove visualization channels. Not thread-safe except `counts()`:
    one thread calls `record*`, `flush*` and `finish` (the process hands samples to it through a queue).

    `clock` (seconds, monotonic) paces the time-based flush; `wall_clock_ns` stamps the scene written at start.
    """

    def __init__(self, path: str | os.PathLike, scene: Scene | None = None, *,
                 chunk_size: int = DEFAULT_CHUNK_BYTES, flush_period_s: float = DEFAULT_FLUSH_PERIOD_S,
                 viz_config: viz.VizConfig = viz.VizConfig(), clock: Callable[[], float] = time.monotonic,
                 wall_clock_ns: Callable[[], int] = time.time_ns, log: logging.Logger | None = None):
        if not isinstance(path, (str, os.PathLike)):
            raise InputError("path", path, "expected a file path")
        if not (isinstance(chunk_size, int) and not isinstance(chunk_size, bool)
                and CHUNK_BYTES_RANGE[0] <= chunk_size <= CHUNK_BYTES_RANGE[1]):
            raise InputError("chunk_size", chunk_size, f"must be an integer in [{CHUNK_BYTES_RANGE[0]}, "
                                                       f"{CHUNK_BYTES_RANGE[1]}] bytes")
        if not (isinstance(flush_period_s, (int, float)) and not isinstance(flush_period_s, bool)
                and math.isfinite(flush_period_s) and flush_period_s > 0):
            raise InputError("flush_period_s", flush_period_s, "must be a finite number > 0")
        if scene is not None and not isinstance(scene, Scene):
            raise InputError("scene", type(scene).__name__, "expected a Scene or None")
        if not isinstance(viz_config, viz.VizConfig):
            raise InputError("viz_config", type(viz_config).__name__, "expected a VizConfig")
        self.path = Path(path)
        self.chunk_size = chunk_size
        self.flush_period_s = float(flush_period_s)
        self._viz = viz_config
        self._clock = clock
        self._log = log or logging.getLogger("hfmpc.recorder")
        self._map_version = 0
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise InputError("path", str(path), f"cannot create: {exc.strerror or exc}") from None
        self._writer = Writer(self._file, chunk_size=4 * chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="hfmpc recorder")
        self._finished = False
        self._schemas: dict[str, int] = {}
        self._routes: dict[str, tuple[Topic | None, str | None]] = {}
        self._raw_channels: dict[str, int] = {}
        self._json_channels: dict[str, int] = {}
        self._viz_channels: dict[str, int] = {}
        self._executed: dict[str, viz.ExecutedPath] = {}
        self._pending_bytes = 0
        self._pending_since_s: float | None = None
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._keyed_counters: set[str] = set()
        self._envelope = EnvelopeConfig.for_scene(scene) if scene is not None else EnvelopeConfig()
        warm_up_value_checks(self._envelope)     # not in the writer thread at the first plan: it would fall behind
        if scene is not None:
            self._writer.add_metadata("hfmpc.scene", {"name": scene.name, "content_hash": scene.content_hash,
                                                      "source": str(scene.source or "")})
            now_ns = wall_clock_ns()
            self._add_protobuf(VIZ_SCENE_TOPIC, now_ns, now_ns, viz.scene_update(viz.scene_entities(scene, now_ns)))
        self.flush()    # header (and scene) on disk at once: even a recorder killed at start leaves a valid prefix

    # --- input ------------------------------------------------------------------------------------------------
    def record(self, key: str, payload: bytes, log_time_ns: int) -> Message | None:
        """Write one received payload raw on the channel of `key`; returns the decoded message, None when the
        payload is malformed (counted `malformed`), the key is outside the topic table (`unknown_key`) or the
        topic is not logged (`not_logged`, not written)."""
        self._check_open()
        if not isinstance(key, str) or not key:
            raise InputError("key", key, "expected a non-empty key string")
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise InputError("payload", type(payload).__name__, "expected bytes")
        log_time_ns = self._check_time(log_time_ns)
        self.flush_if_due()     # before adding: an overdue chunk must not take in a message beyond its period
        topic, vehicle = self._route(key)
        if topic is not None and not topic.logged:
            self._count("not_logged")
            return None
        channel_id = self._raw_channel(key, topic)
        if channel_id is None:
            self._count("channel_overflow")
            return None
        msg = None
        if topic is None:
            self._count("unknown_key")
        else:
            try:
                msg = decode(payload, topic.message)
            except InputError as exc:
                total = self._count("malformed")
                if total <= _LOG_FIRST_MALFORMED or total % _LOG_EVERY_MALFORMED == 0:
                    self._log.warning("recorded malformed message #%d on %s raw: %s", total, key, exc)
        self._add(channel_id, log_time_ns, bytes(payload), msg.stamp_ns if msg else log_time_ns,
                  msg.seq & _SEQUENCE_MASK if msg else 0)
        self._count("recorded")
        self._count_key(key)
        if msg is not None:
            # Recorded raw whatever it holds; a plan or goal drawn only when its values are plausible (a hostile
            # plan whose rollout overflows is a record of what was sent, not a path to draw). Poses and
            # setpoints, 220 a second, are drawn as they are: decoding proved them finite.
            problem = check_values(msg, self._envelope) if isinstance(msg, (Trajectory, Goal)) else ""
            if problem:
                self._count("not_drawn")
            else:
                try:
                    self._visualize(topic, vehicle, msg, log_time_ns)
                except InputError:
                    self._count("not_drawn")
        return msg

    def record_liveliness(self, key: str, alive: bool, log_time_ns: int) -> None:
        """One liveliness change (a token `key` appeared or vanished) on the `liveliness` JSON channel."""
        self._check_open()
        if not isinstance(key, str) or not key:
            raise InputError("key", key, "expected a non-empty key string")
        if not isinstance(alive, bool):
            raise InputError("alive", alive, "expected a boolean")
        log_time_ns = self._check_time(log_time_ns)
        self.flush_if_due()
        channel_id = self._json_channel(LIVELINESS_TOPIC, LIVELINESS_SCHEMA, _LIVELINESS_SCHEMA_TEXT)
        self._add(channel_id, log_time_ns, _json_bytes({"key": key, "alive": alive, "stamp_ns": log_time_ns}),
                  log_time_ns, 0)
        self._count("liveliness")

    # --- durability -------------------------------------------------------------------------------------------
    def flush_if_due(self) -> bool:
        """Close the open chunk when its oldest message has waited `flush_period_s`; True when it did."""
        if self._finished or self._pending_since_s is None:
            return False
        if self._clock() - self._pending_since_s < self.flush_period_s:
            return False
        self.flush()
        return True

    def seconds_until_flush(self) -> float | None:
        """How long the open chunk may still wait (None: nothing pending), for the caller's idle timeout."""
        if self._pending_since_s is None:
            return None
        return max(0.0, self._pending_since_s + self.flush_period_s - self._clock())

    def flush(self) -> None:
        self._check_open()
        self._writer.flush()
        self._pending_bytes = 0
        self._pending_since_s = None

    def finish(self) -> None:
        """Write the summary and close the file (clean shutdown); calling it again does nothing."""
        if self._finished:
            return
        self._finished = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.finish()

    def counts(self) -> dict[str, int]:
        """Counters for Status: `recorded`, `malformed`, `unknown_key`, `liveliness`, `viz`, per key, ..."""
        with self._lock:
            return dict(self._counts)

    # --- internals --------------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._finished:
            raise InputError("recorder", str(self.path), "already finished")

    @staticmethod
    def _check_time(log_time_ns: object) -> int:
        if not (isinstance(log_time_ns, int) and not isinstance(log_time_ns, bool) and 0 <= log_time_ns < 2 ** 64):
            raise InputError("log_time_ns", log_time_ns, "expected an integer number of ns in [0, 2^64)")
        return log_time_ns

    def _count(self, name: str) -> int:
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + 1
            return self._counts[name]

    def _count_key(self, key: str) -> None:
        if key not in self._keyed_counters:
            if len(key) > MAX_COUNTER_NAME or len(self._keyed_counters) >= MAX_KEYED_COUNTERS:
                self._count("other_keys")
                return
            self._keyed_counters.add(key)
        self._count(key)

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name, encoding, data)
        return self._schemas[name]

    def _route(self, key: str) -> tuple[Topic | None, str | None]:
        """The key's topic in the table (None outside it) and its vehicle id; cached per key."""
        route = self._routes.get(key)
        if route is None:
            try:
                topic, ids = parse(key)
                route = (topic, ids.get("vehicle"))
            except InputError:
                route = (None, None)
            if len(self._routes) < MAX_RAW_CHANNELS:
                self._routes[key] = route
        return route

    def _raw_channel(self, key: str, topic: Topic | None) -> int | None:
        channel_id = self._raw_channels.get(key)
        if channel_id is None:
            if len(self._raw_channels) >= MAX_RAW_CHANNELS:
                return None
            schema_id = 0 if topic is None else self._schema(schema_name(topic.message), "", b"")
            channel_id = self._raw_channels[key] = self._writer.register_channel(key, RAW_ENCODING, schema_id)
        return channel_id

    def _json_channel(self, topic: str, schema: str, data: bytes) -> int:
        if topic not in self._json_channels:
            schema_id = self._schema(schema, JSON_SCHEMA_ENCODING, data)
            self._json_channels[topic] = self._writer.register_channel(topic, JSON_ENCODING, schema_id)
        return self._json_channels[topic]

    def _viz_channel(self, topic: str, message: Any) -> int:
        """The protobuf channel of `topic` with the schema of a foxglove-sdk message (all of one type per topic)."""
        if topic not in self._viz_channels:
            schema = message.get_schema()
            schema_id = self._schema(schema.name, schema.encoding, schema.data)
            self._viz_channels[topic] = self._writer.register_channel(topic, PROTOBUF_ENCODING, schema_id)
        return self._viz_channels[topic]

    def _add(self, channel_id: int, log_time_ns: int, data: bytes, publish_time_ns: int, sequence: int) -> None:
        self._writer.add_message(channel_id, log_time=log_time_ns, data=data, publish_time=publish_time_ns,
                                 sequence=sequence)
        if self._pending_since_s is None:
            self._pending_since_s = self._clock()
        self._pending_bytes += len(data) + _RECORD_OVERHEAD_BYTES
        if self._pending_bytes >= self.chunk_size:
            self.flush()

    def _add_protobuf(self, topic: str, log_time_ns: int, publish_time_ns: int, message: Any) -> None:
        self._add(self._viz_channel(topic, message), log_time_ns, message.encode(), publish_time_ns, 0)

    def _visualize(self, topic: Topic, vehicle: str, msg: Message, log_time_ns: int) -> None:
        if isinstance(msg, Pose):
            self._add_viz(viz_topic(vehicle, "vehicle"), log_time_ns, msg, viz.pose_in_frame(msg))
            path = self._executed.setdefault(vehicle, viz.ExecutedPath(self._viz)).update(msg, log_time_ns)
            if path is not None:
                self._add_viz(viz_topic(vehicle, "executed_path"), log_time_ns, msg, viz.scene_update([path]))
        elif isinstance(msg, Trajectory) and topic.name == "accepted":
            self._add_viz(viz_topic(vehicle, "planned_path"), log_time_ns, msg,
                          viz.scene_update([viz.planned_path_entity(msg, self._viz)]))
        elif isinstance(msg, Goal):
            self._add_viz(viz_topic(vehicle, "goal"), log_time_ns, msg, viz.scene_update([viz.goal_entity(msg)]))
        elif isinstance(msg, MapUpdate) and msg.map_version > self._map_version:
            self._map_version = msg.map_version     # the boxes of the newest version, beside the scene's
            self._add_viz(VIZ_SCENE_TOPIC, log_time_ns, msg,
                          viz.scene_update([viz.added_boxes_entity(msg, log_time_ns)]))

    def _add_viz(self, topic: str, log_time_ns: int, source: Message, message: Any) -> None:
        self._add_protobuf(topic, log_time_ns, source.stamp_ns, message)
        self._count("viz")
