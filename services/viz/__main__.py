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
import math
import queue
import sys
import time
from typing import Any

from hfmpc.common.errors import InputError
from hfmpc.common.messages import wall_clock_ns
from hfmpc.common.inbound import EnvelopeConfig
from hfmpc.common.runtime import ServiceContext, service_flags, service_session
from hfmpc.common.scene import load_scene
from hfmpc.common.topics import SERVICES, parse, render, status_key
from hfmpc.common.field_client import FieldClient, FieldQueryError, FieldTimeout
from hfmpc.services.viz.live import LiveView, Problem
from hfmpc.services.viz.payloads import SliceConfig
from hfmpc.services.viz.server import DEFAULT_HOST, DEFAULT_PORT, VizServer

QUEUE_CAPACITY = 10_000         # ~40 s of the vehicle's traffic: only a stalled main loop fills it
STATUS_PERIOD_S = 1.0
_POLL_S = 0.05                  # longest wait for a sample; bounds how late a new subscriber gets the latched view
_BATCH = 2000                   # samples handled between two rounds of periodic work
_VEHICLE_TOPICS = ("pose", "candidate", "verdict", "accepted", "setpoint", "goal")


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
    parser.add_argument("--scene", metavar="SCENE.toml", help="scene whose obstacles, workspace and goal to draw")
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


def subscribed_keys(vehicle: str) -> list[str]:
    """Every key the viz reads: exact keys, no wildcards (an ACL'd router delivers nothing to a subscription
    broader than the role may read)."""
    return [render(name, vehicle=vehicle) for name in _VEHICLE_TOPICS] + [status_key(vehicle, s) for s in SERVICES]


class Viz:
    """The main loop's work: samples → LiveView → server, the rate-limited slice, the viz's own status."""

    def __init__(self, ctx: ServiceContext, view: LiveView, server: VizServer, args: argparse.Namespace):
        self.ctx = ctx
        self.view = view
        self.server = server
        self.samples: queue.Queue = queue.Queue(QUEUE_CAPACITY)
        self._slice_period_s = args.slice_period
        self._field_timeout_s = args.field_timeout
        self._clients: dict[str, FieldClient] = {}

    def on_sample(self, sample: Any) -> None:
        """Zenoh callback: stamp and enqueue, nothing else."""
        try:
            self.samples.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        except queue.Full:
            self.ctx.counters.increment("queue_dropped")

    def handle(self, key: str, payload: bytes, receive_ns: int) -> None:
        try:
            topic, ids = parse(key)
        except InputError:
            self.ctx.counters.increment("unknown_key")
            return
        msg = self.ctx.gate.admit_bytes(key, payload, topic.message, receive_ns)
        if msg is None:
            return
        self.ctx.counters.increment("received")
        try:
            outputs = self.view.on_message(topic.name, ids.get("service"), msg, receive_ns)
        except InputError as exc:   # valid on the wire yet not drawable: dropped like a malformed one
            self.ctx.counters.malformed(key, exc)
            return
        for out in outputs:
            if isinstance(out, Problem):
                self.server.show_problem(out)
            else:
                self.server.publish(out)

    def update_slice(self) -> None:
        field_id = self.view.field_id
        try:
            client = self._clients.get(field_id)
            if client is None:
                client = self._clients[field_id] = FieldClient(self.ctx.session, field_id)
            if self.view.needs_field_info:
                self.view.set_field_info(client.info(timeout_s=self._field_timeout_s))
            request = self.view.slice_request()
            if request is None:
                return
            directions = client.directions(request.points_m, timeout_s=self._field_timeout_s)
        except FieldTimeout:
            self.ctx.counters.increment("field_timeouts")
            return
        except (FieldQueryError, InputError) as exc:
            if self.ctx.counters.increment("field_errors") == 1:
                self.ctx.log.warning("field %r: %s", field_id, exc)
            return
        self.server.publish(self.view.on_slice(request, directions, wall_clock_ns()))
        self.ctx.counters.increment("slices")

    def run(self) -> None:
        subscribers = [self.ctx.session.declare_subscriber(key, self.on_sample)
                       for key in subscribed_keys(self.ctx.vehicle)]
        try:
            for out in self.view.scene_outputs(wall_clock_ns()):
                self.server.publish(out)
            print(f"viz: serving ws://{self.server.host}:{self.server.port}", flush=True)
            next_slice_s = next_status_s = time.monotonic()
            while not self.ctx.stop.is_set():
                try:
                    self.handle(*self.samples.get(timeout=_POLL_S))
                    for _ in range(_BATCH):     # what is already waiting, but a flood must not starve the rest
                        self.handle(*self.samples.get_nowait())
                except queue.Empty:
                    pass
                self.server.replay_to_new_subscribers()
                now_s = time.monotonic()
                if now_s >= next_slice_s:
                    self.update_slice()
                    next_slice_s = time.monotonic() + self._slice_period_s
                if now_s >= next_status_s:
                    self.server.publish(self.view.own_status("ok", self.ctx.counters.snapshot(), wall_clock_ns()))
                    next_status_s += STATUS_PERIOD_S
        finally:
            for subscriber in subscribers:
                subscriber.undeclare()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        scene = load_scene(args.scene) if args.scene else None
        view = LiveView(args.vehicle, args.field_id, scene, slice_config=SliceConfig(spacing_m=args.slice_spacing))
        server = VizServer(args.vehicle, args.host, args.port)
        try:
            # No liveliness token: the viz role may only subscribe and query (docs/architecture.md).
            live = not args.replay
            envelope = EnvelopeConfig.for_scene(scene, live=live) if scene is not None else EnvelopeConfig(live=live)
            with service_session("viz", args, alive=False, envelope=envelope) as ctx:
                Viz(ctx, view, server, args).run()
        finally:
            server.stop()
    except InputError as exc:
        print(f"viz: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
