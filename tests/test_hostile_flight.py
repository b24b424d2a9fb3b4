"""Hostile values into a live routed flight (docs/architecture.md, "Inbound gate"): the arena flown through one
router with usrpwd and ACL, and, once the streamer tracks plans, a faulty insider on every published key of the
topic table — a client holding that key's own role — sends hypothesis-generated messages that are well formed but
hostile in value: extreme and subnormal floats, far-future and far-past stamps and times, wrong and repeated seq,
replays of the real messages, teleports, measured starts far from the vehicle, tiny stage lengths and oversize
payloads. Asserted: no process exits (every exit code 0), the mission completes, and every consumer of a key
counted every hostile message (`received_<topic>`) and refused at least those that must be refused.

`-m slow` runs the same with ≥ 10⁴ messages per key."""
from __future__ import annotations

import hashlib
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hfmpc.common.geometry import clearance
from hfmpc.common.messages import MAX_PAYLOAD_BYTES, wall_clock_ns
from hfmpc.common.topics import render, status_key
from fault_rig import Recording, assert_flight_succeeded, fly
from router_rig import open_client
from hfmpc.services import launch
from hfmpc.services.stack_config import ROUTER_PREFIX, SERVICE_ORDER, local_routing

pytestmark = pytest.mark.process

V = "cf1"
# The key, the role whose own client config the insider holds, and who consumes every message of the key through
# a gate (the planner and the validator take only the newest pose, once per cycle / candidate).
KEYS = {
    "pose": ("mocap_sim", ("crazyflie",)),
    "candidate": ("planner", ("validator",)),
    "verdict": ("validator", ("planner",)),
    "accepted": ("validator", ("planner", "crazyflie")),
    "goal": ("operator", ("planner",)),
    "setpoint": ("crazyflie", ()),
    "status": ("planner", ()),
}
MUTATIONS = ("replay", "seq_repeat", "seq_max", "stamp", "time", "float", "teleport", "measured_far", "dt",
             "oversize")
# Mutations every gate must refuse, whatever value they drew (the others may or may not be plausible).
ALWAYS_REFUSED = {"replay", "seq_repeat", "stamp", "oversize"}
HOSTILE_FLOATS = (1.7e308, -1.7e308, 5e-324, -5e-324, 1e300, 40.0, -40.0, 3.5)
TIME_FIELDS = {"Pose": ("capture_ns",), "Trajectory": ("t0_ns", "epoch_ns"), "Setpoint": ("t_ns",)}
PACE_S = 0.002


def _key(name: str) -> str:
    return status_key(V, "planner") if name == "status" else render(name, vehicle=V)


def _float_fields(wire: dict) -> list[str]:
    return [k for k, v in wire.items()
            if (isinstance(v, float) or (isinstance(v, list) and len(v) == 2 and isinstance(v[1], bytes)))
            and k not in ("schema",)]


def _with_float(wire: dict, field: str, index: int, value: float) -> None:
    if isinstance(wire[field], float):
        wire[field] = value
        return
    shape, data = wire[field]
    array = np.frombuffer(data, dtype="<f8").copy()
    if len(array):
        array[index % len(array)] = value
    wire[field] = [shape, array.tobytes()]


