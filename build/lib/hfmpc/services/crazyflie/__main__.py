"""`python -m hfmpc.services.crazyflie --backend {sim,radio} --start X,Y,Z [--uri URI] [...] [shared flags]`: the 100 Hz
setpoint streamer. Subscribes `hfmpc/<v>/validator/accepted` (plans) and `hfmpc/<v>/mocap/pose`, streams
full-state setpoints to the vehicle and publishes them on `hfmpc/<v>/crazyflie/setpoint`; Status on
`hfmpc/<v>/crazyflie/status` at 1 Hz and on change. SIGINT/SIGTERM: land along a certified landing (or hold and say why), then exit 0. A landing of its own (mocap lost):
exit 3 (`EXIT_LANDED`), so that a supervisor knows the vehicle is down and does not restart it. Bad flags: one line on
stderr, exit 2; a link that cannot be opened: one line, exit 1.

Threads: the main thread ticks at absolute 100 Hz deadlines, by default under SCHED_FIFO (`--realtime`), sleeping
and then spinning the last `--spin-ms` (only under SCHED_FIFO: an ordinary thread that spins uses up its time
slice and is preempted, measured worse than sleeping alone); a pose thread forwards every mocap pose to the
vehicle (extpos) the moment it arrives. The Zenoh callback only hands the payload over; the plans wait in a Zenoh
channel for the next tick.
"""
from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from hfmpc.common.errors import InputError
from hfmpc.common.flags import parse_xyz
from hfmpc.common.inbound import EnvelopeConfig
from hfmpc.common.messages import Pose, Trajectory, encode, wall_clock_ns
from hfmpc.common.pose_gate import PoseGateConfig
from hfmpc.common.runtime import (EXIT_LANDED, Inbox, admit, RateLoop, ServiceContext, add_realtime_flag, guarded, service_flags,
                            service_session)
from hfmpc.common.scene import Scene, load_scene
from hfmpc.services.crazyflie.backends import BACKENDS, DEFAULT_URIS, LinkError, check_uri, make_backend
from hfmpc.services.crazyflie.buffer import BufferConfig, warm_up
from hfmpc.services.crazyflie.streamer import FlightConfig, Streamer
from hfmpc.common.validate import ValidatorGeometry

RATE_HZ = 100.0
STATUS_PERIOD_S = 1.0
SPIN_MS = 1.0               # a timed sleep wakes late by up to ~1 ms on a loaded host: spin the rest
POSE_INBOX = 16             # poses waiting for the forwarder; beyond that the oldest are dropped (counted)
PLAN_INBOX = 8              # plans waiting for the next tick (one comes per 100 ms); full, the newest are kept
# A thread waiting for the GIL gets it after at most this (Python's default is 5 ms): a pose that arrives while the
# tick runs Python, or a tick due while a pose is forwarded, waits no longer than that.
SWITCH_INTERVAL_S = 0.0005


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.crazyflie", parents=[service_flags()],
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=BACKENDS, required=True)
    parser.add_argument("--scene", required=True, metavar="PATH",
                        help="scene TOML file: its workspace bounds every pose and plan the streamer takes")
    parser.add_argument("--uri", help=f"link URI (default: {DEFAULT_URIS['sim']} for sim, "
                                      f"{DEFAULT_URIS['radio']} for radio)")
    parser.add_argument("--start", required=True, metavar="X,Y,Z",
                        help="take off (from below it) to this position and hold it until the first plan")
    parser.add_argument("--yaw-deg", type=float, default=0.0, help="heading held throughout (default 0)")
    parser.add_argument("--takeoff-duration", type=float, default=FlightConfig.takeoff_duration_s, metavar="S")
    parser.add_argument("--land-duration", type=float, default=FlightConfig.land_duration_s, metavar="S")
    parser.add_argument("--staleness-ms", type=float, default=BufferConfig.staleness_limit_s * 1e3,
                        help="refuse plans whose start lies further in the past")
    parser.add_argument("--spin-ms", type=float, default=SPIN_MS,
                        help=f"spin (instead of sleeping) this long before each tick (default {SPIN_MS})")
    add_realtime_flag(parser, "crazyflie")
    return parser


def flight_config(args: argparse.Namespace, scene: Scene) -> FlightConfig:
    return FlightConfig(start_m=tuple(parse_xyz("--start", args.start)), yaw_rad=math.radians(args.yaw_deg),
                        takeoff_duration_s=args.takeoff_duration, land_duration_s=args.land_duration,
                        buffer=BufferConfig(staleness_limit_s=args.staleness_ms / 1e3),
                        pose_gate=PoseGateConfig.for_scene(scene))


def spin_seconds(spin_ms: float) -> float:
    if isinstance(spin_ms, bool) or not isinstance(spin_ms, (int, float)) or not 0.0 <= spin_ms < 1e3 / RATE_HZ:
        raise InputError("--spin-ms", spin_ms, f"must be a number in [0, {1e3 / RATE_HZ:g})")
    return spin_ms / 1e3


