"""Wire messages: round trips of every type, validation naming type/field/value, and hostile-bytes fuzzing."""
from __future__ import annotations

import dataclasses
import json
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from hfmpc.common.errors import InputError
from hfmpc.common import messages as m

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
ints = st.integers(0, 2 ** 63 - 1)
names = st.text(st.characters(min_codepoint=33, max_codepoint=0x2FF), min_size=1, max_size=20)


def vec(n: int) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, (n,), elements=finite)


def rows(lo: int, hi: int) -> st.SearchStrategy[np.ndarray]:
    return st.integers(lo, hi).flatmap(lambda k: hnp.arrays(np.float64, (k, 3), elements=finite))


def unit(array: np.ndarray) -> np.ndarray:
    norms = np.linalg.norm(array, axis=-1, keepdims=True)
    return np.where(norms > 1e-3, array / np.where(norms > 1e-3, norms, 1.0), 0.0)


quaternion = hnp.arrays(np.float64, (4,), elements=st.floats(0.1, 1.0)).map(unit)
directions = rows(0, 30).map(unit)


def common_fields() -> dict:
    return {"stamp_ns": ints, "seq": ints}


STRATEGIES = {
    m.Pose: st.builds(m.Pose, capture_ns=ints, position_m=vec(3), orientation_xyzw=quaternion, velocity_mps=vec(3),
                      **common_fields()),
    m.Trajectory: st.builds(
        lambda epoch, offset, jerk, frac, **kw: m.Trajectory(
            epoch_ns=epoch, t0_ns=epoch + offset, jerk_mps3=jerk, committed_stages=int(frac * len(jerk)), **kw),
        epoch=st.integers(0, 2 ** 62), offset=st.integers(0, 2 ** 40), jerk=rows(1, 40), frac=st.floats(0, 1),
        plan_id=ints, dt_s=st.floats(1e-4, 1.0), x0=vec(9), method=st.sampled_from(m.PLANNER_METHODS),
        solve_ms=st.floats(0, 1e3), x0_source=st.sampled_from(m.X0_SOURCES), map_version=ints, **common_fields()),
    m.Verdict: st.builds(
        lambda failed, **kw: m.Verdict(accepted=not failed, failed=failed, **kw),
        failed=st.lists(names, max_size=5).map(tuple), plan_id=ints,
        worst=st.dictionaries(names, finite, max_size=6), check_ms=st.floats(0, 100), **common_fields()),
    m.Setpoint: st.builds(m.Setpoint, t_ns=ints, plan_id=st.integers(-1, 2 ** 63 - 1),
                          mode=st.sampled_from(m.SETPOINT_MODES), position_m=vec(3), velocity_mps=vec(3),
                          acceleration_mps2=vec(3), yaw_rad=finite, body_rate_radps=vec(3), **common_fields()),
    m.Goal: st.builds(m.Goal, center_m=vec(3), radius_m=st.floats(1e-3, 10), field_id=names, **common_fields()),
    m.Status: st.builds(m.Status, service=names, state=st.sampled_from(m.SERVICE_STATES),
                        counters=st.dictionaries(names, ints, max_size=6), fault=st.text(max_size=50),
                        **common_fields()),
    m.DirectionQuery: st.builds(m.DirectionQuery, field_id=names, points_m=rows(1, 30), **common_fields()),
    m.DirectionReply: st.one_of(
        st.builds(m.DirectionReply, field_id=names, query_seq=ints, directions=directions, error=st.just(""),
                  **common_fields()),
        st.builds(m.DirectionReply, field_id=st.just(""), query_seq=ints, directions=st.just(np.zeros((0, 3))),
                  error=st.text(min_size=1, max_size=40), **common_fields())),
    m.FieldInfo: st.builds(m.FieldInfo, field_id=names, method=st.sampled_from(m.FIELD_METHODS),
                           origin_m=vec(3), resolution_m=st.floats(1e-3, 1.0),
                           shape=st.tuples(*[st.integers(1, 500)] * 3),
                           meta_json=st.dictionaries(names, finite, max_size=4).map(json.dumps), **common_fields()),
    m.FieldBuild: st.builds(m.FieldBuild, center_m=vec(3), radius_m=st.floats(1e-3, 10),
                            map_version=st.integers(m.LATEST_MAP, 2 ** 62), **common_fields()),
    m.FieldBuilt: st.one_of(
        st.builds(m.FieldBuilt, request_seq=ints, field_id=names, error=st.just(""), build_ms=st.floats(0, 1e5),
                  **common_fields()),
        st.builds(m.FieldBuilt, request_seq=ints, field_id=st.just(""), error=st.text(min_size=1, max_size=40),
                  build_ms=st.floats(0, 1e5), **common_fields())),
    m.MapUpdate: st.integers(0, 6).flatmap(lambda k: st.builds(
        lambda lo, size, version, n_added, removed, **kw: m.MapUpdate(
            map_version=version + 1, names=tuple(f"box{i}" for i in range(k)), min_m=lo, max_m=lo + size,
            added=tuple(f"box{i}" for i in range(min(n_added, k))), removed=removed, **kw),
        lo=hnp.arrays(np.float64, (k, 3), elements=st.floats(-100, 100)),
        size=hnp.arrays(np.float64, (k, 3), elements=st.floats(0.01, 10)),
        version=st.integers(0, 2 ** 62), n_added=st.integers(0, 6),
        removed=st.lists(st.sampled_from(["gone", "went", "left"]), max_size=3, unique=True).map(tuple),
        **common_fields())),
}
any_message = st.one_of(*STRATEGIES.values())


