"""Shared helpers of the router tests: the shipped router profile on a fresh loopback port, clients of a role from
the shipped client configs, and an inbox that collects what a subscriber received."""
from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from hfmpc.services.router.router import router_config

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
SETTLE_S = 0.3          # declarations reach the router and its other clients well within this on loopback


def open_router(listen: str, profile: Path = DEPLOY / "router.json5") -> zenoh.Session:
    return zenoh.open(router_config(profile, listen=[listen]))


def client_config(role: str, endpoint: str, password: str | None = None) -> zenoh.Config:
    config = zenoh.Config.from_file(str(DEPLOY / "clients" / f"{role}.json5"))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if password is not None:
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return config


def open_client(role: str, endpoint: str, password: str | None = None) -> zenoh.Session:
    return zenoh.open(client_config(role, endpoint, password))


class Inbox:
    """Payloads received per key (a subscriber or liveliness callback; it only appends)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.received: dict[str, list[bytes]] = {}

    def __call__(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes() if sample.kind == zenoh.SampleKind.PUT else b"<delete>"
        with self._lock:
            self.received.setdefault(str(sample.key_expr), []).append(payload)

    def get(self, key: str) -> list[bytes]:
        with self._lock:
            return list(self.received.get(key, []))


def wait_for(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()
