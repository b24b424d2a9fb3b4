"""Runtime benchmark of the distributed stack: one real flight on arena (every service its own
process, loopback Zenoh) with a benchmark peer of its own attached to the running mesh; and, separately, a small
experiment on how fast a stalled or restarted Zenoh peer carries data again.

    .venv/bin/python bench/runtime.py [--log DIR] [--out FILE] [--field-queries N] [--no-prepare]
    .venv/bin/python bench/runtime.py --reconnect [--out FILE]

JSON on stdout (and in --out). Every time is a wall-clock stamp (`stamp_ns`, time.time_ns) of one host, so
differences between processes are meaningful. Definitions (flight):
- streamer period: differences of consecutive Setpoint.stamp_ns (the streamer's tick time) from the MCAP, while
  the planner is planning in its own process (first to last candidate); |period − 10 ms| p50/p99/max. The same
  for the arrivals of the full-state packets at the simulated vehicle (`vehicle_setpoint_period_jitter_ms`).
- pose → vehicle (the "pose → setpoint path" target; `pose_to_vehicle_ms`): what actually reaches the vehicle.
  The streamer forwards every mocap pose to the vehicle on arrival (extpos.send_extpose, over the same cflib UDP
  link as the setpoints); mocap_sim matches each external-pose packet that reaches the simulated vehicle to the
  frame it carries and logs (`--link-log`) its arrival time: arrival − Pose.stamp_ns of that frame (mocap_sim's
  publish stamp). The setpoints themselves are sampled from the validated plan, not computed from poses, so no
  pose → setpoint latency exists any more; `pose_delivery_ms` is the one Zenoh hop (publish → receive by the
  benchmark peer) inside it. Frames never matched (dropped on the way) are counted.
- field query round trip: FieldClient.directions with 12 points from the benchmark's session against a field
  service process of its own (`python -m hfmpc.services.field`, loopback), after the flight, send → decoded reply. Not
  during the flight: 50 extra queries a second there loaded the field service and the 2 cores, and made the
  planner cycle measured next to it ~5 ms slower at p50.
- planner cycle incl. field query and validation (`planner_cycle_to_validation_end_ms`, the target): from
  Trajectory.stamp_ns (the planner's cycle start) to the end of the validation (Verdict.stamp_ns, the validator's
  receive time, + Verdict.check_ms), from the MCAP alone. It contains the field query over Zenoh, the QP, the
  candidate's trip to the validator and the validation; not the verdict's one hop back. The validator's own share
  is Verdict.check_ms, the QP's the candidates' solve_ms. `planner_cycle_round_trip_ms` runs to the verdict's
  arrival at the benchmark peer instead: an upper bound, as that peer is an ordinary process the real-time
  services preempt (its pose deliveries and field queries show the same). The planner prepares each cycle's plan
  once the previous answer is in (PlannerNode.prepare); a cycle whose inputs are as foreseen only checks them and
  publishes, one that is not (the first, a measured replan, a new goal) plans on this path: how many of each
  (`planner_preparation`, from the planner's last Status) says which path the distribution describes.
  `--no-prepare` flies the planner with its `--no-prepare`: every cycle on the critical path (the baseline).
Reconnect (`--reconnect`): `bench/reconnect.py`, whose docstring says what it measures.
"""
from __future__ import annotations

import argparse
import csv
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


import zenoh  # noqa: E402

from hfmpc.common.errors import InputError  # noqa: E402
from hfmpc.common.mcap_log import messages_on  # noqa: E402
from hfmpc.common.messages import Pose, Setpoint, Status, Trajectory, Verdict, decode  # noqa: E402
from hfmpc.common.runtime import zenoh_config  # noqa: E402
from hfmpc.common.scene import load_scene  # noqa: E402
from hfmpc.common.topics import render  # noqa: E402
from hfmpc.services.field.build import build_field  # noqa: E402
from hfmpc.common.field_client import FieldClient, FieldQueryError  # noqa: E402
from hfmpc.services.field.fieldfile import save_field  # noqa: E402
from hfmpc.services.launch import run_flight  # noqa: E402
from hfmpc.services.stack_config import FIELD_ID, StackConfig, endpoint, free_tcp_port  # noqa: E402
from hfmpc.common.resources import shipped_scene
from reconnect import reconnect_experiment  # noqa: E402  (bench/reconnect.py, beside this script)
from report_output import emit

