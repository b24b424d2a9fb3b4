"""Field service: the FieldServer library (bytes in, bytes out) and `python -m hfmpc.services.field` as a real process
on loopback Zenoh, queried through FieldClient."""
from __future__ import annotations

import json
import logging
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from hfmpc.common import runtime as rt
from hfmpc.common.errors import InputError
from hfmpc.common.messages import DirectionQuery, DirectionReply, FieldInfo, Status, decode, encode
from hfmpc.common.scene import load_scene
from hfmpc.services.field.build import build_field
from hfmpc.common.field_client import FieldClient, FieldQueryError
from hfmpc.services.field.fieldfile import Field, load_field, save_field
from hfmpc.services.field.service import FieldServer, load_fields, parse_field_spec
from hfmpc.services.stack import wait_until
from loopback import free_endpoint, listening_session
from scene_texts import TINY_SCENE
from service_process import REPO, ServiceProcess, module_command


@pytest.fixture(scope="module")
def field_files(tmp_path_factory) -> dict[str, Path]:
    """One harmonic and one Dijkstra field file of the tiny scene, built with the project's own builder."""
    root = tmp_path_factory.mktemp("fields")
    scene_path = root / "tiny.toml"
    scene_path.write_text(TINY_SCENE)
    scene = load_scene(scene_path)
    files = {}
    for field_id, method in (("tiny-hf", "harmonic"), ("tiny-dij", "dijkstra")):
        files[field_id] = root / f"{field_id}.npz"
        save_field(files[field_id], build_field(scene, method))
    return files


@pytest.fixture(scope="module")
def fields(field_files) -> dict[str, Field]:
    return {field_id: load_field(path) for field_id, path in field_files.items()}


def counters() -> rt.Counters:
    return rt.Counters(logging.getLogger("hfmpc.test-field"))


def free_points(k: int, seed: int = 0) -> np.ndarray:
    """Points spread over the grid box (some inside the wall, where the answer is a zero row)."""
    rng = np.random.default_rng(seed)
    return rng.uniform([0.01, 0.01, 0.01], [1.59, 1.19, 0.79], size=(k, 3))


def query_bytes(field_id: str, points: np.ndarray, seq: int = 1) -> bytes:
    return encode(DirectionQuery(stamp_ns=time.time_ns(), seq=seq, field_id=field_id, points_m=points))


# ---------------------------------------------------------------------------------------------------- library

def test_query_answers_exactly_what_the_field_answers(fields):
    server = FieldServer(fields, counters())
    points = free_points(50)
    for field_id, field in fields.items():
        reply = decode(server.handle_query(query_bytes(field_id, points, seq=41), key_field_id=field_id),
                       DirectionReply)
        assert reply.error == "" and reply.field_id == field_id and reply.query_seq == 41
        expected = field.directions(points)
        assert np.array_equal(reply.directions, expected)
        norms = np.linalg.norm(expected, axis=1)
        assert (norms > 0.5).sum() > 25          # real guidance, not all zero rows


def test_the_two_fields_differ(fields):
    points = free_points(20, seed=3)
    assert not np.allclose(fields["tiny-hf"].directions(points), fields["tiny-dij"].directions(points))


def test_guidance_points_toward_the_goal_next_to_it(fields):
    server = FieldServer(fields, counters())
    beside_goal = np.array([[1.0, 0.3, 0.4]])             # 0.3 m on the -x side of the goal centre, past the wall
    for field_id in fields:
        reply = decode(server.handle_query(query_bytes(field_id, beside_goal)), DirectionReply)
        assert reply.directions[0, 0] > 0.9, field_id


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x81\xa1a\x01", encode(
    Status(stamp_ns=1, seq=1, service="planner", state="ok", counters={}, fault=""))])
def test_malformed_query_gets_an_error_reply_and_is_counted(fields, payload):
    c = counters()
    server = FieldServer(fields, c)
    reply = decode(server.handle_query(payload, key_field_id="tiny-hf"), DirectionReply)
    assert reply.error.startswith("malformed query: DirectionQuery.")
    assert reply.field_id == "tiny-hf" and len(reply.directions) == 0
    assert c.get("malformed") == 1 and c.get("queries") == 0


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=200))
def test_any_bytes_get_a_reply_never_an_exception(fields, payload):
    reply = decode(FieldServer(fields, counters()).handle_query(payload), DirectionReply)
    assert reply.error


def test_unanswerable_queries_get_error_replies(fields):
    c = counters()
    server = FieldServer(fields, c)
    unknown = decode(server.handle_query(query_bytes("nope", free_points(2))), DirectionReply)
    assert "unknown field 'nope'" in unknown.error and unknown.query_seq == 1
    crossed = decode(server.handle_query(query_bytes("tiny-dij", free_points(2)), key_field_id="tiny-hf"),
                     DirectionReply)
    assert "sent on the key of field 'tiny-hf'" in crossed.error
    outside = np.array([[0.5, 0.5, 0.5], [5.0, 0.5, 0.5]])
    off_grid = decode(server.handle_query(query_bytes("tiny-hf", outside), key_field_id="tiny-hf"), DirectionReply)
    assert off_grid.error and "5.0" in off_grid.error and len(off_grid.directions) == 0
    assert c.get("query_errors") == 3 and c.get("malformed") == 0


def test_info_describes_the_field(fields):
    server = FieldServer(fields, counters())
    for field_id, field in fields.items():
        info = decode(server.handle_info(field_id), FieldInfo)
        assert info.field_id == field_id and info.method == field.method
        assert np.array_equal(info.origin_m, field.origin) and info.resolution_m == field.h
        assert info.shape == tuple(field.shape) == (16, 12, 8)
        assert json.loads(info.meta_json) == field.info()
    with pytest.raises(InputError):
        server.handle_info("nope")


