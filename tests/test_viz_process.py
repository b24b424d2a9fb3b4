"""`python -m hfmpc.services.viz` as a real process: real Zenoh on loopback (explicit endpoints, scouting off), a real
field service, and a real WebSocket client speaking the Foxglove protocol (`foxglove.sdk.v1`, the name foxglove-sdk
0.30 gives the `foxglove.websocket.v1` protocol): what the test publishes on the real keys comes back as Foxglove
payloads (protobuf decoded with the schemas the server advertises; the status in JSON); the slice arrows come from
the field service; malformed input is counted; SIGTERM and SIGINT exit 0; bad flags exit 2 with one line."""
from __future__ import annotations

import asyncio
import itertools
import json
import re
import signal
import struct
import time
from pathlib import Path

import numpy as np
import pytest
import websockets
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from hfmpc.common import messages as m
from hfmpc.common.scene import load_scene
from hfmpc.common.topics import render
from loopback import free_endpoint, listening_session
from hfmpc.services.field.build import build_field
from hfmpc.services.field.fieldfile import load_field, save_field
from hfmpc.common import viz_scene as viz
from hfmpc.services.viz.__main__ import main as viz_main
from hfmpc.services.viz.server import SUBPROTOCOL
from foxglove_decode import advertised_decoder, decoded, meta, stamp_ns, xyz, xyzw
from service_process import REPO, ServiceProcess

ARENA = REPO / "scenes" / "arena.toml"
SHORT_MCAP = REPO / "tests" / "data" / "arena_short.mcap"
OP_MESSAGE_DATA = 1
POSE_KEY = render("pose", vehicle="cf1")
ACCEPTED_KEY = render("accepted", vehicle="cf1")
SERVING = re.compile(r"^viz: serving ws://\S+:(\d+)\n", re.MULTILINE)


def pose(i: int) -> m.Pose:
    now = m.wall_clock_ns()
    return m.Pose(stamp_ns=now, seq=i, capture_ns=now - 1_000_000, position_m=[-1.5 + 0.01 * i, -1.0, 1.0],
                  orientation_xyzw=[0.0, 0.0, 0.0, 1.0], velocity_mps=[0.5, 0.0, 0.0])


def accepted(i: int) -> m.Trajectory:
    now = m.wall_clock_ns()
    jerk = np.column_stack([np.linspace(-1.0, 1.0, 12), np.zeros(12), np.full(12, 0.3)])
    return m.Trajectory(stamp_ns=now, seq=i, plan_id=100 + i, epoch_ns=now, t0_ns=now, dt_s=0.05,
                        x0=np.array([-1.5, -1.0, 1.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0]), jerk_mps3=jerk,
                        committed_stages=2, method="hf", solve_ms=0.5, x0_source="reference")


@pytest.fixture
def field_file(tmp_path) -> Path:
    path = tmp_path / "arena.dijkstra.npz"
    save_field(path, build_field(load_scene(ARENA), "dijkstra"))
    return path


def serving_port(viz_process: ServiceProcess) -> int:
    """The port of the `viz: serving ws://HOST:PORT` line (the viz has subscribed by then)."""
    viz_process.wait_for(lambda: SERVING.search(viz_process.output()), "the viz's serving line")
    return int(SERVING.search(viz_process.output()).group(1))


async def collect(port: int, wanted: set[str], publish, enough, timeout_s: float = 20.0) -> dict[str, list]:
    """Connect, subscribe the `wanted` topics, then alternate `next(publish)` (one batch of puts) with ~20 ms of
    receiving until `enough(topic, payloads)` holds for every topic (or the generator and the time run out);
    returns the decoded (log time ns, payload) per topic."""
    received: dict[str, list] = {t: [] for t in wanted}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        server_info = json.loads(await ws.recv())
        assert server_info["op"] == "serverInfo"
        advertised: dict[str, dict] = {}
        while not wanted <= advertised.keys():
            message = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
            assert message["op"] == "advertise"
            advertised.update({c["topic"]: c for c in message["channels"]})
        subscriptions = {i: topic for i, topic in enumerate(sorted(wanted), start=1)}
        decoders = {i: json.loads if advertised[topic]["encoding"] == "json" else advertised_decoder(advertised[topic])
                    for i, topic in subscriptions.items()}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": advertised[topic]["id"]} for i, topic in subscriptions.items()]}))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not all(enough(t, received[t]) for t in wanted):
            next(publish, None)
            try:
                while True:
                    frame = await asyncio.wait_for(ws.recv(), 0.02)
                    if isinstance(frame, bytes) and frame[0] == OP_MESSAGE_DATA:
                        sub_id, log_time_ns = struct.unpack_from("<IQ", frame, 1)
                        received[subscriptions[sub_id]].append((log_time_ns, decoders[sub_id](frame[13:])))
            except asyncio.TimeoutError:
                pass
    return received