class Insider:
    """The latest real payload per key (seen by the insider's operator client, which also sees what the insiders
    send: those are skipped, or hostile variants would be made of hostile variants, growing a megabyte of padding
    with every oversize one) and the hostile variants of it."""

    def __init__(self, watcher: zenoh.Session):
        self._lock = threading.Lock()
        self.real: dict[str, bytes] = {}
        self._sent: set[bytes] = set()
        self._subs = [watcher.declare_subscriber(_key(name), self._keeper(name)) for name in KEYS if name != "goal"]
        self.real["goal"] = msgpack.packb({"schema": 1, "type": "Goal", "stamp_ns": wall_clock_ns(), "seq": 0,
                                           "center_m": [[3], np.array([1.5, 1.5, 1.0]).tobytes()],
                                           "radius_m": 0.25, "field_id": "main"}, use_bin_type=True)

    def _keeper(self, name: str):
        def keep(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            with self._lock:
                if _digest(payload) not in self._sent:
                    self.real[name] = payload
        return keep

    def sending(self, payload: bytes) -> bytes:
        """Note `payload` as the insiders' own (before it is sent) and return it."""
        with self._lock:
            self._sent.add(_digest(payload))
        return payload

    def latest(self, name: str) -> bytes:
        with self._lock:
            return self.real[name]

    def seen_every_key(self) -> bool:
        with self._lock:
            return set(self.real) == set(KEYS)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def _digest(payload: bytes) -> bytes:
    return hashlib.blake2b(payload, digest_size=16).digest()


def hostile_payload(real: bytes, mutation: str, draw) -> bytes:
    if mutation == "replay":
        return real
    wire = msgpack.unpackb(real, raw=False)
    now = wall_clock_ns()
    if mutation != "seq_repeat":
        wire["stamp_ns"] = now
        wire["seq"] = draw(st.integers(0, 2 ** 40))
    floats = _float_fields(wire)
    if mutation in ("seq_repeat", "float", "seq_max") and floats:
        _with_float(wire, draw(st.sampled_from(floats)), draw(st.integers(0, 63)),
                    draw(st.sampled_from(HOSTILE_FLOATS)))
    if mutation == "seq_max":
        wire["seq"] = 2 ** 63 - 1
    elif mutation == "stamp":
        wire["stamp_ns"] = draw(st.sampled_from([now + 3600 * 10 ** 9, now - 3600 * 10 ** 9, now + 600_000_000,
                                                 now - 600_000_000, 0, 2 ** 63 - 1]))
    elif mutation == "time":
        for name in TIME_FIELDS.get(wire.get("type"), ("stamp_ns",)):
            wire[name] = draw(st.sampled_from([now + 3600 * 10 ** 9, now - 3600 * 10 ** 9, now + 400_000_000, 0]))
        if wire.get("type") == "Trajectory":
            wire["epoch_ns"] = min(wire["epoch_ns"], wire["t0_ns"])
    elif mutation in ("teleport", "measured_far"):
        field = {"Pose": "position_m", "Setpoint": "position_m", "Goal": "center_m", "Trajectory": "x0"}.get(
            wire.get("type"))
        if field:
            shape, data = wire[field]
            array = np.frombuffer(data, dtype="<f8").copy()
            array[draw(st.integers(0, 2))] += draw(st.sampled_from([0.5, -0.7, 1.5, 3.0]))
            wire[field] = [shape, array.tobytes()]
            if wire.get("type") == "Pose":
                wire["capture_ns"] = now
        if wire.get("type") == "Trajectory" and mutation == "measured_far":
            wire["x0_source"] = "measured"
    elif mutation == "dt" and "dt_s" in wire:
        wire["dt_s"] = draw(st.sampled_from([5e-324, 1e-9, 1e-4, 1.0]))
    payload = msgpack.packb(wire, use_bin_type=True)
    if mutation == "oversize":
        wire["padding"] = b"\x00" * (MAX_PAYLOAD_BYTES + draw(st.integers(1, 30_000)))
        payload = msgpack.packb(wire, use_bin_type=True)
    return payload


def issue_cases(insider: Insider) -> list[tuple[str, bytes]]:
    """The hostile messages a faulty insider was seen to send (key, payload): an accepted plan whose rollout
    overflows (v = a = 1.7e308, dt 1 s), one an hour ahead, one with dt 5e-324, a measured replan 1 m from the
    vehicle, a pose captured an hour ahead; each also as a candidate."""
    now = wall_clock_ns()
    plan = msgpack.unpackb(insider.latest("accepted"), raw=False)
    cases = []

    def variant(**changes) -> bytes:
        wire = {**plan, "stamp_ns": now, "seq": 10 ** 9 + len(cases), **changes}
        return msgpack.packb(wire, use_bin_type=True)

    x0 = np.frombuffer(plan["x0"][1], dtype="<f8").copy()
    overflow = x0.copy()
    overflow[3:9] = 1.7e308
    far = x0.copy()
    far[0] += 1.0
    for key in ("accepted", "candidate"):
        cases += [(key, variant(x0=[[9], overflow.tobytes()], dt_s=1.0)),
                  (key, variant(t0_ns=now + 3600 * 10 ** 9)),
                  (key, variant(dt_s=5e-324)),
                  (key, variant(x0=[[9], far.tobytes()], x0_source="measured"))]
    pose = msgpack.unpackb(insider.latest("pose"), raw=False)
    cases.append(("pose", msgpack.packb({**pose, "stamp_ns": now, "seq": 10 ** 9,
                                         "capture_ns": now + 3600 * 10 ** 9}, use_bin_type=True)))
    return cases


def _pair(payload: bytes) -> tuple | None:
    """(stamp_ns, seq) of a hostile payload, when it carries them: what tells it from the real ones in the log."""
    try:
        wire = msgpack.unpackb(payload, raw=False)
    except (ValueError, msgpack.UnpackException):
        return None
    return (wire.get("stamp_ns"), wire.get("seq")) if isinstance(wire, dict) else None


def _send_cases(insider: Insider, clients: dict, sent: dict, refused: dict, pairs: dict, pace_s: float) -> None:
    for name, payload in issue_cases(insider):
        pairs[name].append(_pair(payload))
        clients[KEYS[name][0]].put(_key(name), insider.sending(payload),
                                   congestion_control=zenoh.CongestionControl.BLOCK)
        sent[name] += 1
        refused[name] += 1
        time.sleep(pace_s)      # pacing, so that no consumer's inbox overflows


def _send_hostile(insider: Insider, clients: dict, name: str, examples: int, sent: dict, refused: dict,
                  pairs: dict, pace_s: float) -> None:
    publisher = clients[KEYS[name][0]].declare_publisher(_key(name), congestion_control=zenoh.CongestionControl.BLOCK)

    @settings(max_examples=examples, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(mutation=st.sampled_from(MUTATIONS), data=st.data())
    def send(mutation, data):
        payload = hostile_payload(insider.latest(name), mutation, data.draw)
        pairs[name].append(_pair(payload))
        publisher.put(insider.sending(payload))
        sent[name] += 1
        refused[name] += mutation in ALWAYS_REFUSED
        time.sleep(pace_s)      # pacing, so that no consumer's inbox overflows

    try:
        send()
    finally:
        publisher.undeclare()


def _wait_for_every_status(watch) -> None:
    """Until a Status of every service arrived (judged by its key: a hostile one may still claim any stamp)."""
    reported: set[str] = set()
    lock = threading.Lock()

    def arrived(sample: zenoh.Sample) -> None:
        with lock:
            reported.add(str(sample.key_expr).split("/")[2])

    def every_service() -> bool:
        with lock:
            return reported >= set(SERVICE_ORDER)

    sub = watch.session.declare_subscriber(f"hfmpc/{V}/*/status", arrived)
    try:
        watch.wait(every_service, "a Status of every service after the last hostile message")
    finally:
        sub.undeclare()


def hostile_flight(log_dir, examples_per_key: int, pace_s: float = PACE_S):
    sent = {name: 0 for name in KEYS}
    refused = {name: 0 for name in KEYS}
    pairs: dict[str, list] = {name: [] for name in KEYS}

    def insiders(stack, watch, log) -> None:
        watch.flying_on_plans(0, 3)
        endpoint = stack.config.routing.monitor_endpoint
        roles = {role for role, _consumers in KEYS.values()}
        clients = {role: open_client(role, endpoint) for role in roles}
        insider = Insider(clients["operator"])
        try:
            watch.wait(insider.seen_every_key, "a real message on every key")
            log.notes["start_ns"] = wall_clock_ns()
            _send_cases(insider, clients, sent, refused, pairs, pace_s)
            for name in KEYS:
                _send_hostile(insider, clients, name, examples_per_key, sent, refused, pairs, pace_s)
            log.notes["end_ns"] = wall_clock_ns()
            _wait_for_every_status(watch)
        finally:
            insider.close()
            for client in clients.values():
                client.close()
        log.notes.update(sent=dict(sent), refused=dict(refused),
                         hostile_pairs={name: set(p for p in found if p) for name, found in pairs.items()})

    return fly(log_dir, insiders, routing=local_routing())


def _refusals(counters: dict) -> int:
    return sum(n for k, n in counters.items()
               if k == "malformed" or k.startswith(("refused_", "poses_refused_", "plans_rejected_", "failed_",
                                                    "repeated_", "foreign_", "unknown_")))


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return hostile_flight(tmp_path_factory.mktemp("hostile"), examples_per_key=200)


def test_no_process_exits_and_the_mission_completes(flight):
    assert_flight_succeeded(flight)
    assert flight.ok, flight.describe()
    codes = flight.summary["exit_codes"]
    assert set(codes) == {*SERVICE_ORDER, ROUTER_PREFIX + "local"} and set(codes.values()) == {0}, codes


def test_every_consumer_counted_every_hostile_message(flight):
    rec = Recording(flight.mcap)
    sent, refused = flight.notes["sent"], flight.notes["refused"]
    assert all(n >= 100 for n in sent.values()), sent       # the examples of each key, and the cases
    for name, (_role, consumers) in KEYS.items():
        for service in consumers:
            counters = rec.statuses(service)[-1].counters
            assert counters.get(f"received_{name}", 0) >= sent[name], (service, name, counters)
            assert counters.get("internal_errors", 0) == 0, (service, counters)
    recorder = rec.statuses("recorder")[-1].counters        # a flood is recorded as counts, not bytes
    not_recorded = sum(recorder.get(f"{why}_not_recorded", 0) for why in ("repeats", "flood", "oversize"))
    for name in KEYS:
        assert rec.raw_counts.get(_key(name), 0) + not_recorded >= sent[name], (name, "the recorder lost messages")
    for service in ("planner", "validator", "crazyflie"):
        counters = rec.statuses(service)[-1].counters
        must = sum(refused[name] for name, (_r, consumers) in KEYS.items() if service in consumers)
        assert _refusals(counters) >= must, (service, must, counters)


def test_every_setpoint_stayed_in_the_inflated_free_space(flight):
    rec = Recording(flight.mcap)
    scene = flight.config.scene
    hostile = flight.notes["hostile_pairs"]["setpoint"]
    streamed = [s for _t, s in rec.setpoints if (s.stamp_ns, s.seq) not in hostile]
    assert len(streamed) > 500
    positions = np.array([s.position_m for s in streamed])
    margin = clearance(positions, scene.obstacles_lo, scene.obstacles_hi, scene.workspace_min, scene.workspace_max)
    assert margin.min() >= scene.vehicle.inflation - 1e-6, margin.min()


@pytest.mark.slow
def test_ten_thousand_hostile_messages_per_key(tmp_path, monkeypatch):
    """The same insiders with 10⁴ messages per key, unpaced (the vehicle hovers at the goal once the mission is
    complete, and the flight ends when the insiders are done)."""
    monkeypatch.setattr(launch, "SCRIPT_JOIN_TIMEOUT_S", 1800.0)
    heavy = hostile_flight(tmp_path, examples_per_key=10_000, pace_s=0.0)
    test_no_process_exits_and_the_mission_completes(heavy)
    test_every_consumer_counted_every_hostile_message(heavy)
    test_every_setpoint_stayed_in_the_inflated_free_space(heavy)
