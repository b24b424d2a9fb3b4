"""`python -m hfmpc.services.planner --scene SCENE --field-id ID [--method hf|dijkstra] [shared flags]`: the planner
process (docs/architecture.md).

At 10 Hz (absolute deadlines) it runs one PlannerNode cycle from the latest pose on `hfmpc/<v>/mocap/pose`, with
directions from the field service (`hfmpc/field/<ID>/query`), and publishes the candidate on
`hfmpc/<v>/planner/candidate`. Once the candidate's answer is in, it prepares the next cycle's plan
(PlannerNode.prepare: field query and QP), so that a cycle whose inputs are as foreseen only checks them and
publishes. The executing plan comes from `hfmpc/<v>/validator/accepted` (what the streamer
flies), verdicts (bookkeeping) from `hfmpc/<v>/validator/verdict`, goals from `hfmpc/<v>/mission/goal`, map changes from
`hfmpc/map/update` (and the field service's `hfmpc/map/current` at start), after which the field of the goal on
the new map is built on request and switched to when it is served.
Liveliness `hfmpc/<v>/planner/alive`; Status at 1 Hz and on change. SIGINT/SIGTERM: exit 0. Bad flags or scene:
one line on stderr, exit 2.
"""
from __future__ import annotations

import argparse
import sys
import time

import zenoh

from hfmpc.common.resources import scene_flag
from hfmpc.common.envelope import EnvelopeConfig
from hfmpc.common.map_client import fetch_map_in_background, serve_map
from hfmpc.common.messages import Goal, MapUpdate, Pose, Trajectory, Verdict, encode, wall_clock_ns
from hfmpc.common.runtime import RateLoop, ServiceContext, add_realtime_flag, admit_latest, service_flags
from hfmpc.common.scene import Scene, load_scene
from hfmpc.common.service_kit import Inbox, StatusReporter, run_service
from hfmpc.common.field_client import FieldQueryError
from hfmpc.common.topics import MAP_UPDATE_KEY
from hfmpc.services.planner.fields import PlannerFields
from hfmpc.services.planner.node import FIELD_METHOD, PlannerNode

# After publishing a candidate the loop waits this long for its whole answer, then prepares the next cycle from
# what it has. The next cycle takes what has come since without waiting: an answer later than a period is the
# validator's stall, and a second wait there would only delay every cycle while the validator is gone.
VERDICT_GRACE_S = 0.04
# Counters every Status carries from the start, so that a zero is visible as a zero.
REPORTED_COUNTERS = ("cycles", "candidates", "accepted", "rejected", "unanswered", "failed_solves",
                     "field_timeouts", "field_errors", "malformed", "missed_deadlines", "mocap_stale_cycles",
                     "missions_completed", "internal_errors", "prepared_hits", "prepared_misses", "goals",
                     "goals_rejected", "goals_superseded", "goals_abandoned", "map_updates", "field_switches",
                     "fields_stale", "map_brakes")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.planner", parents=[service_flags()],
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--scene", required=True, metavar="SCENE", type=scene_flag,
                        help="scene TOML file or shipped scene name")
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


def _prepare(ctx: ServiceContext, node: PlannerNode, directions, next_cycle_ns: int) -> None:
    try:
        node.prepare(next_cycle_ns, directions)
    except FieldQueryError:     # the cycle will ask the field itself, and count what goes wrong then
        ctx.counters.increment("preparation_failures")
    except Exception:           # a bug must not ground the mission
        ctx.counters.increment("internal_errors")
        ctx.log.exception("preparing the next plan failed")


def serve(ctx: ServiceContext, node: PlannerNode, *, prepare: bool = True) -> None:
    for name in REPORTED_COUNTERS:
        ctx.counters.increment(name, 0)
    fields = PlannerFields(ctx.session, node, ctx.counters, ctx.log)
    fields.check_own_field()
    answers, goals, maps = Inbox(ctx, "answers", 64), Inbox(ctx, "goals", 4), Inbox(ctx, "maps", 8)
    # Poses come at 120 Hz and a cycle needs the newest: Zenoh keeps it without waking Python for each.
    poses = ctx.session.declare_subscriber(ctx.key("pose"), zenoh.handlers.RingChannel(1))
    declared = [poses,
                ctx.session.declare_subscriber(ctx.key("accepted"), answers.callback(Trajectory)),
                ctx.session.declare_subscriber(ctx.key("verdict"), answers.callback(Verdict)),
                ctx.session.declare_subscriber(ctx.key("goal"), goals.callback(Goal)),
                ctx.session.declare_subscriber(MAP_UPDATE_KEY, maps.callback(MapUpdate))]
    map_queryable, map_worker = serve_map(ctx.session, lambda: node.map.latest_update, ctx.counters, ctx.log)
    declared.append(map_queryable)
    fetch_map_in_background(ctx.session, maps.put, ctx.log)
    publisher = ctx.session.declare_publisher(ctx.key("candidate"))
    try:
        ctx.declare_alive()
        loop = RateLoop(node.config.planner.period_s, stop=ctx.stop)
        status = StatusReporter(ctx, loop)
        status.publish(*node.status)
        while loop.wait():
            cycle_start_ns = wall_clock_ns()
            candidate = None
            try:
                pose = admit_latest(ctx.gate, poses, Pose)
                if pose is not None:
                    node.on_pose(pose)
                for update in maps.take_all():
                    if node.on_map(update):
                        ctx.log.info("map version %d: avoiding %d added boxes", update.map_version,
                                     len(update.names))
                fields.take_field_versions()
                fields.take_goals(goals.take_all())
                fields.ask_field_version()
                _take_answers(node, answers, 0.0)
                candidate = node.cycle(cycle_start_ns, fields.directions)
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
                    _prepare(ctx, node, fields.directions, cycle_start_ns + node.config.period_ns)
            status.update(*node.status)
        status.publish("stopping")
    finally:
        publisher.undeclare()
        for subscriber in declared:
            subscriber.undeclare()
        map_worker.close()


def _serve(ctx: ServiceContext, args: argparse.Namespace, scene: Scene) -> None:
    node = PlannerNode(scene, ctx.counters, field_id=args.field_id, method=args.method)
    node.warm_up()
    ctx.log.info("planning %s on %s toward %s, guided by field %r", args.method, scene.name,
                 node.goal.center.tolist(), node.field_id)
    serve(ctx, node, prepare=not args.no_prepare)


def main(argv: list[str] | None = None) -> int:
    return run_service("planner", build_parser(), argv, _serve, prepare=lambda args, _closing: load_scene(args.scene),
                       envelope=lambda _args, scene: EnvelopeConfig.for_scene(scene), alive=False)


if __name__ == "__main__":
    sys.exit(main())