def flight_traffic(session, published: dict[str, list]):
    """Poses at ~50 Hz, an accepted plan every tenth, one malformed pose; what was put goes to `published`."""
    for i in itertools.count():
        p = pose(i)
        session.put(POSE_KEY, m.encode(p))
        published["pose"].append(p)
        if i % 10 == 0:
            plan = accepted(i)
            session.put(ACCEPTED_KEY, m.encode(plan))
            published["accepted"].append(plan)
        if i == 5:
            session.put(POSE_KEY, b"\xc1 not msgpack")
        yield


def _enough(topic: str, payloads: list) -> bool:
    if topic == "viz/cf1/status":   # the viz's own status once it has counted the malformed pose
        return any(p["service"] == "viz" and p["counters"].get("malformed", 0) >= 1 for _t, p in payloads)
    if topic == "viz/cf1/field_slice":
        return any(p.entities[0].arrows for _t, p in payloads)
    return len(payloads) >= 3 if topic == "viz/cf1/vehicle" else len(payloads) >= 1


@pytest.mark.process
def test_published_traffic_reaches_a_foxglove_client(tmp_path, field_file):
    # The topology is exactly the flags (no gossip): the viz dials the field it queries as well as the test.
    endpoint, field_endpoint = free_endpoint(), free_endpoint()
    with listening_session(endpoint) as session, \
            ServiceProcess("field", ["--connect", endpoint, "--listen", field_endpoint, "--field", f"main={field_file}",
                                     "--log-level", "warning"], tmp_path / "field.log"), \
            ServiceProcess("viz", ["--connect", endpoint, "--connect", field_endpoint, "--host", "127.0.0.1",
                                   "--port", "0", "--scene", str(ARENA), "--slice-period", "0.2",
                                   "--log-level", "warning"], tmp_path / "viz.log") as proc:
        port = serving_port(proc)
        wanted = {"viz/cf1/vehicle", "viz/cf1/planned_path", "viz/scene", "viz/cf1/field_slice", "viz/cf1/status",
                  "viz/cf1/executed_path"}
        published: dict[str, list] = {"pose": [], "accepted": []}
        received = asyncio.run(collect(port, wanted, flight_traffic(session, published), _enough))
        missing = {t for t in wanted if not _enough(t, received[t])}
        assert not missing, (missing, {t: len(v) for t, v in received.items()})

        by_capture = {p.capture_ns: p for p in published["pose"]}
        for _log_ns, payload in received["viz/cf1/vehicle"]:
            sent = by_capture[stamp_ns(payload.timestamp)]
            assert payload.SerializeToString() == decoded(viz.pose_in_frame(sent)).SerializeToString()
            assert xyz(payload.pose.position) == list(sent.position_m) and payload.frame_id == "world"

        plans = {p.plan_id: p for p in published["accepted"]}
        for _log_ns, payload in received["viz/cf1/planned_path"]:
            (entity,) = payload.entities
            plan = plans[int(meta(entity)["plan_id"])]
            expected = decoded(viz.scene_update([viz.planned_path_entity(plan, viz.VizConfig())]))
            assert payload.SerializeToString() == expected.SerializeToString()

        (_scene,) = {p.SerializeToString() for _t, p in received["viz/scene"]}    # replayed: the latched scene
        obstacles = received["viz/scene"][0][1].entities[0]
        assert obstacles.id == "obstacles" and len(obstacles.cubes) == len(load_scene(ARENA).obstacles_lo)

        slices = [p.entities[0] for _t, p in received["viz/cf1/field_slice"] if p.entities[0].arrows]
        info = meta(slices[-1])
        assert info["field_id"] == "main" and abs(float(info["z_m"]) - 1.0) < 0.05    # through the vehicle
        arrows = slices[-1].arrows
        assert 20 <= len(arrows) <= int(info["points"])
        # each arrow points along the field's own direction at its tail (the served file, queried here)
        tails = np.array([xyz(a.pose.position) for a in arrows])
        quats = np.array([xyzw(a.pose.orientation) for a in arrows])
        np.testing.assert_allclose(Rotation.from_quat(quats).apply([1.0, 0.0, 0.0]),
                                   load_field(field_file).directions(tails), atol=1e-5)

        assert proc.alive()
        assert proc.stop() == 0, proc.output()      # SIGTERM