def test_field_specs(field_files, tmp_path):
    assert parse_field_spec("a=b=c.npz") == ("a", "b=c.npz")
    loaded = load_fields([f"{fid}={path}" for fid, path in field_files.items()])
    assert sorted(loaded) == sorted(field_files)
    path = field_files["tiny-hf"]
    for specs, fragment in ((["nopath"], "ID=PATH"), (["x="], "empty PATH"), ([f"a/b={path}"], "'/'"),
                            ([f"a={path}", f"a={path}"], "twice"), ([], "at least one")):
        with pytest.raises(InputError) as info:
            load_fields(specs)
        assert info.value.field == "--field" and fragment in str(info.value)
    with pytest.raises(InputError) as info:
        load_fields([f"a={tmp_path / 'missing.npz'}"])
    assert "missing.npz" in str(info.value)


# ---------------------------------------------------------------------------------------------------- process

class FieldProcess:
    """`python -m hfmpc.services.field` connecting to a test session that listens on a fresh loopback port (the other
    way round, the test would wait for Zenoh's connect retry while the service starts)."""

    def __init__(self, specs: list[str], log: Path, vehicle: str = "cf1"):
        self.endpoint = free_endpoint()
        self.session = listening_session(self.endpoint)
        self.alive: list[str] = []
        self.session.liveliness().declare_subscriber(
            f"hfmpc/{vehicle}/field/alive", lambda s: self.alive.append(str(s.kind)), history=True)
        self.statuses = self.session.declare_subscriber(f"hfmpc/{vehicle}/field/status",
                                                        zenoh.handlers.FifoChannel(64))
        self.proc = ServiceProcess("field", [*sum((["--field", s] for s in specs), []), "--connect", self.endpoint,
                                             "--vehicle", vehicle, "--log-level", "warning"], log)

    def close(self) -> None:
        self.proc.close()
        self.session.close()


@pytest.fixture
def service(field_files, tmp_path):
    running = FieldProcess([f"{fid}={path}" for fid, path in field_files.items()], tmp_path / "field.log")
    try:
        running.proc.wait_for(lambda: "SampleKind.PUT" in running.alive, "liveliness token")
        yield running
    finally:
        running.close()


@pytest.mark.process
def test_process_serves_the_same_directions_as_the_field(service, fields):
    points = free_points(100, seed=7)
    for field_id, field in fields.items():
        client = FieldClient(service.session, field_id)
        got = client.directions(points, timeout_s=2.0)
        assert np.array_equal(got, field.directions(points))
        info = client.info(timeout_s=2.0)
        assert info.method == field.method and info.shape == tuple(field.shape)
    with pytest.raises(FieldQueryError, match="no field service answers"):
        FieldClient(service.session, "not-served").directions(points[:3], timeout_s=0.5)


@pytest.mark.process
def test_process_survives_malformed_queries(service, fields):
    key = "hfmpc/field/tiny-hf/query"
    for hostile in (b"\xc1\xc1", b"", query_bytes("tiny-hf", free_points(3))[:-5]):
        replies = list(service.session.get(key, payload=hostile, timeout=2.0))
        assert len(replies) == 1
        reply = decode(replies[0].ok.payload.to_bytes(), DirectionReply)
        assert reply.error.startswith("malformed query")
    client = FieldClient(service.session, "tiny-hf")
    with pytest.raises(FieldQueryError, match="outside"):
        client.directions(np.array([[0.5, 0.5, 0.5], [9.0, 0.5, 0.5]]), timeout_s=2.0)
    points = free_points(12, seed=11)
    assert np.array_equal(client.directions(points, timeout_s=2.0), fields["tiny-hf"].directions(points))
    # the 1 Hz status reports what happened
    statuses: list[Status] = []

    def reported() -> bool:
        while (sample := service.statuses.try_recv()) is not None:
            statuses.append(decode(sample.payload.to_bytes(), Status))
        return bool(statuses) and statuses[-1].counters.get("malformed", 0) == 3

    service.proc.wait_for(reported, "Status counting the malformed queries", timeout_s=5.0)
    status = statuses[-1]
    assert status.service == "field" and status.state == "ok"
    assert status.counters["malformed"] == 3 and status.counters["query_errors"] == 1
    assert status.counters["queries"] >= 1


@pytest.mark.process
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_process_exits_cleanly_on_signal(service, signum):
    t0 = time.monotonic()
    service.proc.send_signal(signum)
    code = service.proc.wait()
    elapsed = time.monotonic() - t0
    assert code == 0, service.proc.output()
    print(f"exit after {signum.name}: {elapsed * 1e3:.0f} ms")
    assert wait_until(lambda: "SampleKind.DELETE" in service.alive, 3.0)


@pytest.mark.process
def test_stalled_process_loses_its_liveliness_after_the_short_lease(service):
    """SIGSTOP keeps the socket open: only the 1 s lease (hfmpc.common.runtime.LEASE_MS) reveals the stall."""
    service.proc.send_signal(signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        assert wait_until(lambda: "SampleKind.DELETE" in service.alive, 8.0, poll_s=0.02)
        elapsed = time.monotonic() - t0
        print(f"stall seen after {elapsed * 1e3:.0f} ms")
        assert elapsed < 5 * rt.LEASE_MS / 1e3       # Zenoh's default 10 s lease would not get here
    finally:
        service.proc.send_signal(signal.SIGCONT)


@pytest.mark.process
def test_process_bad_field_file_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a field")
    proc = subprocess.run(module_command("field", ["--field", f"x={bad}"]), cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("field: error:") and "bad.npz" in lines[0]
