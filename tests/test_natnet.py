"""mocap_sim's NatNet server (hfmpc.services.mocap_sim.natnet) and the bridge's side of the wire
(hfmpc.services.mocap.source) without libmotioncapture: packet layouts against NatNet 3.1's, the probe that finds
the data port, the frame stream in the motion-capture frame, and the wrapper's handling of repeated frames. The
real backend reads the same packets in tests/test_mocap_bridge_process.py."""
from __future__ import annotations

import socket
import struct
import sys
import threading
import types

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.messages import Pose
from hfmpc.common.vehicles import FrameTransform
from hfmpc.services.mocap.source import MotionCaptureSource, SourceError, parse_options, probe_natnet, system_options
from hfmpc.services.mocap_sim.natnet import (NAT_FRAMEOFDATA, NAT_MODELDEF, NatNetServer, NatNetStream,
                                             encode_frame, model_definitions, server_info)
from hfmpc.services.stack_config import free_udp_port


def read_frame(packet: bytes) -> dict:
    """NAT_FRAMEOFDATA of NatNet 3.1 read field by field (the order NatNet's SDK samples unpack it in)."""
    message, size = struct.unpack_from("<HH", packet)
    assert message == NAT_FRAMEOFDATA and size == len(packet) - 4
    at = 4
    frame, marker_sets, others, bodies = struct.unpack_from("<iiii", packet, at)
    at += 16
    assert marker_sets == 0 and others == 0 and bodies == 1
    body_id, x, y, z, qx, qy, qz, qw, error, params = struct.unpack_from("<i3f4ffh", packet, at)
    at += 38
    skeletons, labeled, plates, devices = struct.unpack_from("<iiii", packet, at)
    at += 16
    timecode, sub, timestamp = struct.unpack_from("<IId", packet, at)
    at += 16
    exposure, received, transmit = struct.unpack_from("<QQQ", packet, at)
    at += 24
    frame_params, end = struct.unpack_from("<hi", packet, at)
    assert at + 6 == len(packet) and (skeletons, labeled, plates, devices, end) == (0, 0, 0, 0, 0)
    return {"frame": frame, "id": body_id, "p": (x, y, z), "q": (qx, qy, qz, qw), "tracked": bool(params & 1),
            "exposure": exposure, "transmit": transmit, "timestamp": timestamp}


def test_server_info_and_model_definitions_have_natnets_layout():
    info = server_info(4321)
    assert len(info) == 284 and struct.unpack_from("<HH", info) == (1, 280)
    assert info[4:19] == b"hfmpc mocap_sim" and tuple(info[264:268]) == (3, 1, 0, 0)
    assert struct.unpack_from("<Q", info, 268)[0] == 1_000_000_000 and struct.unpack_from("<H", info, 276)[0] == 4321
    assert info[278] == 0           # unicast
    model = model_definitions("cf1")
    message, size = struct.unpack_from("<HH", model)
    assert message == NAT_MODELDEF and size == len(model) - 4
    datasets, kind = struct.unpack_from("<ii", model, 4)
    assert (datasets, kind) == (1, 1) and model[12:16] == b"cf1\0"
    assert struct.unpack_from("<ii3fi", model, 16) == (1, -1, 0.0, 0.0, 0.0, 0)


def test_a_frame_carries_the_body_its_tracking_flag_and_stamps():
    packet = read_frame(encode_frame(7, np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.6, 0.8]), 100, 120, 150))
    assert packet["frame"] == 7 and packet["id"] == 1 and packet["tracked"]
    np.testing.assert_allclose(packet["p"], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(packet["q"], [0.0, 0.0, 0.6, 0.8])
    assert (packet["exposure"], packet["transmit"]) == (100, 150) and packet["timestamp"] == 100e-9
    assert not read_frame(encode_frame(8, None, None, 1, 1, 1))["tracked"]


def test_the_server_answers_the_probe_with_its_data_port_and_streams_in_the_mocap_frame():
    command, data = free_udp_port(), free_udp_port()
    y_up = FrameTransform(np.array([1.0, 0.0, 0.0]), np.array([0.7071068, 0.0, 0.0, 0.7071068]))
    stream = NatNetStream(NatNetServer("127.0.0.1", command, data, "cf1"), y_up)
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        receiver.bind(("127.0.0.1", data))
        receiver.settimeout(2.0)
        assert probe_natnet("127.0.0.1", command, 2.0) == data
        assert probe_natnet("127.0.0.1", free_udp_port(), 0.2) is None       # nobody there
        pose = Pose(stamp_ns=10, seq=0, capture_ns=5, position_m=np.array([1.0, 2.0, 1.5]),
                    orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]), velocity_mps=np.zeros(3))
        assert stream.send(pose, now_wall_ns=4_000_005) == 1
        frame = read_frame(receiver.recvfrom(65535)[0])
        np.testing.assert_allclose(y_up.position(np.array(frame["p"])), [1.0, 2.0, 1.5], atol=1e-6)
        assert frame["transmit"] - frame["exposure"] == 4_000_000        # captured 4 ms before it was sent
        assert stream.send(None, now_wall_ns=0) == 1 and not read_frame(receiver.recvfrom(65535)[0])["tracked"]
    finally:
        receiver.close()
        stream.close()
    with pytest.raises(InputError, match="rigid_body"):
        NatNetServer("127.0.0.1", free_udp_port(), free_udp_port(), "")


