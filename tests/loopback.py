"""Loopback Zenoh for process-level tests: fresh explicit endpoints, scouting off (shared by the test files)."""
from __future__ import annotations

import json

import zenoh

from hfmpc.services.stack import endpoint, free_tcp_port


def free_endpoint() -> str:
    return endpoint(free_tcp_port())


def listening_session(at: str) -> zenoh.Session:
    """A peer session that listens on `at` (services under test connect to it)."""
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps([at]))
    return zenoh.open(config)
