"""New goals while flying: how long from the operator's request to the first accepted plan toward the new goal,
on one real flight of the distributed stack (arena, loopback mesh), beside a cold build of the same fields.

    .venv/bin/python bench/online.py [--goals N] [--out FILE]

Mid-flight, the benchmark sends N goals in turn (the first one before the scene's goal is reached, each next one
once the planner flies the previous), in process through `hfmpc goal`'s own `send` on an operator session. Per
goal, from wall-clock stamps of one host:
- request → goal published: the FieldBuild sent to the field service, the field built and served, the planner's
  Status heard, the Goal published (Goal.stamp_ns in the log);
- goal published → first accepted plan: the first accepted Trajectory stamped after the goal (the planner's next
  cycle plans toward it; the validator certifies it);
- request → first accepted plan: the sum, the figure the target is about (≤ 1.0 s on 2 cores);
- the same field built cold offline afterwards (`build_field`), which is what the service's build costs.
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

from hfmpc.common.mcap_log import messages_on
from hfmpc.common.messages import Goal, Trajectory, wall_clock_ns
from hfmpc.common.resources import shipped_scene
from hfmpc.common.runtime import zenoh_config
from hfmpc.common.scene import GoalRegion, load_scene
from hfmpc.common.topics import render
from hfmpc.services import goal_cli
from hfmpc.services.field.build import build_field
from hfmpc.services.launch import _ensure_field, run_flight
from hfmpc.services.stack_config import StackConfig, operator_flags
from report_output import emit

ARENA = shipped_scene("arena")
VEHICLE = "cf1"
GOALS = ((1.4, -1.2, 1.2), (-1.2, 1.2, 1.0), (1.2, 0.2, 0.8))
TARGET_S = 1.0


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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--goals", type=int, default=3, help=f"new goals per flight, 1..{len(GOALS)} (default 3)")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args(argv)
    if not 1 <= args.goals <= len(GOALS):
        print(f"online: error: --goals {args.goals}: must be in 1..{len(GOALS)}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="hfmpc-online-") as tmp:
        report = measure(args.goals, Path(tmp))
    emit(report, args.out)
    return 0 if report["flight_ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
