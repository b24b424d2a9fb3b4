"""`python -m hfmpc.services.planner --scene SCENE --field-id ID [--method hf|dijkstra] [shared flags]`: the planner
process (docs/architecture.md).

At 10 Hz (absolute deadlines) it runs one PlannerNode cycle from the latest pose on `hfmpc/<v>/mocap/pose`, with
directions from the field service (`hfmpc/field/<ID>/query`), and publishes the candidate on
`hfmpc/<v>/planner/candidate`. Once the candidate's answer is in, it prepares the next cycle's plan
(PlannerNode.prepare: field query and QP), so that a cycle whose inputs are as foreseen only checks them and
publishes. The executing plan comes from `hfmpc/<v>/validator/accepted` (what the streamer
flies), verdicts (bookkeeping) from `hfmpc/<v>/validator/verdict`, goals from `hfmpc/<v>/mission/goal`.
Liveliness `hfmpc/<v>/planner/alive`; Status at 1 Hz and on change. SIGINT/SIGTERM: exit 0. Bad flags or scene:
one line on stderr, exit 2.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import zenoh

from hfmpc.common.errors import InputError
from hfmpc.common.inbound import EnvelopeConfig
from hfmpc.common.messages import Goal, Pose, Trajectory, Verdict, encode, wall_clock_ns
from hfmpc.common.runtime import (Inbox, RateLoop, ServiceContext, add_realtime_flag, admit_latest, service_flags,
                            service_session)
from hfmpc.common.scene import load_scene
from hfmpc.common.field_client import FieldClient, FieldQueryError
from hfmpc.services.planner.node import FIELD_METHOD, PlannerNode

STATUS_PERIOD_S = 1.0
FIELD_TIMEOUT_S = 0.05      # a direction query slower than this costs the cycle, not the schedule
GOAL_INFO_TIMEOUT_S = 0.2   # checking a new goal's field: rare, so it may take a little longer
FIELD_CHECK_TIMEOUT_S = 1.0     # the start-up check of the planner's own field (start-up may take a little)
# After publishing a candidate the loop waits this long for its whole answer, then prepares the next cycle from
# what it has. The next cycle takes what has come since without waiting: an answer later than a period is the
# validator's stall, and a second wait there would only delay every cycle while the validator is gone.
VERDICT_GRACE_S = 0.04
# Counters every Status carries from the start, so that a zero is visible as a zero.
REPORTED_COUNTERS = ("cycles", "candidates", "accepted", "rejected", "unanswered", "failed_solves",
                     "field_timeouts", "field_errors", "malformed", "missed_deadlines", "mocap_stale_cycles",
                     "missions_completed", "internal_errors", "prepared_hits", "prepared_misses")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.planner", parents=[service_flags()],
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--scene", required=True, metavar="PATH", help="scene TOML file")
    parser.add_argument("--field-id", required=True, metavar="ID", help="id of the served guidance field")
    parser.add_argument("--method", choices=sorted(FIELD_METHOD), default="hf")
    parser.add_argument("--no-prepare", action="store_true",
                        help="plan every cycle on its own critical path instead of preparing it once the previous "
                             "answer is in (the baseline of bench/runtime.py --no-prepare)")
    add_realtime_flag(parser, "planner")
    return parser


def _take_answers(node: PlannerNode, answers: Inbox, grace_s: float) -> None:
    """Hand every waiting accepted plan and verdict to the node (in arrival order), waiting up to `grace_s` for
    the whole answer to the last candidate (`PlannerNode.answer_pending`)."""
    deadline = time.monotonic() + grace_s
    while True:
        wait_s = max(0.0, deadline - time.monotonic()) if node.answer_pending else 0.0
        message = answers.get(wait_s)
        if message is None:
            return
        if isinstance(message, Trajectory):
            node.on_accepted(message)
        else:
            node.on_verdict(message)


def _take_goals(ctx: ServiceContext, node: PlannerNode, goals: Inbox) -> None:
    """The newest goal that came since the last cycle (each asks the field service once: a flood of goals must
    cost one query per cycle, and an older goal is overridden by a newer one anyway)."""
    waiting = goals.take_all()
    if waiting:
        ctx.counters.increment("goals_superseded", len(waiting) - 1)
    for goal in waiting[-1:]:
        try:
            info = FieldClient(ctx.session, goal.field_id).info(timeout_s=GOAL_INFO_TIMEOUT_S)
        except (FieldQueryError, InputError) as exc:    # no answer, or an id that is no key: the node refuses it
            ctx.log.warning("goal field %r: %s", goal.field_id, exc)
            info = None
        try:
            node.on_goal(goal, info)
        except InputError as exc:
            ctx.log.warning("goal refused: %s", exc)
            continue
        ctx.log.info("new goal %s r=%.2f guided by field %r", goal.center_m.tolist(), goal.radius_m, goal.field_id)


def _prepare(ctx: ServiceContext, node: PlannerNode, directions, next_cycle_ns: int) -> None:
    try:
        node.prepare(next_cycle_ns, directions)
    except FieldQueryError:     # the cycle will ask the field itself, and count what goes wrong then
        ctx.counters.increment("preparation_failures")
    except Exception:           # a bug must not ground the mission
        ctx.counters.increment("internal_errors")
        ctx.log.exception("preparing the next plan failed")


def _check_field(ctx: ServiceContext, node: PlannerNode, client: FieldClient) -> None:
    """Before the first cycle, ask the field service about the planner's field: one of the other method or leading
    to another goal is refused (InputError, exit 2), as a goal naming it would be; one that does not answer yet is
    only logged (the cycles count its failures until it does). A directions query follows, so that the first
    cycle's is not the session's first (measured: ~10 ms instead of ~2)."""
    try:
        info = client.info(timeout_s=FIELD_CHECK_TIMEOUT_S)
    except FieldQueryError as exc:
        ctx.log.warning("field %r not confirmed before the first cycle: %s", node.field_id, exc)
        return
    node.check_field(info)
    try:
        client.directions(np.tile(node.goal.center, (node.config.planner.horizon_stages, 1)),
                          timeout_s=FIELD_CHECK_TIMEOUT_S)
    except FieldQueryError as exc:
        ctx.log.warning("field %r: %s", node.field_id, exc)


def serve(ctx: ServiceContext, node: PlannerNode, *, prepare: bool = True) -> None:
    for name in REPORTED_COUNTERS:
        ctx.counters.increment(name, 0)
    clients = {node.field_id: FieldClient(ctx.session, node.field_id)}
    _check_field(ctx, node, clients[node.field_id])

    def directions(points):
        if node.field_id not in clients:
            clients[node.field_id] = FieldClient(ctx.session, node.field_id)
        return clients[node.field_id].directions(points, timeout_s=FIELD_TIMEOUT_S)

    answers, goals = Inbox(ctx, "answers", 64), Inbox(ctx, "goals", 4)
    # Poses come at 120 Hz and a cycle needs the newest: Zenoh keeps it without waking Python for each.
    poses = ctx.session.declare_subscriber(ctx.key("pose"), zenoh.handlers.RingChannel(1))
    declared = [poses,
                ctx.session.declare_subscriber(ctx.key("accepted"), answers.callback(Trajectory)),
                ctx.session.declare_subscriber(ctx.key("verdict"), answers.callback(Verdict)),
                ctx.session.declare_subscriber(ctx.key("goal"), goals.callback(Goal))]
    publisher = ctx.session.declare_publisher(ctx.key("candidate"))
    try:
        ctx.declare_alive()
        ctx.publish_status(*node.health)
        loop = RateLoop(node.config.planner.period_s, stop=ctx.stop)
        last_status_s, last_health, reported_missed = time.monotonic(), node.health, 0
        while loop.wait():
            cycle_start_ns = wall_clock_ns()
            candidate = None
            try:
                pose = admit_latest(ctx.gate, poses, Pose)
                if pose is not None:
                    node.on_pose(pose)
                _take_goals(ctx, node, goals)
                _take_answers(node, answers, 0.0)
                candidate = node.cycle(cycle_start_ns, directions)
            except Exception:   # a bug must not ground the mission: count it, say it loudly, keep cycling
                ctx.counters.increment("internal_errors")
                ctx.log.exception("planning cycle failed")
            if candidate is not None:
                publisher.put(encode(candidate))
                # Idle until the next deadline anyway: take this candidate's answer now and prepare the next
                # cycle's plan.
                try:
                    _take_answers(node, answers, VERDICT_GRACE_S)
                except Exception:
                    ctx.counters.increment("internal_errors")
                    ctx.log.exception("taking the validator's answer failed")
                if prepare:
                    _prepare(ctx, node, directions, cycle_start_ns + node.config.period_ns)
            if loop.missed > reported_missed:
                ctx.counters.increment("missed_deadlines", loop.missed - reported_missed)
                reported_missed = loop.missed
            now_s = time.monotonic()
            if node.health != last_health or now_s - last_status_s >= STATUS_PERIOD_S:
                if node.health != last_health and node.health[1]:
                    ctx.log.warning("%s", node.health[1])
                ctx.publish_status(*node.health)
                last_status_s, last_health = now_s, node.health
        ctx.publish_status("stopping")
    finally:
        publisher.undeclare()
        for subscriber in declared:
            subscriber.undeclare()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        scene = load_scene(args.scene)
        with service_session("planner", args, alive=False, envelope=EnvelopeConfig.for_scene(scene)) as ctx:
            node = PlannerNode(scene, ctx.counters, field_id=args.field_id, method=args.method)
            node.warm_up()
            ctx.log.info("planning %s on %s toward %s, guided by field %r", args.method, scene.name,
                         node.goal.center.tolist(), node.field_id)
            serve(ctx, node, prepare=not args.no_prepare)
    except InputError as exc:
        print(f"planner: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
