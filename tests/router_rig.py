"""Shared helpers of the router tests: the shipped router profile on a fresh loopback port, clients of a role from
the shipped client configs, an inbox that collects what a subscriber received, and waits for a route to exist."""
from __future__ import annotations

import base64
import json
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import zenoh

from hfmpc.services.router.profiles import client_path
from hfmpc.services.router.router import router_config
from hfmpc.services.router.secrets import deployment, files, write
from hfmpc.services.stack import wait_until

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
QUIET_S = 0.3           # a test waits this long to show nothing more arrives (loopback deliveries take milliseconds)
PROBE = b"probe"        # payload of a probe put: an Inbox keeps it apart from what it received
PROBE_VEHICLE = "probe"  # vehicle of a probe liveliness token (a token carries no payload to mark it by)


def make_secrets(out: Path, vehicles: Sequence[str] = ("cf1", "cf2"),
                 ground_hosts: Sequence[str] = ("127.0.0.1",)) -> Path:
    """A deployment folder as `hfmpc secrets init` writes it (with a vehicle router: it has a ground host)."""
    write(out, files(deployment(vehicles, ground_hosts), out), force=False)
    return out


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def open_router(listen: str, profile: Path = DEPLOY / "router.json5") -> zenoh.Session:
    return zenoh.open(router_config(profile, listen=[listen]))


def client_config(role: str, endpoint: str, password: str | None = None, vehicle: str = "cf1",
                  clients_dir: Path = DEPLOY / "clients") -> zenoh.Config:
    """The client config of `role` for `vehicle` (of the test profile, or of `clients_dir`), dialling `endpoint`."""
    config = zenoh.Config.from_file(str(client_path(clients_dir, role, vehicle)))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if password is not None:
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return config


def open_client(role: str, endpoint: str, password: str | None = None, vehicle: str = "cf1",
                clients_dir: Path = DEPLOY / "clients") -> zenoh.Session:
    return zenoh.open(client_config(role, endpoint, password, vehicle, clients_dir))


class Inbox:
    """Payloads received per key (a subscriber or liveliness callback; it only appends); probes are kept apart, as
    the keys they arrived on."""

    def __init__(self):
        self._lock = threading.Lock()
        self.received: dict[str, list[bytes]] = {}
        self._probed: set[str] = set()

    def __call__(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes() if sample.kind == zenoh.SampleKind.PUT else b"<delete>"
        with self._lock:
            if payload == PROBE or key.split("/")[1:2] == [PROBE_VEHICLE]:
                self._probed.add(key)
            else:
                self.received.setdefault(key, []).append(payload)

    def get(self, key: str) -> list[bytes]:
        with self._lock:
            return list(self.received.get(key, []))

    def probed(self, key: str) -> bool:
        with self._lock:
            return key in self._probed


def wait_for(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Whether `predicate()` came to hold within `timeout_s` (polled every 10 ms: deliveries on loopback are fast)."""
    return wait_until(predicate, timeout_s, poll_s=0.01)


def routed(put: Callable[[bytes], object], *arrivals: tuple[Inbox, str]) -> bool:
    """Whether a probe sent by `put` reached every (inbox, key) of `arrivals` within wait_for's timeout: the
    subscribers' declarations have spread through the router. It is sent again each poll, as one sent before the route
    exists is dropped."""
    def arrived() -> bool:
        put(PROBE)
        return all(inbox.probed(key) for inbox, key in arrivals)
    return wait_for(arrived)
