"""`python -m hfmpc.services.viz [--host H] [--port P] [--scene SCENE] [--field-id ID] [shared flags]`: the remote
visualization subscriber.

Read-only on Zenoh: subscribes the vehicle's keys (pose, candidate, verdict, accepted, setpoint, goal, every
service's status), queries the field service for a horizontal slice of directions through the vehicle (at most
once per `--slice-period`), and never puts, publishes or declares a token. Serves Foxglove on ws://H:P
(`--port 0`: a free port); prints `viz: serving ws://H:P` on stdout once subscribed. Malformed messages are
counted and dropped; the viz's own counters appear on its `status` channel. SIGINT/SIGTERM: clean exit 0; bad
flags or files: one line on stderr, exit 2. Runs on any machine that reaches a peer or router (`--connect`).
"""
from __future__ import annotations

import argparse
import contextlib
import math
import sys
from typing import NamedTuple

from hfmpc.common.resources import scene_flag
from hfmpc.common.envelope import EnvelopeConfig
from hfmpc.common.runtime import service_flags
from hfmpc.common.scene import Scene, load_scene
from hfmpc.common.service_kit import run_service
from hfmpc.services.viz.live import LiveView
from hfmpc.services.viz.payloads import SliceConfig
from hfmpc.services.viz.relay import Viz
from hfmpc.services.viz.server import DEFAULT_HOST, DEFAULT_PORT, VizServer


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.viz", parents=[service_flags()],
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--host", default=DEFAULT_HOST, help=f"WebSocket bind address (default {DEFAULT_HOST})")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"WebSocket port (default {DEFAULT_PORT}; 0: a free port, printed)")
    parser.add_argument("--scene", metavar="SCENE", type=scene_flag,
                        help="scene file or shipped scene name, whose obstacles, workspace and goal to draw")
    parser.add_argument("--replay", action="store_true",
                        help="show recorded traffic put again on its keys: messages are not refused for their "
                             "old stamps or as replays (sizes and values are still checked)")
    parser.add_argument("--field-id", default="main", metavar="ID",
                        help="field of the direction slice (default main; a Goal names its own)")
    parser.add_argument("--slice-period", type=_positive, default=1.0, metavar="S",
                        help="seconds between direction-slice queries (default 1)")
    parser.add_argument("--slice-spacing", type=_positive, default=SliceConfig.spacing_m, metavar="M",
                        help=f"arrow spacing on the slice, m (default {SliceConfig.spacing_m})")
    parser.add_argument("--field-timeout", type=_positive, default=0.3, metavar="S",
                        help="timeout of one field query, s (default 0.3)")
    return parser


class VizSetup(NamedTuple):
    scene: Scene | None
    view: LiveView
    server: VizServer


def _prepare(args: argparse.Namespace, closing: contextlib.ExitStack) -> VizSetup:
    scene = load_scene(args.scene) if args.scene else None
    view = LiveView(args.vehicle, args.field_id, scene, slice_config=SliceConfig(spacing_m=args.slice_spacing))
    server = VizServer(args.vehicle, args.host, args.port)
    closing.callback(server.stop)
    return VizSetup(scene, view, server)


def _envelope(args: argparse.Namespace, prepared: VizSetup) -> EnvelopeConfig:
    live = not args.replay
    scene = prepared.scene
    return EnvelopeConfig.for_scene(scene, live=live) if scene is not None else EnvelopeConfig(live=live)


def main(argv: list[str] | None = None) -> int:
    # No liveliness token: the viz role may only subscribe and query (docs/architecture.md).
    return run_service("viz", build_parser(), argv,
                       lambda ctx, args, prepared: Viz(ctx, prepared.view, prepared.server, args).run(),
                       prepare=_prepare, envelope=_envelope, alive=False)


if __name__ == "__main__":
    sys.exit(main())
