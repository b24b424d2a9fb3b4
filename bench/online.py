"""Online updates: new goals and map changes while flying, each on one real flight of the distributed stack
(arena, loopback mesh), beside a cold build of the same fields.

    .venv/bin/python bench/online.py [--goals N] [--boxes N] [--out FILE]

Mid-flight, the benchmark sends N goals in turn (the first one before the scene's goal is reached, each next one
once the planner flies the previous), in process through `hfmpc goal`'s own `send` on an operator session. Per
goal, from wall-clock stamps of one host:
- request → goal published: the FieldBuild sent to the field service, the field built and served, the planner's
  Status heard, the Goal published (Goal.stamp_ns in the log);
- goal published → first accepted plan: the first accepted Trajectory stamped after the goal (the planner's next
  cycle plans toward it; the validator certifies it);
- request → first accepted plan: the sum, the figure the target is about (≤ 1.0 s on 2 cores);
- the same field built cold offline afterwards (`build_field`), which is what the service's build costs.

Map changes (a second flight): N times, a box appears 1.0 m ahead of the vehicle across its heading (inside the
executing reference, beyond the braking distance), through `hfmpc map`'s own functions on an operator session, and
is removed once the planner flies the field of its map. Per box, from wall-clock stamps of one host (arrival at
the benchmark's subscriber):
- map change → validator enforcing it: the braking plan the validator publishes as accepted (its recheck of the
  executing reference against the new box; a box the reference turned away from needs none, and is not timed);
  target ≤ 100 ms, one planner period;
- map change → new field in use: the first accepted plan made on the new map version (the field service built
  the field of the goal on it, the planner switched);
- the field of that map built cold offline, and on structured3d (h = 0.08) with one box, the re-solve the target
  "warm ≤ 30 % of cold" is about. The field service re-solves cold (docs/architecture.md, "Map changes"): no warm
  figure is reported.
JSON on stdout (and in --out).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from hfmpc.common.map_brake import BRAKE_PLAN_ID_BASE
from hfmpc.common.map_state import MapState, edited
from hfmpc.common.mcap_log import messages_on
from hfmpc.common.messages import Goal, MapUpdate, Setpoint, Trajectory, decode, wall_clock_ns
from hfmpc.common.resources import shipped_scene
from hfmpc.common.runtime import zenoh_config
from hfmpc.common.scene import GoalRegion, load_scene
from hfmpc.common.topics import render
from hfmpc.services import goal_cli
from hfmpc.services.map_cli import current_map, publish_map
from hfmpc.services.field.build import build_field
from hfmpc.services.launch import _ensure_field, run_flight
from hfmpc.services.stack_config import StackConfig, operator_flags
from report_output import emit

ARENA = shipped_scene("arena")
VEHICLE = "cf1"
GOALS = ((1.4, -1.2, 1.2), (-1.2, 1.2, 1.0), (1.2, 0.2, 0.8))
TARGET_S = 1.0
ENFORCING_TARGET_S = 0.1
BOX_AHEAD_M = 1.0
STRUCTURED_BOX = (np.array([4.0, -1.0, 0.0]), np.array([4.3, 1.0, 2.0]))     # one wall-like box, h = 0.08


def _send_goals(count: int, requests: list[int], codes: list[int]):
    def script(stack, monitor, flight_over: threading.Event) -> None:
        while monitor.counter("planner", "accepted") < 5 and not flight_over.is_set():
            time.sleep(0.02)
        parser = argparse.ArgumentParser(parents=goal_cli.parents())
        goal_cli.add_arguments(parser)
        for center in GOALS[:count]:
            args = parser.parse_args([*operator_flags(stack.config), "--", ",".join(map(str, center))])
            with zenoh.open(zenoh_config(args)) as session:
                requests.append(wall_clock_ns())
                codes.append(goal_cli.send(session, args))
            time.sleep(2.0)     # the planner flies toward it before the next goal
    return script


def measure(count: int, work: Path) -> dict:
    scene = load_scene(ARENA)
    field_path = _ensure_field(ARENA, "hf", work / "arena.harmonic.npz")
    config = StackConfig(scene_path=ARENA, scene=scene, field_path=field_path, log_dir=work / "flight")
    requests: list[int] = []
    codes: list[int] = []
    ok, summary = run_flight(config, 60.0, threading.Event(), _send_goals(count, requests, codes))
    mcap = config.log_dir / "flight.mcap"
    goals = [m for _t, m in messages_on(mcap, render("goal", vehicle=VEHICLE), Goal)]
    accepted = sorted(m.stamp_ns for _t, m in messages_on(mcap, render("accepted", vehicle=VEHICLE), Trajectory))
    rows = []
    for request_ns, goal in zip(requests, goals):
        first = next((t for t in accepted if t > goal.stamp_ns), None)
        cold = build_field(dataclasses.replace(scene, goal=GoalRegion(center=np.array(goal.center_m),
                                                                      radius=goal.radius_m)), "harmonic")
        rows.append({"center_m": goal.center_m.tolist(), "field_id": goal.field_id,
                     "request_to_goal_published_s": (goal.stamp_ns - request_ns) * 1e-9,
                     "goal_published_to_first_accepted_s": None if first is None else (first - goal.stamp_ns) * 1e-9,
                     "request_to_first_accepted_s": None if first is None else (first - request_ns) * 1e-9,
                     "offline_cold_build_s": cold.meta["build_seconds"]})
    totals = [r["request_to_first_accepted_s"] for r in rows if r["request_to_first_accepted_s"] is not None]
    median = float(np.median(totals)) if totals else None
    return {"bench": "online", "scene": "arena", "host": platform.node(), "python": platform.python_version(),
            "load_average_1_5_15_min_at_end": [round(v, 2) for v in os.getloadavg()],
            "flight_ok": ok, "flight_failure": summary.get("failure"), "cli_exit_codes": codes,
            "goals_in_summary": summary.get("goals"), "new_goals": rows,
            "target_request_to_first_accepted_s": {"target": TARGET_S, "median": median,
                                                   "pass": median is not None and median <= TARGET_S}}


class _Flight:
    """The benchmark's view of a flight: the newest setpoint, and every accepted plan with its arrival time."""

    def __init__(self, session: zenoh.Session):
        self.setpoint: Setpoint | None = None
        self.accepted: list[tuple[int, Trajectory]] = []
        self._lock = threading.Lock()
        self._subs = [session.declare_subscriber(render("setpoint", vehicle=VEHICLE), self._on_setpoint),
                      session.declare_subscriber(render("accepted", vehicle=VEHICLE), self._on_accepted)]

    def _on_setpoint(self, sample) -> None:
        self.setpoint = decode(sample.payload.to_bytes(), Setpoint)

    def _on_accepted(self, sample) -> None:
        plan = decode(sample.payload.to_bytes(), Trajectory)
        with self._lock:
            self.accepted.append((wall_clock_ns(), plan))

    def first(self, after_ns: int, predicate) -> int | None:
        with self._lock:
            return next((t for t, plan in self.accepted if t > after_ns and predicate(plan)), None)

    def speed(self) -> float:
        return 0.0 if self.setpoint is None else float(np.linalg.norm(self.setpoint.velocity_mps))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def _wait(predicate, flight_over: threading.Event, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if flight_over.is_set() or time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def _box_ahead(setpoint: Setpoint) -> tuple[np.ndarray, np.ndarray]:
    heading = setpoint.velocity_mps / max(float(np.linalg.norm(setpoint.velocity_mps)), 1e-9)
    center = setpoint.position_m + BOX_AHEAD_M * heading
    half = np.array([0.3, 0.3, 0.3])
    half[int(np.argmax(np.abs(heading[:2])))] = 0.05
    lo, hi = center - half, center + half
    lo[2] = max(lo[2], 0.0)
    return lo, hi


def _change_maps(count: int, events: list[dict]):
    def script(stack, monitor, flight_over: threading.Event) -> None:
        flight = _Flight(monitor.session)
        try:
            for k in range(count):
                if not _wait(lambda: len(flight.accepted) >= 5 and flight.speed() > 0.5, flight_over):
                    return
                current = current_map(monitor.session, 10.0)
                lo, hi = _box_ahead(flight.setpoint)
                update = edited(current, add=(f"box{k + 1}", lo, hi))
                sent_ns = wall_clock_ns()
                publish_map(monitor.session, update, 10.0)
                version = update.map_version
                _wait(lambda: flight.first(sent_ns, lambda p: p.map_version == version
                                           and p.plan_id < BRAKE_PLAN_ID_BASE) is not None, flight_over)
                brake_ns = flight.first(sent_ns, lambda p: p.plan_id >= BRAKE_PLAN_ID_BASE)
                switch_ns = flight.first(sent_ns, lambda p: p.map_version == version
                                         and p.plan_id < BRAKE_PLAN_ID_BASE)
                events.append({"map_version": version, "box_m": [lo.tolist(), hi.tolist()],
                               "to_validator_enforcing_s": None if brake_ns is None else (brake_ns - sent_ns) * 1e-9,
                               "to_new_field_in_use_s": None if switch_ns is None else (switch_ns - sent_ns) * 1e-9,
                               "update": update})
                publish_map(monitor.session, edited(update, remove=f"box{k + 1}"), 10.0)
                time.sleep(1.0)
        finally:
            flight.close()
    return script


def measure_maps(count: int, work: Path) -> dict:
    scene = load_scene(ARENA)
    field_path = _ensure_field(ARENA, "hf", work / "arena.harmonic.npz")
    config = StackConfig(scene_path=ARENA, scene=scene, field_path=field_path, log_dir=work / "map-flight")
    events: list[dict] = []
    ok, summary = run_flight(config, 90.0, threading.Event(), _change_maps(count, events))
    state = MapState(scene)
    for event in events:
        update: MapUpdate = event.pop("update")
        state.apply(update)
        event["offline_cold_build_s"] = build_field(state.scene_at(update.map_version), "harmonic").meta[
            "build_seconds"]
    structured = load_scene(shipped_scene("structured3d"))
    plain = build_field(structured, "harmonic", resolution=0.08).meta["build_seconds"]
    boxed = MapState(structured)
    boxed.apply(MapUpdate(stamp_ns=wall_clock_ns(), seq=1, map_version=1, names=("wall",),
                          min_m=STRUCTURED_BOX[0][None], max_m=STRUCTURED_BOX[1][None], added=("wall",), removed=()))
    one_box = build_field(boxed.scene_at(1), "harmonic", resolution=0.08).meta["build_seconds"]
    enforcing = [e["to_validator_enforcing_s"] for e in events if e["to_validator_enforcing_s"] is not None]
    worst = max(enforcing) if enforcing else None
    return {"flight_ok": ok, "flight_failure": summary.get("failure"), "map_versions_in_summary":
            [v["map_version"] for v in summary.get("map_versions", [])], "boxes": events,
            "structured3d_h0.08_cold_build_s": {"scene": plain, "one_box_added": one_box},
            "warm_resolve": "not implemented: the field service re-solves cold (measured slower warm)",
            # A box the executing reference does not reach needs no braking: the validator enforces it on the
            # next candidate, which shows in no message of its own. The target is judged on the boxes it braked for.
            "target_to_validator_enforcing_s": {"target": ENFORCING_TARGET_S, "max": worst,
                                                "boxes_braked_for": len(enforcing), "boxes": len(events),
                                                "pass": worst is not None and worst <= ENFORCING_TARGET_S}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--goals", type=int, default=3, help=f"new goals per flight, 1..{len(GOALS)} (default 3)")
    parser.add_argument("--boxes", type=int, default=2, help="map changes in the second flight, 0..5 (default 2)")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args(argv)
    if not 0 <= args.goals <= len(GOALS):
        print(f"online: error: --goals {args.goals}: must be in 0..{len(GOALS)}", file=sys.stderr)
        return 2
    if not 0 <= args.boxes <= 5:
        print(f"online: error: --boxes {args.boxes}: must be in 0..5", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="hfmpc-online-") as tmp:
        report = measure(args.goals, Path(tmp)) if args.goals else {"bench": "online"}
        if args.boxes:
            report["map_changes"] = measure_maps(args.boxes, Path(tmp))
    emit(report, args.out)
    return 0 if report.get("flight_ok", True) and report.get("map_changes", {}).get("flight_ok", True) else 1


if __name__ == "__main__":
    sys.exit(main())
