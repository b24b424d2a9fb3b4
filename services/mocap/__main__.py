"""`python -m hfmpc.services.mocap --type TYPE [--host H] [--option KEY=VALUE]... [--vehicles FILE] [--scene SCENE]
[--latency-ms MS] [--velocity-tau-ms MS] [shared flags]`: the motion-capture bridge (docs/hardware.md).

Reads a real motion-capture system through libmotioncapture (vicon, optitrack, qualisys, vrpn, ... or `mock`) and
publishes a Pose per vehicle of the vehicles file on `hfmpc/<v>/mocap/pose` at the system's rate: capture time
corrected by the configured latency, in scene coordinates, velocity from a filtered derivative, gated
(hfmpc.services.mocap.tracking). Each vehicle has its own Status (`hfmpc/<v>/mocap/status`, 1 Hz and on change,
counters of every refusal) and liveliness token, declared once the system is connected. `--type mock` places each
rigid body at its vehicle's start (unless `--option rigid_bodies=...` says otherwise).
Without `--vehicles`: the one vehicle `--vehicle`, its rigid body of the same name, identity frame, the scene's
start. Bad flags or files: one line on stderr, exit 2; a system that refuses the connection: exit 1.
SIGINT/SIGTERM: exit 0.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import logging
import os
import sys
import threading
import time
from typing import NamedTuple

from hfmpc.common.counters import Counters
from hfmpc.common.errors import InputError
from hfmpc.common.messages import encode
from hfmpc.common.resources import scene_flag, shipped_scene
from hfmpc.common.runtime import EXIT_FAILED, ServiceContext, add_realtime_flag, service_flags
from hfmpc.common.scene import Scene, load_scene
from hfmpc.common.service_kit import StatusReporter, run_service
from hfmpc.common.vehicles import FrameTransform, VehicleSpec, load_vehicles
from hfmpc.services.mocap.bridge import Bridge, Outcome, mock_rigid_bodies
from hfmpc.services.mocap.source import (SYSTEM_TYPES, MotionCaptureSource, SourceError, parse_options,
                                        system_options)
from hfmpc.services.mocap.tracking import TRACKING_OUTCOMES, TrackingConfig

POSE_SILENCE_S = 0.5        # no pose of a vehicle for this long: its Status says degraded
READER_JOIN_S = 1.0         # after the stop, how long the frame reader may take to leave the system's wait
_BLOCKED_READERS: list = []


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.mocap", parents=[service_flags()],
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--type", required=True, choices=SYSTEM_TYPES, help="libmotioncapture backend")
    parser.add_argument("--host", help="the system's host or address (its `hostname` option)")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="a libmotioncapture option, e.g. port_command=1510, frequency=120 (repeatable)")
    parser.add_argument("--vehicles", metavar="FILE", help="vehicles file (deploy/vehicles.toml, schema 1)")
    parser.add_argument("--scene", type=scene_flag, default=shipped_scene("arena"), metavar="SCENE",
                        help="scene whose workspace gates the poses and whose start places `mock` bodies "
                             "(default: arena)")
    parser.add_argument("--latency-ms", type=float, default=TrackingConfig.latency_s * 1e3, metavar="MS",
                        help="capture to hand-over latency of the system, subtracted from the arrival time "
                             "(default 0: measure it)")
    parser.add_argument("--velocity-tau-ms", type=float, default=TrackingConfig.velocity_tau_s * 1e3, metavar="MS",
                        help="time constant of the velocity low-pass (default 20)")
    add_realtime_flag(parser, "mocap")
    return parser


class BridgeSetup(NamedTuple):
    scene: Scene
    vehicles: dict[str, VehicleSpec]
    system_type: str
    options: dict[str, str]
    tracking: TrackingConfig


def _prepare(args: argparse.Namespace, _closing: contextlib.ExitStack) -> BridgeSetup:
    scene = load_scene(args.scene)
    if args.vehicles:
        vehicles = load_vehicles(args.vehicles).vehicles
    else:
        vehicles = {args.vehicle: VehicleSpec(args.vehicle, "sim", "udp://unused", args.vehicle, None, 0.0,
                                              FrameTransform())}
    options = system_options(args.type, args.host, parse_options(args.option))
    if args.type == "mock":
        options.setdefault("rigid_bodies", mock_rigid_bodies(vehicles, scene))
    try:
        tracking = TrackingConfig(latency_s=args.latency_ms / 1e3, velocity_tau_s=args.velocity_tau_ms / 1e3)
    except InputError as exc:
        flag = {"latency_s": "--latency-ms", "velocity_tau_s": "--velocity-tau-ms"}.get(exc.field, exc.field)
        raise InputError(flag, exc.value * 1e3, exc.reason) from None
    return BridgeSetup(scene, vehicles, args.type, options, tracking)


class VehicleChannel:
    """One vehicle's side of the bridge: its publisher, its own Status and counters, its liveliness token."""

    def __init__(self, ctx: ServiceContext, vehicle: str):
        self.ctx = ctx if ctx.vehicle == vehicle else dataclasses.replace(
            ctx, vehicle=vehicle, counters=Counters(ctx.log), _status_seq=itertools.count(), _alive_token=None)
        for name in ("poses_published", "stale_frames", *TRACKING_OUTCOMES):
            self.ctx.counters.increment(name, 0)
        self.publisher = ctx.session.declare_publisher(self.ctx.key("pose"))
        self.status = StatusReporter(self.ctx)
        self.last_published_s = -1.0

    def take(self, outcome: Outcome) -> None:
        if outcome.pose is None:
            self.ctx.counters.increment(outcome.refusal)
            return
        self.publisher.put(encode(outcome.pose))
        self.ctx.counters.increment("poses_published")
        self.last_published_s = time.monotonic()

    def report(self, connected: bool, last_frame_s: float, system: str) -> None:
        now = time.monotonic()
        if not connected:
            self.status.update("starting", f"connecting to the {system} system")
        elif now - last_frame_s > POSE_SILENCE_S:
            self.status.update("degraded", f"no frame from the {system} system for {now - last_frame_s:.1f} s")
        elif now - self.last_published_s > POSE_SILENCE_S:
            self.status.update("degraded", "no pose of the vehicle passed the gate for "
                                           f"{now - max(self.last_published_s, 0.0):.1f} s")
        else:
            self.status.update("ok")


