"""McapRecorder (library, no Zenoh): raw round trip of every logged message type read back by the independent
reader, channel/schema layout, counters, chunking by size and by time, and truncated files losing ≤ ~1 s."""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np
import pytest
from foxglove.messages import PoseInFrame, SceneUpdate
from mcap.reader import make_reader

from hfmpc.common import messages as m
from hfmpc.common.errors import InputError
from hfmpc.common.mcap_log import channels, is_complete, read_messages, topic_rates
from hfmpc.common.scene import load_scene
from hfmpc.services.recorder.recorder import MAX_KEYED_COUNTERS, McapRecorder
from foxglove_decode import decoder, xyz
from scene_texts import UNIT_SCENE

T0_NS = 1_700_000_000_000_000_000   # a wall-clock epoch for the synthetic flights



@pytest.fixture
def scene(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(UNIT_SCENE)
    return load_scene(path)


# ------------------------------------------------------------------------------------------------ sample messages

def pose(i: int, stamp_ns: int) -> m.Pose:
    return m.Pose(stamp_ns=stamp_ns, seq=i, capture_ns=stamp_ns - 2_000_000,
                  position_m=[0.5 + 0.01 * i, 0.1 * np.sin(0.05 * i), 1.0],
                  orientation_xyzw=[0.0, 0.0, np.sin(0.01 * i), np.cos(0.01 * i)], velocity_mps=[1.0, 0.0, 0.0])


def plan(i: int, stamp_ns: int, stages: int = 12) -> m.Trajectory:
    jerk = np.column_stack([np.linspace(-1, 1, stages), np.full(stages, 0.5), np.cos(np.arange(stages))])
    return m.Trajectory(stamp_ns=stamp_ns, seq=i, plan_id=i, epoch_ns=T0_NS, t0_ns=stamp_ns, dt_s=0.05,
                        x0=np.array([0.5, 0.0, 1.0, 0.8, 0.1, 0.0, 0.2, 0.0, -0.1]) + 0.01 * i, jerk_mps3=jerk,
                        committed_stages=2, method="hf", solve_ms=0.4, x0_source="reference")


def verdict(i: int, stamp_ns: int) -> m.Verdict:
    accepted = i % 4 != 3
    return m.Verdict(stamp_ns=stamp_ns, seq=i, plan_id=i, accepted=accepted,
                     failed=() if accepted else ("speed",), worst={"speed": 1.2 + 0.01 * i}, check_ms=0.2)


def setpoint(i: int, stamp_ns: int) -> m.Setpoint:
    return m.Setpoint(stamp_ns=stamp_ns, seq=i, t_ns=stamp_ns, plan_id=i // 10, mode="track",
                      position_m=[0.5 + 0.01 * i, 0.0, 1.0], velocity_mps=[1.0, 0.0, 0.0],
                      acceleration_mps2=[0.0, 0.1, 0.0], yaw_rad=0.0, body_rate_radps=[0.0, 0.0, 0.01])


def goal(i: int, stamp_ns: int) -> m.Goal:
    return m.Goal(stamp_ns=stamp_ns, seq=i, center_m=[3.5, 0.0, 1.0], radius_m=0.25, field_id="arena-hf")


def status(i: int, stamp_ns: int, service: str = "planner") -> m.Status:
    return m.Status(stamp_ns=stamp_ns, seq=i, service=service, state="ok", counters={"cycles": i}, fault="")


def flight_schedule(seconds: float, vehicle: str = "cf1") -> list[tuple[float, str, m.Message]]:
    """(time s, key, message) of a synthetic flight: poses and setpoints at 100 Hz, planner traffic at 10 Hz,
    status at 1 Hz, one goal."""
    out = []
    for k in range(int(round(seconds * 100))):
        t = k / 100.0
        stamp = T0_NS + k * 10_000_000
        out.append((t, f"hfmpc/{vehicle}/mocap/pose", pose(k, stamp)))
        out.append((t, f"hfmpc/{vehicle}/crazyflie/setpoint", setpoint(k, stamp)))
        if k % 10 == 0:
            out.append((t, f"hfmpc/{vehicle}/planner/candidate", plan(k // 10, stamp)))
            out.append((t, f"hfmpc/{vehicle}/validator/verdict", verdict(k // 10, stamp)))
            out.append((t, f"hfmpc/{vehicle}/validator/accepted", plan(k // 10, stamp)))
        if k % 100 == 0:
            out.append((t, f"hfmpc/{vehicle}/planner/status", status(k // 100, stamp)))
        if k == 5:
            out.append((t, f"hfmpc/{vehicle}/mission/goal", goal(0, stamp)))
    return out


class SimClock:
    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


def raw_records(path: Path) -> list[tuple[str, int, int, int, bytes, str]]:
    """(topic, log_time, publish_time, sequence, data, schema name) of every message, read with mcap directly."""
    with open(path, "rb") as f:
        return [(c.topic, msg.log_time, msg.publish_time, msg.sequence, msg.data, s.name if s else "")
                for s, c, msg in make_reader(f).iter_messages(log_time_order=False)]


# ------------------------------------------------------------------------------------------------ round trip

SCHEMA_BY_LAST_CHUNK = {"pose": "hfmpc.Pose", "candidate": "hfmpc.Trajectory", "verdict": "hfmpc.Verdict",
                        "accepted": "hfmpc.Trajectory", "setpoint": "hfmpc.Setpoint", "goal": "hfmpc.Goal",
                        "status": "hfmpc.Status"}


def test_every_logged_type_round_trips_raw_and_decoded(tmp_path, scene, caplog):
    caplog.set_level(logging.WARNING, logger="hfmpc.recorder")
    path = tmp_path / "flight.mcap"
    sent = []      # (key, payload, log_ns, message or None)
    msgs = [("hfmpc/cf1/mocap/pose", pose(1, T0_NS)), ("hfmpc/cf1/planner/candidate", plan(1, T0_NS + 1)),
            ("hfmpc/cf1/validator/verdict", verdict(3, T0_NS + 2)),
            ("hfmpc/cf1/validator/accepted", plan(2, T0_NS + 3)),
            ("hfmpc/cf1/crazyflie/setpoint", setpoint(4, T0_NS + 4)), ("hfmpc/cf1/mission/goal", goal(5, T0_NS + 5)),
            ("hfmpc/cf1/planner/status", status(6, T0_NS + 6)),
            ("hfmpc/cf1/validator/status", status(7, T0_NS + 7, "validator"))]
    with McapRecorder(path, scene) as rec:
        for i, (key, msg) in enumerate(msgs):
            log_ns = T0_NS + 1_000_000 * (i + 1)
            payload = m.encode(msg)
            assert rec.record(key, payload, log_ns) == msg
            sent.append((key, payload, log_ns, msg))
        for key, payload in (("hfmpc/cf1/mocap/pose", b"\xc1 not msgpack"),
                             ("hfmpc/cf1/validator/verdict", m.encode(pose(9, T0_NS))),  # wrong type on the key
                             ("hfmpc/elsewhere/custom", b"\x01\x02"),                    # outside the table
                             ("hfmpc/cf1/mocap/pose", b"")):                             # e.g. a DELETE sample
            log_ns = T0_NS + 1_000_000 * (len(sent) + 1)
            assert rec.record(key, payload, log_ns) is None
            sent.append((key, payload, log_ns, None))
        rec.record_liveliness("hfmpc/cf1/planner/alive", True, T0_NS + 50_000_000)
        rec.record_liveliness("hfmpc/cf1/planner/alive", False, T0_NS + 60_000_000)
        counts = rec.counts()
    assert is_complete(path)

    raw = [r for r in raw_records(path) if r[0].startswith("hfmpc/")]
    assert len(raw) == len(sent)
    for (topic, log_ns, publish_ns, sequence, data, schema), (key, payload, sent_ns, msg) in zip(raw, sent):
        assert (topic, log_ns, data) == (key, sent_ns, payload)     # byte-identical, at the receive time
        assert publish_ns == (msg.stamp_ns if msg else sent_ns)
        assert sequence == (msg.seq if msg else 0)
        assert schema == ("" if key == "hfmpc/elsewhere/custom" else SCHEMA_BY_LAST_CHUNK[key.rsplit("/", 1)[1]])

    decoded = [r for r in read_messages(path) if r.topic.startswith("hfmpc/")]
    assert [(r.topic, r.log_time_ns) for r in decoded] == [(k, t) for k, _p, t, _m in sent]
    for record, (_key, payload, _t, msg) in zip(decoded, sent):
        if msg is None:
            assert record.value == payload          # malformed: the raw bytes come back
        else:
            assert type(record.value) is type(msg) and record.value == msg
    alive = [r.value for r in read_messages(path) if r.topic == "liveliness"]
    assert alive == [{"key": "hfmpc/cf1/planner/alive", "alive": True, "stamp_ns": T0_NS + 50_000_000},
                     {"key": "hfmpc/cf1/planner/alive", "alive": False, "stamp_ns": T0_NS + 60_000_000}]

    assert counts["recorded"] == 12 and counts["malformed"] == 3 and counts["unknown_key"] == 1
    malformed_logs = [r.getMessage() for r in caplog.records if "malformed" in r.getMessage()]
    assert len(malformed_logs) == 3 and "on hfmpc/cf1/validator/verdict raw: Verdict.type" in malformed_logs[1]
    assert counts["hfmpc/cf1/mocap/pose"] == 3 and counts["hfmpc/cf1/validator/verdict"] == 2
    assert counts["liveliness"] == 2
    # 1 PoseInFrame + 1 executed path (the first pose) + 1 planned path + 1 goal
    assert counts["viz"] == 4


def test_channels_and_schemas_are_the_documented_layout(tmp_path, scene):
    path = tmp_path / "layout.mcap"
    with McapRecorder(path, scene) as rec:
        for t, key, msg in flight_schedule(0.3):
            rec.record(key, m.encode(msg), T0_NS + int(t * 1e9))
        rec.record("hfmpc/other/raw", b"xyz", T0_NS)
        rec.record_liveliness("hfmpc/cf1/planner/alive", True, T0_NS)
    found = channels(path)
    raw_expected = {"hfmpc/cf1/mocap/pose": "hfmpc.Pose", "hfmpc/cf1/crazyflie/setpoint": "hfmpc.Setpoint",
                    "hfmpc/cf1/planner/candidate": "hfmpc.Trajectory", "hfmpc/cf1/validator/verdict": "hfmpc.Verdict",
                    "hfmpc/cf1/validator/accepted": "hfmpc.Trajectory", "hfmpc/cf1/planner/status": "hfmpc.Status",
                    "hfmpc/cf1/mission/goal": "hfmpc.Goal", "hfmpc/other/raw": ""}
    viz_expected = {"viz/scene": SceneUpdate, "viz/cf1/vehicle": PoseInFrame, "viz/cf1/executed_path": SceneUpdate,
                    "viz/cf1/planned_path": SceneUpdate, "viz/cf1/goal": SceneUpdate}
    assert set(found) == set(raw_expected) | set(viz_expected) | {"liveliness"}
    for topic, schema in raw_expected.items():
        info = found[topic]
        assert (info.message_encoding, info.schema_name, info.schema_encoding, info.schema_data) == (
            "msgpack", schema, "", b"")
    for topic, message in viz_expected.items():
        info = found[topic]
        name = f"foxglove.{message.__name__}"
        assert (info.message_encoding, info.schema_name, info.schema_encoding) == ("protobuf", name, "protobuf")
        assert info.schema_data == message.get_schema().data      # the SDK's FileDescriptorSet, as it is
        assert decoder(name, info.schema_data)(b"").DESCRIPTOR.full_name == name
    liveliness = found["liveliness"]
    assert (liveliness.message_encoding, liveliness.schema_name, liveliness.schema_encoding) == (
        "json", "hfmpc.LivelinessChange", "jsonschema")
    assert json.loads(liveliness.schema_data)["title"] == "hfmpc.LivelinessChange"


def test_the_scene_is_written_once_at_start(tmp_path, scene):
    path = tmp_path / "scene.mcap"
    with McapRecorder(path, scene, wall_clock_ns=lambda: T0_NS - 5) as rec:
        for t, key, msg in flight_schedule(0.5):
            rec.record(key, m.encode(msg), T0_NS + int(t * 1e9))
    records = list(read_messages(path))
    scene_msgs = [r for r in records if r.topic == "viz/scene"]
    assert len(scene_msgs) == 1 and records[0].topic == "viz/scene" and scene_msgs[0].log_time_ns == T0_NS - 5
    entities = {e.id: e for e in scene_msgs[0].value.entities}
    assert set(entities) == {"obstacles", "workspace", "goal"}
    cubes = entities["obstacles"].cubes
    assert len(cubes) == len(scene.obstacles_lo) == 2
    for cube, lo, hi in zip(cubes, scene.obstacles_lo, scene.obstacles_hi):
        assert xyz(cube.pose.position) == pytest.approx((lo + hi) / 2)
        assert xyz(cube.size) == pytest.approx(hi - lo)
    sphere = entities["goal"].spheres[0]
    assert xyz(sphere.pose.position) == pytest.approx(scene.goal.center)
    assert xyz(sphere.size) == pytest.approx([2 * scene.goal.radius] * 3)
    with open(path, "rb") as f:
        meta = list(make_reader(f).iter_metadata())
    assert meta[0].name == "hfmpc.scene" and meta[0].metadata["content_hash"] == scene.content_hash


def test_without_a_scene_there_is_no_scene_channel(tmp_path):
    path = tmp_path / "noscene.mcap"
    with McapRecorder(path) as rec:
        rec.record("hfmpc/cf1/mocap/pose", m.encode(pose(0, T0_NS)), T0_NS)
    assert "viz/scene" not in channels(path) and "viz/cf1/vehicle" in channels(path)


# ------------------------------------------------------------------------------------------------ counters

def test_status_counters_stay_within_what_a_status_message_holds(tmp_path):
    with McapRecorder(tmp_path / "many.mcap") as rec:
        for k in range(MAX_KEYED_COUNTERS + 40):
            rec.record(f"hfmpc/v{k}/mocap/pose", m.encode(pose(k, T0_NS)), T0_NS + k)
        rec.record("hfmpc/" + "x" * 80 + "/mocap/pose", m.encode(pose(0, T0_NS)), T0_NS + 10_000)
        counts = rec.counts()
    keyed = [name for name in counts if "/" in name]
    assert len(keyed) == MAX_KEYED_COUNTERS
    assert counts["other_keys"] == 41 and counts["recorded"] == MAX_KEYED_COUNTERS + 41
    status_msg = m.Status(stamp_ns=1, seq=1, service="recorder", state="ok", counters=counts, fault="")
    assert m.decode(m.encode(status_msg), m.Status).counters == counts


def test_unlogged_topics_are_counted_not_written(tmp_path):
    path = tmp_path / "unlogged.mcap"
    with McapRecorder(path) as rec:
        assert rec.record("hfmpc/field/arena/query", b"\x80", T0_NS) is None
        rec.record("hfmpc/cf1/mocap/pose", m.encode(pose(0, T0_NS)), T0_NS)
        counts = rec.counts()
    assert counts["not_logged"] == 1 and counts["recorded"] == 1
    assert "hfmpc/field/arena/query" not in channels(path)


# ------------------------------------------------------------------------------------------------ bad input

def test_bad_arguments_raise_input_errors_naming_them(tmp_path):
    cases = [
        (lambda: McapRecorder(tmp_path / "missing-dir" / "x.mcap"), "path"),
        (lambda: McapRecorder(123), "path"),
        (lambda: McapRecorder(tmp_path / "a.mcap", chunk_size=10), "chunk_size"),
        (lambda: McapRecorder(tmp_path / "a.mcap", chunk_size=True), "chunk_size"),
        (lambda: McapRecorder(tmp_path / "a.mcap", flush_period_s=float("nan")), "flush_period_s"),
        (lambda: McapRecorder(tmp_path / "a.mcap", flush_period_s=0), "flush_period_s"),
        (lambda: McapRecorder(tmp_path / "a.mcap", scene="scene.toml"), "scene"),
    ]
    for make, field in cases:
        with pytest.raises(InputError) as info:
            make()
        assert info.value.field == field
    rec = McapRecorder(tmp_path / "ok.mcap")
    for call, field in ((lambda: rec.record("", b"", 1), "key"), (lambda: rec.record(7, b"", 1), "key"),
                        (lambda: rec.record("hfmpc/cf1/mocap/pose", "text", 1), "payload"),
                        (lambda: rec.record("hfmpc/cf1/mocap/pose", b"", -1), "log_time_ns"),
                        (lambda: rec.record("hfmpc/cf1/mocap/pose", b"", 1.5), "log_time_ns"),
                        (lambda: rec.record_liveliness("hfmpc/cf1/x/alive", 1, 1), "alive")):
        with pytest.raises(InputError) as info:
            call()
        assert info.value.field == field
    rec.finish()
    rec.finish()        # idempotent
    with pytest.raises(InputError, match="already finished"):
        rec.record("hfmpc/cf1/mocap/pose", m.encode(pose(0, T0_NS)), T0_NS)


# ------------------------------------------------------------------------------------------------ durability

def test_a_quiet_stream_is_flushed_by_time(tmp_path):
    clock = SimClock()
    path = tmp_path / "quiet.mcap"
    rec = McapRecorder(path, flush_period_s=0.5, clock=clock)
    header_size = os.path.getsize(path)
    assert header_size > 8 and rec.seconds_until_flush() is None
    rec.record("hfmpc/cf1/mocap/pose", m.encode(pose(0, T0_NS)), T0_NS)
    assert os.path.getsize(path) == header_size           # still in the open chunk
    clock.now_s = 0.3
    assert rec.seconds_until_flush() == pytest.approx(0.2)
    assert not rec.flush_if_due() and os.path.getsize(path) == header_size
    clock.now_s = 0.5
    assert rec.flush_if_due() and os.path.getsize(path) > header_size
    assert rec.seconds_until_flush() is None and not rec.flush_if_due()
    assert [r.topic for r in read_messages(path)] == ["hfmpc/cf1/mocap/pose", "viz/cf1/vehicle",
                                                      "viz/cf1/executed_path"]
    rec.finish()


def test_chunks_are_closed_by_size_and_by_time(tmp_path):
    clock = SimClock()
    path = tmp_path / "chunks.mcap"
    chunk_size = 16 * 1024
    with McapRecorder(path, flush_period_s=0.5, chunk_size=chunk_size, clock=clock) as rec:
        for t, key, msg in flight_schedule(3.0):       # ~40 kB/s: chunks close on size, every ~0.3 s
            clock.now_s = t
            rec.record(key, m.encode(msg), T0_NS + int(t * 1e9))
        for k in range(30):                            # 10 Hz: chunks close on time, every 0.5 s
            clock.now_s = t = 3.0 + 0.1 * k
            rec.record("hfmpc/cf1/validator/verdict", m.encode(verdict(k, T0_NS)), T0_NS + int(t * 1e9))
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    spans_s = [(c.message_end_time - c.message_start_time) * 1e-9 for c in summary.chunk_indexes]
    sizes = [c.uncompressed_size for c in summary.chunk_indexes]
    biggest_record = max(len(r[4]) for r in raw_records(path)) + 31      # + a message record's header
    schema_bytes = sum(len(s.data) + len(s.name) + 32 for s in summary.schemas.values())
    channel_bytes = sum(len(c.topic) + 64 for c in summary.channels.values())
    assert sizes[0] <= chunk_size + biggest_record + schema_bytes + channel_bytes     # the first holds the schemas
    assert max(sizes[1:]) <= chunk_size + biggest_record
    assert max(spans_s) <= 0.5 + 1e-9
    assert sum(s >= 0.35 for s in spans_s[-5:]) >= 4      # the 10 Hz tail closed on time, not size
    print(f"{len(sizes)} chunks, sizes {min(sizes)}..{max(sizes)} B, spans up to {max(spans_s):.2f} s")


def write_flight(path: Path, seconds: float) -> tuple[list[tuple[str, int, int]], list[tuple[float, int]]]:
    """Record a synthetic flight on a simulated clock; returns the (key, log_ns, seq) written and, after each
    call, (time s, bytes in the file): what a kill -9 at that moment would leave."""
    clock = SimClock()
    written, sizes = [], []
    with McapRecorder(path, clock=clock, chunk_size=32 * 1024, flush_period_s=0.5) as rec:
        for t, key, msg in flight_schedule(seconds):
            clock.now_s = t
            rec.record(key, m.encode(msg), T0_NS + int(round(t * 1e9)))
            written.append((key, T0_NS + int(round(t * 1e9)), msg.seq))
            sizes.append((t, os.path.getsize(path)))
    return written, sizes


def test_truncated_files_read_up_to_the_last_chunk_and_lose_at_most_a_second(tmp_path):
    path = tmp_path / "full.mcap"
    written, sizes = write_flight(path, seconds=4.0)
    data = path.read_bytes()
    rng = np.random.default_rng(4)
    cuts = sorted({0, 1, 7, 8, 9, 100, len(data) - 1, *rng.integers(0, len(data), 30).tolist()})
    size_at = np.array([s for _t, s in sizes])
    time_at = np.array([t for t, _s in sizes])
    worst_loss_s = 0.0
    cut_path = tmp_path / "cut.mcap"
    for cut in cuts:
        cut_path.write_bytes(data[:cut])
        assert not is_complete(cut_path)
        got = [(r.topic, r.log_time_ns, r.value.seq) for r in read_messages(cut_path) if r.topic.startswith("hfmpc/")]
        assert got == written[:len(got)], cut          # a prefix, in order, nothing invented
        reached = np.flatnonzero(size_at >= cut)
        if len(reached) == 0:
            continue                                   # beyond what the flight had written before finish()
        kill_s = time_at[reached[0]]                   # the first moment the file held `cut` bytes
        last_s = (got[-1][1] - T0_NS) * 1e-9 if got else -1.0
        must_have = [w for w in written if (w[1] - T0_NS) * 1e-9 <= kill_s - 1.0]
        assert len(got) >= len(must_have), (cut, kill_s, last_s)
        if kill_s >= 1.0:
            worst_loss_s = max(worst_loss_s, kill_s - last_s)
    print(f"{len(cuts)} cuts of {len(data)} B: worst loss {worst_loss_s:.2f} s of messages")
    assert worst_loss_s <= 1.0


def test_the_complete_and_the_truncated_reader_agree(tmp_path):
    path = tmp_path / "full.mcap"
    write_flight(path, seconds=1.5)
    whole = list(read_messages(path))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-1])            # summary intact but no closing magic: read linearly
    assert is_complete(path) and not is_complete(cut)
    assert [(r.topic, r.log_time_ns) for r in read_messages(cut)] == [(r.topic, r.log_time_ns) for r in whole]
    assert all(a.value == b.value for a, b in zip(read_messages(cut), whole))


def test_topic_rates_of_a_recorded_flight(tmp_path):
    path = tmp_path / "rates.mcap"
    write_flight(path, seconds=3.0)
    rates = topic_rates(path)
    expected = {"hfmpc/cf1/mocap/pose": 100.0, "hfmpc/cf1/crazyflie/setpoint": 100.0,
                "hfmpc/cf1/planner/candidate": 10.0, "hfmpc/cf1/validator/verdict": 10.0,
                "hfmpc/cf1/validator/accepted": 10.0, "hfmpc/cf1/planner/status": 1.0,
                "hfmpc/cf1/mission/goal": 0.0, "viz/cf1/vehicle": 100.0, "viz/cf1/planned_path": 10.0}
    for topic, hz in expected.items():
        assert rates[topic] == pytest.approx(hz, rel=1e-9), topic
    assert 1.9 <= rates["viz/cf1/executed_path"] <= 2.1       # re-sent every 0.5 s of receive time