class PoseForwarder:
    """Mocap poses to the vehicle on arrival: the Zenoh callback admits the pose (the inbound gate) into an inbox
    that keeps the newest, this thread hands each to `streamer.on_pose`, which forwards it to the backend at once."""

    def __init__(self, ctx: ServiceContext, streamer: Streamer):
        self._ctx, self._streamer = ctx, streamer
        self.inbox = Inbox(ctx, "poses", POSE_INBOX)
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pose-forwarder", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 2.0) -> None:
        """Forward what is queued, then stop (call it once the subscriber is undeclared)."""
        self._closing.set()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        forward = guarded(self._ctx.counters, self._ctx.log, "forwarding a pose",
                          lambda pose: self._streamer.on_pose(pose, time.monotonic()))
        while True:
            pose = self.inbox.get(timeout_s=0.05)
            if pose is not None:
                forward(pose)
            elif self._closing.is_set():
                return


def serve(ctx: ServiceContext, streamer: Streamer, spin_s: float = SPIN_MS / 1e3, tick_at_once: bool = False) -> None:
    """Stream until the streamer is done. `tick_at_once`: the first tick runs now, not a period from now (a standby
    taking over from a dead streamer: every millisecond without setpoints counts)."""
    plans = Inbox(ctx, "plans", PLAN_INBOX)
    forwarder = PoseForwarder(ctx, streamer)
    declared = [ctx.session.declare_subscriber(ctx.key("accepted"), plans.callback(Trajectory)),
                ctx.session.declare_subscriber(ctx.key("pose"), forwarder.inbox.callback(Pose))]
    setpoints = ctx.session.declare_publisher(ctx.key("setpoint"))
    offer = guarded(ctx.counters, ctx.log, "taking a plan", streamer.on_plan)
    sent: list = []
    tick = guarded(ctx.counters, ctx.log, "the 100 Hz tick",
                   lambda now_s, now_wall_ns: sent.append(streamer.tick(now_s, now_wall_ns)))
    # Its own stop event: SIGINT/SIGTERM (ctx.stop) starts the landing, the loop ends when the streamer is done.
    loop = RateLoop(1.0 / RATE_HZ, stop=threading.Event(), spin_s=spin_s if ctx.scheduling == "fifo" else 0.0)
    state = {"status_s": -math.inf, "health": None, "missed": 0}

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
        if loop.missed > state["missed"]:
            ctx.counters.increment("missed_deadlines", loop.missed - state["missed"])
            state["missed"] = loop.missed
        health = streamer.health(now_s, now_wall_ns)
        if health != state["health"] or now_s - state["status_s"] >= STATUS_PERIOD_S:
            if health != state["health"] and health[1]:
                ctx.log.warning("%s", health[1])
            ctx.publish_status(*health)
            state["status_s"], state["health"] = now_s, health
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


def _prepared(args: argparse.Namespace) -> tuple[Scene, FlightConfig, float, str, ValidatorGeometry]:
    scene = load_scene(args.scene)
    config = flight_config(args, scene)
    spin_s = spin_seconds(args.spin_ms)
    uri = check_uri(args.backend, args.uri or DEFAULT_URIS[args.backend])
    return scene, config, spin_s, uri, ValidatorGeometry.from_scene(scene)


def _fly(ctx: ServiceContext, args: argparse.Namespace, config: FlightConfig, spin_s: float, uri: str,
         geometry: ValidatorGeometry, known_pose: tuple[Pose, float] | None = None) -> bool:
    """Connect the vehicle and stream until done; True when the streamer landed on its own (mocap lost).
    `known_pose`: (pose, monotonic arrival) of the latest pose a standby received before it took over, if it is
    still fresh (it holds there at its first tick; a stale one would be taken for where the vehicle is now)."""
    backend = make_backend(args.backend, uri, ctx.counters)
    try:
        backend.connect()
        ctx.log.info("%s backend on %s; start %s", args.backend, uri, list(config.start_m))
        streamer = Streamer(config, backend, ctx.counters, wall_clock_ns(), ctx.log, geometry=geometry)
        if known_pose is not None:
            streamer.on_pose(*known_pose)
        serve(ctx, streamer, spin_s, tick_at_once=known_pose is not None)
        ctx.publish_status("stopping", "landed after losing motion capture" if streamer.landed_on_its_own else "")
        return streamer.landed_on_its_own
    finally:
        backend.close()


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
    args = build_parser().parse_args(argv)
    try:
        scene, config, spin_s, uri, geometry = _prepared(args)
        warm_up()       # before the liveliness token: alive means ready to stream at full rate
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        with service_session("crazyflie", args, alive=go is None,
                             envelope=EnvelopeConfig.for_scene(scene)) as ctx:
            known = None
            if go is not None:
                latest: list[tuple[Pose, float]] = []

                def keep(sample: Any) -> None:
                    pose = admit(ctx.gate, sample, Pose)
                    if pose is not None:
                        latest[:] = [(pose, time.monotonic())]

                watching = ctx.session.declare_subscriber(ctx.key("pose"),
                                                          guarded(ctx.counters, ctx.log, "keeping a pose", keep))
                ready()
                taking_over = go()
                watching.undeclare()
                if not taking_over:
                    return 0
                ctx.declare_alive()
                fresh = latest and time.monotonic() - latest[0][1] <= config.pose_timeout_s
                known = latest[0] if fresh else None
            landed = _fly(ctx, args, config, spin_s, uri, geometry, known)
    except InputError as exc:
        print(f"crazyflie: error: {exc}", file=sys.stderr)
        return 2
    except LinkError as exc:
        print(f"crazyflie: error: {exc}", file=sys.stderr)
        return 1
    return EXIT_LANDED if landed else 0


if __name__ == "__main__":
    sys.exit(main())