class FrameReader:
    """The thread that connects to the system and turns every frame into poses (waits release the interpreter)."""

    def __init__(self, setup: BridgeSetup, channels: dict[str, VehicleChannel], stop: threading.Event):
        self.setup, self.channels, self.stop = setup, channels, stop
        self.bridge = Bridge(setup.vehicles, setup.scene, setup.tracking)
        self.connected = threading.Event()
        self.failure = ""
        self.last_frame_s = -1.0
        self.source: MotionCaptureSource | None = None
        self.thread = threading.Thread(target=self._run, name="mocap-frames", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            source = MotionCaptureSource(self.setup.system_type, self.setup.options, self.stop)
        except SourceError as exc:
            self.failure = str(exc)
            self.stop.set()
            return
        self.source = source
        self.connected.set()
        while not self.stop.is_set():
            arrival_ns, frame = source.next_frame()
            if self.stop.is_set():
                break
            if frame is None:
                for channel in self.channels.values():
                    channel.ctx.counters.increment("stale_frames")
                continue
            self.last_frame_s = time.monotonic()
            for outcome in self.bridge.process(arrival_ns, frame):
                self.channels[outcome.vehicle].take(outcome)

    def finish(self, timeout_s: float) -> bool:
        """After `stop`: wake the wait for a frame and let the thread end; whether it did within `timeout_s`."""
        if self.source is not None:
            self.source.wake()
        self.thread.join(timeout_s)
        return not self.thread.is_alive()


def _serve(ctx: ServiceContext, _args: argparse.Namespace, setup: BridgeSetup) -> int:
    channels = {v: VehicleChannel(ctx, v) for v in setup.vehicles}
    reader = FrameReader(setup, channels, ctx.stop)
    declared = False
    # Publishers and tokens go with the session, which run_service closes after this returns.
    while not ctx.stop.wait(0.05):
        connected = reader.connected.is_set()
        if connected and not declared:
            for channel in channels.values():
                channel.ctx.declare_alive()
            declared = True
            ctx.log.info("connected to the %s system: %s", setup.system_type,
                         ", ".join(f"{v.vehicle} = body {v.rigid_body!r}" for v in setup.vehicles.values()))
        for channel in channels.values():
            channel.report(connected, reader.last_frame_s, setup.system_type)
    if reader.failure:
        print(f"mocap: error: {reader.failure}", file=sys.stderr)
        return EXIT_FAILED
    if not reader.finish(READER_JOIN_S):
        _BLOCKED_READERS.append(reader)
    for channel in channels.values():
        channel.status.publish("stopping")
    return 0


def main(argv: list[str] | None = None) -> int:
    code = run_service("mocap", build_parser(), argv, _serve, prepare=_prepare, alive=False)
    if _BLOCKED_READERS:
        # A reader still inside the system's wait for a frame (no frame came since the stop) cannot be joined,
        # and the interpreter's finalization under it ends in std::terminate: the session is closed, so leave.
        sys.stdout.flush()
        sys.stderr.flush()
        logging.shutdown()
        os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
