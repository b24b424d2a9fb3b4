"""The Foxglove WebSocket server of the live view (foxglove-sdk's `foxglove.start_server`): one channel per stream
(the SDK's typed protobuf channels for the Foxglove messages, a JSON channel with its schema for the status),
latched outputs replayed to late subscribers, service faults in Foxglove's problems list. No Zenoh.

Not thread-safe: one thread calls `publish`, `show_problem` and `replay_to_new_subscribers`. The SDK's listener
callbacks (its own threads) only note the subscribed channel; the replay happens on the caller's thread.
"""
from __future__ import annotations

import queue
from typing import Any

import foxglove
from foxglove import Channel, Context, StatusLevel
from foxglove.channels import PoseInFrameChannel, SceneUpdateChannel
from foxglove.messages import PoseInFrame, SceneUpdate
from foxglove.websocket import ChannelView, Client, ServerListener

from hfmpc.common.errors import InputError
from hfmpc.services.viz import payloads
from hfmpc.services.viz.live import Output, Problem

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
SUBPROTOCOL = "foxglove.sdk.v1"     # what foxglove-sdk 0.30 speaks (the old name foxglove.websocket.v1 is refused)
_LEVELS = {"error": StatusLevel.Error, "warning": StatusLevel.Warning}
_TYPED_CHANNELS = {PoseInFrame: PoseInFrameChannel, SceneUpdate: SceneUpdateChannel}


def _channel(vehicle: str, stream: str, context: Context) -> Any:
    topic = payloads.topic(vehicle, stream)
    message = payloads.STREAM_MESSAGES[stream]
    if message is None:
        return Channel(topic, context=context, schema=payloads.STATUS_SCHEMA)
    return _TYPED_CHANNELS[message](topic, context=context)


class _Subscriptions(ServerListener):
    def __init__(self) -> None:
        self.subscribed: queue.SimpleQueue[str] = queue.SimpleQueue()     # topics, as clients subscribe

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        self.subscribed.put(channel.topic)


class VizServer:
    """Serves the streams of `payloads.STREAMS` for `vehicle` on ws://host:port (port 0: an ephemeral port,
    see `port`)."""

    def __init__(self, vehicle: str, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "hfmpc viz"):
        if not isinstance(host, str) or not host:
            raise InputError("host", host, "expected a host name or address")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise InputError("port", port, "expected an integer in [0, 65535] (0: any free port)")
        self._context = Context()
        self._channels = {stream: _channel(vehicle, stream, self._context) for stream in payloads.STREAMS}
        self._by_topic = {channel.topic(): stream for stream, channel in self._channels.items()}
        self._latched: dict[str, dict[str, Output]] = {stream: {} for stream in payloads.STREAMS}
        self._problems: set[str] = set()
        self._listener = _Subscriptions()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._context,
                                                 server_listener=self._listener)
        except RuntimeError as exc:    # what the SDK raises for an address in use, an unknown host ...
            raise InputError("--host/--port", f"{host}:{port}", f"cannot serve: {exc}") from None
        self.host = host
        self.port = self._server.port

    def topic(self, stream: str) -> str:
        return self._channels[stream].topic()

    def publish(self, output: Output) -> None:
        if output.stream not in self._channels:
            raise InputError("output.stream", output.stream, f"must be one of {', '.join(payloads.STREAMS)}")
        if output.latched:
            self._latched[output.stream][output.key] = output
        self._channels[output.stream].log(output.payload, log_time=output.log_time_ns)

    def show_problem(self, problem: Problem) -> None:
        """A service's fault in the problems list, or its removal when `problem.level` is None."""
        if problem.level is None:
            if problem.service in self._problems:
                self._server.remove_status([problem.service])
                self._problems.discard(problem.service)
            return
        self._server.publish_status(problem.message, _LEVELS[problem.level], id=problem.service)
        self._problems.add(problem.service)

    def replay_to_new_subscribers(self) -> int:
        """Log the latched outputs again on every channel subscribed since the last call; how many."""
        topics = set()
        while True:
            try:
                topics.add(self._listener.subscribed.get_nowait())
            except queue.Empty:
                break
        replayed = 0
        for stream in (self._by_topic[t] for t in topics if t in self._by_topic):
            for output in self._latched[stream].values():
                self._channels[stream].log(output.payload, log_time=output.log_time_ns)
                replayed += 1
        return replayed

    def stop(self) -> None:
        self._server.stop()
