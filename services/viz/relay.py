"""The viz's main loop: samples of the vehicle's keys (handed over by an Inbox) through the inbound gate into the
LiveView and out to the Foxglove server, the rate-limited direction slice from the field service, and the viz's
own status (on the server, never on Zenoh)."""
from __future__ import annotations

import argparse
import time
from typing import Any

from hfmpc.common.errors import InputError
from hfmpc.common.field_client import FieldClient, FieldQueryError, FieldTimeout
from hfmpc.common.messages import wall_clock_ns
from hfmpc.common.runtime import ServiceContext
from hfmpc.common.service_kit import STATUS_PERIOD_S, Inbox
from hfmpc.common.topics import MAP_UPDATE_KEY, SERVICES, parse, render, status_key
from hfmpc.services.viz.live import LiveView, Problem
from hfmpc.services.viz.server import VizServer

QUEUE_CAPACITY = 10_000         # ~40 s of the vehicle's traffic: only a stalled main loop fills it
_POLL_S = 0.05                  # longest wait for a sample; bounds how late a new subscriber gets the latched view
_BATCH = 2000                   # samples handled between two rounds of periodic work
_VEHICLE_TOPICS = ("pose", "candidate", "verdict", "accepted", "setpoint", "goal")


def subscribed_keys(vehicle: str) -> list[str]:
    """Every key the viz reads: exact keys, no wildcards (an ACL'd router delivers nothing to a subscription
    broader than the role may read)."""
    return ([render(name, vehicle=vehicle) for name in _VEHICLE_TOPICS] + [status_key(vehicle, s) for s in SERVICES]
            + [MAP_UPDATE_KEY])


class Viz:
    """The main loop's work: samples → LiveView → server, the rate-limited slice, the viz's own status."""

    def __init__(self, ctx: ServiceContext, view: LiveView, server: VizServer, args: argparse.Namespace):
        self.ctx = ctx
        self.view = view
        self.server = server
        self.samples = Inbox(ctx, "samples", QUEUE_CAPACITY, counter="queue_dropped", keep="oldest")
        self._slice_period_s = args.slice_period
        self._field_timeout_s = args.field_timeout
        self._clients: dict[str, FieldClient] = {}

    def on_sample(self, sample: Any) -> None:
        """Zenoh callback: stamp and enqueue, nothing else."""
        self.samples.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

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
                wait_s = _POLL_S
                for _ in range(1 + _BATCH):     # one, then what is already waiting: a flood must not starve the rest
                    item = self.samples.get(timeout_s=wait_s)
                    if item is None:
                        break
                    self.handle(*item)
                    wait_s = 0.0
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
