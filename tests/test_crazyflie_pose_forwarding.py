"""Mocap poses forwarded to the vehicle on arrival: cflib's extpos packet as the simulated firmware
decodes it, what the firmware does with it, how mocap_sim matches it to the frame it carries, the sim backend's
cflib code path over a real UDP socket, and both processes together (`--link-log`)."""
from __future__ import annotations

import csv
import logging
import math
import sys
import time

import numpy as np
import pytest

from hfmpc.common import runtime as rt
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Pose
from hfmpc.services.crazyflie.backends import LinkCrazyflie, SimBackend
from hfmpc.services.mocap_sim import crtp
from hfmpc.services.mocap_sim.firmware import Firmware
from hfmpc.services.mocap_sim.mocap import MocapConfig, MotionCapture
from hfmpc.services.mocap_sim.service import FRAMES_MATCHED, VehicleSim
from hfmpc.services.mocap_sim.simulator import Simulator
from hfmpc.services.mocap_sim.udp import DatagramReceiver
from hfmpc.services.stack_config import free_udp_port
from loopback import Received, free_endpoint, listening_session
from service_process import REPO, ServiceProcess, wait_for

HOVER = np.array([0.5, 0.5, 0.8])
WALL0_NS = 1_700_000_000_000_000_000


class Tap:
    """A link driver that keeps the datagrams cflib would send (header byte + payload)."""

    def __init__(self):
        self.now_s = 0.0
        self.datagrams: list[tuple[float, bytes]] = []

    def send_packet(self, pk) -> None:
        self.datagrams.append((self.now_s, bytes([pk.header]) + bytes(pk.data)))

    def take(self) -> list[tuple[float, bytes]]:
        out, self.datagrams = self.datagrams, []
        return out


def counters() -> rt.Counters:
    return rt.Counters(logging.getLogger("hfmpc.test-pose-forwarding"))


def pose(seq: int, position, stamp_ns: int = WALL0_NS) -> Pose:
    return Pose(stamp_ns=stamp_ns, seq=seq, capture_ns=stamp_ns - 4_000_000, position_m=np.asarray(position, float),
                orientation_xyzw=np.array([0.0, 0.0, math.sin(0.2), math.cos(0.2)]), velocity_mps=np.zeros(3))


# ---------------------------------------------------------------------------------------------------- packets

def test_cflib_extpose_decodes_to_the_float32_values_sent():
    tap = Tap()
    LinkCrazyflie(tap).extpos.send_extpose(0.1, -2.5, 1.3, 0.0, 0.0, 0.38941834, 0.92106099)
    (_t, datagram), = tap.take()
    assert datagram[0] >> 4 == crtp.PORT_LOCALIZATION and datagram[0] & 0x03 == crtp.CHANNEL_LOCALIZATION_GENERIC
    packet = crtp.decode_datagram(datagram)
    assert isinstance(packet, crtp.ExternalPose)
    assert np.array_equal(packet.position_m, np.float32([0.1, -2.5, 1.3]).astype(float))
    assert np.array_equal(packet.orientation_xyzw, np.float32([0.0, 0.0, 0.38941834, 0.92106099]).astype(float))


@pytest.mark.parametrize("body, field", [
    (np.float32([0, 0, 0, 0, 0, 0, 1]).tobytes()[:-1], "ext_pose.payload"),
    (np.float32([0, np.nan, 0, 0, 0, 0, 1]).tobytes(), "ext_pose.y"),
    (np.float32([0, 0, 0, 0, 0, 0, 0]).tobytes(), "ext_pose.quaternion"),
])
def test_malformed_extpose_names_the_field(body, field):
    header = crtp.PORT_LOCALIZATION << 4 | 0x0C | crtp.CHANNEL_LOCALIZATION_GENERIC
    with pytest.raises(InputError) as info:
        crtp.decode_datagram(bytes([header, crtp.LOC_EXT_POSE]) + body)
    assert info.value.field == field


def test_the_firmware_keeps_the_pose_and_its_watchdog_ignores_it():
    fw = Firmware()
    fw.hover_at(HOVER, 0.0, 0.0)
    full = crtp.FullStateSetpoint(HOVER, np.zeros(3), np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3))
    fw.receive(full, 0.0, HOVER, 0.0)
    ext = crtp.ExternalPose(HOVER + 0.01, np.array([0.0, 0.0, 0.0, 1.0]))
    for k in range(1, 100):                          # 1 s of poses, no setpoints after the first
        fw.receive(ext, 0.01 * k, HOVER, 0.0)
    assert fw.external_pose is ext and fw.external_pose_s == pytest.approx(0.99)
    assert fw.state(0.49) == "tracking" and fw.state(0.99) == "level_out"


