"""The MCAP flight log (docs/architecture.md): its layout, and reading it back — complete or cut short by a kill.

Layout (what `services/recorder` writes):
- one raw channel per Zenoh key: topic = the key, `message_encoding = "msgpack"`, the payload bytes exactly as
  received (malformed ones too), log_time = receive time, publish_time = the message's `stamp_ns` when it decodes
  (else the receive time); keys of the topic table have the schema `hfmpc.<MessageType>` (schema encoding "",
  no data: msgpack describes itself), other keys no schema;
- `liveliness`: JSON {key, alive, stamp_ns} per liveliness token change seen (schema `hfmpc.LivelinessChange`);
- visualization channels in protobuf with the schemas of foxglove-sdk's messages (`foxglove.PoseInFrame`,
  `foxglove.SceneUpdate`; schema encoding "protobuf", data a FileDescriptorSet): `viz/scene` (SceneUpdate:
  obstacles, workspace, goal of the scene) and per vehicle `viz/<v>/vehicle` (PoseInFrame), `viz/<v>/goal`,
  `viz/<v>/planned_path`, `viz/<v>/executed_path` (SceneUpdate).

Reading uses only the `mcap` package's readers, `hfmpc.common.messages.decode` and mcap-protobuf-support's decoder
(the protobuf classes built from the schemas the file holds), so it checks the recorder rather than trusting it:
`make_reader` (the summary section) for complete files, and for a file without its summary — a recorder killed
before `finish()` — `NonSeekingReader` over the file's complete records only (the record framing is walked first,
so the half-written record at the cut is never parsed). Messages come in file order (chunk by chunk, as written),
the same for both readers. Array views of the poses and plans: `hfmpc.common.log_arrays`.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple, TypeVar

import zstandard
from google.protobuf.message import DecodeError
from mcap.decoder import DecoderFactory
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Channel, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from hfmpc.common.errors import InputError
from hfmpc.common.messages import MESSAGE_TYPES, Message, decode
from hfmpc.common.topics import validate_vehicle

RAW_ENCODING = "msgpack"
JSON_ENCODING = "json"
JSON_SCHEMA_ENCODING = "jsonschema"
PROTOBUF_ENCODING = "protobuf"      # message and schema encoding of the visualization channels
SCHEMA_PREFIX = "hfmpc."
LIVELINESS_TOPIC = "liveliness"
LIVELINESS_SCHEMA = "hfmpc.LivelinessChange"
VIZ_SCENE_TOPIC = "viz/scene"
VIZ_STREAMS = ("vehicle", "goal", "planned_path", "executed_path")
MCAP_MAGIC = b"\x89MCAP0\r\n"

_TYPES_BY_SCHEMA = {SCHEMA_PREFIX + t.__name__: t for t in MESSAGE_TYPES}
# What a damaged (not merely truncated) file can raise from inside the mcap package.
_CORRUPTION = (McapError, struct.error, ValueError, zstandard.ZstdError)

M = TypeVar("M", bound=Message)


def schema_name(message_type: type[Message]) -> str:
    """Name of the raw channels' schema for a message type, e.g. `hfmpc.Pose`."""
    if message_type not in MESSAGE_TYPES:
        raise InputError("message_type", message_type, "not a message type")
    return SCHEMA_PREFIX + message_type.__name__


def viz_topic(vehicle: str, stream: str) -> str:
    """`viz/<v>/<stream>`: a per-vehicle visualization channel."""
    if stream not in VIZ_STREAMS:
        raise InputError("stream", stream, f"must be one of {', '.join(VIZ_STREAMS)}")
    return f"viz/{validate_vehicle(vehicle)}/{stream}"


# --------------------------------------------------------------------------------------------------- decoding

def _or_bytes(decode_data: Callable[[bytes], Any], errors: type | tuple[type, ...]) -> Callable[[bytes], Any]:
    """`decode_data`, or the raw bytes when it raises one of `errors` (recorded malformed: the bytes are the record)."""
    def decoder(data: bytes) -> Any:
        try:
            return decode_data(data)
        except errors:
            return bytes(data)
    return decoder


