"""Flood benchmark of the distributed stack (docs/architecture.md, "Inbound gate"): one real flight of the arena
per key (every service its own process, loopback Zenoh), during which the launcher's session floods that key at
`--rate` messages a second for `--seconds`, starting once the streamer tracks plans. The flood is what a faulty
insider sends most cheaply and what every gate must refuse: replays of the last real message seen on the key
(keys with no traffic of their own, like the goal, get malformed payloads).

    .venv/bin/python bench/faults.py [--keys pose,candidate,...] [--rate 10000] [--seconds 3] [--out FILE]
    .venv/bin/python bench/faults.py --resume 5 [--out FILE]

--resume RUNS: the supervision benchmark instead. RUNS flights of the main job's supervisor (hfmpc.services.supervisor),
each killing (SIGKILL, from outside the stack) the recorder, field, validator, crazyflie and planner in turn, 4
accepted plans apart. Per service, p50 and max over the runs of: the restart latency (death seen → new process;
summary.json restart_log), the first accepted plan after the kill (its Verdict stamp − the kill; for the recorder
kill this is the first plan logged again, i.e. how much the log lost), and the largest setpoint gap from the kill to
0.5 s after that plan (or to the next kill, if that comes first).

Key `none` is the baseline: the same flight and the same window, with nothing sent. JSON on stdout (and in
--out), per key: messages sent and the achieved rate, the streamer's setpoint gaps during
the flood (differences of consecutive Setpoint.stamp_ns, the streamer's tick times, from the MCAP) p50/p99/max in
ms, whether the mission completed, and the refusals the services counted (last Status of each).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from hfmpc.common.mcap_log import messages_on
from hfmpc.common.messages import Setpoint, Status, Trajectory, wall_clock_ns
from hfmpc.common.scene import load_scene
from hfmpc.common.topics import render, status_key
from hfmpc.services.launch import _ensure_field, run_flight
from hfmpc.services.stack_config import SERVICE_ORDER, StackConfig
from hfmpc.services.supervisor import RestartPolicy
from hfmpc.common.resources import shipped_scene
from report_output import emit

ARENA = shipped_scene("arena")
VEHICLE = "cf1"
RESTARTABLE = ("recorder", "field", "validator", "crazyflie", "planner")    # killed in this order (--resume)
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


def _kill_in_turn(stack, monitor, flight_over: threading.Event, kills: list) -> None:
    """SIGKILL each restartable service in turn from outside the stack, 4 accepted plans apart."""
    accepted: list[int] = []
    sub = monitor.session.declare_subscriber(render("accepted", vehicle=VEHICLE),
                                             lambda _sample: accepted.append(wall_clock_ns()))
    try:
        after_ns = 0
        for service in RESTARTABLE:
            deadline = time.monotonic() + 60.0
            while sum(t > after_ns for t in accepted) < 4:
                if flight_over.is_set() or time.monotonic() > deadline:
                    return
                time.sleep(0.01)
            pid = stack.procs[service].pid
            kill_ns = wall_clock_ns()
            os.kill(pid, signal.SIGKILL)
            while not (stack.procs[service].pid != pid and stack.alive(service)):
                if flight_over.is_set() or time.monotonic() > deadline:
                    return
                time.sleep(0.005)
            kills.append((service, kill_ns))
            after_ns = kill_ns
    finally:
        sub.undeclare()


def measure_resume(log_dir: Path) -> dict:
    """One supervised flight (the main job's RestartPolicy) with every restartable service killed in turn."""
    scene = load_scene(ARENA)
    config = StackConfig(scene_path=ARENA, scene=scene, field_path=_ensure_field(ARENA, "hf", None), log_dir=log_dir)
    kills: list[tuple[str, int]] = []
    ok, summary = run_flight(config, timeout_s=90.0, stop=threading.Event(),
                             fault_script=lambda stack, monitor, over: _kill_in_turn(stack, monitor, over, kills),
                             supervise=RestartPolicy())
    mcap = log_dir / "flight.mcap"
    plans = np.array(sorted(m.stamp_ns for _t, m in messages_on(mcap, render("accepted", vehicle=VEHICLE),
                                                                  Trajectory)), dtype=np.int64)
    stamps = np.array(sorted(m.stamp_ns for _t, m in messages_on(mcap, render("setpoint", vehicle=VEHICLE),
                                                                   Setpoint)), dtype=np.int64)
    restart_after = {r["service"]: r["restart_after_s"] for r in summary.get("restart_log", [])}
    per_service = {}
    for k, (service, kill_ns) in enumerate(kills):
        later = plans[plans > kill_ns]
        first_s = float((later[0] - kill_ns) * 1e-9) if len(later) else None
        end_ns = (later[0] if len(later) else kill_ns) + 500_000_000
        if k + 1 < len(kills):      # up to the next kill: its gap is that service's
            end_ns = min(end_ns, kills[k + 1][1] - 20_000_000)
        window = stamps[(stamps >= kill_ns - 20_000_000) & (stamps <= end_ns)]
        per_service[service] = {"restart_after_s": restart_after.get(service),
                                "first_accepted_plan_s": first_s,
                                "setpoint_gap_max_ms": float(np.diff(window).max() * 1e-6) if len(window) > 1
                                else None}
    return {"mission_completed": bool(ok), "restarts": summary.get("restarts"), "per_service": per_service,
            "exit_codes": summary.get("exit_codes")}


def _p50_max(values: list) -> dict:
    values = [v for v in values if v is not None]
    return {"p50": float(np.median(values)) if values else None, "max": float(max(values)) if values else None,
            "n": len(values)}


def resume_report(runs: list[dict]) -> dict:
    services = {}
    for service in RESTARTABLE:
        rows = [r["per_service"].get(service, {}) for r in runs]
        services[service] = {name: _p50_max([row.get(name) for row in rows])
                             for name in ("restart_after_s", "first_accepted_plan_s", "setpoint_gap_max_ms")}
    return {"bench": "faults/resume", "runs": len(runs),
            "missions_completed": sum(r["mission_completed"] for r in runs), "services": services,
            "raw": runs}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keys", default=",".join(KEYS))
    parser.add_argument("--rate", type=float, default=10_000.0)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--resume", type=int, metavar="RUNS",
                        help="instead of the floods: RUNS supervised flights, each killing every restartable "
                             "service in turn (resume times)")
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    if args.resume is not None:
        if args.resume < 1:
            print(f"faults: error: --resume={args.resume}: must be >= 1", file=sys.stderr)
            return 2
        with tempfile.TemporaryDirectory() as tmp:
            runs = []
            for k in range(args.resume):
                runs.append(measure_resume(Path(tmp) / f"resume{k}"))
                print(json.dumps(runs[-1]), file=sys.stderr)
        emit(resume_report(runs), args.out)
        return 0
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
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
