"""The streamer process's flags and what it makes of them before its session opens: the flight configuration, the
spin before each tick, the link URI and the scene's geometry, checked (InputError names the flag) and warmed up."""
from __future__ import annotations

import argparse
import math
import sys
from typing import NamedTuple

from hfmpc.common.resources import scene_flag
from hfmpc.common.errors import InputError
from hfmpc.common.flags import parse_xyz
from hfmpc.common.pose_gate import PoseGateConfig
from hfmpc.common.runtime import add_realtime_flag, service_flags
from hfmpc.common.scene import Scene, load_scene
from hfmpc.common.validate import ValidatorGeometry
from hfmpc.services.crazyflie.backends import BACKENDS, DEFAULT_URIS, check_uri
from hfmpc.services.crazyflie.buffer import BufferConfig, warm_up
from hfmpc.services.crazyflie.flight_config import FlightConfig

RATE_HZ = 100.0
SPIN_MS = 1.0               # a timed sleep wakes late by up to ~1 ms on a loaded host: spin the rest
# A thread waiting for the GIL gets it after at most this (Python's default is 5 ms): a pose that arrives while the
# tick runs Python, or a tick due while a pose is forwarded, waits no longer than that.
SWITCH_INTERVAL_S = 0.0005


class StreamerSetup(NamedTuple):
    scene: Scene
    config: FlightConfig
    spin_s: float
    uri: str
    geometry: ValidatorGeometry


def build_parser(description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.crazyflie", parents=[service_flags()],
                                     description=description)
    parser.add_argument("--backend", choices=BACKENDS, required=True)
    parser.add_argument("--scene", required=True, metavar="SCENE", type=scene_flag,
                        help="scene TOML file or shipped scene name: its workspace bounds every pose and plan the "
                             "streamer takes")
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


def prepare(args: argparse.Namespace) -> StreamerSetup:
    """The checked flags, then the warm-up: before the liveliness token, since alive means ready to stream at full
    rate."""
    scene = load_scene(args.scene)
    prepared = StreamerSetup(scene, flight_config(args, scene), spin_seconds(args.spin_ms),
                        check_uri(args.backend, args.uri or DEFAULT_URIS[args.backend]),
                        ValidatorGeometry.from_scene(scene))
    warm_up()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    return prepared
