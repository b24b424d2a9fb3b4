"""The launcher's Monitor (real Zenoh sessions on loopback): a Status counts only on the key of the service it
names; one that speaks for another service is refused and counted."""
from __future__ import annotations

import json

import zenoh

from hfmpc.common.messages import Status, encode, wall_clock_ns
from hfmpc.common.topics import status_key
from hfmpc.services.monitor import Monitor
from loopback import free_endpoint, listening_session
from router_rig import wait_for

V = "cf1"


def _status(service: str, seq: int, state: str = "ok") -> bytes:
    return encode(Status(stamp_ns=wall_clock_ns(), seq=seq, service=service, state=state, counters={}, fault=""))


def test_a_status_on_another_services_key_is_refused_and_counted():
    at = free_endpoint()
    with listening_session(at) as here:
        monitor = Monitor(here, V)
        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("connect/endpoints", json.dumps([at]))
        with zenoh.open(config) as sender:
            impostor = sender.declare_publisher(status_key(V, "planner"))
            assert wait_for(lambda: impostor.matching_status.matching)
            impostor.put(_status("validator", 0, state="fault"))
            sender.put(status_key(V, "validator"), _status("validator", 1))
            assert wait_for(lambda: monitor.state("validator") == "ok")
            assert wait_for(lambda: monitor.counters.snapshot().get("status_service_mismatch") == 1)
            assert monitor.state("planner") is None and monitor.state("validator") == "ok"
