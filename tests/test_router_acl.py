"""Both router profiles enforce the role table (docs/security.md; real Zenoh sessions on loopback: a router and
clients of each role): the loopback test profile (deploy/router.json5, deploy/clients/) and a deployment from
`hfmpc secrets init` (mutual TLS). usrpwd refuses wrong credentials; each role puts only its own keys, and a
vehicle's roles only that vehicle's; viz only subscribes and queries; the operator sends goals. Every "denied"
case is paired with the legitimate sender's message on the same key arriving, so that a broken subscriber cannot
pass for a working ACL."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from hfmpc.common.topics import alive_key, field_info_key, render, status_key
from router_rig import (DEPLOY, PROBE_VEHICLE, QUIET_S, Inbox, make_secrets, open_client, open_router, routed,
                        wait_for)
from loopback import free_endpoint
from hfmpc.services.stack_config import free_tcp_port

V = "cf1"
ACCEPTED, SETPOINT, GOAL = (render(n, vehicle=V) for n in ("accepted", "setpoint", "goal"))


@dataclass(frozen=True)
class Router:
    at: str             # where clients dial it
    clients_dir: Path

    def open(self, role: str, password: str | None = None, vehicle: str = V) -> zenoh.Session:
        return open_client(role, self.at, password, vehicle, self.clients_dir)


@pytest.fixture(scope="module", params=["loopback", "tls"])
def router(request, tmp_path_factory):
    if request.param == "loopback":
        at = free_endpoint()
        session, made = open_router(at), Router(at, DEPLOY / "clients")
    else:
        folder = make_secrets(tmp_path_factory.mktemp("acl") / "secrets")
        port = free_tcp_port()
        session = open_router(f"tls/127.0.0.1:{port}", folder / "router.json5")
        made = Router(f"tls/127.0.0.1:{port}", folder / "clients")
    yield made
    session.close()


@pytest.fixture
def clients(router):
    opened: dict[tuple[str, str], zenoh.Session] = {}

    def get(role: str, vehicle: str = V) -> zenoh.Session:
        if (role, vehicle) not in opened:
            opened[role, vehicle] = router.open(role, vehicle=vehicle)
        return opened[role, vehicle]
    yield get
    for session in opened.values():
        session.close()


def test_wrong_password_and_unknown_user_are_refused(router):
    with pytest.raises(zenoh.ZError):
        router.open("planner", password="not-the-password")
    with pytest.raises(zenoh.ZError):
        router.open("planner", password="")
    router.open("planner").close()        # the right one opens


def test_a_vehicles_roles_put_only_that_vehicles_keys(clients):
    recorder = Inbox()
    sub = clients("recorder").declare_subscriber("hfmpc/**", recorder)
    assert routed(lambda payload: clients("validator").put(ACCEPTED, payload), (recorder, ACCEPTED))
    for role, key in (("validator", ACCEPTED), ("crazyflie", SETPOINT), ("planner", render("candidate", vehicle=V)),
                      ("mocap_sim", render("pose", vehicle=V)), ("planner", status_key(V, "planner"))):
        clients(role, "cf2").put(key, b"cf2 speaking for cf1")
    clients("validator").put(ACCEPTED, b"validated")
    assert wait_for(lambda: recorder.get(ACCEPTED))
    time.sleep(QUIET_S)     # a denied put would have arrived by now
    assert recorder.received == {ACCEPTED: [b"validated"]}
    sub.undeclare()


def test_a_vehicles_roles_read_nothing_of_another_vehicle(clients):
    other = render("accepted", vehicle="cf2")
    recorder, streamer = Inbox(), Inbox()
    subs = [clients("recorder").declare_subscriber("hfmpc/**", recorder),
            clients("crazyflie").declare_subscriber(other, streamer)]
    assert routed(lambda payload: clients("validator", "cf2").put(other, payload), (recorder, other))
    clients("validator", "cf2").put(other, b"cf2's plan")
    assert wait_for(lambda: recorder.get(other))
    time.sleep(QUIET_S)     # a delivery to cf1's streamer would have arrived by now
    assert recorder.get(other) == [b"cf2's plan"] and streamer.received == {} and not streamer.probed(other)
    for sub in subs:
        sub.undeclare()


def test_a_viz_put_on_command_keys_never_reaches_subscribers(clients):
    recorder, streamer = Inbox(), Inbox()
    subs = [clients("recorder").declare_subscriber("hfmpc/**", recorder),
            clients("crazyflie").declare_subscriber(ACCEPTED, streamer)]
    accepted_pub = clients("validator").declare_publisher(ACCEPTED)
    setpoint_pub = clients("crazyflie").declare_publisher(SETPOINT)
    viz = clients("viz")
    assert routed(accepted_pub.put, (recorder, ACCEPTED), (streamer, ACCEPTED))
    assert routed(setpoint_pub.put, (recorder, SETPOINT))
    forger = viz.declare_publisher(ACCEPTED)        # a publisher sends only once it knows of a subscriber:
    assert wait_for(lambda: forger.matching_status.matching)    # else the router would never see its put
    viz.put(ACCEPTED, b"forged plan")
    viz.put(SETPOINT, b"forged setpoint")
    forger.put(b"forged plan via a publisher")
    accepted_pub.put(b"validated plan")
    setpoint_pub.put(b"streamed setpoint")
    assert wait_for(lambda: recorder.get(ACCEPTED) and recorder.get(SETPOINT) and streamer.get(ACCEPTED))
    time.sleep(QUIET_S)     # a forged message would have arrived by now
    assert recorder.get(ACCEPTED) == [b"validated plan"]
    assert recorder.get(SETPOINT) == [b"streamed setpoint"]
    assert streamer.get(ACCEPTED) == [b"validated plan"]
    for sub in subs:
        sub.undeclare()


def test_services_put_only_their_own_keys(clients):
    recorder = Inbox()
    sub = clients("recorder").declare_subscriber("hfmpc/**", recorder)
    planner, validator = clients("planner"), clients("validator")
    candidate = render("candidate", vehicle=V)
    assert routed(lambda payload: planner.put(candidate, payload), (recorder, candidate))
    assert routed(lambda payload: validator.put(ACCEPTED, payload), (recorder, ACCEPTED))
    planner.put(ACCEPTED, b"planner bypassing the validator")
    planner.put(status_key(V, "validator"), b"planner posing as the validator")
    planner.put(GOAL, b"planner sending itself a goal")
    planner.put(candidate, b"candidate")
    planner.put(status_key(V, "planner"), b"planner status")
    validator.put(ACCEPTED, b"validated")
    assert wait_for(lambda: len(recorder.received) >= 3)
    time.sleep(QUIET_S)     # a denied put would have arrived by now
    assert recorder.received == {candidate: [b"candidate"],
                                 status_key(V, "planner"): [b"planner status"], ACCEPTED: [b"validated"]}
    sub.undeclare()


def test_only_the_operator_sends_goals(clients):
    goals = Inbox()
    sub = clients("planner").declare_subscriber(GOAL, goals)
    assert routed(lambda payload: clients("operator").put(GOAL, payload), (goals, GOAL))
    clients("viz").put(GOAL, b"viz goal")
    clients("crazyflie").put(GOAL, b"streamer goal")
    clients("operator").put(GOAL, b"operator goal")
    assert wait_for(lambda: goals.get(GOAL))
    time.sleep(QUIET_S)     # a denied goal would have arrived by now
    assert goals.get(GOAL) == [b"operator goal"]
    sub.undeclare()


def _replies(session: zenoh.Session, key: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=1.0) if r.ok is not None]


def test_field_queries_by_the_planner_and_viz_but_not_by_the_validator(clients):
    key = field_info_key("main")
    queryable = clients("field").declare_queryable(key, lambda q: q.reply(key, b"info"))
    assert wait_for(lambda: _replies(clients("planner"), key) == [b"info"])     # asked again until the route exists
    assert _replies(clients("viz"), key) == [b"info"]
    assert _replies(clients("validator"), key) == []
    queryable.undeclare()


def test_liveliness_tokens_of_services_are_seen_and_a_viz_token_is_not(clients):
    seen = Inbox()
    sub = clients("operator").liveliness().declare_subscriber("hfmpc/**", seen, history=True)
    probe = alive_key(PROBE_VEHICLE, "recorder")
    probe_token = clients("recorder").liveliness().declare_token(probe)
    assert wait_for(lambda: seen.probed(probe))     # the subscriber is live: the tokens below arrive as news
    probe_token.undeclare()
    tokens = [clients("planner").liveliness().declare_token(alive_key(V, "planner")),
              clients("viz").liveliness().declare_token(alive_key(V, "viz")),
              clients("planner").liveliness().declare_token(alive_key(V, "validator"))]
    assert wait_for(lambda: seen.get(alive_key(V, "planner")))
    time.sleep(QUIET_S)     # a denied token would have arrived by now
    assert set(seen.received) == {alive_key(V, "planner")}
    late = Inbox()      # history: a subscriber declared after the token still learns of it
    late_sub = clients("recorder").liveliness().declare_subscriber("hfmpc/**", late, history=True)
    assert wait_for(lambda: late.get(alive_key(V, "planner")))
    for token in tokens:
        token.undeclare()
    sub.undeclare()
    late_sub.undeclare()
