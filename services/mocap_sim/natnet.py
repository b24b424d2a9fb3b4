"""The simulated vehicle as an OptiTrack (Motive) server would stream it: NatNet 3.1 over UDP, unicast.

What a NatNet client does, and this server answers (the packet layouts are NatNet's public ones, as OptiTrack's
NatNet SDK samples and libmotioncapture's optitrack backend read them):
- on the command port, NAT_CONNECT → NAT_SERVERINFO (application name, versions, the high-resolution clock's
  frequency, the data port, unicast); the client's address is then subscribed to the frames;
- NAT_REQUEST_MODELDEF → NAT_MODELDEF: one rigid-body description (name, id, no parent, zero offset, no markers);
- on the data port of each subscribed client, NAT_FRAMEOFDATA per frame: the rigid body (position, orientation
  x y z w, mean marker error, params bit 0 = tracked in this frame), no markers, skeletons, force plates or devices,
  then timecode, timestamp, the three high-resolution stamps (mid-exposure, data received, transmit) and the frame
  params.
Coordinates are those of the motion-capture system's frame; `encode_frame` takes them already there.
"""
from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.messages import Pose
from hfmpc.common.vehicles import FrameTransform

NAT_CONNECT, NAT_SERVERINFO = 0, 1
NAT_REQUEST_MODELDEF, NAT_MODELDEF = 4, 5
NAT_FRAMEOFDATA = 7
NATNET_VERSION = (3, 1, 0, 0)
APP_VERSION = (2, 3, 0, 0)
CLOCK_HZ = 1_000_000_000            # the high-resolution stamps are monotonic ns
RIGID_BODY_ID = 1
_SERVERINFO = struct.Struct("<HH256s4s4s8sH?4sx")
_RIGID_BODY = struct.Struct("<i3f4ffh")


def server_info(data_port: int, name: str = "hfmpc mocap_sim") -> bytes:
    payload_size = _SERVERINFO.size - 4
    return _SERVERINFO.pack(NAT_SERVERINFO, payload_size, name.encode()[:255], bytes(APP_VERSION),
                            bytes(NATNET_VERSION), struct.pack("<Q", CLOCK_HZ), data_port, False, bytes(4))


def model_definitions(body: str) -> bytes:
    description = (struct.pack("<i", 1) + body.encode() + b"\0"
                   + struct.pack("<ii3fi", RIGID_BODY_ID, -1, 0.0, 0.0, 0.0, 0))
    payload = struct.pack("<i", 1) + description
    return struct.pack("<HH", NAT_MODELDEF, len(payload)) + payload


def encode_frame(frame_number: int, position: np.ndarray | None, orientation_xyzw: np.ndarray | None,
                 exposure_ticks: int, received_ticks: int, transmit_ticks: int) -> bytes:
    """One NAT_FRAMEOFDATA; position None: the body was not tracked in this frame (params bit 0 clear)."""
    tracked = position is not None and orientation_xyzw is not None
    p = position if tracked else np.zeros(3)
    q = orientation_xyzw if tracked else np.array([0.0, 0.0, 0.0, 1.0])
    body = _RIGID_BODY.pack(RIGID_BODY_ID, *(float(v) for v in p), *(float(v) for v in q), 0.0005 if tracked else 0.0,
                            1 if tracked else 0)
    payload = b"".join((
        struct.pack("<ii", frame_number & 0x7FFFFFFF, 0),     # frame number, marker sets
        struct.pack("<i", 0),                                  # other (unlabeled) markers
        struct.pack("<i", 1), body,                            # rigid bodies
        struct.pack("<iiii", 0, 0, 0, 0),                      # skeletons, labeled markers, force plates, devices
        struct.pack("<IId", 0, 0, exposure_ticks / CLOCK_HZ),  # timecode, subframe, timestamp (s)
        struct.pack("<QQQ", exposure_ticks, received_ticks, transmit_ticks),
        struct.pack("<hi", 0, 0),                              # frame params, end of data
    ))
    return struct.pack("<HH", NAT_FRAMEOFDATA, len(payload)) + payload


class NatNetServer:
    """The command port (a thread answering requests) and the frames sent to every client that connected."""

    def __init__(self, host: str, command_port: int, data_port: int, body: str):
        if not body or "\0" in body:
            raise InputError("rigid_body", body, "must be a non-empty name")
        self.body = body
        self.data_port = data_port
        self._clients: set[str] = set()
        self._lock = threading.Lock()
        self._frame = 0
        self._command = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._command.bind((host, command_port))
        except OSError as exc:
            self._command.close()
            raise InputError("--natnet", f"{host}:{command_port}", exc.strerror or str(exc)) from None
        self._command.settimeout(0.2)
        self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._serve_commands, name="natnet-commands", daemon=True)
        self._thread.start()

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def _serve_commands(self) -> None:
        while not self._closed.is_set():
            try:
                request, sender = self._command.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            if len(request) < 4:
                continue
            message = struct.unpack_from("<H", request)[0]
            if message == NAT_CONNECT:
                with self._lock:
                    self._clients.add(sender[0])
                self._reply(server_info(self.data_port), sender)
            elif message == NAT_REQUEST_MODELDEF:
                self._reply(model_definitions(self.body), sender)

    def _reply(self, packet: bytes, sender: tuple[str, int]) -> None:
        try:
            self._command.sendto(packet, sender)
        except OSError:
            pass        # a client gone: it asks again

    def send(self, position: np.ndarray | None, orientation_xyzw: np.ndarray | None, exposure_age_s: float) -> int:
        """Send one frame of the body (None: not tracked) captured `exposure_age_s` ago; the clients it went to."""
        now = time.monotonic_ns()
        exposure = now - round(exposure_age_s * 1e9)
        packet = encode_frame(self._frame, position, orientation_xyzw, exposure, exposure, now)
        self._frame += 1
        with self._lock:
            clients = tuple(self._clients)
        for address in clients:
            try:
                self._data.sendto(packet, (address, self.data_port))
            except OSError:
                pass
        return len(clients)

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=1.0)
        self._command.close()
        self._data.close()


class NatNetStream:
    """The simulated capture of one vehicle, out through a NatNet server in the motion-capture system's frame
    (the inverse of the vehicle's mocap_to_scene transform): what a bridge reads back is the scene pose."""

    def __init__(self, server: NatNetServer, transform: FrameTransform):
        self.server, self.transform = server, transform

    def send(self, pose: Pose | None, now_wall_ns: int) -> int:
        """One frame: the pose (None: not tracked in this frame), captured when the pose says."""
        if pose is None:
            return self.server.send(None, None, 0.0)
        return self.server.send(self.transform.position_in_mocap(pose.position_m),
                                self.transform.orientation_in_mocap(pose.orientation_xyzw),
                                max(0.0, (now_wall_ns - pose.capture_ns) * 1e-9))

    def close(self) -> None:
        self.server.close()