@functools.lru_cache(maxsize=64)
def protobuf_decoder(name: str, data: bytes) -> Callable[[bytes], Any] | None:
    """The decoder of protobuf schema `name` described by the FileDescriptorSet `data` (None when it does not
    describe `name`); one per schema, so that messages read twice are of one class and compare equal."""
    try:
        schema = Schema(id=1, name=name, encoding=PROTOBUF_ENCODING, data=data)
        return ProtobufDecoderFactory().decoder_for(PROTOBUF_ENCODING, schema)
    except (McapError, DecodeError, TypeError, KeyError):
        return None


class HfmpcDecoderFactory(DecoderFactory):
    """Decoders for the log's channels: msgpack → the message (by schema name), JSON → objects, protobuf → the
    protobuf message of the channel's schema (e.g. `foxglove.SceneUpdate`); anything that does not decode
    (malformed payloads, keys outside the topic table, unusable schemas, unknown encodings) → the raw bytes."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any]:
        if message_encoding == RAW_ENCODING:
            message_type = _TYPES_BY_SCHEMA.get(schema.name) if schema is not None else None
            return bytes if message_type is None else _or_bytes(lambda data: decode(data, message_type), InputError)
        if message_encoding == JSON_ENCODING:
            return _or_bytes(json.loads, (UnicodeDecodeError, ValueError))
        if message_encoding == PROTOBUF_ENCODING and schema is not None and schema.encoding == PROTOBUF_ENCODING:
            decoder = protobuf_decoder(schema.name, bytes(schema.data))
            if decoder is not None:
                return _or_bytes(decoder, DecodeError)
        return bytes


# ---------------------------------------------------------------------------------------------------- reading

class LoggedMessage(NamedTuple):
    topic: str
    log_time_ns: int
    value: Any          # a Message (raw), a JSON object (JSON), a protobuf message (protobuf) or the raw bytes


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    message_encoding: str
    schema_name: str            # "" without a schema
    schema_encoding: str
    schema_data: bytes


def _checked_path(path: str | os.PathLike) -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise InputError("path", path, "expected a file path")
    resolved = Path(path)
    if not resolved.is_file():
        raise InputError("path", str(path), "no such file")
    return resolved


def is_complete(path: str | os.PathLike) -> bool:
    """True when the file was finished (summary and closing magic present) and its summary reads back."""
    source = _checked_path(path)
    with open(source, "rb") as f:
        return _is_complete(f)


def _is_complete(f: BinaryIO) -> bool:
    f.seek(0, os.SEEK_END)
    if f.tell() < 2 * len(MCAP_MAGIC):
        return False
    f.seek(-len(MCAP_MAGIC), os.SEEK_END)
    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        return False
    f.seek(0)
    try:
        return make_reader(f).get_summary() is not None
    except (EndOfFile, *_CORRUPTION):
        return False


class _Prefix:
    """The first `length` bytes of a file, as the only method the mcap stream readers call (`read`)."""

    def __init__(self, f: BinaryIO, length: int):
        self._f = f
        self._left = length
        f.seek(0)

    def read(self, n: int = -1) -> bytes:
        n = self._left if n is None or n < 0 else min(n, self._left)
        data = self._f.read(n)
        self._left -= len(data)
        return data


def _complete_records_length(f: BinaryIO, source: Path) -> int:
    """Bytes up to the end of the last complete record: where a file cut short stops making sense.

    Walks the record framing (opcode u8, length u64, body) without parsing bodies; what lies beyond is a record
    the writer had not finished when it was killed.
    """
    f.seek(0, os.SEEK_END)
    size = f.tell()
    f.seek(0)
    magic = f.read(len(MCAP_MAGIC))
    if magic != MCAP_MAGIC[:len(magic)]:
        raise InputError("path", str(source), "not an MCAP file (bad magic)")
    pos = len(magic)
    while True:
        f.seek(pos)
        frame = f.read(9)
        if len(frame) < 9:
            return pos
        (length,) = struct.unpack("<Q", frame[1:])
        if pos + 9 + length > size:
            return pos
        pos += 9 + length


def _open_records(f: BinaryIO, source: Path) -> tuple[Any, bool] | None:
    """(stream for the readers, complete?): the whole file when finished, else its complete records only;
    None when not even the leading magic was written."""
    if _is_complete(f):
        f.seek(0)
        return f, True
    length = _complete_records_length(f, source)
    return (_Prefix(f, length), False) if length >= len(MCAP_MAGIC) else None


def read_messages(path: str | os.PathLike) -> Iterator[LoggedMessage]:
    """Every message of the log in file order as (topic, log_time_ns, decoded value or raw bytes).

    A truncated file yields everything up to its last complete chunk and then ends; a file that is not MCAP or
    is damaged within its complete records raises InputError naming it.
    """
    yield from _iter_messages(path, decoded=True)


def read_raw_messages(path: str | os.PathLike) -> Iterator[LoggedMessage]:
    """Like `read_messages`, with every payload as the bytes recorded (for readers that gate them themselves)."""
    yield from _iter_messages(path, decoded=False)


def _iter_messages(path: str | os.PathLike, decoded: bool) -> Iterator[LoggedMessage]:
    source = _checked_path(path)
    factories = [HfmpcDecoderFactory()] if decoded else []
    with open(source, "rb") as f:
        opened = _open_records(f, source)
        if opened is None:
            return
        stream, complete = opened
        reader = make_reader(stream, decoder_factories=factories) if complete else NonSeekingReader(
            stream, decoder_factories=factories)
        try:
            if decoded:
                for _schema, channel, message, value in reader.iter_decoded_messages(log_time_order=False):
                    yield LoggedMessage(channel.topic, message.log_time, value)
            else:
                for _schema, channel, message in reader.iter_messages(log_time_order=False):
                    yield LoggedMessage(channel.topic, message.log_time, bytes(message.data))
        except EndOfFile:
            return      # the end of the complete records of a file cut short
        except _CORRUPTION as exc:
            raise InputError("path", str(source), f"not a readable MCAP log: {exc}") from None


# Segments overlap: a standby recorder starts its segment with the last seconds before the death of the one it
# replaces. A message of a later segment is the same message as one of an earlier segment when its topic and bytes
# are (every payload carries its publisher's seq and stamp), or, for liveliness (whose JSON carries each recorder's
# own receive stamp), its token and state are, within these windows of log time.
MERGE_REPEAT_WINDOW_NS = 30 * 10 ** 9
MERGE_LIVELINESS_WINDOW_NS = 2 * 10 ** 9


def _merge_identity(channel: Channel, data: bytes) -> tuple[tuple, int]:
    if channel.topic == LIVELINESS_TOPIC:
        try:
            change = json.loads(data)
            return (LIVELINESS_TOPIC, str(change["key"]), bool(change["alive"])), MERGE_LIVELINESS_WINDOW_NS
        except (ValueError, KeyError, TypeError):
            pass
    return (channel.topic, hashlib.blake2b(data, digest_size=16).digest()), MERGE_REPEAT_WINDOW_NS


def merge_logs(sources: list[str | os.PathLike], out: str | os.PathLike) -> int:
    """Write the messages of several logs (the segments of restarted recorders, each complete or cut short) into
    one MCAP file `out`, in log-time order, with their channels, schemas and metadata; returns the message count.
    A message that two segments hold (MERGE_REPEAT_WINDOW_NS) is written once. `out` appears only
    once it is complete (written beside it, then renamed)."""
    paths = [_checked_path(p) for p in sources]
    rows: list[tuple[int, int, int, Any]] = []      # (log_time, segment, order, (schema, channel, message))
    metadata: dict[str, dict[str, str]] = {}
    for segment, source in enumerate(paths):
        with open(source, "rb") as f:
            opened = _open_records(f, source)
            if opened is None:
                continue
            stream, complete = opened
            reader = make_reader(stream) if complete else NonSeekingReader(stream)
            try:
                for order, (schema, channel, message) in enumerate(reader.iter_messages(log_time_order=False)):
                    rows.append((message.log_time, segment, order, (schema, channel, message)))
            except EndOfFile:
                pass
            except _CORRUPTION as exc:
                raise InputError("sources", str(source), f"not a readable MCAP log: {exc}") from None
            if complete:
                f.seek(0)
                for record in make_reader(f).iter_metadata():
                    metadata.setdefault(record.name, dict(record.metadata))
    rows.sort(key=lambda row: row[:3])
    rows = _without_overlap(rows)
    target = Path(out)
    partial = target.with_name(target.name + ".partial")
    with open(partial, "wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="hfmpc merge_logs")
        schema_ids: dict[tuple, int] = {}
        channel_ids: dict[tuple, int] = {}
        for _t, _segment, _order, (schema, channel, message) in rows:
            schema_id = 0
            if schema is not None:
                skey = (schema.name, schema.encoding, bytes(schema.data))
                if skey not in schema_ids:
                    schema_ids[skey] = writer.register_schema(schema.name, schema.encoding, bytes(schema.data))
                schema_id = schema_ids[skey]
            ckey = (channel.topic, channel.message_encoding, schema_id)
            if ckey not in channel_ids:
                channel_ids[ckey] = writer.register_channel(channel.topic, channel.message_encoding, schema_id,
                                                            dict(channel.metadata))
            writer.add_message(channel_ids[ckey], message.log_time, bytes(message.data), message.publish_time,
                               message.sequence)
        for name, data in metadata.items():
            writer.add_metadata(name, data)
        writer.finish()
    os.replace(partial, target)
    return len(rows)


def _without_overlap(rows: list[tuple[int, int, int, Any]]) -> list[tuple[int, int, int, Any]]:
    """`rows` (in log-time order) without the second copy of a message that two segments hold: each occurrence in
    one segment stands for at most one in another (so repeats within one segment stay, as that recorder logged
    them), and the first copy in time is the one kept."""
    unmatched: dict[tuple, list[list[int]]] = {}    # identity → kept occurrences [segment, log time] not paired yet
    kept = []
    for row in rows:
        log_time, segment, _order, (_schema, channel, message) = row
        identity, window_ns = _merge_identity(channel, bytes(message.data))
        occurrences = unmatched.setdefault(identity, [])
        occurrences[:] = [o for o in occurrences if log_time - o[1] <= window_ns]
        twin = next((o for o in occurrences if o[0] != segment), None)
        if twin is not None:
            occurrences.remove(twin)        # the same message, recorded by two recorders
            continue
        occurrences.append([segment, log_time])
        kept.append(row)
    return kept


def channels(path: str | os.PathLike) -> dict[str, ChannelInfo]:
    """The channels the file declares (up to its last complete record), by topic."""
    source = _checked_path(path)
    schemas: dict[int, Schema] = {}
    out: dict[str, ChannelInfo] = {}
    with open(source, "rb") as f:
        opened = _open_records(f, source)
        if opened is None:
            return out
        try:
            for record in StreamReader(opened[0]).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    schema = schemas.get(record.schema_id)
                    out[record.topic] = ChannelInfo(
                        record.topic, record.message_encoding, schema.name if schema else "",
                        schema.encoding if schema else "", bytes(schema.data) if schema else b"")
        except EndOfFile:
            pass
        except _CORRUPTION as exc:
            raise InputError("path", str(source), f"not a readable MCAP log: {exc}") from None
    return out


def topic_rates(path: str | os.PathLike) -> dict[str, float]:
    """Mean message rate per topic, Hz: (count − 1) / (last − first log time); 0.0 for a topic seen once."""
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    count: dict[str, int] = {}
    for topic, log_ns, _value in read_messages(path):
        first.setdefault(topic, log_ns)
        last[topic] = log_ns
        count[topic] = count.get(topic, 0) + 1
    return {topic: (n - 1) / ((last[topic] - first[topic]) * 1e-9) if last[topic] > first[topic] else 0.0
            for topic, n in count.items()}


def messages_on(path: str | os.PathLike, key: str, message_type: type[M], gate: Any = None
                ) -> list[tuple[int, M]]:
    """(log_time_ns, message) of every well-formed `message_type` message recorded on `key`, in file order. With
    `gate` (a `hfmpc.common.inbound.InboundGate`) only those it admits at their receive time, as the receiving service's
    own gate would have: a hostile message in the log is counted there, not used."""
    if message_type not in MESSAGE_TYPES:
        raise InputError("message_type", message_type, "not a message type")
    if gate is not None:
        admitted = ((log_ns, gate.admit_bytes(topic, payload, message_type, now_ns=log_ns))
                    for topic, log_ns, payload in read_raw_messages(path) if topic == key)
        return [(log_ns, msg) for log_ns, msg in admitted if msg is not None]
    return [(log_ns, value) for topic, log_ns, value in read_messages(path)
            if topic == key and isinstance(value, message_type)]
