"""`hfmpc goal X,Y,Z [--radius R] [--method hf|dijkstra] [--field ID] [--timeout S] [shared Zenoh flags]`: send the
vehicle to a new goal while it flies (docs/architecture.md, "New goals"), as the operator.

1. The field service builds the field of the served field ID's kind and grid for the goal (FieldBuild on
   `hfmpc/field/<ID>/build`) and serves it under a new id, or says why it cannot (a goal outside the workspace
   or in an obstacle, no scene, too many fields): that reason is printed and the exit status is 1.
2. The goal is published naming that field; the planner switches to it at its next cycle and flies there without
   landing. The command waits until the planner's Status shows the goal taken (exit 0) or refused (exit 1).
Bad flags, or no field service answering: one line, exit 2. A center with x < 0 follows `--` (after the flags).
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import zenoh

from hfmpc.common.errors import InputError
from hfmpc.common.flags import xyz_type
from hfmpc.common.field_client import FieldClient, FieldQueryError
from hfmpc.common.messages import (GOAL_REFUSED_FAULT, FieldBuild, FieldBuilt, Goal, Status, decode, encode,
                                   wall_clock_ns)
from hfmpc.common.runtime import service_flags, zenoh_config
from hfmpc.common.topics import field_build_key, render, status_key, validate_id

FIELD_KINDS = {"hf": "harmonic", "dijkstra": "dijkstra"}
DEFAULT_RADIUS_M = 0.3
PLANNER_COUNTERS = ("goals", "goals_rejected", "goals_superseded")


def parents() -> list[argparse.ArgumentParser]:
    """The shared Zenoh flags, as every service has them."""
    return [service_flags()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("center", type=xyz_type("goal center"), metavar="X,Y,Z", help="goal center in m (scene frame)")
    parser.add_argument("--radius", type=float, default=DEFAULT_RADIUS_M, help="goal radius in m (default 0.3)")
    parser.add_argument("--method", choices=sorted(FIELD_KINDS), help="refuse unless the field is of this kind")
    parser.add_argument("--field", default="main", help="the served field to build from (default main)")
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the build and the planner")


def _build(session: zenoh.Session, args: argparse.Namespace) -> FieldBuilt:
    if args.method is not None:
        try:
            info = FieldClient(session, args.field).info(timeout_s=min(args.timeout, 5.0))
        except FieldQueryError as exc:
            raise InputError("--field", args.field, f"no field service answered: {exc}") from None
        if info.method != FIELD_KINDS[args.method]:
            raise InputError("--method", args.method, f"field {args.field!r} is a {info.method} field")
    request = FieldBuild(stamp_ns=wall_clock_ns(), seq=1, center_m=args.center, radius_m=args.radius)
    for reply in session.get(field_build_key(args.field), payload=encode(request), timeout=args.timeout):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), FieldBuilt)
        raise InputError("--field", args.field, f"the field service failed: {reply.err.payload.to_bytes()!r}")
    raise InputError("--field", args.field, f"no field service answered within {args.timeout:g} s")


class PlannerCounters:
    """The planner's goal counters, from its Status (callbacks only store)."""

    def __init__(self, session: zenoh.Session, vehicle: str):
        self.latest: dict[str, int] | None = None
        self.fault = ""
        self._sub = session.declare_subscriber(status_key(vehicle, "planner"), self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            status = decode(sample.payload.to_bytes(), Status)
        except InputError:
            return
        if status.service == "planner":
            self.fault = status.fault
            self.latest = {name: int(status.counters.get(name, 0)) for name in PLANNER_COUNTERS}


def _wait(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def send(session: zenoh.Session, args: argparse.Namespace) -> int:
    planner = PlannerCounters(session, args.vehicle)
    built = _build(session, args)
    if built.error:
        print(f"goal: refused: {built.error}", file=sys.stderr)
        return 1
    print(f"goal: field {built.field_id!r} serves the goal (built in {built.build_ms:.0f} ms)", file=sys.stderr)
    if not _wait(lambda: planner.latest is not None, args.timeout):
        print("goal: no planner status heard; the goal was not sent", file=sys.stderr)
        return 1
    before = dict(planner.latest)
    publisher = session.declare_publisher(render("goal", vehicle=args.vehicle))
    _wait(lambda: publisher.matching_status.matching, args.timeout)     # a client sends only to known subscribers
    publisher.put(encode(Goal(stamp_ns=wall_clock_ns(), seq=1, center_m=args.center, radius_m=args.radius,
                              field_id=built.field_id)))
    if not _wait(lambda: any(planner.latest[n] > before[n] for n in PLANNER_COUNTERS), args.timeout):
        print(f"goal: the planner did not take the goal within {args.timeout:g} s", file=sys.stderr)
        return 1
    if planner.latest["goals"] > before["goals"]:
        print(f"goal: the planner flies to {args.center.tolist()} r={args.radius:g} m", file=sys.stderr)
        return 0
    reason = planner.fault[len(GOAL_REFUSED_FAULT):] if planner.fault.startswith(GOAL_REFUSED_FAULT) else "see its log"
    print(f"goal: the planner refused the goal: {reason}", file=sys.stderr)
    return 1


def run(args: argparse.Namespace) -> int:
    validate_id("--field", args.field)
    if not (math.isfinite(args.radius) and args.radius > 0):
        raise InputError("--radius", args.radius, "must be a positive number of m")
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise InputError("--timeout", args.timeout, "must be a positive number of s")
    try:
        session = zenoh.open(zenoh_config(args))
    except zenoh.ZError as exc:
        raise InputError("--connect", args.connect, f"cannot open a Zenoh session: {exc}") from None
    with session:
        return send(session, args)
