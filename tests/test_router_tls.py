"""A deployment from `hfmpc secrets init` (real Zenoh sessions on loopback): the ground router and the vehicle
router, linked over mutual TLS, with the vehicle's streamer and a recorder on each side. Five intruders try to
connect to both routers and to put on the vehicle's command keys: none gets a message through, and the
vehicle's own validated plans still arrive after each of them."""
from __future__ import annotations

import json
import time

import pytest
import zenoh

from hfmpc.common.topics import render
from hfmpc.services.router.pki import CertificateAuthority
from hfmpc.services.router.router import router_config
from hfmpc.services.stack_config import free_tcp_port
from router_rig import QUIET_S, Inbox, b64, client_config, make_secrets, routed, wait_for

V = "cf1"
COMMAND_KEYS = tuple(render(name, vehicle=V) for name in ("accepted", "setpoint", "pose", "goal", "candidate"))
ACCEPTED = COMMAND_KEYS[0]
FORGED = b"intruder"


class Deployment:
    def __init__(self, folder):
        self.folder = folder
        self.clients_dir = folder / "clients"
        self.ground_at = f"tls/127.0.0.1:{free_tcp_port()}"
        self.vehicle_at = f"tls/127.0.0.1:{free_tcp_port()}"
        self.ground = zenoh.open(router_config(folder / "router.json5", listen=[self.ground_at]))
        self.vehicle = zenoh.open(router_config(folder / "router-vehicle.json5", listen=[self.vehicle_at],
                                                connect=[self.ground_at]))
        self.sessions: list[zenoh.Session] = []

    def client(self, role: str, at: str, vehicle: str = V) -> zenoh.Session:
        session = zenoh.open(client_config(role, at, vehicle=vehicle, clients_dir=self.clients_dir))
        self.sessions.append(session)
        return session

    def close(self) -> None:
        for session in [*self.sessions, self.vehicle, self.ground]:
            session.close()


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    made = Deployment(make_secrets(tmp_path_factory.mktemp("tls") / "secrets"))
    yield made
    made.close()


@pytest.fixture(scope="module")
def watched(deployment):
    """The vehicle's streamer (vehicle side), recorders on both sides, and its validator on the ground, with a
    route from the validator to the streamer across the router link."""
    streamer, ground_log, vehicle_log = Inbox(), Inbox(), Inbox()
    crazyflie = deployment.client("crazyflie", deployment.vehicle_at)
    for key in (ACCEPTED, render("pose", vehicle=V)):      # what the streamer reads (its ACL allows no more)
        crazyflie.declare_subscriber(key, streamer)
    deployment.client("recorder", deployment.ground_at).declare_subscriber("hfmpc/**", ground_log)
    deployment.client("recorder", deployment.vehicle_at).declare_subscriber("hfmpc/**", vehicle_log)
    validator = deployment.client("validator", deployment.ground_at)
    assert routed(lambda payload: validator.put(ACCEPTED, payload),
                  (streamer, ACCEPTED), (ground_log, ACCEPTED), (vehicle_log, ACCEPTED))
    return validator, (streamer, ground_log, vehicle_log)


def _intruder_config(deployment: Deployment, at: str, **changes: object) -> zenoh.Config:
    """The validator@cf1 client config with `changes` (json values by Zenoh config path; None removes)."""
    config = client_config("validator", at, clients_dir=deployment.clients_dir)
    for key, value in changes.items():
        config.insert_json5(key, json.dumps(value))
    return config


def _rogue_certificate() -> dict:
    rogue = CertificateAuthority("rogue CA")
    issued = rogue.issue(f"validator@{V}")
    return {"connect_certificate_base64": b64(issued.certificate_pem),
            "connect_private_key_base64": b64(issued.key_pem)}


def _forge_and_check(deployment: Deployment, watched, session: zenoh.Session) -> None:
    """`session` puts on every command key; nothing arrives anywhere, the validator's next plan does."""
    validator, inboxes = watched
    before = [{k: len(inbox.get(k)) for k in COMMAND_KEYS} for inbox in inboxes]
    for _ in range(3):
        for key in COMMAND_KEYS:
            session.put(key, FORGED)
    validator.put(ACCEPTED, b"validated")
    assert wait_for(lambda: all(len(inbox.get(ACCEPTED)) > before[i][ACCEPTED] for i, inbox in enumerate(inboxes)))
    time.sleep(QUIET_S)     # a forged message would have arrived by now
    for inbox in inboxes:
        assert all(FORGED not in inbox.get(key) for key in COMMAND_KEYS), inbox.received


def _refused(config: zenoh.Config) -> bool:
    try:
        zenoh.open(config).close()
    except zenoh.ZError:
        return True
    return False


