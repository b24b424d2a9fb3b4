"""The role table (services/router/roles.py) against the topic table and the services' own code, and the shipped
deploy/ profiles against the generator, so that neither can drift."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import zenoh

from hfmpc.common.errors import InputError
from hfmpc.common.topics import SERVICES, TOPICS, render, status_key
from hfmpc.services.router import roles
from hfmpc.services.router.profiles import TEST_VEHICLES, loopback_profile, main, read_credentials, users
from hfmpc.services.router.roles import (ALL_KEYS, ROLES, Principal, Role, check_roles, client_items, key_of,
                                         link_items, principals)

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
_SUBSCRIBE = re.compile(r'declare_subscriber\(\s*ctx\.key\("(\w+)"\)')
_PUBLISH = re.compile(r'(?:declare_publisher|session\.put)\(\s*ctx\.key\("(\w+)"\)')


def test_the_shipped_role_table_matches_the_topic_table():
    check_roles()
    assert set(ROLES) == set(SERVICES)


@pytest.mark.parametrize("service", [s for s in SERVICES if (REPO / "services" / s / "__main__.py").exists()])
def test_what_each_service_declares_in_its_code_is_in_its_role(service):
    source = (REPO / "services" / service / "__main__.py").read_text()
    role = ROLES[service]
    for topic in _SUBSCRIBE.findall(source):
        assert topic in role.reads or ALL_KEYS in role.reads, f"{service} subscribes {topic}: not in its role"
    for topic in _PUBLISH.findall(source):
        assert topic in role.publishes or topic == "status", f"{service} publishes {topic}: not in its role"
    if "RECORD_ALL" in source:
        assert ALL_KEYS in role.reads


def test_the_scan_finds_the_declarations_it_checks():
    """The source scan above is not vacuous: it sees the planner's and the validator's declarations."""
    planner = (REPO / "services" / "planner" / "__main__.py").read_text()
    validator = (REPO / "services" / "validator" / "__main__.py").read_text()
    assert {"pose", "verdict", "goal"} <= set(_SUBSCRIBE.findall(planner))
    assert {"verdict", "accepted"} <= set(_PUBLISH.findall(validator))


def test_role_keys_cover_the_concrete_keys_and_name_the_own_service():
    assert key_of("status", "planner") == "hfmpc/*/planner/status"
    assert key_of("field_query", "planner") == "hfmpc/field/*/query"
    assert key_of(ALL_KEYS, "recorder") == ALL_KEYS
    for name, topic in TOPICS.items():
        ids = {p: {"vehicle": "cf1", "field": "main", "service": "planner"}[p] for p in topic.placeholders}
        assert zenoh.KeyExpr(key_of(name, "planner")).includes(zenoh.KeyExpr(render(name, **ids)))
    assert not zenoh.KeyExpr(key_of("status", "planner")).includes(zenoh.KeyExpr("hfmpc/cf1/validator/status"))
    assert key_of("candidate", "planner", "cf1") == "hfmpc/cf1/planner/candidate"
    assert key_of("field_query", "planner", "cf1") == "hfmpc/field/*/query"
    with pytest.raises(InputError, match="topic"):
        key_of("no_such_topic", "planner")


def test_per_vehicle_roles_get_one_user_per_vehicle_and_fleet_roles_one():
    found = {p.user for p in principals(tuple(ROLES), ("cf1", "cf2"))}
    assert {"planner@cf1", "planner@cf2", "validator@cf2", "crazyflie@cf1", "mocap_sim@cf2"} <= found
    assert {"field", "mocap", "recorder", "viz", "operator"} <= found and "planner" not in found
    assert len(found) == 4 * 2 + 5
    with pytest.raises(InputError, match="role"):
        principals(("pilot",), ("cf1",))


def test_viz_sends_nothing_but_subscriptions_and_queries():
    sent = {m for item in client_items(Principal("viz")) if item.flow == "ingress" for m in item.messages}
    assert sent == {"declare_subscriber", "query", "declare_liveliness_subscriber"}


def test_only_the_operator_may_put_goals_and_only_the_vehicles_own_validator_accepted_plans():
    def putters(key: str) -> set[str]:
        return {p.user for p in principals(tuple(ROLES), ("cf1", "cf2")) for i in client_items(p)
                if i.flow == "ingress" and "put" in i.messages
                and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in i.keys)}
    assert putters(render("goal", vehicle="cf1")) == {"operator"}
    assert putters(render("accepted", vehicle="cf1")) == {"validator@cf1"}
    assert putters(render("setpoint", vehicle="cf2")) == {"crazyflie@cf2"}
    assert putters(render("pose", vehicle="cf1")) == {"mocap_sim@cf1", "mocap"}
    assert putters(status_key("cf2", "planner")) == {"planner@cf2"}


def test_a_router_link_passes_in_what_the_far_side_sends_and_out_what_the_near_side_sends():
    items = link_items(near=[Principal("validator", "cf1")], far=[Principal("crazyflie", "cf1")])
    ingress = {(m, k) for i in items if i.flow == "ingress" for m in i.messages for k in i.keys}
    egress = {(m, k) for i in items if i.flow == "egress" for m in i.messages for k in i.keys}
    assert ("put", "hfmpc/cf1/crazyflie/setpoint") in ingress and ("put", "hfmpc/cf1/validator/accepted") in egress
    assert ("put", "hfmpc/cf1/validator/accepted") not in ingress


def test_check_roles_refuses_a_table_that_drifted(monkeypatch):
    table = dict(ROLES)
    del table["validator"]
    monkeypatch.setattr(roles, "ROLES", table)
    with pytest.raises(InputError, match="ROLES"):
        check_roles()
    table["validator"] = Role("validator", publishes=("verdict",), reads=("candidate",))   # accepted: nobody
    with pytest.raises(InputError, match="'accepted': no role publishes"):
        check_roles()
    table["validator"] = Role("validator", publishes=("field_query",))
    with pytest.raises(InputError, match="validator.publishes"):
        check_roles()


def test_the_shipped_profiles_are_what_the_generator_makes():
    for path, text in loopback_profile(DEPLOY / "test-credentials.txt", DEPLOY).items():
        assert path.read_text() == text, f"{path} is out of date: python -m hfmpc.services.router.profiles"


def test_credentials_files_are_checked(tmp_path):
    names = users(TEST_VEHICLES)
    good = "".join(f"{u}:pw-{u}\n" for u in names)
    path = tmp_path / "credentials.txt"
    path.write_text(good)
    assert read_credentials(path, names) == {u: f"pw-{u}" for u in names}
    for text, match in ((good.replace("planner@cf1:", "planner@cf1"), "expected user:password"),
                        (good + "viz:again\n", "given twice"),
                        (good.replace("operator:pw-operator\n", ""), "no password for operator"),
                        (good.replace("planner@cf2:pw-planner@cf2\n", ""), "no password for planner@cf2"),
                        (good.replace("viz:pw-viz", "viz: pw-viz"), "no blanks")):
        path.write_text(text)
        with pytest.raises(InputError, match=match):
            read_credentials(path, names)
    with pytest.raises(InputError, match="cannot read"):
        read_credentials(tmp_path / "missing.txt", names)


def test_the_generator_writes_checks_and_names_an_outside_credentials_file_absolutely(tmp_path):
    credentials = tmp_path / "secret" / "credentials.txt"
    credentials.parent.mkdir()
    credentials.write_text("".join(f"{u}:pw-{u}\n" for u in users(TEST_VEHICLES)))
    out = tmp_path / "zenoh"
    argv = ["--credentials", str(credentials), "--out", str(out)]
    assert main([*argv, "--check"]) == 1            # nothing written yet
    assert main(argv) == 0
    assert main([*argv, "--check"]) == 0
    assert sorted(p.name for p in (out / "clients").iterdir()) == sorted(f"{u}.json5" for u in users(TEST_VEHICLES))
    assert f'"dictionary_file": "{credentials}"' in (out / "router.json5").read_text()
    assert '"password": "pw-planner@cf2"' in (out / "clients" / "planner@cf2.json5").read_text()
    assert (out / "clients" / "planner@cf1.json5").stat().st_mode & 0o077 == 0
    credentials.write_text("planner:pw\n")
    assert main(argv) == 2
