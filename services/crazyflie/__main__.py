"""`python -m hfmpc.services.crazyflie --backend {sim,radio} --start X,Y,Z [--uri URI] [...] [shared flags]`: the 100 Hz
setpoint streamer. Subscribes `hfmpc/<v>/validator/accepted` (plans) and `hfmpc/<v>/mocap/pose`, streams
full-state setpoints to the vehicle and publishes them on `hfmpc/<v>/crazyflie/setpoint`; Status on
`hfmpc/<v>/crazyflie/status` at 1 Hz and on change. SIGINT/SIGTERM: land along a certified landing (or hold and
say why), then exit 0. A landing of its own (mocap lost): exit 3 (`EXIT_LANDED`), so that a supervisor knows the
vehicle is down and does not restart it. Bad flags: one line on stderr, exit 2; a link that cannot be opened: one
line, exit 1.

Threads: the main thread ticks at absolute 100 Hz deadlines, by default under SCHED_FIFO (`--realtime`), sleeping
and then spinning the last `--spin-ms` (only under SCHED_FIFO: an ordinary thread that spins uses up its time
slice and is preempted, measured worse than sleeping alone); a pose thread forwards every mocap pose to the
vehicle (extpos) the moment it arrives. The Zenoh callbacks only hand the message over; the plans wait in an
inbox for the next tick.
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable

from hfmpc.common.envelope import EnvelopeConfig
from hfmpc.common.messages import Pose, Trajectory, encode, wall_clock_ns
from hfmpc.common.runtime import EXIT_FAILED, EXIT_LANDED, RateLoop, ServiceContext, admit, guarded
from hfmpc.common.service_kit import Inbox, InboxWorker, StatusReporter, run_service
from hfmpc.services.crazyflie.backends import LinkError, make_backend
from hfmpc.services.crazyflie.startup import RATE_HZ, SPIN_MS, StreamerSetup, build_parser, prepare
from hfmpc.services.crazyflie.flight_config import FlightConfig
from hfmpc.services.crazyflie.streamer import Streamer

POSE_INBOX = 16             # poses waiting for the forwarder; beyond that the oldest are dropped (counted)
PLAN_INBOX = 8              # plans waiting for the next tick (one comes per 100 ms); full, the newest are kept


def serve(ctx: ServiceContext, streamer: Streamer, spin_s: float = SPIN_MS / 1e3, tick_at_once: bool = False) -> None:
    """Stream until the streamer is done. `tick_at_once`: the first tick runs now, not a period from now (a standby
    taking over from a dead streamer: every millisecond without setpoints counts). Mocap poses go to the vehicle
    on arrival: the forwarder's thread hands each to `streamer.on_pose`, which forwards it to the backend at once."""
    plans, poses = Inbox(ctx, "plans", PLAN_INBOX), Inbox(ctx, "poses", POSE_INBOX)
    forwarder = InboxWorker(ctx, poses, "forwarding a pose", lambda pose: streamer.on_pose(pose, time.monotonic()),
                            thread_name="pose-forwarder")
    declared = [ctx.session.declare_subscriber(ctx.key("accepted"), plans.callback(Trajectory)),
                ctx.session.declare_subscriber(ctx.key("pose"), poses.callback(Pose))]
    setpoints = ctx.session.declare_publisher(ctx.key("setpoint"))
    offer = guarded(ctx.counters, ctx.log, "taking a plan", streamer.on_plan)
    sent: list = []
    tick = guarded(ctx.counters, ctx.log, "the 100 Hz tick",
                   lambda now_s, now_wall_ns: sent.append(streamer.tick(now_s, now_wall_ns)))
    # Its own stop event: SIGINT/SIGTERM (ctx.stop) starts the landing, the loop ends when the streamer is done.
    loop = RateLoop(1.0 / RATE_HZ, stop=threading.Event(), spin_s=spin_s if ctx.scheduling == "fifo" else 0.0)
    status = StatusReporter(ctx, loop)

    def cycle() -> bool:
        """One tick: plans in, a setpoint out, Status on change; True once the streamer is done."""
        now_s, now_wall_ns = time.monotonic(), wall_clock_ns()
        if ctx.stop.is_set():
            streamer.request_stop(now_s)        # once it took effect, repeating it changes nothing
        for plan in plans.take_all():
            offer(plan, now_wall_ns, now_s)
        sent.clear()
        tick(now_s, now_wall_ns)
        if sent and sent[0] is not None:
            setpoints.put(encode(sent[0]))
        status.update(*streamer.health(now_s, now_wall_ns))
        return streamer.done

    try:
        if not (tick_at_once and cycle()):
            while loop.wait():
                if cycle():
                    break
    finally:
        setpoints.undeclare()
        for subscriber in declared:
            subscriber.undeclare()
        forwarder.close()


