"""The topic table: the keys and payloads of docs/architecture.md, id validation, parsing keys back to topics."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from hfmpc.common import messages as m
from hfmpc.common import topics as t
from hfmpc.common.errors import InputError

ARCHITECTURE = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"
DOC_PLACEHOLDERS = {"<v>": "{vehicle}", "<service>": "{service}", "<f>": "{field}"}
IDS = {"vehicle": "cf1", "service": "planner", "field": "maze"}


def documented_keys() -> dict[str, str]:
    """Key template → payload column of the key table in docs/architecture.md (`…/info` continues the key before
    it)."""
    rows = {}
    for line in ARCHITECTURE.read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 3 or "`hfmpc/" not in cells[0]:
            continue
        previous = ""
        for key in re.findall(r"`([^`]+)`", cells[0]):
            key = previous.rsplit("/", 1)[0] + key[1:] if key.startswith("…/") else key
            previous = key
            for doc, ours in DOC_PLACEHOLDERS.items():
                key = key.replace(doc, ours)
            rows[key] = cells[-1]
    return rows


def ids_for(topic: t.Topic) -> dict[str, str]:
    return {name: IDS[name] for name in topic.placeholders}


def test_the_table_has_exactly_the_documented_keys_and_payloads():
    documented = documented_keys()
    assert {topic.key_template for topic in t.TOPICS.values()} == set(documented)
    for topic in t.TOPICS.values():
        payload = documented[topic.key_template]
        named = set(re.findall(r"\b[A-Z][A-Za-z]+\b", payload))
        used = {kind.__name__ for kind in (topic.message, topic.reply) if kind is not None}
        assert used <= named, (topic.name, used, payload)
        if topic.kind == "publish":
            assert payload.split()[0] == topic.message.__name__, (topic.name, payload)


def test_every_payload_type_is_a_message_the_decoder_knows():
    for topic in t.TOPICS.values():
        for kind in (topic.message, topic.reply):
            assert kind is None or issubclass(kind, m.Message), (topic.name, kind)
    for topic in t.TOPICS.values():
        assert (topic.kind == "query") == (topic.reply is not None), topic.name     # only queryables reply
        if topic.kind == "publish":
            assert topic.message is not None, topic.name


def test_the_recorder_logs_exactly_the_published_samples():
    """A `hfmpc/**` subscriber sees samples only: queries and liveliness tokens are not logged as messages."""
    assert {name for name, topic in t.TOPICS.items() if topic.logged} == \
        {name for name, topic in t.TOPICS.items() if topic.kind == "publish"}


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
    for name, topic in t.TOPICS.items():
        key = t.render(name, **ids_for(topic))
        assert "{" not in key
        parsed, ids = t.parse(key)
        assert parsed is topic and ids == ids_for(topic)
    topic, ids = t.parse("hfmpc/cf7/mocap_sim/status")
    assert topic.name == "status" and ids == {"vehicle": "cf7", "service": "mocap_sim"}


@pytest.mark.parametrize("key", ["hfmpc/cf1/mocap/velocity", "hfmpc/cf1/bogus/status", "hfmpc/field/f/alive",
                                 "other/cf1/mocap/pose", "hfmpc/cf1/mocap", "", "hfmpc/field/a b/query"])
def test_parse_refuses_keys_outside_the_table(key):
    with pytest.raises(InputError) as info:
        t.parse(key)
    assert info.value.field == "key" and info.value.value == key
