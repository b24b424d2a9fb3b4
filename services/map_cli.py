"""`hfmpc map add-box NAME --min X,Y,Z --max X,Y,Z` and `hfmpc map remove-box NAME` [--timeout S] [shared Zenoh
flags]: put a box in the room, or take one away, while the vehicle flies (docs/architecture.md, "Map changes"), as
the operator.

The field service, the planner and the validator say which map version they hold (`hfmpc/map/current`); the next
version after the newest, with the box added or removed, is published on `hfmpc/map/update`, and the command waits
until the newest map held is it (exit 0; another edit that took the same version first: exit 1, run it again).
The validator enforces it from its next candidate, the planner avoids it and flies the field rebuilt on it. A name
already on the map (or not on it, to remove), or a box whose max is not above its min: the reason, exit 2. No field
service answering: one line, exit 2. A coordinate < 0 needs `--min=-1,0,0`.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import zenoh

from hfmpc.common.errors import InputError
from hfmpc.common.flags import xyz_type
from hfmpc.common.map_client import fetch_map
from hfmpc.common.map_state import edited
from hfmpc.common.messages import MapUpdate, encode
from hfmpc.common.runtime import service_flags, zenoh_config
from hfmpc.common.topics import MAP_UPDATE_KEY


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", required=True)
    add = actions.add_parser("add-box", parents=[service_flags()],
                             help="an obstacle box appears (raw extent; the vehicle's inflation is added)")
    add.add_argument("name", help="the box's name (one key chunk: no '/', '*', whitespace)")
    add.add_argument("--min", dest="box_min", type=xyz_type("--min"), required=True, metavar="X,Y,Z",
                     help="min corner, m")
    add.add_argument("--max", dest="box_max", type=xyz_type("--max"), required=True, metavar="X,Y,Z",
                     help="max corner, m")
    remove = actions.add_parser("remove-box", parents=[service_flags()], help="a box added while flying goes away")
    remove.add_argument("name")
    for sub in (add, remove):
        sub.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the field service")


def current_map(session: zenoh.Session, timeout_s: float) -> MapUpdate:
    """The newest map version a service holds; InputError when none answers within `timeout_s`."""
    current = fetch_map(session, timeout_s)
    if current is None:
        raise InputError("--connect", "hfmpc/map/current",
                         f"no service holding the map answered within {timeout_s:g} s")
    return current


def holds(held: MapUpdate, update: MapUpdate) -> bool:
    """`held` (a version as new or newer) has `update`'s change: its added boxes as sent, its removed ones gone.
    Two edits that took the same version number each find only one of them held."""
    if held.map_version < update.map_version:
        return False
    boxes = {name: (held.min_m[i].tolist(), held.max_m[i].tolist()) for i, name in enumerate(held.names)}
    for i, name in enumerate(update.names):
        if name in update.added and boxes.get(name) != (update.min_m[i].tolist(), update.max_m[i].tolist()):
            return False
    return not any(name in boxes for name in update.removed)


def publish_map(session: zenoh.Session, update: MapUpdate, timeout_s: float) -> bool:
    """Publish `update` on `hfmpc/map/update`; whether the fleet's newest map (`hfmpc/map/current`) holds its
    change within `timeout_s`."""
    publisher = session.declare_publisher(MAP_UPDATE_KEY)
    try:
        deadline = time.monotonic() + timeout_s
        while not publisher.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)        # a client sends only once it knows of a subscriber
        publisher.put(encode(update))
        while time.monotonic() < deadline:
            held = fetch_map(session, min(1.0, max(deadline - time.monotonic(), 0.05)))
            if held is not None and holds(held, update):
                return True
            if held is not None and held.map_version >= update.map_version:
                return False        # another edit took the version: ours is not what the fleet holds
            time.sleep(0.02)
        return False
    finally:
        publisher.undeclare()


def send(session: zenoh.Session, args: argparse.Namespace) -> int:
    current = current_map(session, args.timeout)
    if args.action == "add-box":
        update = edited(current, add=(args.name, args.box_min, args.box_max))
    else:
        update = edited(current, remove=args.name)
    held = publish_map(session, update, args.timeout)
    change = f"box {args.name!r} {'added' if update.added else 'removed'}"
    if held:
        print(f"map: version {update.map_version} ({change}; {len(update.names)} boxes added in all)",
              file=sys.stderr)
        return 0
    print(f"map: version {update.map_version} sent ({change}), but the fleet's map does not hold it (another edit "
          f"took the version, or no service confirmed within {args.timeout:g} s): run it again", file=sys.stderr)
    return 1


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise InputError("--timeout", args.timeout, "must be a positive number of s")
    try:
        session = zenoh.open(zenoh_config(args))
    except zenoh.ZError as exc:
        raise InputError("--connect", args.connect, f"cannot open a Zenoh session: {exc}") from None
    with session:
        return send(session, args)
