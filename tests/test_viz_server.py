"""VizServer (foxglove-sdk WebSocket server, no Zenoh) with a real WebSocket client: every stream advertised with
its schema (protobuf FileDescriptorSet of the SDK's message, or the status JSON schema), messageData frames carrying
the log time and the payload, latched outputs replayed to a late subscriber (streamed ones not), problems as
protocol status messages, bind errors as InputError."""
from __future__ import annotations

import asyncio
import json
import struct
import time

import pytest
import websockets

from hfmpc.common import messages as m
from hfmpc.common import viz_scene as viz
from hfmpc.common.errors import InputError
from hfmpc.services.viz import payloads
from hfmpc.services.viz.live import Output, Problem
from hfmpc.services.viz.server import SUBPROTOCOL, VizServer
from foxglove_decode import advertised_decoder, decoded

OP_MESSAGE_DATA = 1


@pytest.fixture
def server():
    s = VizServer("cf1", "127.0.0.1", 0)
    yield s
    s.stop()


async def _connect(port: int):
    ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL])
    info = json.loads(await ws.recv())
    advertised = {}
    while len(advertised) < len(payloads.STREAMS):
        message = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
        assert message["op"] == "advertise"
        advertised.update({c["topic"]: c for c in message["channels"]})
    return ws, info, advertised


async def _frames(ws, wait_s: float) -> list:
    out = []
    try:
        while True:
            out.append(await asyncio.wait_for(ws.recv(), wait_s))
    except asyncio.TimeoutError:
        return out


async def _noted(server: VizServer, subscriptions: int, timeout_s: float = 5.0) -> None:
    """Until the server's listener has noted `subscriptions` subscribed channels (the SDK calls it once a channel's
    subscription is in place, and the replay reads what it noted)."""
    deadline = time.monotonic() + timeout_s
    while server._listener.subscribed.qsize() < subscriptions:
        assert time.monotonic() < deadline, f"{server._listener.subscribed.qsize()} of {subscriptions} subscriptions"
        await asyncio.sleep(0.005)


def _data(frames: list, decoders: dict) -> list[tuple[int, int, object]]:
    """(subscription id, log time ns, decoded payload) of the messageData frames; `decoders` by subscription id."""
    out = []
    for frame in frames:
        if isinstance(frame, bytes) and frame[0] == OP_MESSAGE_DATA:
            sub_id, log_time_ns = struct.unpack_from("<IQ", frame, 1)
            out.append((sub_id, log_time_ns, decoders[sub_id](frame[13:])))
    return out


def _pose(x: float) -> m.Pose:
    return m.Pose(stamp_ns=10 ** 18, seq=1, capture_ns=10 ** 18, position_m=[x, 0.0, 1.0],
                  orientation_xyzw=[0.0, 0.0, 0.0, 1.0], velocity_mps=[0.0, 0.0, 0.0])


def test_every_stream_is_advertised_with_its_schema(server):
    async def scenario():
        ws, info, advertised = await _connect(server.port)
        await ws.close()
        return info, advertised
    info, advertised = asyncio.run(scenario())
    assert info["op"] == "serverInfo" and info["name"] == "hfmpc viz"
    assert set(advertised) == {payloads.topic("cf1", s) for s in payloads.STREAMS}
    for stream in payloads.STREAMS:
        channel = advertised[payloads.topic("cf1", stream)]
        name = payloads.schema_name(stream)
        assert channel["schemaName"] == name
        if payloads.STREAM_MESSAGES[stream] is None:
            assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
            assert json.loads(channel["schema"]) == payloads.STATUS_SCHEMA
        else:
            assert advertised_decoder(channel)(b"").DESCRIPTOR.full_name == name


def test_late_subscribers_get_the_latched_picture_but_not_old_stream_messages(server):
    scene = Output("scene", "scene", viz.scene_update([viz.entity("obstacles", 7)]), 111, True)
    old_pose = Output("vehicle", "vehicle", viz.pose_in_frame(_pose(1.0)), 222, False)
    status_a = Output("status", "planner", {"service": "planner", "n": 1}, 333, True)
    status_b = Output("status", "planner", {"service": "planner", "n": 2}, 444, True)   # replaces status_a
    status_c = Output("status", "field", {"service": "field", "n": 3}, 555, True)
    for out in (scene, old_pose, status_a, status_b, status_c):
        server.publish(out)                 # before anyone listens: nothing is delivered

    async def scenario():
        ws, _info, advertised = await _connect(server.port)
        ids = {1: payloads.topic("cf1", "scene"), 2: payloads.topic("cf1", "vehicle"),
               3: payloads.topic("cf1", "status")}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": advertised[t]["id"]} for i, t in ids.items()]}))
        await _noted(server, len(ids))
        replayed = server.replay_to_new_subscribers()
        new_pose = viz.pose_in_frame(_pose(2.0))
        server.publish(Output("vehicle", "vehicle", new_pose, 666, False))
        frames = await _frames(ws, 0.5)
        await ws.close()
        decoders = {i: json.loads if t == payloads.topic("cf1", "status") else advertised_decoder(advertised[t])
                    for i, t in ids.items()}
        return replayed, _data(frames, decoders), new_pose
    replayed, data, new_pose = asyncio.run(scenario())
    assert replayed == 3
    assert sorted(data, key=lambda d: d[1]) == [
        (1, 111, decoded(scene.payload)), (3, 444, status_b.payload), (3, 555, status_c.payload),
        (2, 666, decoded(new_pose))]
    assert server.replay_to_new_subscribers() == 0     # nobody new


def test_problems_are_shown_and_cleared(server):
    async def scenario():
        ws, _info, _advertised = await _connect(server.port)
        server.show_problem(Problem("planner", "error", "planner: fault: stalled"))
        server.show_problem(Problem("planner", None, "planner: ok"))
        server.show_problem(Problem("field", None, "field: ok"))        # never shown: nothing to remove
        frames = await _frames(ws, 0.5)
        await ws.close()
        return [json.loads(f) for f in frames if isinstance(f, str)]
    messages = asyncio.run(scenario())
    assert [m["op"] for m in messages] == ["status", "removeStatus"]
    assert messages[0]["message"] == "planner: fault: stalled" and messages[0]["id"] == "planner"
    assert messages[0]["level"] == 2        # protocol levels: 0 info, 1 warning, 2 error
    assert messages[1]["statusIds"] == ["planner"]


def test_bind_errors_and_bad_arguments_are_input_errors(server):
    with pytest.raises(InputError) as info:
        VizServer("cf1", "127.0.0.1", server.port)
    assert "in use" in str(info.value)
    for kwargs, field in (({"port": 70000}, "port"), ({"port": True}, "port"), ({"host": ""}, "host")):
        with pytest.raises(InputError) as info:
            VizServer("cf1", **kwargs)
        assert info.value.field == field
    with pytest.raises(InputError) as info:
        server.publish(Output("lidar", "x", {}, 0, False))
    assert info.value.field == "output.stream"
