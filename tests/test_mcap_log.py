"""hfmpc.common.mcap_log on files written here with the bare `mcap` Writer (not the recorder): decoding per channel
(msgpack, JSON, protobuf), file order, truncation at any byte, damage and bad paths, rates, and the pose/plan array
views (hfmpc.common.log_arrays)."""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from foxglove.messages import PoseInFrame
from mcap.writer import CompressionType, Writer

from hfmpc.common import messages as m
from hfmpc.common import viz_scene as viz
from hfmpc.common.errors import InputError
from hfmpc.common.log_arrays import accepted_plans, poses
from hfmpc.common.mcap_log import (LoggedMessage, channels, is_complete, merge_logs, messages_on, read_messages,
                                   read_raw_messages, schema_name, topic_rates, viz_topic)
from foxglove_decode import decoded
from test_recorder import T0_NS, plan, pose

_SCHEMA_DATA = {"json": ("jsonschema", b'{"type":"object"}'),
                "protobuf": ("protobuf", PoseInFrame.get_schema().data),   # a FileDescriptorSet of PoseInFrame
                "msgpack": ("", b"")}


def write_log(path: Path, entries: list[tuple[str, str, str, bytes, int]], chunk_size: int = 1024,
              finish: bool = True) -> bytes:
    """entries: (topic, message encoding, schema name ("" = none), data, log ns). Returns the file bytes."""
    buffer = io.BytesIO()
    writer = Writer(buffer, chunk_size=chunk_size, compression=CompressionType.ZSTD)
    writer.start()
    schema_ids: dict[tuple[str, str], int] = {}
    channel_ids: dict[str, int] = {}
    for topic, encoding, schema, data, log_ns in entries:
        if topic not in channel_ids:
            if schema and (schema, encoding) not in schema_ids:
                schema_ids[schema, encoding] = writer.register_schema(schema, *_SCHEMA_DATA.get(encoding, ("", b"")))
            channel_ids[topic] = writer.register_channel(topic, encoding, schema_ids.get((schema, encoding), 0))
        writer.add_message(channel_ids[topic], log_time=log_ns, data=data, publish_time=log_ns)
    if finish:
        writer.finish()
    else:
        writer.flush()
    path.write_bytes(buffer.getvalue())
    return buffer.getvalue()


def record_offsets(data: bytes) -> dict[int, list[int]]:
    """Offsets of the top-level records by opcode (framing: opcode u8, length u64 little-endian, body)."""
    out: dict[int, list[int]] = {}
    pos = 8
    while pos + 9 <= len(data):
        out.setdefault(data[pos], []).append(pos)
        pos += 9 + int.from_bytes(data[pos + 1: pos + 9], "little")
    return out


def mixed_entries() -> list[tuple[str, str, str, bytes, int]]:
    return [
        ("hfmpc/cf1/mocap/pose", "msgpack", "hfmpc.Pose", m.encode(pose(1, T0_NS)), T0_NS + 30),
        ("hfmpc/cf1/validator/accepted", "msgpack", "hfmpc.Trajectory", m.encode(plan(1, T0_NS)), T0_NS + 10),
        ("hfmpc/cf1/mocap/pose", "msgpack", "hfmpc.Pose", b"\x93\x01\x02", T0_NS + 20),       # malformed
        ("hfmpc/x/unknown", "msgpack", "", m.encode(pose(2, T0_NS)), T0_NS + 40),            # no schema
        ("viz/thing", "json", "foxglove.PoseInFrame", b'{"frame_id": "world"}', T0_NS + 50),
        ("viz/bad", "json", "foxglove.PoseInFrame", b"{not json", T0_NS + 60),
        ("other/cbor", "cbor", "", b"\xa0", T0_NS + 70),
        ("viz/pose", "protobuf", "foxglove.PoseInFrame", viz.pose_in_frame(pose(1, T0_NS)).encode(), T0_NS + 80),
        ("viz/pose", "protobuf", "foxglove.PoseInFrame", b"\xff\xff\xff", T0_NS + 90),            # corrupt
        ("viz/unnamed", "protobuf", "foxglove.Grid", b"", T0_NS + 100),      # the schema does not describe it
    ]


