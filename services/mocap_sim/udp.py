"""The simulated Crazyflie's radio: a UDP socket receiving one CRTP packet per datagram (cflib's UDP link driver),
read on a thread that stamps each datagram with its arrival time on the simulator's clock.

The arrival time is the kernel's receive timestamp (SO_TIMESTAMPNS, Linux), carried over to the simulator's clock:
when the datagram reached the vehicle, not when the reader thread got the CPU and the GIL (on a loaded host that
is milliseconds later). Where the kernel gives none, it is the time the reader read it.
"""
from __future__ import annotations

import queue
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable

from hfmpc.common.errors import InputError

_RECV_BYTES = 64            # more than any CRTP datagram (31): longer ones arrive whole and are refused by the decoder
_POLL_S = 0.2               # how often the thread looks at the stop flag
# Linux: SO_TIMESTAMPNS (= its SCM_TIMESTAMPNS control message type) gives a struct timespec of CLOCK_REALTIME;
# Python's socket module has no name for it.
_SO_TIMESTAMPNS = 35 if sys.platform.startswith("linux") else None
_TIMESPEC = struct.Struct("@qq")


def parse_host_port(flag: str, text: str) -> tuple[str, int]:
    """`HOST:PORT` → (host, port)."""
    host, sep, port = text.rpartition(":") if isinstance(text, str) else ("", "", "")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(flag, text, "expected HOST:PORT with a port in 1..65535")
    return host, int(port)


class DatagramReceiver:
    """Bound UDP socket + reader thread; `drain()` returns the (arrival time, bytes) received since the last call."""

    def __init__(self, host: str, port: int, clock: Callable[[], float] = time.monotonic, capacity: int = 4096):
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise InputError("--udp", f"{host}:{port}", f"cannot bind: {exc.strerror or exc}") from None
        self._sock.settimeout(_POLL_S)
        self.kernel_timestamps = False   # arrival times from the kernel (else: when the reader thread read them)
        if _SO_TIMESTAMPNS is not None:
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.kernel_timestamps = True
            except OSError:
                pass
        self._clock = clock
        self._queue: queue.Queue = queue.Queue(capacity)
        self.overflowed = 0         # datagrams dropped because nobody drained the queue
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="crtp-udp", daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    def drain(self) -> list[tuple[float, bytes]]:
        out = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2 * _POLL_S + 1.0)
        self._sock.close()

    def _run(self) -> None:
        control_bytes = socket.CMSG_SPACE(_TIMESPEC.size)
        while not self._stop.is_set():
            try:
                data, control, _flags, _address = self._sock.recvmsg(_RECV_BYTES, control_bytes)
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue            # e.g. ICMP errors surfacing on the socket: keep listening
            try:
                self._queue.put_nowait((self._arrival(control), data))
            except queue.Full:
                self.overflowed += 1

    def _arrival(self, control: list[tuple[int, int, bytes]]) -> float:
        """The arrival time on the receiver's clock: now, minus how long ago the kernel received it."""
        now = self._clock()
        for level, kind, payload in control:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                seconds, nanoseconds = _TIMESPEC.unpack(payload[:_TIMESPEC.size])
                ago_ns = time.time_ns() - (seconds * 1_000_000_000 + nanoseconds)
                return now - max(ago_ns, 0) * 1e-9
        return now
