"""The flight of a deployment across machines, on one host (docs/security.md): `hfmpc secrets init`'s ground router
(recorder, field, validator, planner) and vehicle router (mocap_sim, crazyflie), linked over mutual TLS, every
service a client of its own user. The arena is flown start → goal. Mid-flight five intruders try both routers:
without credentials, with a wrong password, with another vehicle's credentials, with a certificate another CA
signed, and reusing the ground router's zid. Each puts well-formed plans, setpoints, poses and goals on this
vehicle's command keys: nothing of it reaches the recorder or the streamer, while every legitimate topic does."""
from __future__ import annotations

import json

import numpy as np
import pytest
import zenoh

from hfmpc.common.messages import Goal, Pose, Trajectory, encode, wall_clock_ns
from hfmpc.common.topics import render, status_key
from hfmpc.services.router.pki import CertificateAuthority
from hfmpc.services.stack_config import (ROUTER_PREFIX, SERVICE_ORDER, RouterHost, Routing, free_tcp_port)
from fault_rig import Recording, assert_flight_succeeded, fly
from hostile_payloads import fuzz_templates
from router_rig import b64, client_config, make_secrets

pytestmark = pytest.mark.process

V = "cf1"
VEHICLE_SERVICES = ("mocap_sim", "crazyflie")
FORGED_PLAN_ID = 7          # fuzz_templates' plans; the validator's ids are far larger
FORGERIES = 5


def two_routers(secrets) -> Routing:
    ground_port, vehicle_port = free_tcp_port(), free_tcp_port()
    ground_at = f"tls/127.0.0.1:{ground_port}"
    ground = RouterHost("ground", tuple(s for s in SERVICE_ORDER if s not in VEHICLE_SERVICES),
                        secrets / "router.json5", (f"tls/127.0.0.1:{ground_port}",), ground_at)
    vehicle = RouterHost("vehicle", VEHICLE_SERVICES, secrets / "router-vehicle.json5",
                         (f"tls/127.0.0.1:{vehicle_port}",), f"tls/127.0.0.1:{vehicle_port}", connect=(ground_at,))
    return Routing((ground, vehicle), secrets / "clients", ground_at)


def _forgeries() -> list[tuple[str, bytes]]:
    templates = fuzz_templates(wall_clock_ns())
    return [(render(name, vehicle=V), encode(templates[name])) for name in ("accepted", "pose", "goal")] + \
           [(render(name, vehicle=V), b"forged") for name in ("setpoint", "candidate")]


def _intruders(secrets, at: str, ground_zid: str) -> dict[str, zenoh.Config]:
    def changed(role: str, vehicle: str = V, **changes) -> zenoh.Config:
        config = client_config(role, at, vehicle=vehicle, clients_dir=secrets / "clients")
        for key, value in changes.items():
            config.insert_json5(key, json.dumps(value))
        return config
    rogue = CertificateAuthority("rogue CA").issue(f"validator@{V}")
    return {
        "no credentials": changed("validator", **{"transport/auth/usrpwd": {}}),
        "wrong credentials": changed("validator", **{"transport/auth/usrpwd/password": "guessed"}),
        "another vehicle's credentials": changed("crazyflie", vehicle="cf2"),
        "a certificate the CA did not sign": changed("validator", **{
            "transport/link/tls/connect_certificate_base64": b64(rogue.certificate_pem),
            "transport/link/tls/connect_private_key_base64": b64(rogue.key_pem)}),
        "the ground router's zid": changed("mocap_sim", vehicle="cf2", id=ground_zid),
    }


def _attack(config: zenoh.Config) -> str:
    """Open and forge; returns what happened."""
    try:
        session = zenoh.open(config)
    except zenoh.ZError:
        return "refused"
    try:
        for _ in range(FORGERIES):
            for key, payload in _forgeries():
                session.put(key, payload)
    finally:
        session.close()
    return "connected, forged"


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("routed")
    secrets = make_secrets(log_dir / "secrets")
    routing = two_routers(secrets)

    def intrude(stack, watch, log) -> None:
        watch.flying_on_plans(0, 5)
        ground_zid = str(watch.session.info.routers_zid()[0])
        log.notes["intruders"] = {f"{case} @ {host.name}": _attack(config)
                                  for host in routing.hosts
                                  for case, config in _intruders(secrets, host.local_endpoint, ground_zid).items()}
        (log_dir / "intruders.json").write_text(json.dumps(log.notes["intruders"], indent=1) + "\n")
        log.notes["forged_until_accepted"] = watch.accepted_after(0)

    return fly(log_dir, intrude, routing=routing)


def test_the_flight_over_mutual_tls_succeeds_and_every_process_exits_0(flight):
    assert_flight_succeeded(flight)
    assert flight.ok, flight.describe()
    codes = flight.summary["exit_codes"]
    assert set(codes) == {*SERVICE_ORDER, ROUTER_PREFIX + "ground", ROUTER_PREFIX + "vehicle"}, codes
    assert set(codes.values()) == {0}, codes


def test_intruders_without_valid_credentials_and_certificate_are_refused(flight):
    outcomes = flight.notes["intruders"]
    assert len(outcomes) == 10, outcomes
    for case, outcome in outcomes.items():
        if case.startswith(("no credentials", "wrong credentials", "a certificate the CA", "the ground router's")):
            assert outcome == "refused", (case, outcome)
    assert outcomes["another vehicle's credentials @ ground"] == "connected, forged"
    assert outcomes["another vehicle's credentials @ vehicle"] == "connected, forged"


def test_no_intruder_message_reached_the_log_or_the_streamer(flight):
    rec = Recording(flight.mcap)
    forged_plans = [p for _t, p in rec.accepted if p.plan_id == FORGED_PLAN_ID]
    assert forged_plans == [] and all(s.plan_id != FORGED_PLAN_ID for _t, s in rec.setpoints)
    assert all(p.seq != 0 or np.any(p.position_m) for _t, p in rec.poses), "a forged pose was recorded"
    forged_goals = [m for topic, _t, m in rec.messages if topic == render("goal", vehicle=V)
                    and isinstance(m, Goal) and np.allclose(m.center_m, 1.0)]
    assert forged_goals == []
    for name, kind in (("accepted", Trajectory), ("pose", Pose), ("setpoint", None), ("candidate", Trajectory)):
        key = render(name, vehicle=V)
        assert rec.raw_counts.get(key, 0) > 20, name
        if kind is not None:
            assert all(isinstance(m, kind) for topic, _t, m in rec.messages if topic == key), name
    for service in SERVICE_ORDER:
        assert rec.raw_counts.get(status_key(V, service), 0) >= 3, service
    assert flight.notes["forged_until_accepted"] >= 5
    last = rec.statuses("crazyflie")[-1].counters      # one incarnation: nothing was restarted
    refused = {k: v for k, v in last.items() if k == "malformed" or k.startswith(("refused_", "poses_refused_"))}
    assert not any(refused.values()), refused