def sample_pose() -> m.Pose:
    return m.Pose(stamp_ns=10, seq=1, capture_ns=9, position_m=[1.0, 2.0, 3.0], orientation_xyzw=[0, 0, 0, 1],
                  velocity_mps=[0.1, 0.0, -0.1])


def sample_query(k: int = 4) -> m.DirectionQuery:
    return m.DirectionQuery(stamp_ns=5, seq=7, field_id="structured", points_m=np.arange(3.0 * k).reshape(k, 3))


def wire(msg: m.Message) -> dict:
    return msgpack.unpackb(m.encode(msg), raw=False)


def assert_valid(msg: m.Message) -> None:
    """What decoding promises: every number finite, and the message survives another round trip."""
    for spec in dataclasses.fields(msg):
        value = getattr(msg, spec.name)
        if isinstance(value, (np.ndarray, float)):
            assert np.isfinite(value).all(), spec.name
    assert m.decode(m.encode(msg), type(msg)) == msg


def pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# ---------------------------------------------------------------------------------------------------- round trips

def test_every_message_type_has_a_strategy():
    assert set(STRATEGIES) == set(m.MESSAGE_TYPES)


@pytest.mark.parametrize("message_type", m.MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_round_trip_every_type(message_type):
    @FUZZ
    @given(STRATEGIES[message_type])
    def check(msg):
        payload = m.encode(msg)
        back = m.decode(payload, message_type)
        assert type(back) is message_type
        for spec in dataclasses.fields(msg):
            mine, theirs = getattr(msg, spec.name), getattr(back, spec.name)
            if isinstance(mine, np.ndarray):
                assert theirs.dtype == np.float64 and theirs.shape == mine.shape
                assert np.array_equal(mine, theirs)
            else:
                assert mine == theirs
        assert back == msg
        assert m.encode(back) == payload
    check()


def test_wire_layout_is_the_documented_one():
    pose = sample_pose()
    raw = wire(pose)
    assert raw["schema"] == m.SCHEMA_VERSION and raw["type"] == "Pose"
    assert raw["stamp_ns"] == 10 and raw["seq"] == 1 and raw["capture_ns"] == 9
    shape, data = raw["position_m"]
    assert shape == [3] and data == np.array([1.0, 2.0, 3.0], dtype="<f8").tobytes()
    assert set(raw) == {"schema", "type", "stamp_ns", "seq", "capture_ns", "position_m", "orientation_xyzw",
                        "velocity_mps"}


def test_two_dimensional_arrays_are_row_major():
    query = sample_query(2)
    shape, data = wire(query)["points_m"]
    assert shape == [2, 3]
    assert np.frombuffer(data, "<f8").tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]


