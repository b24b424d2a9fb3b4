"""Reconnect experiment of the runtime benchmark (`bench/runtime.py --reconnect`, or this script on its own):
how fast a stalled or restarted Zenoh peer carries data again.

    .venv/bin/python bench/reconnect.py [--out FILE]

A publisher peer in a child process, the benchmark's session subscribing, linked
either both ways (`mesh`: each listens and connects to the other, as the stack's services did until they dialled
each pair once) or one way (`connect_only`: the subscriber connects, the publisher only listens, as the stack's
services now — the later-started dials — and a client of a router or a peer on another host that cannot connect
back). The child is stalled (SIGSTOP for longer than the lease, SIGCONT) and
restarted on the same port (kill -9, down 1.5 s, started again); reported: time from SIGCONT / from the new
process's session open to the first sample received, with Zenoh's default connect retry (1 s, doubling to 4 s)
and with the runtime's (hfmpc.common.runtime.RETRY_PERIOD_MS).
"""
from __future__ import annotations

import argparse
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from hfmpc.common.runtime import RETRY_PERIOD_MS, zenoh_config
from hfmpc.services.stack_config import endpoint, free_tcp_port
from report_output import emit

VEHICLE = "cf1"
RECONNECT_KEY = "hfmpc/bench/reconnect"
RECONNECT_PERIOD_S = 0.01
RECONNECT_STALL_S = 3.0             # > the 1 s lease: the peers close the link
RECONNECT_DOWN_S = 1.5
RECONNECT_REPEATS = 3
RECONNECT_WAIT_S = 20.0
# Zenoh's own connect retry, written out: a --config that sets it keeps it (zenoh_config's defaults yield to it).
ZENOH_DEFAULT_RETRY_JSON5 = "{ connect: { retry: { period_init_ms: 1000, period_max_ms: 4000, " \
                            "period_increase_factor: 2 } } }\n"


def _session_args(listen: list[str], connect: list[str], config: str | None) -> argparse.Namespace:
    return argparse.Namespace(vehicle=VEHICLE, connect=connect, listen=listen, config=config, log_level="warning")


def reconnect_peer(listen: str, connect: str, config: str) -> int:
    """The child: publish a counter every 10 ms; say `open <monotonic s>` once the session is open."""
    args = _session_args([listen], [] if connect == "-" else [connect], None if config == "-" else config)
    with zenoh.open(zenoh_config(args)) as session:
        print("open", time.monotonic(), flush=True)
        publisher = session.declare_publisher(RECONNECT_KEY)
        k = 0
        while True:
            publisher.put(str(k).encode())
            k += 1
            time.sleep(RECONNECT_PERIOD_S)


class _Arrivals:
    def __init__(self):
        self._lock = threading.Lock()
        self._times: list[float] = []

    def on_sample(self, _sample: zenoh.Sample) -> None:
        now = time.monotonic()
        with self._lock:
            self._times.append(now)

    def first_after(self, t_s: float) -> float | None:
        """Seconds from t_s to the first sample received after it (None: none within RECONNECT_WAIT_S)."""
        deadline = time.monotonic() + RECONNECT_WAIT_S
        while time.monotonic() < deadline:
            with self._lock:
                later = [t for t in self._times if t > t_s]      # appended in time order
            if later:
                return round(later[0] - t_s, 4)
            time.sleep(0.005)
        return None


def _reconnect_trial(topology: str, config: str | None) -> dict:
    """Stalls and restarts of a publisher child; the seconds until this process receives again each time."""
    child_at, own_at = endpoint(free_tcp_port()), endpoint(free_tcp_port())
    mesh = topology == "mesh"
    child_cmd = [sys.executable, str(Path(__file__).resolve()), "--peer", child_at,
                 own_at if mesh else "-", config or "-"]

    def spawn() -> tuple[subprocess.Popen, float]:
        proc = subprocess.Popen(child_cmd, stdout=subprocess.PIPE, text=True)
        line = proc.stdout.readline().split()
        if len(line) != 2 or line[0] != "open":
            proc.kill()
            raise RuntimeError(f"reconnect peer did not start: {line}")
        return proc, float(line[1])

    arrivals = _Arrivals()
    child, opened_s = spawn()
    result: dict = {"stall_resume_s": [], "restart_s": []}
    try:
        own = _session_args([own_at] if mesh else [], [child_at], config)
        with zenoh.open(zenoh_config(own)) as session:
            subscriber = session.declare_subscriber(RECONNECT_KEY, arrivals.on_sample)
            result["first_data_s"] = arrivals.first_after(opened_s)
            for _ in range(RECONNECT_REPEATS):
                time.sleep(0.5)
                child.send_signal(signal.SIGSTOP)
                time.sleep(RECONNECT_STALL_S)
                resumed_s = time.monotonic()
                child.send_signal(signal.SIGCONT)
                # what the child queued while stopped may come at once: wait for fresh samples (one period on)
                result["stall_resume_s"].append(arrivals.first_after(resumed_s + 2 * RECONNECT_PERIOD_S))
            for _ in range(RECONNECT_REPEATS):
                child.kill()
                child.wait()
                time.sleep(RECONNECT_DOWN_S)
                child, opened_s = spawn()
                result["restart_s"].append(arrivals.first_after(opened_s))
            subscriber.undeclare()
    finally:
        child.kill()
        child.wait()
    return result


def reconnect_experiment(tmp: Path) -> dict:
    default_retry = tmp / "zenoh-default-retry.json5"
    default_retry.write_text(ZENOH_DEFAULT_RETRY_JSON5)
    report: dict = {"bench": "runtime.reconnect", "host": platform.node(), "stall_s": RECONNECT_STALL_S,
                    "down_s": RECONNECT_DOWN_S, "runtime_retry_period_ms": RETRY_PERIOD_MS}
    for topology in ("mesh", "connect_only"):
        report[topology] = {"zenoh_default_retry": _reconnect_trial(topology, str(default_retry)),
                            "runtime_retry": _reconnect_trial(topology, None)}
    report["load_average_1_5_15_min_at_end"] = [round(v, 2) for v in os.getloadavg()]
    return report



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="also write the JSON here")
    parser.add_argument("--peer", nargs=3, help=argparse.SUPPRESS)   # the experiment's child process
    args = parser.parse_args(argv)
    if args.peer:
        return reconnect_peer(*args.peer)
    with tempfile.TemporaryDirectory(prefix="hfmpc-reconnect-") as tmp:
        report = reconnect_experiment(Path(tmp))
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