def recorded_traffic(session, mcap: Path, batch: int = 40):
    """The raw Zenoh payloads of a recorded flight put again on their keys, `batch` per step, in file order."""
    with open(mcap, "rb") as f:
        raw = [(channel.topic, bytes(message.data)) for _schema, channel, message
               in make_reader(f).iter_messages(log_time_order=False) if channel.message_encoding == "msgpack"]
    for start in range(0, len(raw), batch):
        for key, payload in raw[start:start + batch]:
            session.put(key, payload)
        yield


@pytest.mark.process
def test_a_recorded_flight_replayed_on_its_keys_shows_every_stream(tmp_path):
    endpoint = free_endpoint()
    with listening_session(endpoint) as session, \
            ServiceProcess("viz", ["--connect", endpoint, "--host", "127.0.0.1", "--port", "0", "--log-level",
                                   "warning", "--replay"], tmp_path / "viz.log") as proc:
        port = serving_port(proc)
        streams = ("vehicle", "setpoint", "candidate", "planned_path", "executed_path", "status")
        wanted = {f"viz/cf1/{s}" for s in streams}
        services = {"planner", "validator", "field", "crazyflie", "mocap_sim", "recorder"}

        def enough(topic: str, got: list) -> bool:
            if topic == "viz/cf1/status":
                return services <= {p["service"] for _t, p in got} and any(
                    p["service"] == "viz" and p["counters"].get("received", 0) >= 1000 for _t, p in got)
            return len(got) >= 2

        received = asyncio.run(collect(port, wanted, recorded_traffic(session, SHORT_MCAP), enough))
        assert all(enough(t, received[t]) for t in wanted), {t: len(v) for t, v in received.items()}
        verdicts = {meta(p.entities[0]).get("verdict") for _t, p in received["viz/cf1/candidate"]}
        assert "accepted" in verdicts                   # candidates recoloured by the recorded verdicts
        (own,) = [p for _t, p in received["viz/cf1/status"] if p["service"] == "viz"][-1:]
        assert own["counters"].get("malformed", 0) == 0 and own["counters"].get("unknown_key", 0) == 0
        setpoint = received["viz/cf1/setpoint"][-1][1]
        assert setpoint.DESCRIPTOR.full_name == "foxglove.PoseInFrame" and setpoint.frame_id == "world"
        assert np.isfinite(xyz(setpoint.pose.position)).all()
        assert proc.stop() == 0, proc.output()      # SIGTERM


@pytest.mark.process
def test_sigint_exits_0_without_any_peer(tmp_path):
    with ServiceProcess("viz", ["--connect", free_endpoint(), "--host", "127.0.0.1", "--port", "0",
                                "--log-level", "warning"], tmp_path / "viz.log") as proc:
        serving_port(proc)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout_s=10) == 0, proc.output()


@pytest.mark.parametrize("flags, named", [
    (["--scene", "no/such/scene.toml"], "scene"),
    (["--port", "70000"], "port"),
    (["--slice-period", "0"], "--slice-period"),
    (["--vehicle", "a/b"], "vehicle"),
])
def test_bad_flags_exit_2_with_one_line(capsys, flags, named):
    try:
        code = viz_main(["--connect", free_endpoint(), *flags])
    except SystemExit as exc:       # argparse's own errors: usage + one error line
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 or "usage:" in err
    assert named in err.splitlines()[-1]