def test_decoded_arrays_are_read_only():
    back = m.decode(m.encode(sample_pose()), m.Pose)
    with pytest.raises(ValueError):
        back.position_m[0] = 5.0


def test_trajectory_time_base():
    traj = m.Trajectory(stamp_ns=0, seq=0, plan_id=3, epoch_ns=1_700_000_000_000_000_000,
                        t0_ns=1_700_000_000_000_000_000 + 2_500_000_001, dt_s=0.05, x0=np.zeros(9),
                        jerk_mps3=np.zeros((12, 3)), committed_stages=2, method="hf", solve_ms=0.4,
                        x0_source="reference")
    assert traj.t0_s == pytest.approx(2.500000001, abs=1e-12)
    assert traj.stages == 12


# ---------------------------------------------------------------------------------------------------- validation

def test_construction_validates_and_names_type_and_field():
    with pytest.raises(InputError) as info:
        m.Pose(stamp_ns=1, seq=0, capture_ns=1, position_m=[0.0, math.nan, 0.0], orientation_xyzw=[0, 0, 0, 1],
               velocity_mps=[0, 0, 0])
    assert info.value.field == "Pose.position_m" and "finite" in info.value.reason
    with pytest.raises(InputError) as info:
        m.Pose(stamp_ns=1, seq=0, capture_ns=1, position_m=[0, 0, 0], orientation_xyzw=[0, 0, 0, 2],
               velocity_mps=[0, 0, 0])
    assert info.value.field == "Pose.orientation_xyzw[0]"
    with pytest.raises(InputError) as info:
        m.Goal(stamp_ns=-1, seq=0, center_m=[0, 0, 0], radius_m=0.3, field_id="f")
    assert info.value.field == "Goal.stamp_ns" and info.value.value == -1
    with pytest.raises(InputError) as info:
        m.Goal(stamp_ns=1, seq=0, center_m=[0, 0, 0], radius_m=0.0, field_id="f")
    assert info.value.field == "Goal.radius_m"
    for not_numbers in (["1", "2", "3"], [True, False, True], [1j, 0, 0], [[1, 2], [3]], None):
        with pytest.raises(InputError) as info:
            m.Goal(stamp_ns=1, seq=0, center_m=not_numbers, radius_m=1.0, field_id="f")
        assert info.value.field == "Goal.center_m"
    with pytest.raises(InputError) as info:
        m.Goal(stamp_ns=1, seq=True, center_m=[0, 0, 0], radius_m=1.0, field_id="f")
    assert info.value.field == "Goal.seq"


@pytest.mark.parametrize("kwargs, field", [
    ({"accepted": True, "failed": ("speed",)}, "Verdict.accepted"),
    ({"accepted": False, "failed": ()}, "Verdict.accepted"),
    ({"accepted": False, "failed": ("",)}, "Verdict.failed[0]"),
])
def test_verdict_rules(kwargs, field):
    with pytest.raises(InputError) as info:
        m.Verdict(stamp_ns=0, seq=0, plan_id=1, worst={}, check_ms=0.1, **kwargs)
    assert info.value.field == field


def test_trajectory_rules():
    base = dict(stamp_ns=0, seq=0, plan_id=1, epoch_ns=100, t0_ns=200, dt_s=0.05, x0=np.zeros(9),
                jerk_mps3=np.zeros((12, 3)), committed_stages=2, method="hf", solve_ms=0.5, x0_source="measured")
    m.Trajectory(**base)
    for change, field in [({"committed_stages": 13}, "Trajectory.committed_stages"),
                          ({"t0_ns": 99}, "Trajectory.t0_ns"),
                          ({"method": "astar"}, "Trajectory.method"),
                          ({"x0_source": "guess"}, "Trajectory.x0_source"),
                          ({"dt_s": 0.0}, "Trajectory.dt_s"),
                          ({"x0": np.zeros(6)}, "Trajectory.x0"),
                          ({"jerk_mps3": np.zeros((0, 3))}, "Trajectory.jerk_mps3"),
                          ({"jerk_mps3": np.zeros((12, 2))}, "Trajectory.jerk_mps3"),
                          ({"solve_ms": math.inf}, "Trajectory.solve_ms")]:
        with pytest.raises(InputError) as info:
            m.Trajectory(**{**base, **change})
        assert info.value.field == field, change


