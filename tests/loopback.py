"""Loopback Zenoh for process-level tests: fresh explicit endpoints, scouting off, and what a subscriber got
(shared by the test files)."""
from __future__ import annotations

import json
import time

import zenoh

from hfmpc.common.messages import decode
from hfmpc.services.stack_config import endpoint, free_tcp_port


def free_endpoint() -> str:
    return endpoint(free_tcp_port())


def listening_session(at: str) -> zenoh.Session:
    """A peer session that listens on `at` (services under test connect to it)."""
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps([at]))
    return zenoh.open(config)


class Received:
    """Everything a subscriber of `key` got, decoded as `kind`, with the local receive time (`pull` drains it)."""

    def __init__(self, session: zenoh.Session, key: str, kind: type):
        self.kind = kind
        self.items: list[tuple[float, object]] = []
        self._sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(100_000))

    def pull(self) -> list:
        while (sample := self._sub.try_recv()) is not None:
            self.items.append((time.time(), decode(sample.payload.to_bytes(), self.kind)))
        return [msg for _t, msg in self.items]
