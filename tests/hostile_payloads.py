"""Malformed and hostile payloads for the inbound gates (tests/test_faults_inputs.py): `fuzz_corpus` makes, of a
valid message, variants that `decode` must refuse; `fuzz_templates` holds a valid message for every key the
services subscribe to."""
from __future__ import annotations

import msgpack
import numpy as np

from hfmpc.common.messages import (MAX_PAYLOAD_BYTES, DirectionQuery, Goal, Message, Pose, Status, Trajectory, Verdict,
                                   encode)


def _wire(msg: Message) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(wire: object) -> bytes:
    return msgpack.packb(wire, use_bin_type=True)


def _array_fields(wire: dict) -> list[str]:
    return [k for k, v in wire.items() if isinstance(v, list) and len(v) == 2 and isinstance(v[1], bytes)]


def _float_fields(wire: dict) -> list[str]:
    return [k for k, v in wire.items() if isinstance(v, float)]


def fuzz_corpus(template: Message, rng: np.random.Generator) -> list[bytes]:
    """Malformed and hostile variants of the valid message `template`: random bytes, truncated msgpack, wrong
    types, NaN and infinity, huge shapes, wrong schema and type, a missing and an unknown key, a message of another
    type, a non-map, a nesting bomb and (last) an oversized payload. `decode(payload, type(template))` refuses
    every one."""
    good = encode(template)
    wire = _wire(template)

    def changed(**fields) -> bytes:
        return _pack({**wire, **fields})

    other = Status(stamp_ns=1, seq=0, service="planner", state="ok", counters={}, fault="")
    required = next(k for k in wire if k not in ("schema", "type"))
    payloads = [
        rng.bytes(int(rng.integers(1, 200))),
        good[: len(good) // 2],
        good[:-1],
        b"",
        changed(schema=2),
        changed(schema="1"),
        changed(type="Goal" if type(template).__name__ != "Goal" else "Pose"),
        changed(stamp_ns="yesterday"),
        changed(seq=-1),
        changed(surprise=1),
        _pack({k: v for k, v in wire.items() if k != required}),
        encode(other),
        _pack([1, 2, 3]),
        _pack({1: "int key"}),
        b"\x91" * 100_000,                     # a 100 000-deep nest of one-element arrays
    ]
    for name in _array_fields(wire)[:1]:
        shape = wire[name][0]
        n = int(np.prod(shape))
        payloads += [
            changed(**{name: [shape, np.full(n, np.nan).tobytes()]}),
            changed(**{name: [shape, np.full(n, np.inf).tobytes()]}),
            changed(**{name: [[10 ** 9, 3], b""]}),
            changed(**{name: [[2 ** 62] * 2, b"\0" * 48]}),
            changed(**{name: [shape, b"\0" * 7]}),
            changed(**{name: [shape, "not bytes"]}),
            changed(**{name: [float("nan")] * 3}),
        ]
    for name in _float_fields(wire)[:1]:
        payloads += [changed(**{name: float("nan")}), changed(**{name: float("-inf")}), changed(**{name: "1.0"}),
                     changed(**{name: [1.0] * 10 ** 5})]
    payloads.append(_pack({**wire, "pad": b"\0" * (MAX_PAYLOAD_BYTES + 1)}))
    return payloads


def fuzz_templates(now_ns: int) -> dict[str, Message]:
    """A valid message for every key the services subscribe to (pose, candidate, verdict, accepted, goal, field
    query), far from anything the flight does: the fuzz variants of these are what the fuzzer sends."""
    plan = Trajectory(stamp_ns=now_ns, seq=0, plan_id=7, epoch_ns=now_ns, t0_ns=now_ns, dt_s=0.05, x0=np.zeros(9),
                      jerk_mps3=np.zeros((12, 3)), committed_stages=2, method="hf", solve_ms=0.1,
                      x0_source="measured")
    return {
        "pose": Pose(stamp_ns=now_ns, seq=0, capture_ns=now_ns, position_m=np.zeros(3),
                     orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]), velocity_mps=np.zeros(3)),
        "candidate": plan,
        "accepted": plan,
        "verdict": Verdict(stamp_ns=now_ns, seq=0, plan_id=7, accepted=True, failed=(), worst={}, check_ms=0.1),
        "goal": Goal(stamp_ns=now_ns, seq=0, center_m=np.array([1.0, 1.0, 1.0]), radius_m=0.3, field_id="main"),
        "field_query": DirectionQuery(stamp_ns=now_ns, seq=0, field_id="main", points_m=np.zeros((4, 3))),
    }
