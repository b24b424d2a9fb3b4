"""The recorder's intake (hfmpc.services.recorder.__main__.Intake) without a network: a standby keeps the last
seconds of what it receives, hands them to the writer first and in order once it records, then everything live;
floods are screened before anything is kept."""
from __future__ import annotations

import logging
import threading
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh

from hfmpc.common import messages as m
from hfmpc.common import runtime as rt
from hfmpc.services.recorder.__main__ import Intake


class Payload:
    def __init__(self, data: bytes):
        self._data = data

    def __len__(self) -> int:
        return len(self._data)

    def to_bytes(self) -> bytes:
        return self._data


class Sample:
    def __init__(self, key: str, payload: bytes):
        self.key_expr = key
        self.payload = Payload(payload)


class CollectingWriter:
    def __init__(self):
        self.items: list[tuple] = []

    def offer(self, item: tuple) -> None:
        self.items.append(item)


def context() -> SimpleNamespace:
    log = logging.getLogger("hfmpc.test-recorder-intake")
    return SimpleNamespace(counters=rt.Counters(log), log=log, stop=threading.Event())


def pose_payload(seq: int) -> bytes:
    return m.encode(m.Pose(stamp_ns=1_700_000_000_000_000_000 + seq, seq=seq, capture_ns=1_700_000_000_000_000_000 + seq,
                           position_m=np.zeros(3), orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
                           velocity_mps=np.zeros(3)))


def test_a_standby_keeps_only_the_last_seconds_and_hands_them_over_first(monkeypatch):
    clock = {"ns": 0}
    monkeypatch.setattr("hfmpc.services.recorder.__main__.time.time_ns", lambda: clock["ns"])
    intake = Intake(context(), keep_s=5.0)
    for k in range(20):                      # one a second: the first 14 are older than 5 s at the last
        clock["ns"] = k * 10 ** 9
        intake.on_sample(Sample("hfmpc/cf1/mocap/pose", pose_payload(k)))
    writer = CollectingWriter()
    assert intake.attach(writer) == 6        # received at 14 s .. 19 s
    clock["ns"] = 20 * 10 ** 9
    intake.on_sample(Sample("hfmpc/cf1/mocap/pose", pose_payload(20)))
    seqs = [m.decode(item[2], m.Pose).seq for item in writer.items]
    assert seqs == list(range(14, 21))
    assert [item[3] for item in writer.items] == [k * 10 ** 9 for k in range(14, 21)]   # receive stamps kept


def test_without_standby_everything_goes_straight_to_the_writer_and_repeats_are_screened():
    ctx = context()
    intake = Intake(ctx)
    writer = CollectingWriter()
    assert intake.attach(writer) == 0
    payload = pose_payload(1)
    intake.on_sample(Sample("hfmpc/cf1/mocap/pose", payload))
    intake.on_sample(Sample("hfmpc/cf1/mocap/pose", payload))      # a replay within the window: counted only
    assert len(writer.items) == 1 and ctx.counters.get("repeats_not_recorded") == 1


def test_a_payload_bigger_than_any_message_is_counted_not_recorded():
    ctx = context()
    intake = Intake(ctx)
    writer = CollectingWriter()
    intake.attach(writer)
    intake.on_sample(Sample("hfmpc/cf1/mocap/pose", b"\x00" * (m.MAX_PAYLOAD_BYTES + 1)))
    intake.on_sample(Sample("hfmpc/cf1/mocap/pose", pose_payload(3)))
    assert len(writer.items) == 1 and ctx.counters.get("oversize_not_recorded") == 1


@pytest.mark.parametrize("alive", [True, False])
def test_liveliness_changes_are_kept_with_their_state(alive):
    intake = Intake(context(), keep_s=5.0)
    sample = SimpleNamespace(key_expr="hfmpc/cf1/planner/alive",
                             kind=zenoh.SampleKind.PUT if alive else zenoh.SampleKind.DELETE)
    intake.on_liveliness(sample)
    writer = CollectingWriter()
    intake.attach(writer)
    assert writer.items[0][:3] == ("alive", "hfmpc/cf1/planner/alive", alive)