def test_direction_reply_rules():
    ok = dict(stamp_ns=0, seq=0, field_id="f", query_seq=3, error="")
    m.DirectionReply(directions=[[1.0, 0, 0], [0, 0, 0]], **ok)
    with pytest.raises(InputError) as info:
        m.DirectionReply(directions=[[1.0, 0, 0], [0.5, 0, 0]], **ok)
    assert info.value.field == "DirectionReply.directions[1]"
    with pytest.raises(InputError) as info:
        m.DirectionReply(directions=[[1.0, 0, 0]], **{**ok, "error": "boom"})
    assert info.value.field == "DirectionReply.directions"
    with pytest.raises(InputError) as info:
        m.DirectionReply(directions=np.zeros((0, 3)), **{**ok, "field_id": ""})
    assert info.value.field == "DirectionReply.field_id"


def test_query_point_count_is_bounded():
    with pytest.raises(InputError) as info:
        m.DirectionQuery(stamp_ns=0, seq=0, field_id="f", points_m=np.zeros((m.MAX_QUERY_POINTS + 1, 3)))
    assert info.value.field == "DirectionQuery.points_m" and "rows" in info.value.reason


def test_field_info_meta_must_be_a_json_object():
    base = dict(stamp_ns=0, seq=0, field_id="f", method="harmonic", origin_m=[0, 0, 0], resolution_m=0.1,
                shape=(3, 4, 5))
    assert m.FieldInfo(meta_json='{"a": 1}', **base).shape == (3, 4, 5)
    for bad in ("[1, 2]", "{nope", ""):
        with pytest.raises(InputError) as info:
            m.FieldInfo(meta_json=bad, **base)
        assert info.value.field == "FieldInfo.meta_json"
    with pytest.raises(InputError) as info:
        m.FieldInfo(meta_json="{}", **{**base, "shape": (3, 0, 5)})
    assert info.value.field == "FieldInfo.shape[1]"


def test_encode_refuses_non_messages():
    with pytest.raises(InputError):
        m.encode({"type": "Pose"})


# ---------------------------------------------------------------------------------------------------- decoding errors

def decode_error(payload: bytes, message_type: type = m.Pose) -> InputError:
    with pytest.raises(InputError) as info:
        m.decode(payload, message_type)
    return info.value


def test_decode_names_what_is_wrong():
    raw = wire(sample_pose())
    assert decode_error(pack({**raw, "schema": 2})).field == "Pose.schema"
    assert decode_error(pack({**raw, "schema": True})).field == "Pose.schema"
    assert decode_error(pack({**raw, "type": "Goal"})).field == "Pose.type"
    assert decode_error(m.encode(sample_pose()), m.Goal).field == "Goal.type"
    missing = {k: v for k, v in raw.items() if k != "velocity_mps"}
    assert decode_error(pack(missing)).field == "Pose.velocity_mps"
    err = decode_error(pack({**raw, "colour": "red"}))
    assert err.field == "Pose.colour" and err.value == "red" and "unknown" in err.reason
    assert decode_error(pack({**raw, b"bin-key": 2})).field == "Pose.<key>"
    assert decode_error(pack({**raw, 1: 2})).field == "Pose.payload"            # msgpack refuses int keys
    assert decode_error(pack([1, 2, 3])).field == "Pose.payload"
    assert decode_error(b"\xc1").field == "Pose.payload"
    assert decode_error(pack(raw) + b"\x00").field == "Pose.payload"       # trailing bytes
    assert decode_error("not bytes").field == "Pose.payload"               # type: ignore[arg-type]
    assert decode_error(b"\x00" * (m.MAX_PAYLOAD_BYTES + 1)).field == "Pose.payload"
    with pytest.raises(InputError):
        m.decode(m.encode(sample_pose()), dict)                            # type: ignore[arg-type]


