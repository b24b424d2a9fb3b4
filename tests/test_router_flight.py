"""The normal flight through one router with usrpwd + ACL (docs/architecture.md; `run_all.sh --profile router`): every
service a client of its role, the arena flown start → goal. Mid-flight a viz client puts forged plans and setpoints
on the command keys: nothing of it reaches the recorder or the streamer, while every legitimate topic does."""
from __future__ import annotations

import time
import pytest

from hfmpc.common.messages import Setpoint, Trajectory
from hfmpc.common.topics import render, status_key
from fault_rig import Recording, assert_flight_succeeded, fly
from router_rig import open_client
from hfmpc.services.stack_config import ROUTER_PREFIX, SERVICE_ORDER, local_routing

pytestmark = pytest.mark.process

V = "cf1"
FORGED = b"forged by viz"
FORGERIES = 20


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("routed")

    def forge(stack, watch, log) -> None:
        watch.flying_on_plans(0, 5)
        viz = open_client("viz", stack.config.routing.monitor_endpoint)
        try:
            for _ in range(FORGERIES):
                viz.put(render("accepted", vehicle=V), FORGED)
                viz.put(render("setpoint", vehicle=V), FORGED)
                time.sleep(0.02)        # pacing: the forgeries span many plan cycles
        finally:
            viz.close()
        log.notes["forged_until_accepted"] = watch.accepted_after(0)

    return fly(log_dir, forge, routing=local_routing())


def test_the_flight_through_the_router_succeeds_and_every_process_exits_0(flight):
    assert_flight_succeeded(flight)
    assert flight.ok, flight.describe()
    codes = flight.summary["exit_codes"]
    assert set(codes) == {*SERVICE_ORDER, ROUTER_PREFIX + "local"} and set(codes.values()) == {0}, codes


def test_every_topic_of_the_flight_passed_the_acl_and_no_forgery_did(flight):
    rec = Recording(flight.mcap)
    for name, kind in (("accepted", Trajectory), ("setpoint", Setpoint)):
        key = render(name, vehicle=V)
        assert rec.raw_counts.get(key, 0) > 20
        forged = [value for topic, _t, value in rec.messages if topic == key and not isinstance(value, kind)]
        assert forged == [], f"{len(forged)} forged messages on {key} were recorded"
    for name in ("pose", "candidate", "verdict"):
        assert rec.raw_counts.get(render(name, vehicle=V), 0) > 20, name
    for service in SERVICE_ORDER:
        assert rec.raw_counts.get(status_key(V, service), 0) >= 3, service
    assert flight.notes["forged_until_accepted"] >= 5
    assert rec.counter_rise("crazyflie", "malformed", 0, rec.last_log_ns) == 0
