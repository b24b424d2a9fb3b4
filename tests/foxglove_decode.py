"""Reading foxglove-sdk messages back in tests, as a Foxglove client does: protobuf decoded with the message
classes built from the schema's FileDescriptorSet (`hfmpc.common.mcap_log.protobuf_decoder`, mcap-protobuf-support's
decoder, so that a message decoded here and one read from a log are of one class and compare equal). The SDK's
own message classes are write-only, so this is how a test sees what a message holds."""
from __future__ import annotations

import base64
from collections.abc import Callable
from typing import Any

import numpy as np

from hfmpc.common.mcap_log import protobuf_decoder


def decoder(name: str, data: bytes) -> Callable[[bytes], Any]:
    """The protobuf decoder of schema `name` described by the FileDescriptorSet `data`."""
    decode = protobuf_decoder(name, bytes(data))
    assert decode is not None, f"the schema data does not describe {name}"
    return decode


def decoded(message: Any) -> Any:
    """The protobuf message a client decodes from a foxglove-sdk message."""
    schema = message.get_schema()
    return decoder(schema.name, schema.data)(message.encode())


def advertised_decoder(channel: dict) -> Callable[[bytes], Any]:
    """Decoder of a channel a Foxglove WebSocket server advertised with a protobuf schema (base64 in `schema`)."""
    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf", channel
    return decoder(channel["schemaName"], base64.b64decode(channel["schema"]))


def xyz(vector: Any) -> list[float]:
    return [vector.x, vector.y, vector.z]


def xyzw(quaternion: Any) -> list[float]:
    return [quaternion.x, quaternion.y, quaternion.z, quaternion.w]


def points(line: Any) -> np.ndarray:
    """(K, 3) points of a foxglove LinePrimitive."""
    return np.array([xyz(p) for p in line.points]).reshape(-1, 3)


def stamp_ns(timestamp: Any) -> int:
    return timestamp.seconds * 10 ** 9 + timestamp.nanos


def meta(entity: Any) -> dict[str, str]:
    return {kv.key: kv.value for kv in entity.metadata}
