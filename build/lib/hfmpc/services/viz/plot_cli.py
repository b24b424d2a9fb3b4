"""`hfmpc plot MCAP --out DIR [--scene SCENE] [--vehicle V] [--allow-truncated]`: PNG figures of a recorded flight
(top and side views with raw and inflated obstacles, planned vs executed path, speed and jerk over time).

Top-level imports stay light (`hfmpc --help` builds every parser); matplotlib loads inside `run`.
"""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mcap", metavar="MCAP", help="flight log written by the recorder")
    parser.add_argument("--out", required=True, metavar="DIR", help="directory for the PNG figures (created)")
    parser.add_argument("--scene", metavar="SCENE.toml",
                        help="scene file (default: the one the recorder stored, found by path or name and hash)")
    parser.add_argument("--vehicle", default="cf1", help="vehicle id (default cf1)")
    parser.add_argument("--allow-truncated", action="store_true",
                        help="plot a log cut short (recorder killed) up to its last flushed chunk")


def run(args: argparse.Namespace) -> int:
    from hfmpc.common.topics import validate_vehicle
    from hfmpc.services.viz.plot import load_flight, plot_flight

    log = load_flight(args.mcap, vehicle=validate_vehicle(args.vehicle), scene_path=args.scene,
                      allow_truncated=args.allow_truncated)
    for path in plot_flight(log, args.out):
        print(path)
    return 0
