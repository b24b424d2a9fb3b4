"""Flood benchmark of the distributed stack (docs/architecture.md, "Inbound gate"): one real flight of the arena
per key (every service its own process, loopback Zenoh), during which the launcher's session floods that key at
`--rate` messages a second for `--seconds`, starting once the streamer tracks plans. The flood is what a faulty
insider sends most cheaply and what every gate must refuse: replays of the last real message seen on the key
(keys with no traffic of their own, like the goal, get malformed payloads).

    .venv/bin/python bench/faults.py [--keys pose,candidate,...] [--rate 10000] [--seconds 3] [--out FILE]

Key `none` is the baseline: the same flight and the same window, with nothing sent. JSON on stdout (and in
--out), per key: messages sent and the achieved rate, the streamer's setpoint gaps during
the flood (differences of consecutive Setpoint.stamp_ns, the streamer's tick times, from the MCAP) p50/p99/max in
ms, whether the mission completed, and the refusals the services counted (last Status of each).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from common.mcap_log import messages_on
from common.messages import Setpoint, Status, wall_clock_ns
from common.scene import load_scene
from common.topics import render, status_key
from services.launch import _ensure_field, run_flight
from services.stack import SERVICE_ORDER, StackConfig

ROOT = Path(__file__).resolve().parents[1]
ARENA = ROOT / "scenes" / "arena.toml"
VEHICLE = "cf1"
KEYS = ("none", "pose", "candidate", "verdict", "accepted", "goal", "setpoint")     # none: the baseline flight


def _flood(session: zenoh.Session, key: str, rate_hz: float, seconds: float, flight_over: threading.Event,
           notes: dict) -> None:
    latest: list[bytes] = []
    sub = session.declare_subscriber(key, lambda s: latest.append(s.payload.to_bytes()) if not latest else None)
    tracking: list[bool] = []
    watch = session.declare_subscriber(render("setpoint", vehicle=VEHICLE),
                                       lambda s: tracking.append(True) if b"track" in s.payload.to_bytes() else None)
    try:
        deadline = time.monotonic() + 60.0
        while not tracking and time.monotonic() < deadline and not flight_over.is_set():
            time.sleep(0.05)
        time.sleep(0.5)
        payload = latest[0] if latest else b"\x93hostile"
        publisher = session.declare_publisher(key)
        start_ns, start = wall_clock_ns(), time.monotonic()
        sent = 0
        while (now := time.monotonic()) - start < seconds and not flight_over.is_set():
            due = int((now - start) * rate_hz)
            while sent < due:
                publisher.put(payload)
                sent += 1
            time.sleep(0.0005)
        notes.update(start_ns=start_ns, end_ns=wall_clock_ns(), sent=sent,
                     rate_hz=sent / max(time.monotonic() - start, 1e-9), replayed=bool(latest))
        publisher.undeclare()
    finally:
        sub.undeclare()
        watch.undeclare()


def measure_key(key: str, rate_hz: float, seconds: float, log_dir: Path) -> dict:
    scene = load_scene(ARENA)
    config = StackConfig(scene_path=ARENA, scene=scene, field_path=_ensure_field(ARENA, "hf", None), log_dir=log_dir)
    notes: dict = {}

    def script(_stack, monitor, flight_over) -> None:
        key_expr = "hfmpc/cf1/bench/none" if key == "none" else render(key, vehicle=VEHICLE)
        _flood(monitor.session, key_expr, 0.0 if key == "none" else rate_hz, seconds, flight_over, notes)

    ok, summary = run_flight(config, timeout_s=90.0, stop=threading.Event(), fault_script=script)
    mcap = log_dir / "flight.mcap"
    stamps = np.array([m.stamp_ns for _t, m in messages_on(mcap, render("setpoint", vehicle=VEHICLE), Setpoint)],
                      dtype=np.int64)
    window = (stamps >= notes.get("start_ns", 0)) & (stamps <= notes.get("end_ns", 0))
    gaps_ms = np.diff(stamps[window]) * 1e-6
    refusals = {}
    for service in SERVICE_ORDER:
        rows = messages_on(mcap, status_key(VEHICLE, service), Status)
        if rows:
            counters = rows[-1][1].counters
            refusals[service] = {k: v for k, v in counters.items()
                                 if v and (k.startswith(("refused_", "dropped_", "poses_refused_", "plans_rejected_"))
                                           or k in ("malformed", "internal_errors"))}
    return {"key": key, "sent": notes.get("sent", 0), "rate_hz": round(notes.get("rate_hz", 0.0), 1),
            "payload": "replay of the last real message" if notes.get("replayed") else "malformed",
            "setpoint_gap_ms": {"p50": float(np.median(gaps_ms)) if len(gaps_ms) else None,
                                "p99": float(np.percentile(gaps_ms, 99)) if len(gaps_ms) else None,
                                "max": float(gaps_ms.max()) if len(gaps_ms) else None, "gaps": int(len(gaps_ms))},
            "mission_completed": bool(ok), "exit_codes": summary.get("exit_codes"), "counted": refusals}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keys", default=",".join(KEYS))
    parser.add_argument("--rate", type=float, default=10_000.0)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    keys = [k for k in args.keys.split(",") if k]
    unknown = sorted(set(keys) - set(KEYS))
    if unknown:
        print(f"faults: error: --keys={args.keys}: unknown {unknown} (known: {', '.join(KEYS)})", file=sys.stderr)
        return 2
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for key in keys:
            results.append(measure_key(key, args.rate, args.seconds, Path(tmp) / key))
            print(json.dumps(results[-1]), file=sys.stderr)
    report = {"bench": "faults/flood", "rate_hz": args.rate, "seconds": args.seconds, "results": results}
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