@pytest.mark.parametrize("side", ["ground", "vehicle"])
def test_no_credentials_wrong_credentials_and_a_foreign_certificate_cannot_connect(deployment, watched, side):
    at = deployment.ground_at if side == "ground" else deployment.vehicle_at
    cases = {
        "no credentials": {"transport/auth/usrpwd": {}},
        "no certificate": {"transport/link/tls": {"root_ca_certificate_base64": b64(
            (deployment.folder / "ca.pem").read_bytes())}},
        "wrong password": {"transport/auth/usrpwd/password": "guessed"},
        "a certificate the CA did not sign": {"transport/link/tls/" + k: v for k, v in _rogue_certificate().items()},
        "plain TCP": {"connect/endpoints": [at.replace("tls/", "tcp/")]},
    }
    for case, changes in cases.items():
        assert _refused(_intruder_config(deployment, at, **changes)), f"{case}: the {side} router let it in"
    _forge_and_check(deployment, watched, deployment.client("recorder", at))     # the route still works


def test_another_vehicles_credentials_reach_nothing_of_this_vehicle(deployment, watched):
    for role in ("validator", "crazyflie", "mocap_sim", "planner"):
        _forge_and_check(deployment, watched, deployment.client(role, deployment.ground_at, vehicle="cf2"))
    for role in ("crazyflie", "mocap_sim"):
        _forge_and_check(deployment, watched, deployment.client(role, deployment.vehicle_at, vehicle="cf2"))


def test_the_vehicle_router_knows_only_its_own_clients_users(deployment):
    for role, vehicle in (("validator", V), ("planner", V), ("viz", V), ("operator", V), ("field", V)):
        config = client_config(role, deployment.vehicle_at, vehicle=vehicle, clients_dir=deployment.clients_dir)
        assert _refused(config), f"the vehicle router let {role} in"


def test_a_certificate_of_one_user_with_the_password_of_another_reaches_nothing(deployment, watched):
    """The ACL requires the username and the certificate's common name to be the same user."""
    cf2 = client_config("validator", deployment.ground_at, vehicle="cf2", clients_dir=deployment.clients_dir)
    config = _intruder_config(deployment, deployment.ground_at, **{
        "transport/auth/usrpwd/user": "validator@cf2",
        "transport/auth/usrpwd/password": json.loads(cf2.get_json("transport/auth/usrpwd/password"))})
    session = zenoh.open(config)
    deployment.sessions.append(session)
    _forge_and_check(deployment, watched, session)


def test_a_session_reusing_the_ground_routers_zid_is_refused_while_the_ground_router_is_linked(deployment,
                                                                                                 watched):
    """A zid is self-declared: the vehicle router trusts the ground router's certificate, not its id. While the
    ground router is linked, Zenoh refuses a second session under its id outright (measured)."""
    zid = str(deployment.ground.info.zid())
    recorder = client_config("recorder", deployment.vehicle_at, clients_dir=deployment.clients_dir)
    recorder.insert_json5("id", json.dumps(zid))
    assert _refused(recorder)
    _forge_and_check(deployment, watched, deployment.client("recorder", deployment.vehicle_at))    # link intact


def test_a_zid_claim_while_the_ground_router_is_away_gets_only_its_own_credentials_rights(deployment):
    """A vehicle router whose uplink is down: a session under the ground router's id, with valid credentials of a
    vehicle-side user, connects, and may send only what that user may."""
    at = f"tls/127.0.0.1:{free_tcp_port()}"
    alone = zenoh.open(router_config(deployment.folder / "router-vehicle.json5", listen=[at],
                                     connect=["tls/127.0.0.1:1"]))
    sessions = []
    try:
        streamer = Inbox()
        sessions.append(zenoh.open(client_config("crazyflie", at, clients_dir=deployment.clients_dir)))
        for key in (ACCEPTED, render("pose", vehicle=V)):
            sessions[-1].declare_subscriber(key, streamer)
        claim = client_config("recorder", at, clients_dir=deployment.clients_dir)
        claim.insert_json5("id", json.dumps(str(deployment.ground.info.zid())))
        sessions.append(zenoh.open(claim))
        impostor = sessions[-1]
        sessions.append(zenoh.open(client_config("mocap_sim", at, clients_dir=deployment.clients_dir)))
        pose = render("pose", vehicle=V)
        assert routed(lambda payload: sessions[-1].put(pose, payload), (streamer, pose))     # the route exists
        for key in COMMAND_KEYS:
            impostor.put(key, FORGED)
        sessions[-1].put(pose, b"measured")
        assert wait_for(lambda: streamer.get(pose))
        time.sleep(QUIET_S)     # a forged message would have arrived by now
        assert FORGED not in streamer.get(ACCEPTED) + streamer.get(pose), streamer.received
    finally:
        for session in [*sessions, alone]:
            session.close()


def test_the_vehicle_router_names_the_ground_router_by_certificate_and_no_zid(deployment):
    text = (deployment.folder / "router-vehicle.json5").read_text()
    assert '"cert_common_names": ["ground-router"]' in text and '"zids"' not in text
    assert '"zids"' not in (deployment.folder / "router.json5").read_text()
