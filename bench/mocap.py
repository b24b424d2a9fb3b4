"""Motion-capture bridge latency: a NatNet frame sent → its Pose received on Zenoh, one host.

    .venv/bin/python bench/mocap.py [--frames N] [--rate HZ] [--out FILE]

This process serves an OptiTrack (NatNet 3.1) stream of one moving rigid body, as mocap_sim does
(hfmpc.services.mocap_sim.natnet), and listens on loopback Zenoh; the bridge (`python -m hfmpc.services.mocap
--type optitrack`) runs as its own process, reads the stream through libmotioncapture and publishes the poses. Each
frame's position encodes its number, so every Pose is matched to the frame it came from. From wall-clock stamps of
this host, per pose:
- sent → received: the whole path (UDP, libmotioncapture's parse, the bridge's tracking and encoding, one Zenoh
  hop);
- sent → handed over: the pose's `stamp_ns`, the moment libmotioncapture returned the frame to the bridge;
- handed over → received: the bridge's own work and the Zenoh hop;
- a Zenoh hop alone, in the same run: Pose-sized payloads from another process at the same rate, stamped at the
  put; `bridge_adds` = the whole path minus the hop (p50 and p99 each), what the target is held to.
JSON on stdout (and in --out): p50/p99/max of each in ms, poses matched, frames sent.
"""
from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from hfmpc.common.messages import Pose, decode, wall_clock_ns
from hfmpc.common.runtime import RateLoop
from hfmpc.services.mocap_sim.natnet import NatNetServer
from hfmpc.services.stack_config import endpoint, free_tcp_port, free_udp_port, module_command
from report_output import emit

TARGET_P99_MS = 1.0
STEP_M = 1e-3               # frame k is at x = X0 + k·STEP_M (0.12 m/s at 120 Hz)
X0_M = -1.5
LEVEL_XYZW = np.array([0.0, 0.0, 0.0, 1.0])
WARM_UP_FRAMES = 120        # not counted: the bridge's first frames (connection, filter start)


def ms_stats(ns: np.ndarray) -> dict:
    ms = ns * 1e-6
    return {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max()),
            "n": int(len(ms))}


HOP_PUBLISHER = """
import sys, time, zenoh
from hfmpc.common.messages import wall_clock_ns
config = zenoh.Config()
config.insert_json5("mode", '"peer"')
config.insert_json5("scouting/multicast/enabled", "false")
config.insert_json5("connect/endpoints", '["' + sys.argv[1] + '"]')
n, period = int(sys.argv[2]), 1.0 / float(sys.argv[3])
with zenoh.open(config) as session:
    publisher = session.declare_publisher("bench/hop")
    time.sleep(1.0)
    start = time.monotonic()
    for k in range(n):
        time.sleep(max(0.0, start + k * period - time.monotonic()))
        publisher.put(wall_clock_ns().to_bytes(8, "little") + bytes(160))
    time.sleep(0.3)
"""


def zenoh_hop(at: str, session: zenoh.Session, n: int, rate_hz: float) -> np.ndarray:
    """One Zenoh hop on loopback from another process, Pose-sized payloads at the bridge's rate: what any
    publisher of poses pays, measured beside the bridge in the same run (ns)."""
    hops: list[int] = []
    sub = session.declare_subscriber("bench/hop", lambda s: hops.append(
        wall_clock_ns() - int.from_bytes(s.payload.to_bytes()[:8], "little")))
    try:
        subprocess.run([sys.executable, "-c", HOP_PUBLISHER, at, str(n), str(rate_hz)], check=True, timeout=120)
    finally:
        sub.undeclare()
    return np.array(hops, dtype=np.int64)


def run(frames: int, rate_hz: float) -> dict:
    at = endpoint(free_tcp_port())
    command_port, data_port = free_udp_port(), free_udp_port()
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", f'["{at}"]')
    received: dict[int, tuple[int, int]] = {}        # frame → (handed over ns, received ns)
    lock = threading.Lock()

    def on_pose(sample: zenoh.Sample) -> None:
        now = wall_clock_ns()
        pose = decode(sample.payload.to_bytes(), Pose)
        k = round((pose.position_m[0] - X0_M) / STEP_M)
        with lock:
            received[k] = (pose.stamp_ns, now)

    server = NatNetServer("127.0.0.1", command_port, data_port, "bench-body")
    sent_ns = np.zeros(frames, dtype=np.int64)
    with zenoh.open(config) as session, tempfile.TemporaryDirectory() as tmp:
        sub = session.declare_subscriber("hfmpc/cf1/mocap/pose", on_pose)
        vehicles = Path(tmp) / "vehicles.toml"
        vehicles.write_text('schema = 1\n[vehicles.cf1]\nbackend = "sim"\nuri = "udp://127.0.0.1:1"\n'
                            'rigid_body = "bench-body"\n')
        log = open(Path(tmp) / "mocap.log", "wb")
        bridge = subprocess.Popen(
            module_command("mocap", ["--type", "optitrack", "--host", "127.0.0.1", "--option",
                                     f"port_command={command_port}", "--vehicles", str(vehicles), "--connect", at]),
            stdout=log, stderr=log, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            deadline = time.monotonic() + 30.0
            while server.clients == 0 and time.monotonic() < deadline:       # until the bridge has connected
                server.send(np.array([X0_M, 0.0, 1.0]), LEVEL_XYZW, 0.0)
                time.sleep(0.05)
            time.sleep(0.5)
            loop = RateLoop(1.0 / rate_hz)
            for k in range(frames):
                loop.wait()
                sent_ns[k] = wall_clock_ns()
                server.send(np.array([X0_M + k * STEP_M, 0.0, 1.0]), LEVEL_XYZW, 0.0)
            time.sleep(0.5)
            hop_ns = zenoh_hop(at, session, frames, rate_hz)
        finally:
            bridge.terminate()
            bridge.wait(10)
            sub.undeclare()
            server.close()
            log.close()
    with lock:
        matched = {k: v for k, v in received.items() if WARM_UP_FRAMES <= k < frames}
    ks = np.array(sorted(matched), dtype=np.int64)
    handed = np.array([matched[k][0] for k in ks], dtype=np.int64)
    got = np.array([matched[k][1] for k in ks], dtype=np.int64)
    whole = ms_stats(got - sent_ns[ks])
    hop = ms_stats(hop_ns)
    added = {"p50": whole["p50"] - hop["p50"], "p99": whole["p99"] - hop["p99"]}
    return {"bench": "mocap", "frames_sent": frames, "rate_hz": rate_hz, "poses_matched": int(len(ks)),
            "sent_to_received_ms": whole, "sent_to_handed_over_ms": ms_stats(handed - sent_ns[ks]),
            "handed_over_to_received_ms": ms_stats(got - handed), "zenoh_hop_ms": hop,
            "bridge_adds_ms": added,
            "target": {"bridge_adds_p99_ms": TARGET_P99_MS, "met": added["p99"] <= TARGET_P99_MS},
            "machine": {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": os.cpu_count()}}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2400)
    parser.add_argument("--rate", type=float, default=120.0)
    parser.add_argument("--out")
    args = parser.parse_args()
    emit(run(args.frames, args.rate), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