def test_each_channel_decodes_by_its_encoding_and_schema_in_file_order(tmp_path):
    path = tmp_path / "mixed.mcap"
    write_log(path, mixed_entries())
    got = list(read_messages(path))
    assert all(isinstance(r, LoggedMessage) for r in got)
    assert [(r.topic, r.log_time_ns) for r in got] == [(e[0], e[4]) for e in mixed_entries()]  # not time order
    values = [r.value for r in got]
    assert values[0] == pose(1, T0_NS) and values[1] == plan(1, T0_NS)
    assert values[2] == b"\x93\x01\x02"                    # malformed: raw
    assert values[3] == m.encode(pose(2, T0_NS))           # no schema: raw, undecoded
    assert values[4] == {"frame_id": "world"} and values[5] == b"{not json" and values[6] == b"\xa0"
    assert values[7] == decoded(viz.pose_in_frame(pose(1, T0_NS))) and values[7].frame_id == "world"
    assert values[8] == b"\xff\xff\xff" and values[9] == b""
    found = channels(path)
    assert found["hfmpc/cf1/mocap/pose"].schema_name == "hfmpc.Pose"
    assert found["hfmpc/x/unknown"].schema_name == "" and found["viz/thing"].schema_encoding == "jsonschema"


def test_any_cut_reads_a_prefix_of_whole_records(tmp_path):
    path = tmp_path / "whole.mcap"
    entries = [("hfmpc/cf1/mocap/pose", "msgpack", "hfmpc.Pose", m.encode(pose(k, T0_NS + k)), T0_NS + k)
               for k in range(120)]
    data = write_log(path, entries, chunk_size=2048)
    assert is_complete(path)
    full = [r.value.seq for r in read_messages(path)]
    assert full == list(range(120))
    cut_path = tmp_path / "cut.mcap"
    counts = []
    for cut in range(0, len(data), 97):
        cut_path.write_bytes(data[:cut])
        assert not is_complete(cut_path)
        seqs = [r.value.seq for r in read_messages(cut_path)]
        assert seqs == full[:len(seqs)], cut
        counts.append(len(seqs))
        assert set(channels(cut_path)) <= {"hfmpc/cf1/mocap/pose"}
    assert counts == sorted(counts) and counts[0] == 0 and 0 < counts[-1] <= 120
    # an unfinished file (writer flushed, never finished) holds everything flushed
    write_log(cut_path, entries, chunk_size=2048, finish=False)
    assert not is_complete(cut_path) and [r.value.seq for r in read_messages(cut_path)] == full


def test_bad_paths_and_damaged_files_raise_input_errors(tmp_path):
    for bad in (tmp_path / "missing.mcap", tmp_path, 42):
        with pytest.raises(InputError) as info:
            list(read_messages(bad))
        assert info.value.field == "path"
    text = tmp_path / "text.mcap"
    text.write_text("hello, not an mcap file")
    for reader in (read_messages, channels):
        with pytest.raises(InputError, match="bad magic"):
            list(reader(text))
    path = tmp_path / "good.mcap"
    data = bytearray(write_log(path, [("hfmpc/cf1/mocap/pose", "msgpack", "hfmpc.Pose",
                                       m.encode(pose(k, T0_NS)), T0_NS + k) for k in range(60)], chunk_size=4096))
    chunk_at = record_offsets(bytes(data))[0x06][0]      # the first Chunk record
    chunk_length = int.from_bytes(data[chunk_at + 1: chunk_at + 9], "little")
    assert chunk_length > 200
    data[chunk_at + 100: chunk_at + 140] = b"\xff" * 40    # inside its compressed records
    damaged = tmp_path / "damaged.mcap"
    for content in (bytes(data), bytes(data[:-1])):    # read through the summary, and linearly
        damaged.write_bytes(content)
        with pytest.raises(InputError, match="not a readable MCAP log"):
            list(read_messages(damaged))


def test_empty_and_magic_only_files_hold_no_messages(tmp_path):
    path = tmp_path / "empty.mcap"
    for content in (b"", b"\x89MC", b"\x89MCAP0\r\n"):
        path.write_bytes(content)
        assert list(read_messages(path)) == [] and channels(path) == {} and not is_complete(path)


