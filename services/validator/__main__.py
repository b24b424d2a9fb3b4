"""`python -m services.validator --scene SCENE [shared flags]`: the validator process (SPEC §6, §8.1).

Checks every candidate on `hfmpc/<v>/planner/candidate` with ValidatorNode against the scene (loaded once),
publishes the accepted plan on `hfmpc/<v>/validator/accepted` and then a Verdict for every candidate on
`hfmpc/<v>/validator/verdict`. Liveliness `hfmpc/<v>/validator/alive`; Status at 1 Hz and on change. Malformed
candidates are counted, logged and dropped. SIGINT/SIGTERM: exit 0. Bad flags or scene: one line on stderr, exit 2.
"""
from __future__ import annotations

import argparse
import queue
import sys
import time

import zenoh

from common.errors import InputError
from common.messages import encode, wall_clock_ns
from common.runtime import ServiceContext, add_realtime_flag, service_flags, service_session
from common.scene import load_scene
from services.validator.node import ValidatorNode
from services.validator.validate import ValidatorGeometry

STATUS_PERIOD_S = 1.0
POLL_S = 0.05               # how often the loop looks at the stop flag and the status clock while idle
INBOX_CAPACITY = 64         # candidates waiting to be checked; beyond that they are dropped (and counted)
REPORTED_COUNTERS = ("candidates", "accepted", "rejected", "malformed", "dropped_candidates", "internal_errors")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m services.validator", parents=[service_flags()],
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--scene", required=True, metavar="PATH", help="scene TOML file")
    add_realtime_flag(parser, "validator")
    return parser


def _answer(ctx: ServiceContext, node: ValidatorNode, payload: bytes, verdict_pub: zenoh.Publisher,
            accepted_pub: zenoh.Publisher) -> None:
    try:
        verdict, accepted = node.on_payload(payload, wall_clock_ns())
    except Exception:   # a bug must not stop validation: count it, say it loudly, keep serving
        ctx.counters.increment("internal_errors")
        ctx.log.exception("validating a candidate failed")
        return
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


def serve(ctx: ServiceContext, node: ValidatorNode) -> None:
    for name in REPORTED_COUNTERS:
        ctx.counters.increment(name, 0)
    inbox: queue.Queue[bytes] = queue.Queue(INBOX_CAPACITY)

    def on_candidate(sample: zenoh.Sample) -> None:     # Zenoh thread: hand over, never block
        try:
            inbox.put_nowait(sample.payload.to_bytes())
        except queue.Full:
            ctx.counters.increment("dropped_candidates")

    subscriber = ctx.session.declare_subscriber(ctx.key("candidate"), on_candidate)
    verdict_pub = ctx.session.declare_publisher(ctx.key("verdict"))
    accepted_pub = ctx.session.declare_publisher(ctx.key("accepted"))
    try:
        ctx.declare_alive()
        ctx.publish_status("ok")
        next_status_s = time.monotonic() + STATUS_PERIOD_S
        while not ctx.stop.is_set():
            try:
                payload = inbox.get(timeout=max(0.0, min(POLL_S, next_status_s - time.monotonic())))
            except queue.Empty:
                payload = None
            if payload is not None:
                _answer(ctx, node, payload, verdict_pub, accepted_pub)
            if time.monotonic() >= next_status_s:
                ctx.publish_status("ok")
                next_status_s = time.monotonic() + STATUS_PERIOD_S
        ctx.publish_status("stopping")
    finally:
        accepted_pub.undeclare()
        verdict_pub.undeclare()
        subscriber.undeclare()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        scene = load_scene(args.scene)
        with service_session("validator", args, alive=False) as ctx:
            node = ValidatorNode(ValidatorGeometry.from_scene(scene), ctx.counters,
                                 candidate_key=ctx.key("candidate"))
            node.warm_up()
            ctx.log.info("validating candidates against %s", scene.name)
            serve(ctx, node)
    except InputError as exc:
        print(f"validator: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
