"""What the launcher knows of a running stack (hfmpc.services.launch): the latest Status per service, the live
services, and whether the planner has reached its last goal, from a Zenoh session (no work in callbacks)."""
from __future__ import annotations

import logging
import threading

import zenoh

from hfmpc.common.envelope import EnvelopeConfig
from hfmpc.common.inbound import InboundGate
from hfmpc.common.messages import Status
from hfmpc.common.runtime import Counters, admit, guarded


class Monitor:
    """Latest Status per service and the set of live services, from a Zenoh session (no work in callbacks). Status
    messages pass the inbound gate, and one whose `service` is not the one its key names is refused
    (`status_service_mismatch`): a service speaks only for itself."""

    def __init__(self, session: zenoh.Session, vehicle: str):
        self.session = session      # fault scripts declare their own (non-blocking) subscribers on it
        self._lock = threading.Lock()
        self.status: dict[str, Status] = {}
        self.alive: set[str] = set()
        log = logging.getLogger("hfmpc.launch")
        self.counters = Counters(log)
        self._gate = InboundGate(EnvelopeConfig(), self.counters, log)
        self._subs = [
            session.declare_subscriber(f"hfmpc/{vehicle}/*/status",
                                       guarded(self.counters, log, "reading a status", self._on_status)),
            session.liveliness().declare_subscriber(f"hfmpc/{vehicle}/*/alive", self._on_alive, history=True),
        ]

    def last_goal_reached(self) -> bool:
        """Whether the planner has reached the goal it flies to, by its own counters: each goal it took, and the
        scene's own, was either reached or abandoned for a newer one. (Counting goals on their key here instead
        would let any message on it, hostile or refused, hold the mission open.)"""
        reached = self.counter("planner", "missions_completed")
        return reached > 0 and reached + self.counter("planner", "goals_abandoned") == 1 + self.counter("planner",
                                                                                                         "goals")

    def _on_status(self, sample: zenoh.Sample) -> None:
        status = admit(self._gate, sample, Status)
        if status is None:
            return
        if status.service != str(sample.key_expr).split("/")[2]:
            self.counters.increment("status_service_mismatch")
            return
        with self._lock:
            self.status[status.service] = status

    def _on_alive(self, sample: zenoh.Sample) -> None:
        service = str(sample.key_expr).split("/")[2]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(service)
            else:
                self.alive.discard(service)

    def is_alive(self, service: str) -> bool:
        with self._lock:
            return service in self.alive

    def state(self, service: str) -> str | None:
        with self._lock:
            status = self.status.get(service)
            return status.state if status else None

    def counter(self, service: str, name: str) -> int:
        with self._lock:
            status = self.status.get(service)
            return int(status.counters.get(name, 0)) if status else 0