def _fly(ctx: ServiceContext, args: argparse.Namespace, prepared: StreamerSetup,
         known_pose: tuple[Pose, float] | None = None) -> bool:
    """Connect the vehicle and stream until done; True when the streamer landed on its own (mocap lost).
    `known_pose`: (pose, monotonic arrival) of the latest pose a standby received before it took over, if it is
    still fresh (it holds there at its first tick; a stale one would be taken for where the vehicle is now)."""
    backend = make_backend(args.backend, prepared.uri, ctx.counters)
    try:
        backend.connect()
        ctx.log.info("%s backend on %s; start %s", args.backend, prepared.uri, list(prepared.config.start_m))
        streamer = Streamer(prepared.config, backend, ctx.counters, wall_clock_ns(), ctx.log,
                            geometry=prepared.geometry)
        if known_pose is not None:
            streamer.on_pose(*known_pose)
        serve(ctx, streamer, prepared.spin_s, tick_at_once=known_pose is not None)
        ctx.publish_status("stopping", "landed after losing motion capture" if streamer.landed_on_its_own else "")
        return streamer.landed_on_its_own
    finally:
        backend.close()


def _stand_by(ctx: ServiceContext, config: FlightConfig, ready: Callable[[], None],
              go: Callable[[], bool]) -> tuple[bool, tuple[Pose, float] | None]:
    """Keep the latest pose until `go()`: (whether to take over, that pose if it is still fresh)."""
    latest: list[tuple[Pose, float]] = []

    def keep(sample) -> None:
        pose = admit(ctx.gate, sample, Pose)
        if pose is not None:
            latest[:] = [(pose, time.monotonic())]

    watching = ctx.session.declare_subscriber(ctx.key("pose"), guarded(ctx.counters, ctx.log, "keeping a pose", keep))
    ready()
    taking_over = go()
    watching.undeclare()
    fresh = latest and time.monotonic() - latest[0][1] <= config.pose_timeout_s
    return taking_over, latest[0] if fresh else None


def main(argv: list[str] | None = None) -> int:
    return _run(argv)


def standby(argv: list[str], ready: Callable[[], None], go: Callable[[], bool]) -> int:
    """A spare streamer that is connected already: its session is open (the stack gives it a standby port to
    listen on: the streamer it stands by for still listens on the streamer's) and it keeps the latest pose. It
    calls `ready()`; once `go()` says so (False: exit 0) it declares its token, connects the vehicle and streams at
    once from that pose: a restarted streamer finds the vehicle airborne and holds where it is, with no wait for
    a session, the next pose or the next tick."""
    return _run(argv, ready, go)


def _run(argv: list[str] | None, ready: Callable[[], None] | None = None,
         go: Callable[[], bool] | None = None) -> int:
    """The process: `main`, or with `ready` and `go` the standby."""
    def fly(ctx: ServiceContext, args: argparse.Namespace, prepared: StreamerSetup) -> int:
        known = None
        if ready is not None and go is not None:
            taking_over, known = _stand_by(ctx, prepared.config, ready, go)
            if not taking_over:
                return 0
            ctx.declare_alive()
        return EXIT_LANDED if _fly(ctx, args, prepared, known) else 0
    return run_service("crazyflie", build_parser(__doc__.splitlines()[0]), argv, fly,
                       prepare=lambda args, _closing: prepare(args),
                       envelope=lambda _args, prepared: EnvelopeConfig.for_scene(prepared.scene),
                       alive=go is None, failures={LinkError: EXIT_FAILED})


if __name__ == "__main__":
    sys.exit(main())