# ---------------------------------------------------------------------------------------------------- matching

def make_vsim() -> tuple[VehicleSim, rt.Counters, Tap, LinkCrazyflie]:
    c = counters()
    vsim = VehicleSim(Simulator(HOVER, 0.0, hovering=True), MotionCapture(MocapConfig(seed=3)), c, 0.0)
    tap = Tap()
    return vsim, c, tap, LinkCrazyflie(tap)


def test_each_extpose_is_matched_to_the_frame_it_carries():
    vsim, c, tap, cf = make_vsim()
    published = []
    for k in range(1, 40):
        tap.now_s = k / 120 + 0.001                 # forwarded 1 ms after the frame's tick
        pose_k = vsim.tick(k / 120, WALL0_NS + round(k / 120 * 1e9), tap.take())
        published.append(pose_k)
        if k % 5:                                   # every fifth frame is lost on the way
            p, q = pose_k.position_m, pose_k.orientation_xyzw
            cf.extpos.send_extpose(*p.tolist(), *q.tolist())
        if k % 7 == 0:
            cf.commander.send_full_state_setpoint(HOVER.tolist(), [0, 0, 0], [0, 0, 0], [0, 0, 0, 1], 0, 0, 0)
    vsim.tick(40 / 120, WALL0_NS + round(40 / 120 * 1e9), tap.take())
    events = vsim.take_link_events()
    ext = [e for e in events if e.kind == "ext_pose"]
    sent = [p for k, p in enumerate(published, start=1) if k % 5]
    assert [(e.pose_seq, e.pose_stamp_ns) for e in ext] == [(p.seq, p.stamp_ns) for p in sent]
    assert all(abs(e.arrival_wall_ns - e.pose_stamp_ns - 1_000_000) <= 2 for e in ext)     # the 1 ms it took
    assert sum(e.kind == "full_state" for e in events) == 39 // 7
    assert c.get("packets_ext_pose") == len(sent) and c.get("ext_pose_unmatched") == 0
    assert vsim.take_link_events() == []
    cf.extpos.send_extpose(9.0, 9.0, 9.0, 0.0, 0.0, 0.0, 1.0)                    # no such frame
    vsim.tick(41 / 120, WALL0_NS, tap.take())
    assert c.get("ext_pose_unmatched") == 1


def test_only_recent_frames_are_kept_for_matching():
    vsim, c, tap, cf = make_vsim()
    first = vsim.tick(1 / 120, WALL0_NS, [])
    for k in range(2, FRAMES_MATCHED + 3):
        vsim.tick(k / 120, WALL0_NS, [])
    cf.extpos.send_extpose(*first.position_m.tolist(), *first.orientation_xyzw.tolist())
    vsim.tick((FRAMES_MATCHED + 3) / 120, WALL0_NS, tap.take())
    assert c.get("ext_pose_unmatched") == 1 and vsim.take_link_events() == []


# ---------------------------------------------------------------------------------------------------- backend

def test_sim_backend_forwards_poses_over_udp_as_extpos():
    receiver = DatagramReceiver("127.0.0.1", 0)
    host, port = receiver.address
    backend = SimBackend(f"udp://{host}:{port}", counters())
    backend.connect()
    sent = [pose(k, [0.25 * k, -0.5, 1.0 + 0.01 * k]) for k in range(3)]
    try:
        for p in sent:
            backend.forward_pose(p)
        got: list = []
        deadline = time.monotonic() + 2.0
        while len(got) < 3 and time.monotonic() < deadline:
            got += [crtp.decode_datagram(data) for _t, data in receiver.drain()]
            time.sleep(0.005)
    finally:
        backend.close()
        receiver.close()
    assert [type(g) for g in got] == [crtp.ExternalPose] * 3
    for g, p in zip(got, sent):
        assert np.allclose(g.position_m, p.position_m, atol=1e-6, rtol=0.0)
        assert np.allclose(g.orientation_xyzw, p.orientation_xyzw, atol=1e-7, rtol=0.0)


