"""A motion-capture system through libmotioncapture (PyPI `motioncapture`, as Crazyswarm2 uses it): connect by type,
host and options, then wait for frames, each a mapping rigid-body name → (position m, orientation w, x, y, z) in the
system's own frame. A body the system does not track in a frame is absent from it.

`motioncapture.connect` holds the interpreter lock for as long as it runs, and the OptiTrack backend's waits for
the server's answer without a timeout: an unreachable server would freeze the whole process, signals included.
So for `optitrack` the server is first asked for its info over NatNet by this module (NAT_CONNECT on the command
port, a timeout per try); `connect` is called only once it has answered.
"""
from __future__ import annotations

import contextlib
import socket
import struct
import threading
from collections.abc import Mapping

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.messages import wall_clock_ns

SYSTEM_TYPES = ("mock", "vicon", "optitrack", "optitrack_closed_source", "qualisys", "nokov", "vrpn",
                "motionanalysis", "fzmotion")
NATNET_COMMAND_PORT = 1510
NAT_CONNECT, NAT_SERVERINFO = 0, 1
Frame = dict[str, tuple[np.ndarray, np.ndarray]]


class SourceError(RuntimeError):
    """The motion-capture system could not be reached or refused the connection."""


def parse_options(items: list[str], flag: str = "--option") -> dict[str, str]:
    """KEY=VALUE items of the command line → libmotioncapture options."""
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(flag, item, "expected KEY=VALUE")
        options[key.strip()] = value.strip()
    return options


def system_options(system_type: str, host: str | None, options: Mapping[str, str]) -> dict[str, str]:
    """libmotioncapture's configuration map: `hostname` from `host`, then the explicit options."""
    if system_type not in SYSTEM_TYPES:
        raise InputError("--type", system_type, f"must be one of {', '.join(SYSTEM_TYPES)}")
    cfg = {} if host is None else {"hostname": host}
    for key, value in options.items():
        if not isinstance(key, str) or not key or not isinstance(value, str):
            raise InputError("--option", f"{key}={value}", "expected KEY=VALUE")
        cfg[key] = value
    if system_type != "mock" and "hostname" not in cfg:
        raise InputError("--host", None, f"the {system_type} system needs its host (or --option hostname=...)")
    return cfg


_SERVERINFO_DATA_PORT = 276       # offset of the data port in NAT_SERVERINFO (after name, versions, clock)


def probe_natnet(host: str, port: int, timeout_s: float) -> int | None:
    """The data port of the NatNet server on `host:port` if it answers NAT_CONNECT within `timeout_s`."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(timeout_s)
        try:
            sock.sendto(struct.pack("<HH", NAT_CONNECT, 0), (host, port))
            reply, _ = sock.recvfrom(65535)
        except OSError:
            return None
    if len(reply) < _SERVERINFO_DATA_PORT + 2 or struct.unpack_from("<H", reply)[0] != NAT_SERVERINFO:
        return None
    return struct.unpack_from("<H", reply, _SERVERINFO_DATA_PORT)[0]


class MotionCaptureSource:
    """One connection to a motion-capture system; `next_frame` blocks until the next frame arrives."""

    def __init__(self, system_type: str, cfg: Mapping[str, str], stop: threading.Event,
                 probe_timeout_s: float = 0.5):
        import motioncapture      # the compiled backend: only a bridge loads it

        self._data_port: int | None = None
        self._last_raw: dict | None = None
        if system_type == "optitrack":
            host = cfg.get("hostname", "localhost")
            try:
                port = int(cfg.get("port_command", NATNET_COMMAND_PORT))
            except ValueError:
                raise SourceError(f"port_command={cfg['port_command']!r} is not a port") from None
            while (data_port := probe_natnet(host, port, probe_timeout_s)) is None:
                if stop.wait(probe_timeout_s):
                    raise SourceError(f"stopped before the NatNet server at {host}:{port} answered")
            self._data_port = data_port
        try:
            self._mc = motioncapture.connect(system_type, dict(cfg))
        except RuntimeError as exc:
            raise SourceError(f"{system_type}: {exc}") from None

    def wake(self) -> None:
        """Make a wait for the next frame return (to stop): an empty datagram on the NatNet data port. Other
        systems' waits end with their next frame."""
        if self._data_port is not None:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                with contextlib.suppress(OSError):
                    sock.sendto(b"", ("127.0.0.1", self._data_port))

    def next_frame(self) -> tuple[int, Frame | None]:
        """(arrival wall clock ns, the frame's bodies), or (arrival, None) for a wait that ended without a new frame.
        The OptiTrack backend's wait also ends on a datagram that is no frame (too short, another message), and
        the bodies are then those of the last frame again: over NatNet a frame whose every body repeats the last
        frame's float32 values exactly is taken for that (a tracked body's values never repeat exactly)."""
        self._mc.waitForNextFrame()
        arrival_ns = wall_clock_ns()
        raw = {name: (tuple(body.position), (body.rotation.w, body.rotation.x, body.rotation.y, body.rotation.z))
               for name, body in self._mc.rigidBodies.items()}
        if self._data_port is not None and raw and raw == self._last_raw:
            return arrival_ns, None
        self._last_raw = raw
        return arrival_ns, {name: (np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64))
                            for name, (p, q) in raw.items()}