def test_topic_rates_are_count_over_span(tmp_path):
    path = tmp_path / "rates.mcap"
    entries = [("a", "json", "", b"{}", T0_NS + k * 20_000_000) for k in range(51)]        # 50 Hz for 1 s
    entries += [("b", "json", "", b"{}", T0_NS + k * 400_000_000) for k in range(6)]       # 2.5 Hz
    entries += [("once", "json", "", b"{}", T0_NS)]
    write_log(path, entries)
    rates = topic_rates(path)
    assert rates == {"a": pytest.approx(50.0, rel=1e-12), "b": pytest.approx(2.5, rel=1e-12), "once": 0.0}


def test_pose_and_plan_arrays(tmp_path):
    path = tmp_path / "arrays.mcap"
    entries = [("hfmpc/cf1/mocap/pose", "msgpack", "hfmpc.Pose", m.encode(pose(k, T0_NS + k * 10)), T0_NS + k * 11)
               for k in range(5)]
    entries += [("hfmpc/cf2/mocap/pose", "msgpack", "hfmpc.Pose", m.encode(pose(99, T0_NS)), T0_NS)]
    entries += [("hfmpc/cf1/mocap/pose", "msgpack", "hfmpc.Pose", b"junk", T0_NS + 100)]
    entries += [("hfmpc/cf1/validator/accepted", "msgpack", "hfmpc.Trajectory",
                 m.encode(plan(k, T0_NS + k, stages=10 + k)), T0_NS + k) for k in range(3)]
    write_log(path, entries)
    track = poses(path)
    assert len(track) == 5
    assert track.seq.tolist() == list(range(5)) and track.log_ns.tolist() == [T0_NS + k * 11 for k in range(5)]
    assert track.stamp_ns.tolist() == [T0_NS + k * 10 for k in range(5)]
    assert track.capture_ns.tolist() == [T0_NS + k * 10 - 2_000_000 for k in range(5)]
    assert np.array_equal(track.position_m, np.array([pose(k, T0_NS).position_m for k in range(5)]))
    assert np.array_equal(track.orientation_xyzw, np.array([pose(k, T0_NS).orientation_xyzw for k in range(5)]))
    assert track.velocity_mps.shape == (5, 3)
    assert poses(path, vehicle="cf2").seq.tolist() == [99]
    empty = poses(path, vehicle="cf3")
    assert len(empty) == 0 and empty.position_m.shape == (0, 3)
    plans = accepted_plans(path)
    assert len(plans) == 3 and plans.plan_id.tolist() == [0, 1, 2]
    assert [j.shape for j in plans.jerk_mps3] == [(10, 3), (11, 3), (12, 3)]
    assert np.array_equal(plans.x0, np.array([plan(k, T0_NS).x0 for k in range(3)]))
    assert plans.t0_ns.tolist() == [T0_NS + k for k in range(3)] and plans.dt_s.tolist() == [0.05] * 3
    assert plans.committed_stages.tolist() == [2, 2, 2] and plans.messages[1] == plan(1, T0_NS + 1, stages=11)
    with pytest.raises(InputError):
        messages_on(path, "hfmpc/cf1/mocap/pose", dict)
    with pytest.raises(InputError) as info:
        poses(path, vehicle="a/b")
    assert info.value.field == "vehicle"


def test_layout_names():
    assert schema_name(m.Pose) == "hfmpc.Pose" and schema_name(m.Status) == "hfmpc.Status"
    assert viz_topic("cf1", "planned_path") == "viz/cf1/planned_path"
    with pytest.raises(InputError):
        viz_topic("cf1", "trail")
    with pytest.raises(InputError):
        viz_topic("c*", "vehicle")
    with pytest.raises(InputError):
        schema_name(json.JSONDecoder)


