"""`python -m hfmpc.services.validator --scene SCENE [shared flags]`: the validator process (docs/methods.md and docs/architecture.md).

Checks every candidate on `hfmpc/<v>/planner/candidate` with ValidatorNode against the scene (loaded once),
publishes the accepted plan on `hfmpc/<v>/validator/accepted` and then a Verdict for every candidate on
`hfmpc/<v>/validator/verdict`. Map changes on `hfmpc/map/update` (and, at start and when a candidate names a newer
version, the field service's `hfmpc/map/current`) are adopted between candidates: the executing reference is
rechecked at once, and a braking plan it needs is published as accepted. Liveliness `hfmpc/<v>/validator/alive`; Status at 1 Hz and on change. Malformed
candidates are counted, logged and dropped. SIGINT/SIGTERM: exit 0. Bad flags or scene: one line on stderr, exit 2.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import zenoh

from hfmpc.common.resources import scene_flag
from hfmpc.common.envelope import EnvelopeConfig
from hfmpc.common.errors import InputError
from hfmpc.common.map_client import fetch_map_in_background, serve_map
from hfmpc.common.map_state import MapState
from hfmpc.common.messages import MAX_PAYLOAD_BYTES, MapUpdate, Pose, Trajectory, decode, encode, wall_clock_ns
from hfmpc.common.runtime import ServiceContext, add_realtime_flag, admit, admit_latest, guarded, service_flags
from hfmpc.common.scene import Scene, load_scene
from hfmpc.common.service_kit import Inbox, StatusReporter, run_service
from hfmpc.common.topics import MAP_UPDATE_KEY
from hfmpc.services.validator.node import ValidatorNode, readable_plan_id
from hfmpc.common.validate import ValidatorGeometry

POLL_S = 0.02               # how often the loop looks at map changes, the stop flag and the status clock while idle
INBOX_CAPACITY = 8          # candidates waiting to be checked; full, the oldest are dropped (and counted)
REPORTED_COUNTERS = ("candidates", "accepted", "rejected", "malformed", "dropped_candidates", "internal_errors",
                     "map_updates", "map_brakes", "map_brakes_uncertified")
MAP_ASK_EVERY_S = 1.0       # a candidate of an unknown map version asks the fleet for it at most this often
MAP_INBOX_CAPACITY = 8      # each update carries the whole map: dropping an older one loses nothing


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.validator", parents=[service_flags()],
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--scene", required=True, metavar="SCENE", type=scene_flag,
                        help="scene TOML file or shipped scene name")
    add_realtime_flag(parser, "validator")
    return parser


def _answer(ctx: ServiceContext, node: ValidatorNode, candidate: Trajectory | int, verdict_pub: zenoh.Publisher,
            accepted_pub: zenoh.Publisher) -> None:
    """Validate `candidate` and publish the answer; an int is the plan_id of a candidate that did not decode."""
    if isinstance(candidate, int):
        verdict, accepted = node.on_unreadable(candidate, wall_clock_ns()), None
    else:
        verdict, accepted = node.on_candidate(candidate, wall_clock_ns())
    if accepted is not None:
        # First: the accepted plan is the record the streamer flies and the planner continues; a validator killed
        # before the verdict leaves both agreeing, only the bookkeeping misses the verdict.
        accepted_pub.put(encode(accepted))
    if verdict is not None:
        verdict_pub.put(encode(verdict))
        if "continuity" in verdict.failed and node.executing is not None:
            # The planner continues another reference than the plan we hold: a peer whose link came back after a
            # stall may have missed our accepted record of it. Say again which plan the streamer flies; a repeat of
            # the plan they already hold changes nothing for the planner or the streamer.
            accepted_pub.put(encode(node.executing))
        if not verdict.accepted:
            ctx.log.info("rejected plan %d: %s", verdict.plan_id, ", ".join(
                f"{name} (worst {verdict.worst[name]:.4g})" if name in verdict.worst else name
                for name in verdict.failed))


def _take_maps(ctx: ServiceContext, node: ValidatorNode, maps: Inbox, accepted_pub: zenoh.Publisher) -> None:
    for update in maps.take_all():
        before = node.map.version
        brake = node.on_map(update, wall_clock_ns())
        if brake is not None:
            accepted_pub.put(encode(brake))
            ctx.log.warning("map version %d: the executing plan enters a new obstacle; braking from plan %d%s",
                            update.map_version, brake.plan_id, f" ({node.fault})" if node.fault else "")
        elif node.map.version > before:
            ctx.log.info("map version %d adopted (%d boxes added)%s", update.map_version, len(update.names),
                         f": {node.fault}" if node.fault else "")


def serve(ctx: ServiceContext, node: ValidatorNode) -> None:
    for name in REPORTED_COUNTERS:
        ctx.counters.increment(name, 0)
    inbox = Inbox(ctx, "candidates", INBOX_CAPACITY)
    maps = Inbox(ctx, "maps", MAP_INBOX_CAPACITY)

    # Poses come at 120 Hz and a candidate needs the newest: Zenoh keeps it without waking Python for each.
    poses = ctx.session.declare_subscriber(ctx.key("pose"), zenoh.handlers.RingChannel(1))

    def on_candidate(sample: zenoh.Sample) -> None:     # Zenoh thread: gate, hand over, never block
        candidate = admit(ctx.gate, sample, Trajectory)
        if candidate is not None:
            inbox.put(candidate)
        elif len(sample.payload) <= MAX_PAYLOAD_BYTES:
            payload = sample.payload.to_bytes()
            try:
                decode(payload, Trajectory)
            except InputError:      # malformed: answered with a well_formed rejection when it names its plan
                plan_id = readable_plan_id(payload)
                if plan_id is not None:
                    inbox.put(plan_id)

    subscribers = [ctx.session.declare_subscriber(ctx.key("candidate"),
                                                  guarded(ctx.counters, ctx.log, "taking a candidate", on_candidate)),
                   poses]
    map_worker = None
    if node.map is not None:
        subscribers.append(ctx.session.declare_subscriber(MAP_UPDATE_KEY, maps.callback(MapUpdate)))
        queryable, map_worker = serve_map(ctx.session, lambda: node.map.latest_update, ctx.counters, ctx.log)
        subscribers.append(queryable)
        fetch_map_in_background(ctx.session, maps.put, ctx.log)
    answer = guarded(ctx.counters, ctx.log, "validating a candidate", _answer)
    verdict_pub = ctx.session.declare_publisher(ctx.key("verdict"))
    accepted_pub = ctx.session.declare_publisher(ctx.key("accepted"))
    status = StatusReporter(ctx)
    try:
        ctx.declare_alive()
        status.publish("ok")
        take_maps = guarded(ctx.counters, ctx.log, "adopting a map change", _take_maps)
        asked_at = -math.inf
        while not ctx.stop.is_set():
            take_maps(ctx, node, maps, accepted_pub)
            candidate = inbox.get(timeout_s=min(POLL_S, status.due_in_s()))
            take_maps(ctx, node, maps, accepted_pub)
            if isinstance(candidate, Trajectory) and node.map is not None \
                    and candidate.map_version > node.map.version and time.monotonic() - asked_at > MAP_ASK_EVERY_S:
                asked_at = time.monotonic()         # made on a map we have not heard of: ask for it
                fetch_map_in_background(ctx.session, maps.put, ctx.log)
            if candidate is not None:
                pose = admit_latest(ctx.gate, poses, Pose)
                if pose is not None:
                    node.on_pose(pose)
                answer(ctx, node, candidate, verdict_pub, accepted_pub)
            status.update(*(("degraded", node.fault) if node.fault else ("ok",)))
        status.publish("stopping")
    finally:
        accepted_pub.undeclare()
        verdict_pub.undeclare()
        for subscriber in subscribers:
            subscriber.undeclare()
        if map_worker is not None:
            map_worker.close()


def _serve(ctx: ServiceContext, _args: argparse.Namespace, scene: Scene) -> None:
    node = ValidatorNode(ValidatorGeometry.from_scene(scene), ctx.counters, candidate_key=ctx.key("candidate"),
                         map_state=MapState(scene))
    node.warm_up()
    ctx.log.info("validating candidates against %s", scene.name)
    serve(ctx, node)


def main(argv: list[str] | None = None) -> int:
    return run_service("validator", build_parser(), argv, _serve,
                       prepare=lambda args, _closing: load_scene(args.scene),
                       envelope=lambda _args, scene: EnvelopeConfig.for_scene(scene), alive=False)


if __name__ == "__main__":
    sys.exit(main())