def test_decode_checks_array_shape_dtype_size_and_finiteness():
    raw = wire(sample_query(4))
    shape, data = raw["points_m"]
    cases = {
        "huge shape": [[2 ** 62, 3], data],
        "huge product": [[4, 2 ** 61], data],
        "wrong ndim": [[12], data],
        "negative dim": [[-4, 3], data],
        "float32 data": [shape, np.zeros((4, 3), np.float32).tobytes()],
        "short data": [shape, data[:-1]],
        "data as str": [shape, "x" * 96],
        "not a pair": [shape],
        "shape not list": [4, data],
        "NaN": [shape, np.array([[0, 0, 0]] * 3 + [[0, math.nan, 0]], "<f8").tobytes()],
        "inf": [shape, np.array([[0, 0, 0]] * 3 + [[0, 0, -math.inf]], "<f8").tobytes()],
        "zero rows": [[0, 3], b""],
    }
    for label, value in cases.items():
        err = decode_error(pack({**raw, "points_m": value}), m.DirectionQuery)
        assert err.field == "DirectionQuery.points_m", label


def test_decode_refuses_non_finite_and_mistyped_scalars():
    raw = wire(m.Goal(stamp_ns=1, seq=2, center_m=[0, 0, 1], radius_m=0.3, field_id="f"))
    for value in (math.nan, math.inf, "0.3", None, True, [0.3]):
        assert decode_error(pack({**raw, "radius_m": value}), m.Goal).field == "Goal.radius_m"
    assert m.decode(pack({**raw, "radius_m": 1}), m.Goal).radius_m == 1.0        # an integer is a number
    for value in (1.5, -1, 2 ** 64 - 1, "3"):
        assert decode_error(pack({**raw, "seq": value}), m.Goal).field == "Goal.seq"


def test_big_endian_bytes_are_read_as_little_endian():
    raw = wire(sample_pose())
    raw["position_m"] = [[3], np.array([1.0, 2.0, 3.0], ">f8").tobytes()]
    back = m.decode(pack(raw), m.Pose)
    assert back.position_m.tolist() == np.frombuffer(np.array([1.0, 2.0, 3.0], ">f8").tobytes(), "<f8").tolist()


# ---------------------------------------------------------------------------------------------------- fuzzing

@FUZZ
@given(st.binary(max_size=300), st.sampled_from(m.MESSAGE_TYPES))
def test_random_bytes_only_ever_raise_input_error(payload, message_type):
    try:
        msg = m.decode(payload, message_type)
    except InputError:
        return
    assert type(msg) is message_type
    assert_valid(msg)


@FUZZ
@given(any_message, st.data())
def test_truncated_payloads_raise_input_error(msg, data):
    payload = m.encode(msg)
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(InputError):
        m.decode(payload[:cut], type(msg))


hostile_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(-2 ** 63, 2 ** 64 - 1), st.floats(), st.text(max_size=10),
    st.binary(max_size=30), st.just(float("nan")))
hostile = st.recursive(hostile_leaf, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=5), inner, max_size=4)), max_leaves=12)


@FUZZ
@given(any_message, st.data())
def test_mutated_fields_only_ever_raise_input_error(msg, data):
    raw = wire(msg)
    key = data.draw(st.sampled_from(sorted(raw)))
    raw[key] = data.draw(hostile)
    try:
        back = m.decode(pack(raw), type(msg))
    except InputError as exc:
        assert exc.field.startswith(type(msg).__name__ + ".")
        return
    assert type(back) is type(msg)
    assert_valid(back)


@FUZZ
@given(any_message, st.data())
def test_flipped_bytes_only_ever_raise_input_error(msg, data):
    payload = bytearray(m.encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        index = data.draw(st.integers(0, len(payload) - 1))
        payload[index] = data.draw(st.integers(0, 255))
    try:
        back = m.decode(bytes(payload), type(msg))
    except InputError:
        return
    assert type(back) is type(msg)
    assert_valid(back)


@FUZZ
@given(st.sampled_from(m.MESSAGE_TYPES), hostile)
def test_arbitrary_msgpack_documents_only_ever_raise_input_error(message_type, document):
    with pytest.raises(InputError):
        m.decode(pack(document), message_type)