def test_merge_writes_once_what_two_overlapping_segments_hold(tmp_path):
    """A standby recorder's segment begins with the seconds before the first recorder's death: the same payloads,
    received a little earlier or later. The merge keeps one copy of each (the first in log time), keeps repeats
    within one segment, and the liveliness changes both recorders saw (their JSON differs by its receive stamp)
    once."""
    def live(key: str, alive: bool, t_ns: int) -> tuple:
        data = json.dumps({"key": key, "alive": alive, "stamp_ns": t_ns}).encode()
        return ("liveliness", "json", "hfmpc.Liveliness", data, t_ns)

    def pose_at(k: int, t_ns: int) -> tuple:
        return ("hfmpc/cf1/mocap/pose", "msgpack", "hfmpc.Pose", m.encode(pose(k, T0_NS + k)), t_ns)

    first = [pose_at(k, T0_NS + k * 10_000_000) for k in range(10)] + [live("hfmpc/cf1/planner/alive", False,
                                                                           T0_NS + 95_000_000)]
    first.append(pose_at(9, T0_NS + 96_000_000))        # a repeat inside one segment is the log's to keep
    # the standby saw poses 5..9 too (1 ms earlier or later), the planner's death, then what came after
    second = [pose_at(k, T0_NS + k * 10_000_000 + (-1) ** k * 1_000_000) for k in range(5, 10)]
    second += [live("hfmpc/cf1/planner/alive", False, T0_NS + 95_300_000)]
    second += [pose_at(k, T0_NS + k * 10_000_000) for k in range(10, 15)]
    write_log(tmp_path / "a.mcap", first)
    write_log(tmp_path / "b.mcap", second)
    count = merge_logs([tmp_path / "a.mcap", tmp_path / "b.mcap"], tmp_path / "merged.mcap")
    merged = list(read_raw_messages(tmp_path / "merged.mcap"))
    assert count == len(merged) == 15 + 1 + 1
    poses_seen = [m.decode(r.value, m.Pose).seq for r in merged if r.topic == "hfmpc/cf1/mocap/pose"]
    assert sorted(poses_seen) == sorted([*range(15), 9])
    assert sum(r.topic == "liveliness" for r in merged) == 1
    times = [r.log_time_ns for r in merged]
    assert times == sorted(times)
    # the first copy in time: pose 5 (odd k are 1 ms early in b, even ones 1 ms late) comes from a, pose 7 from b
    t = {m.decode(r.value, m.Pose).seq: r.log_time_ns for r in merged if r.topic == "hfmpc/cf1/mocap/pose"}
    assert t[6] == T0_NS + 60_000_000 and t[7] == T0_NS + 69_000_000


def test_merge_keeps_every_message_of_complete_and_cut_segments_in_log_time_order(tmp_path):
    """The segments of a restarted recorder: the first cut short by its kill, the second complete; both carry the
    same channels. The merge holds each segment's readable messages, sorted by log time, with channels intact."""
    entries = mixed_entries()
    first = write_log(tmp_path / "a.mcap", entries, chunk_size=64, finish=False)
    cut = len(first) - 5                                         # the last record half-written
    (tmp_path / "a.mcap").write_bytes(first[:cut])
    # the second recorder's messages are others (published later): a segment byte for byte like the first would
    # be the same messages recorded twice, which the merge writes once (next test)
    later = [(topic, enc, schema, data + b"\x00", log_ns + 1000) for topic, enc, schema, data, log_ns in entries]
    write_log(tmp_path / "b.mcap", later)
    expected = sorted([*read_raw_messages(tmp_path / "a.mcap"), *read_raw_messages(tmp_path / "b.mcap")],
                      key=lambda msg: msg.log_time_ns)
    assert len(expected) > len(entries), "the cut segment should still hold some messages"
    count = merge_logs([tmp_path / "a.mcap", tmp_path / "b.mcap"], tmp_path / "merged.mcap")
    assert count == len(expected) and is_complete(tmp_path / "merged.mcap")
    assert list(read_raw_messages(tmp_path / "merged.mcap")) == expected
    assert {t: (c.message_encoding, c.schema_name) for t, c in channels(tmp_path / "merged.mcap").items()} == \
        {t: (c.message_encoding, c.schema_name) for t, c in channels(tmp_path / "b.mcap").items()}
    assert not (tmp_path / "merged.mcap.partial").exists()
