"""`python -m hfmpc.services.recorder` as a real process on loopback Zenoh (scouting off, a fresh port): traffic the
test publishes comes back from the file at its rates; SIGTERM finishes the file, kill -9 loses ≤ 1 s."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from hfmpc.common import messages as m
from hfmpc.common.mcap_log import channels, is_complete, read_messages, topic_rates
from hfmpc.common.runtime import RateLoop
from scene_texts import UNIT_SCENE as SCENE
from test_recorder import goal, plan, pose, setpoint, status, verdict
from loopback import free_endpoint, listening_session
from service_process import REPO, ServiceProcess, wait_for

PUBLISHED_HZ = {"hfmpc/cf1/mocap/pose": 100.0, "hfmpc/cf1/crazyflie/setpoint": 100.0,
                "hfmpc/cf1/planner/candidate": 10.0, "hfmpc/cf1/validator/verdict": 10.0,
                "hfmpc/cf1/validator/accepted": 10.0, "hfmpc/cf1/planner/status": 2.0}
GOAL_KEY = "hfmpc/cf1/mission/goal"


class RecorderProcess:
    """The recorder connecting to a test session that listens on a fresh loopback port."""

    def __init__(self, out: Path, scene: Path | None = None):
        self.out = out
        endpoint = free_endpoint()
        self.session = listening_session(endpoint)
        self.statuses: list[m.Status] = []
        self._status_sub = self.session.declare_subscriber(
            "hfmpc/cf1/recorder/status",
            lambda s: self.statuses.append(m.decode(s.payload.to_bytes(), m.Status)))
        self.proc = ServiceProcess(
            "recorder", ["--out", str(out), "--connect", endpoint, "--log-level", "warning",
                         *(["--scene", str(scene)] if scene else [])], out.with_suffix(".log"))

    def wait_recording(self) -> None:
        """Until the first Status "ok": the recorder has declared its subscribers."""
        self.proc.wait_for(lambda: any(s.state == "ok" for s in self.statuses), "the recorder's first ok Status")

    def wait_recorded(self, sent: list[tuple[str, m.Message | bytes]]) -> None:
        """Until a Status counts every message of `sent` on its key: the recorder has them all."""
        expected = {key: sum(k == key for k, _ in sent) for key, _ in sent}
        self.proc.wait_for(lambda: bool(self.statuses) and all(
            self.statuses[-1].counters.get(key, 0) == n for key, n in expected.items()),
            "a Status counting everything sent", timeout_s=10.0)

    def stopping_status(self) -> m.Status:
        """The last Status, "stopping", once it has come (the process is gone by then, the message maybe not)."""
        wait_for(lambda: bool(self.statuses) and self.statuses[-1].state == "stopping", "the stopping Status", [],
                 timeout_s=5.0)
        return self.statuses[-1]

    def close(self) -> None:
        self.proc.close()
        self.session.close()


def publish_flight(session: zenoh.Session, seconds: float) -> list[tuple[str, m.Message | bytes]]:
    """Poses and setpoints at 100 Hz, planner traffic at 10 Hz, planner status at 2 Hz, one goal and one
    malformed goal; returns what was put, in order."""
    publishers = {key: session.declare_publisher(key) for key in [*PUBLISHED_HZ, GOAL_KEY]}
    sent: list[tuple[str, m.Message | bytes]] = []

    def put(key: str, item: m.Message | bytes) -> None:
        publishers[key].put(item if isinstance(item, bytes) else m.encode(item))
        sent.append((key, item))

    loop = RateLoop(0.01)
    for k in range(int(round(seconds * 100))):
        assert loop.wait()
        stamp = time.time_ns()
        put("hfmpc/cf1/mocap/pose", pose(k, stamp))
        put("hfmpc/cf1/crazyflie/setpoint", setpoint(k, stamp))
        if k % 10 == 0:
            put("hfmpc/cf1/planner/candidate", plan(k // 10, stamp))
            put("hfmpc/cf1/validator/verdict", verdict(k // 10, stamp))
            put("hfmpc/cf1/validator/accepted", plan(k // 10, stamp))
        if k % 50 == 0:
            put("hfmpc/cf1/planner/status", status(k // 50, stamp))
        if k == 5:
            put(GOAL_KEY, goal(0, stamp))
        if k == 7:
            put(GOAL_KEY, b"\x81\xa6schema\x63")   # a map {"schema": 99}: malformed
    for publisher in publishers.values():
        publisher.undeclare()
    print(f"published {len(sent)} messages, {loop.missed} missed 100 Hz slots")
    return sent


@pytest.fixture
def scene_file(tmp_path) -> Path:
    path = tmp_path / "scene.toml"
    path.write_text(SCENE)
    return path


@pytest.mark.process
def test_sigterm_leaves_a_complete_log_of_everything_at_its_rate(tmp_path, scene_file):
    recorder = RecorderProcess(tmp_path / "flight.mcap", scene_file)
    try:
        recorder.wait_recording()
        sent = publish_flight(recorder.session, seconds=2.2)
        recorder.wait_recorded(sent)
        code = recorder.proc.stop(timeout_s=15.0)     # a hang guard, not a performance assertion
        err = recorder.proc.output()
        assert code == 0, err
        last_status = recorder.stopping_status()
    finally:
        recorder.close()
    path = recorder.out
    assert is_complete(path)
    records = list(read_messages(path))
    for key in [*PUBLISHED_HZ, GOAL_KEY]:     # every message put, decoded to what was put, in order
        assert [r.value for r in records if r.topic == key] == [item for k, item in sent if k == key], key
    rates = topic_rates(path)
    for key, hz in PUBLISHED_HZ.items():
        print(f"{key}: {rates[key]:.1f} Hz (nominal {hz})")
        assert rates[key] == pytest.approx(hz, rel=0.2), key
    assert rates["viz/cf1/vehicle"] == pytest.approx(100.0, rel=0.2)
    # the recorder's own traffic: its statuses and its liveliness token
    own = [r.value for r in records if r.topic == "hfmpc/cf1/recorder/status"]
    assert own and own[0].state == "ok" and all(isinstance(s, m.Status) for s in own)
    alive = [r.value for r in records if r.topic == "liveliness"]
    assert {"key": "hfmpc/cf1/recorder/alive", "alive": True} in [
        {k: v for k, v in a.items() if k != "stamp_ns"} for a in alive]
    assert {"viz/scene", "viz/cf1/planned_path", "viz/cf1/executed_path", "viz/cf1/goal"} <= set(channels(path))
    # Status reports the counts (the final "stopping" one went out after the subscriber saw everything)
    counters = last_status.counters
    assert counters["hfmpc/cf1/mocap/pose"] == sum(k == "hfmpc/cf1/mocap/pose" for k, _ in sent)
    assert counters["malformed"] == 1 and counters["hfmpc/cf1/mission/goal"] == 2
    assert counters.get("queue_dropped", 0) == 0
    assert "malformed message #1 on hfmpc/cf1/mission/goal" in err      # logged as well as counted


@pytest.mark.process
def test_sigint_finishes_the_file_too(tmp_path):
    recorder = RecorderProcess(tmp_path / "sigint.mcap")
    try:
        recorder.wait_recording()
        recorder.proc.send_signal(signal.SIGINT)
        code = recorder.proc.wait(timeout_s=15.0)
        assert code == 0, recorder.proc.output()
    finally:
        recorder.close()
    assert is_complete(recorder.out)
    states = [r.value.state for r in read_messages(recorder.out) if r.topic == "hfmpc/cf1/recorder/status"]
    assert states[0] == "ok"


@pytest.mark.process
def test_kill_9_leaves_a_readable_log_missing_at_most_a_second(tmp_path):
    recorder = RecorderProcess(tmp_path / "killed.mcap")
    try:
        recorder.wait_recording()
        sent = publish_flight(recorder.session, seconds=2.0)
        kill_ns = time.time_ns()
        recorder.proc.send_signal(signal.SIGKILL)
        assert recorder.proc.wait(timeout_s=10.0) == -signal.SIGKILL
    finally:
        recorder.close()
    path = recorder.out
    assert not is_complete(path)
    records = list(read_messages(path))
    poses_got = [(r.log_time_ns, r.value.seq) for r in records if r.topic == "hfmpc/cf1/mocap/pose"]
    seqs = [s for _t, s in poses_got]
    assert seqs == list(range(len(seqs)))              # nothing missing before the cut
    lost_s = (kill_ns - poses_got[-1][0]) * 1e-9
    sent_poses = sum(k == "hfmpc/cf1/mocap/pose" for k, _ in sent)
    print(f"kill -9: {len(seqs)}/{sent_poses} poses readable, the last {lost_s:.2f} s before the kill lost")
    assert lost_s <= 1.0
    for key in PUBLISHED_HZ:
        got = [r.value for r in records if r.topic == key]
        assert got == [item for k, item in sent if k == key][:len(got)], key


@pytest.mark.process
def test_bad_flags_exit_2_with_one_line(tmp_path, scene_file):
    bad_scene = tmp_path / "bad.toml"
    bad_scene.write_text("schema = 7\n")
    for argv, fragment in ((["--out", str(tmp_path / "no-dir" / "x.mcap")], "no-dir"),
                           (["--out", str(tmp_path / "x.mcap"), "--scene", str(bad_scene)], "schema"),
                           (["--out", str(tmp_path / "x.mcap"), "--chunk-kib", "0"], "chunk_size")):
        proc = subprocess.run([sys.executable, "-m", "hfmpc.services.recorder", *argv], cwd=REPO, capture_output=True,
                              text=True, timeout=60)
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("recorder: error:") and fragment in lines[0]