class FakeBackend:
    """What MotionCaptureSource uses of libmotioncapture: connect → waitForNextFrame, rigidBodies."""

    def __init__(self, frames):
        self.frames = list(frames)
        self.rigidBodies = {}

    def waitForNextFrame(self):
        self.rigidBodies = self.frames.pop(0)


def body(p, q=(1.0, 0.0, 0.0, 0.0)):
    return types.SimpleNamespace(position=np.array(p, dtype=np.float32),
                                 rotation=types.SimpleNamespace(w=q[0], x=q[1], y=q[2], z=q[3]))


@pytest.fixture()
def fake_motioncapture(monkeypatch):
    made = {}

    def connect(system_type, cfg):
        if system_type == "vicon" and cfg.get("hostname") == "unreachable":
            raise RuntimeError("Could not connect")
        made["backend"] = FakeBackend(made.pop("frames"))
        return made["backend"]
    monkeypatch.setitem(sys.modules, "motioncapture", types.SimpleNamespace(connect=connect))
    return made


def test_a_natnet_frame_that_repeats_the_last_exactly_is_no_new_frame(fake_motioncapture):
    command, data = free_udp_port(), free_udp_port()
    server = NatNetServer("127.0.0.1", command, data, "cf1")
    try:
        a, b = {"cf1": body([1.0, 2.0, 0.5])}, {"cf1": body([1.001, 2.0, 0.5])}
        fake_motioncapture["frames"] = [a, a, b]
        source = MotionCaptureSource("optitrack", {"hostname": "127.0.0.1", "port_command": str(command)},
                                     threading.Event())
        _t, first = source.next_frame()
        assert list(first) == ["cf1"] and first["cf1"][0][0] == pytest.approx(1.0)
        assert source.next_frame()[1] is None          # the wait ended on something that was no frame
        assert source.next_frame()[1]["cf1"][0][0] == pytest.approx(1.001)
    finally:
        server.close()


def test_mock_frames_may_repeat_and_a_refused_connection_is_a_source_error(fake_motioncapture):
    still = {"cf1": body([0.0, 0.0, 1.0])}
    fake_motioncapture["frames"] = [still, still]
    source = MotionCaptureSource("mock", {"rigid_bodies": "cf1(0,0,1,1,0,0,0)"}, threading.Event())
    assert source.next_frame()[1] is not None and source.next_frame()[1] is not None
    fake_motioncapture["frames"] = []
    with pytest.raises(SourceError, match="vicon: Could not connect"):
        MotionCaptureSource("vicon", {"hostname": "unreachable"}, threading.Event())


def test_a_stopped_bridge_gives_up_waiting_for_an_absent_natnet_server(fake_motioncapture):
    stop = threading.Event()
    stop.set()
    with pytest.raises(SourceError, match="stopped before the NatNet server"):
        MotionCaptureSource("optitrack", {"hostname": "127.0.0.1", "port_command": str(free_udp_port())}, stop,
                            probe_timeout_s=0.05)


def test_options_are_checked_with_the_flag_named():
    assert parse_options(["a=1", " b = x "]) == {"a": "1", "b": "x"}
    with pytest.raises(InputError, match="--mocap-option"):
        parse_options(["=1"], "--mocap-option")
    assert system_options("vicon", "10.0.0.2", {"enable_objects": "true"}) == {"hostname": "10.0.0.2",
                                                                            "enable_objects": "true"}
    with pytest.raises(InputError, match="--host"):
        system_options("qualisys", None, {})
    with pytest.raises(InputError, match="--type"):
        system_options("kinect", "h", {})