# ---------------------------------------------------------------------------------------------------- processes

@pytest.mark.process
def test_the_streamer_forwards_every_pose_it_receives_to_the_simulated_vehicle(tmp_path):
    own, sim_at, udp = free_endpoint(), free_endpoint(), free_udp_port()
    link_log = tmp_path / "link.csv"
    session = listening_session(own)
    poses = Received(session, "hfmpc/cf1/mocap/pose", Pose)
    arena = str(REPO / "scenes" / "arena.toml")
    with ServiceProcess("mocap_sim", ["--udp", f"127.0.0.1:{udp}", "--initial", "1.5,1.5,0", "--link-log",
                                      str(link_log), "--listen", sim_at, "--connect", own, "--log-level", "info"],
                        tmp_path / "mocap_sim.log") as mocap_sim, \
            ServiceProcess("crazyflie", ["--backend", "sim", "--scene", arena, "--uri", f"udp://127.0.0.1:{udp}",
                                         "--start", "1.5,1.5,0.8",     # clear of every box
                                         "--takeoff-duration", "1.0", "--connect", own, "--connect", sim_at,
                                         "--log-level", "info"], tmp_path / "crazyflie.log") as crazyflie:
        try:
            wait_for(lambda: len(poses.pull()) >= 240, "~2 s of poses", [crazyflie, mocap_sim], timeout_s=40.0)
            for proc in (crazyflie, mocap_sim):                            # clean exits flush the log
                assert proc.stop(timeout_s=15) == 0, proc.output()
            published = {p.seq: p.stamp_ns for p in poses.pull()}
        finally:
            session.close()
    with open(link_log, newline="", encoding="ascii") as f:
        rows = list(csv.DictReader(f))
    ext = [r for r in rows if r["kind"] == "ext_pose"]
    assert len(ext) >= 200, len(ext)
    # every external pose carries a frame mocap_sim published (the same seq and stamp the test received) ...
    assert all(published.get(int(r["pose_seq"])) == int(r["pose_stamp_ns"]) for r in ext if
               int(r["pose_seq"]) in published)
    assert sum(int(r["pose_seq"]) in published for r in ext) >= 0.9 * len(ext)
    # ... in the order published, each arriving after it was published
    seqs = [int(r["pose_seq"]) for r in ext]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert all(int(r["arrival_wall_ns"]) > int(r["pose_stamp_ns"]) for r in ext)
    assert sum(r["kind"] == "full_state" for r in rows) > 0


# ---------------------------------------------------------------------------------------------------- arrival times

def test_arrival_is_the_kernels_receive_time_on_the_simulators_clock():
    import socket
    import struct
    receiver = DatagramReceiver("127.0.0.1", 0, clock=lambda: 500.0)
    try:
        received_ns = time.time_ns() - 30_000_000          # the kernel got it 30 ms ago
        control = [(socket.SOL_SOCKET, 35, struct.pack("@qq", *divmod(received_ns, 1_000_000_000)))]
        assert receiver._arrival(control) == pytest.approx(500.0 - 0.030, abs=0.002)
        assert receiver._arrival([]) == 500.0                # no timestamp: the time it was read
    finally:
        receiver.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_TIMESTAMPNS is Linux's")
def test_real_datagrams_carry_kernel_timestamps():
    import socket
    receiver = DatagramReceiver("127.0.0.1", 0)
    try:
        assert receiver.kernel_timestamps
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            sent_s = time.monotonic()
            sender.sendto(b"\x7c\x06", receiver.address)
        got: list = []
        deadline = time.monotonic() + 2.0
        while not got and time.monotonic() < deadline:
            got = receiver.drain()
            time.sleep(0.005)
        drained_s = time.monotonic()
    finally:
        receiver.close()
    (arrival_s, data), = got
    assert data == b"\x7c\x06" and sent_s - 0.001 <= arrival_s <= drained_s


@pytest.mark.parametrize("spin_ms", ["-1", "10", "nan"])
def test_a_bad_spin_is_one_line_and_exit_2(spin_ms, capsys):
    from hfmpc.services.crazyflie.__main__ import main
    code = main(["--backend", "sim", "--scene", str(REPO / "scenes" / "arena.toml"), "--start", "0.5,0.5,0.8", f"--spin-ms={spin_ms}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--spin-ms" in err[0]
