"""The topic table: keys exactly as docs/architecture.md, id validation, parsing keys back to topics."""
from __future__ import annotations

import pytest

from hfmpc.common import messages as m
from hfmpc.common import topics as t
from hfmpc.common.errors import InputError

DOCUMENTED_KEYS = {   # docs/architecture.md, literally, with <v> = cf1, <service> = planner, <f> = maze
    "pose": ("hfmpc/cf1/mocap/pose", m.Pose),
    "candidate": ("hfmpc/cf1/planner/candidate", m.Trajectory),
    "verdict": ("hfmpc/cf1/validator/verdict", m.Verdict),
    "accepted": ("hfmpc/cf1/validator/accepted", m.Trajectory),
    "setpoint": ("hfmpc/cf1/crazyflie/setpoint", m.Setpoint),
    "goal": ("hfmpc/cf1/mission/goal", m.Goal),
    "status": ("hfmpc/cf1/planner/status", m.Status),
    "field_query": ("hfmpc/field/maze/query", m.DirectionQuery),
    "field_info": ("hfmpc/field/maze/info", None),
    "alive": ("hfmpc/cf1/planner/alive", None),
}


def ids_for(topic: t.Topic) -> dict[str, str]:
    return {name: {"vehicle": "cf1", "service": "planner", "field": "maze"}[name] for name in topic.placeholders}


def test_table_renders_the_spec_keys():
    assert set(t.TOPICS) == set(DOCUMENTED_KEYS)
    for name, (key, payload) in DOCUMENTED_KEYS.items():
        topic = t.TOPICS[name]
        assert t.render(name, **ids_for(topic)) == key
        assert topic.message is payload


def test_table_metadata():
    assert t.TOPICS["field_query"].reply is m.DirectionReply and t.TOPICS["field_info"].reply is m.FieldInfo
    assert t.TOPICS["setpoint"].rate_hz == 100.0 and t.TOPICS["pose"].rate_hz == 120.0
    assert t.TOPICS["status"].rate_hz == 1.0 and t.TOPICS["goal"].rate_hz is None
    logged = {name for name, topic in t.TOPICS.items() if topic.logged}
    assert logged == {"pose", "candidate", "verdict", "accepted", "setpoint", "goal", "status"}
    assert all(topic.kind == "publish" for name, topic in t.TOPICS.items() if topic.logged)
    assert {topic.kind for topic in t.TOPICS.values()} == {"publish", "query", "liveliness"}


def test_shortcuts():
    assert t.status_key("cf2", "field") == "hfmpc/cf2/field/status"
    assert t.alive_key("cf2", "crazyflie") == "hfmpc/cf2/crazyflie/alive"
    assert t.field_query_key("structured3d-h") == "hfmpc/field/structured3d-h/query"
    assert t.field_info_key("a.b_c") == "hfmpc/field/a.b_c/info"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "cf*", "$*", "a$b", "a#b", "a?b", "a b", "tab\t", "nl\n", 7, 1.5])
def test_bad_ids_are_refused(bad):
    for kwargs, kind in (({"vehicle": bad}, "vehicle"), ({"field": bad}, "field")):
        topic = "pose" if kind == "vehicle" else "field_query"
        with pytest.raises(InputError) as info:
            t.render(topic, **kwargs)
        assert info.value.field == kind and info.value.value == bad


def test_reserved_and_unknown_names():
    with pytest.raises(InputError) as info:
        t.validate_id("field", None)
    assert info.value.field == "field"
    with pytest.raises(InputError) as info:
        t.render("pose", vehicle="field")
    assert info.value.field == "vehicle"
    with pytest.raises(InputError) as info:
        t.status_key("cf1", "plannr")
    assert info.value.field == "service" and "known" in info.value.reason
    with pytest.raises(InputError) as info:
        t.render("posee", vehicle="cf1")
    assert info.value.field == "topic"
    with pytest.raises(InputError):
        t.render("pose")                                  # the vehicle is missing
    with pytest.raises(InputError):
        t.render("field_query", field="f", vehicle="cf1")  # an id the template does not use


def test_parse_inverts_render():
    for name, (key, _payload) in DOCUMENTED_KEYS.items():
        topic, ids = t.parse(key)
        assert topic.name == name and ids == ids_for(topic)
        assert t.render(name, **ids) == key
    topic, ids = t.parse("hfmpc/cf7/mocap_sim/status")
    assert topic.name == "status" and ids == {"vehicle": "cf7", "service": "mocap_sim"}


@pytest.mark.parametrize("key", ["hfmpc/cf1/mocap/velocity", "hfmpc/cf1/bogus/status", "hfmpc/field/f/alive",
                                 "other/cf1/mocap/pose", "hfmpc/cf1/mocap", "", "hfmpc/field/a b/query"])
def test_parse_refuses_keys_outside_the_table(key):
    with pytest.raises(InputError) as info:
        t.parse(key)
    assert info.value.field == "key" and info.value.value == key