ARENA = shipped_scene("arena")
VEHICLE = "cf1"
STREAM_PERIOD_NS = 10_000_000
QUERY_POINTS = 12
QUERY_PERIOD_S = 0.02
TARGETS_MS = {"streamer_period_jitter_p99": 1.0, "pose_to_vehicle_p99": 5.0, "planner_cycle_p99": 10.0}
LINK_LOG = "vehicle_link.csv"


def ms_stats(values_ns: np.ndarray) -> dict[str, float | int | None]:
    if len(values_ns) == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    ms = np.asarray(values_ns, dtype=np.float64) * 1e-6
    return {"n": int(len(ms)), "p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
            "max": float(ms.max())}


class MeshProbe:
    """The benchmark's own Zenoh peer: one-hop delivery times of the poses, arrival times of the verdicts (its
    callbacks only record)."""

    def __init__(self, session: zenoh.Session):
        self._lock = threading.Lock()
        self.pose_delivery_ns: list[int] = []
        self.verdict_arrival_ns: dict[int, int] = {}    # plan_id → wall clock of arrival here
        self._subs = [session.declare_subscriber(render("pose", vehicle=VEHICLE), self._on_pose),
                      session.declare_subscriber(render("verdict", vehicle=VEHICLE), self._on_verdict)]

    def _on_pose(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        try:
            pose = decode(sample.payload.to_bytes(), Pose)
        except InputError:
            return
        with self._lock:
            self.pose_delivery_ns.append(now - pose.stamp_ns)

    def _on_verdict(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        try:
            verdict = decode(sample.payload.to_bytes(), Verdict)
        except InputError:
            return
        with self._lock:
            self.verdict_arrival_ns.setdefault(verdict.plan_id, now)


def _wait_listening(ports: list[int], timeout_s: float, stop: threading.Event) -> bool:
    deadline = time.monotonic() + timeout_s
    pending = set(ports)
    while pending and time.monotonic() < deadline and not stop.is_set():
        for port in list(pending):
            with socket.socket() as s:
                s.settimeout(0.05)
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    pending.discard(port)
        time.sleep(0.05)
    return not pending


def measure(log_dir: Path, field_queries: int, *, prepare: bool = True) -> dict:
    scene = load_scene(ARENA)
    log_dir.mkdir(parents=True, exist_ok=True)
    field_path = log_dir / "arena.harmonic.npz"
    save_field(field_path, build_field(scene, "harmonic"))
    link_log = log_dir / LINK_LOG
    config = StackConfig(scene_path=ARENA, scene=scene, field_path=field_path, log_dir=log_dir,
                         planner_args=() if prepare else ("--no-prepare",),
                         mocap_args=("--link-log", str(link_log)))
    stop, flight_done = threading.Event(), threading.Event()
    result: dict = {}

    def fly() -> None:
        result["ok"], result["summary"] = run_flight(config, timeout_s=scene.timeout_s, stop=stop)
        flight_done.set()

    flight = threading.Thread(target=fly, name="flight")
    flight.start()
    query_ns: list[int] = []
    query_failures: list[str] = []
    probe = None
    if _wait_listening(list(config.ports.values()), 120.0, flight_done):
        args = argparse.Namespace(vehicle=VEHICLE, connect=[endpoint(p) for p in config.ports.values()],
                                  listen=[], config=None, log_level="warning")
        with zenoh.open(zenoh_config(args)) as session:
            probe = MeshProbe(session)
            flight.join()
    flight.join()
    lo, hi = np.asarray(scene.workspace_min) + 0.2, np.asarray(scene.workspace_max) - 0.2
    points = np.random.default_rng(0).uniform(lo, hi, size=(QUERY_POINTS, 3))
    _time_field_queries(field_path, points, query_ns, query_failures, field_queries)
    return _report(config.log_dir / "flight.mcap", link_log, result, probe, query_ns, query_failures)


def _time_field_queries(field_path: Path, points: np.ndarray, out: list[int], failures: list[str],
                        count: int) -> None:
    """`count` round trips against a field service process of its own (as the planner's: default scheduling)."""
    port = free_tcp_port()
    service = subprocess.Popen([sys.executable, "-m", "hfmpc.services.field", "--vehicle", VEHICLE, "--log-level",
                                "warning", "--listen", endpoint(port), "--field", f"{FIELD_ID}={field_path}"])
    try:
        if not _wait_listening([port], 60.0, threading.Event()):
            failures.append("the field service did not start listening")
            return
        args = argparse.Namespace(vehicle=VEHICLE, connect=[endpoint(port)], listen=[], config=None,
                                  log_level="warning")
        with zenoh.open(zenoh_config(args)) as session:
            client = FieldClient(session, FIELD_ID)
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:          # until its queryable is declared and answering
                try:
                    client.directions(points, timeout_s=0.5)
                    break
                except FieldQueryError:
                    time.sleep(0.05)
            for _ in range(count):
                t = time.perf_counter_ns()
                try:
                    client.directions(points, timeout_s=0.5)
                except FieldQueryError as exc:
                    failures.append(str(exc))
                else:
                    out.append(time.perf_counter_ns() - t)
                time.sleep(QUERY_PERIOD_S)
    finally:
        service.send_signal(signal.SIGTERM)
        service.wait(timeout=10.0)


def read_link_log(path: Path) -> tuple[np.ndarray, np.ndarray, set[int], np.ndarray]:
    """From mocap_sim's log: ext-pose arrival ns, the stamps and the seqs of the frames they carry, full-state
    arrival ns."""
    pose_arrival, pose_stamp, pose_seqs, setpoint_arrival = [], [], set(), []
    with open(path, newline="", encoding="ascii") as f:
        for row in csv.DictReader(f):
            if row["kind"] == "ext_pose":
                pose_arrival.append(int(row["arrival_wall_ns"]))
                pose_stamp.append(int(row["pose_stamp_ns"]))
                pose_seqs.add(int(row["pose_seq"]))
            elif row["kind"] == "full_state":
                setpoint_arrival.append(int(row["arrival_wall_ns"]))
    return (np.array(pose_arrival, dtype=np.int64), np.array(pose_stamp, dtype=np.int64), pose_seqs,
            np.array(setpoint_arrival, dtype=np.int64))


def _report(mcap: Path, link_log: Path, result: dict, probe: MeshProbe | None, query_ns: list[int],
            query_failures: list[str]) -> dict:
    setpoints = [m for _t, m in messages_on(mcap, render("setpoint", vehicle=VEHICLE), Setpoint)]
    poses = [m for _t, m in messages_on(mcap, render("pose", vehicle=VEHICLE), Pose)]
    candidates = [m for _t, m in messages_on(mcap, render("candidate", vehicle=VEHICLE), Trajectory)]
    verdicts = {m.plan_id: m for _t, m in messages_on(mcap, render("verdict", vehicle=VEHICLE), Verdict)}
    planner_status = [m for _t, m in messages_on(mcap, render("status", vehicle=VEHICLE, service="planner"), Status)]
    planner_counters = planner_status[-1].counters if planner_status else {}
    if not candidates or len(setpoints) < 2:
        raise RuntimeError(f"the flight recorded {len(candidates)} candidates and {len(setpoints)} setpoints")
    planning = (min(c.stamp_ns for c in candidates), max(c.stamp_ns for c in candidates))

    tick = np.array(sorted(s.stamp_ns for s in setpoints), dtype=np.int64)
    in_span = tick[(tick >= planning[0]) & (tick <= planning[1])]
    jitter = np.abs(np.diff(in_span) - STREAM_PERIOD_NS)

    pose_arrival, carried_stamp, carried_seqs, setpoint_arrival = read_link_log(link_log)
    in_flight = (carried_stamp >= planning[0]) & (carried_stamp <= planning[1])
    pose_to_vehicle = pose_arrival[in_flight] - carried_stamp[in_flight]
    published_in_flight = [p.seq for p in poses if planning[0] <= p.stamp_ns <= planning[1]]
    arrivals = np.sort(setpoint_arrival[(setpoint_arrival >= planning[0]) & (setpoint_arrival <= planning[1])])
    vehicle_jitter = np.abs(np.diff(arrivals) - STREAM_PERIOD_NS)

    to_validation_end = np.array([verdicts[c.plan_id].stamp_ns + round(verdicts[c.plan_id].check_ms * 1e6)
                                  - c.stamp_ns for c in candidates if c.plan_id in verdicts])
    arrived = probe.verdict_arrival_ns if probe else {}
    round_trip = np.array([arrived[c.plan_id] - c.stamp_ns for c in candidates if c.plan_id in arrived])
    check_ns = np.array([v.check_ms * 1e6 for v in verdicts.values()])
    solve_ns = np.array([c.solve_ms * 1e6 for c in candidates])

    stats = {
        "streamer_period_jitter_ms": ms_stats(jitter),
        "streamer_periods_over_15ms": int(np.sum(np.diff(in_span) > 1.5 * STREAM_PERIOD_NS)),
        "vehicle_setpoint_period_jitter_ms": ms_stats(vehicle_jitter),
        "pose_to_vehicle_ms": {**ms_stats(pose_to_vehicle),
                               "frames_published": len(published_in_flight),
                               "frames_not_reaching_vehicle": sum(seq not in carried_seqs
                                                                  for seq in published_in_flight)},
        "pose_delivery_ms": ms_stats(np.array(probe.pose_delivery_ns if probe else [])),
        "field_query_round_trip_ms": {**ms_stats(np.array(query_ns)), "points": QUERY_POINTS,
                                      "failures": len(query_failures)},
        "planner_cycle_round_trip_ms": ms_stats(round_trip),
        "planner_cycle_to_validation_end_ms": ms_stats(to_validation_end),
        "validator_check_ms": ms_stats(check_ns),
        "qp_update_solve_ms": ms_stats(solve_ns),
        "planner_preparation": {name: int(planner_counters.get(name, 0)) for name in
                                ("candidates", "prepared_hits", "prepared_misses", "preparation_failures")},
    }
    measured = {"streamer_period_jitter_p99": stats["streamer_period_jitter_ms"]["p99"],
                "pose_to_vehicle_p99": stats["pose_to_vehicle_ms"]["p99"],
                "planner_cycle_p99": stats["planner_cycle_to_validation_end_ms"]["p99"]}
    summary = result.get("summary", {})
    return {
        "bench": "runtime", "scene": "arena", "host": platform.node(), "python": platform.python_version(),
        "load_average_1_5_15_min_at_end": [round(v, 2) for v in os.getloadavg()],
        "flight_ok": bool(result.get("ok")), "flight_failure": summary.get("failure"),
        "qp_ms": summary.get("qp_ms"), "missed_deadlines": summary.get("missed_deadlines"),
        "tracking_error_m": summary.get("tracking_error_m"),
        **stats,
        "targets_ms": {name: {"target": TARGETS_MS[name], "measured": value,
                              "pass": value is not None and value <= TARGETS_MS[name]}
                       for name, value in measured.items()},
        "log": str(mcap),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", help="flight folder (default: a temporary one)")
    parser.add_argument("--out", help="also write the JSON here")
    parser.add_argument("--field-queries", type=int, default=300, help="field round trips to time (default 300)")
    parser.add_argument("--no-prepare", action="store_true",
                        help="fly the planner with --no-prepare: every cycle plans on its critical path (baseline)")
    parser.add_argument("--reconnect", action="store_true", help="only the reconnect experiment (no flight)")
    args = parser.parse_args(argv)
    if args.field_queries < 1:
        print(f"runtime: error: --field-queries {args.field_queries}: must be >= 1", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="hfmpc-runtime-") as tmp:
        if args.reconnect:
            report = reconnect_experiment(Path(tmp))
        else:
            report = measure(Path(args.log).resolve() if args.log else Path(tmp), args.field_queries,
                             prepare=not args.no_prepare)
            report["planner_prepares"] = not args.no_prepare
            if not args.log:
                report["log"] = None
    emit(report, args.out)
    return 0 if report.get("flight_ok", True) else 1


if __name__ == "__main__":
    sys.exit(main())
