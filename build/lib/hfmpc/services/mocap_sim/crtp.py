"""CRTP packets as the Crazyflie firmware decodes them (crtp_commander_generic.c, crtp_commander_high_level.c,
quatcompress.h): one datagram = header byte + payload, as cflib's UDP link driver sends it.

Header: port = header >> 4, channel = header & 0x03 (bits 2-3 are link bits, ignored). Emulated packets:
- port 7 (generic commander) channel 0, first payload byte = setpoint type:
  0 stop `<B`; 6 full state `<BhhhhhhhhhIhhh` (mm, mm/s, mm/s², compressed quaternion, body rates in mrad/s);
  7 position `<Bffff` (m, yaw in degrees);
- port 7 channel 1 (meta command) type 0: notify-setpoints-stop `<BI` (milliseconds the last setpoint stays valid);
- port 8 (high-level commander) channel 0: 3 stop `<BB`; 7 takeoff and 8 land `<BBff?f` (group mask, height m,
  yaw rad, use current yaw, duration s);
- port 6 (localization) channel 1 (generic) type 8: external pose `<Bfffffff` (x, y, z m, quaternion qx qy qz qw),
  what cflib's `extpos.send_extpose` sends (crtp_localization_service.c hands it to the estimator).
Other well-formed CRTP packets decode to `UnsupportedPacket`. Whatever else arrives (wrong sizes, NaN values,
empty datagrams) raises InputError naming the packet field: the firmware would assert, the simulator counts it.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from hfmpc.common.errors import InputError

MAX_DATAGRAM_BYTES = 31             # header + CRTP_MAX_DATA_SIZE (30)
PORT_LOCALIZATION = 6
PORT_COMMANDER_GENERIC = 7
PORT_SETPOINT_HL = 8
CHANNEL_SETPOINT = 0
CHANNEL_META = 1
CHANNEL_LOCALIZATION_GENERIC = 1

TYPE_STOP = 0
TYPE_FULL_STATE = 6
TYPE_POSITION = 7
META_NOTIFY_SETPOINT_STOP = 0
HL_STOP = 3
HL_TAKEOFF_2 = 7
HL_LAND_2 = 8
LOC_EXT_POSE = 8

_FULL_STATE = struct.Struct("<hhhhhhhhhIhhh")
_POSITION = struct.Struct("<ffff")
_NOTIFY = struct.Struct("<I")
_HL_STOP = struct.Struct("<B")
_HL_TAKEOFF_LAND = struct.Struct("<Bff?f")
_EXT_POSE = struct.Struct("<fffffff")

_QUAT_SMALL_MAX = 1.0 / math.sqrt(2.0)   # the three smaller components of a unit quaternion are <= 1/sqrt(2)
_QUAT_MASK = (1 << 9) - 1


@dataclass(frozen=True)
class Header:
    port: int
    channel: int


@dataclass(frozen=True, eq=False)
class FullStateSetpoint:
    position_m: np.ndarray          # (3,)
    velocity_mps: np.ndarray        # (3,)
    acceleration_mps2: np.ndarray   # (3,)
    orientation_xyzw: np.ndarray    # (4,) unit quaternion, world <- body
    body_rate_radps: np.ndarray     # (3,) roll, pitch, yaw rate


@dataclass(frozen=True, eq=False)
class PositionSetpoint:
    position_m: np.ndarray          # (3,)
    yaw_rad: float


@dataclass(frozen=True)
class StopSetpoint:
    """Generic-commander stop: motors off at once."""


@dataclass(frozen=True)
class NotifySetpointStop:
    remain_valid_s: float


@dataclass(frozen=True)
class HighLevelTakeoff:
    height_m: float
    yaw_rad: float
    use_current_yaw: bool
    duration_s: float


@dataclass(frozen=True)
class HighLevelLand:
    height_m: float
    yaw_rad: float
    use_current_yaw: bool
    duration_s: float


@dataclass(frozen=True)
class HighLevelStop:
    """High-level stop: the planner stops, so do the motors (unless a low-level setpoint is in charge)."""


@dataclass(frozen=True, eq=False)
class ExternalPose:
    """A motion-capture pose for the estimator (not a setpoint: the commander's watchdog does not see it)."""
    position_m: np.ndarray          # (3,) float32 values, as sent
    orientation_xyzw: np.ndarray    # (4,) as sent (the estimator normalises)


@dataclass(frozen=True)
class UnsupportedPacket:
    """A well-formed CRTP packet the simulator does not emulate (parameters, logging, other setpoint types...)."""
    port: int
    channel: int
    kind: int                       # first payload byte (setpoint type / command), -1 when the payload is empty


Packet = (FullStateSetpoint | PositionSetpoint | StopSetpoint | NotifySetpointStop | HighLevelTakeoff
          | HighLevelLand | HighLevelStop | ExternalPose | UnsupportedPacket)


def parse_header(header: int) -> Header:
    if not isinstance(header, int) or not 0 <= header <= 0xFF:
        raise InputError("crtp.header", header, "must be one byte")
    return Header(port=(header >> 4) & 0x0F, channel=header & 0x03)


def decompress_quaternion(comp: int) -> np.ndarray:
    """quatdecompress() of the firmware: 32 bits -> unit quaternion [x, y, z, w].

    Bits 31-30 hold the index of the largest-magnitude component (sent implicitly, positive); the other three follow
    from index 3 down to 0 in 10-bit groups (sign bit + 9-bit magnitude scaled to 1/sqrt(2)), lowest group last.
    """
    if not isinstance(comp, int) or not 0 <= comp <= 0xFFFFFFFF:
        raise InputError("quaternion", comp, "compressed quaternion must be a 32-bit unsigned integer")
    q = np.zeros(4)
    largest = comp >> 30
    bits = comp
    sum_squares = 0.0
    for i in range(3, -1, -1):
        if i == largest:
            continue
        magnitude = bits & _QUAT_MASK
        negative = (bits >> 9) & 1
        bits >>= 10
        q[i] = _QUAT_SMALL_MAX * magnitude / _QUAT_MASK * (-1.0 if negative else 1.0)
        sum_squares += q[i] * q[i]
    if sum_squares > 1.0:
        raise InputError("quaternion", comp, f"small components square to {sum_squares:.4f} > 1: not a unit quaternion")
    q[largest] = math.sqrt(1.0 - sum_squares)
    return q


def decode_datagram(datagram: bytes) -> Packet:
    """The packet in one UDP datagram (header byte + payload)."""
    if not isinstance(datagram, (bytes, bytearray, memoryview)):
        raise InputError("crtp.datagram", type(datagram).__name__, "expected bytes")
    data = bytes(datagram)
    if not 1 <= len(data) <= MAX_DATAGRAM_BYTES:
        raise InputError("crtp.datagram", data[:40], f"{len(data)} bytes; a CRTP datagram holds 1 to "
                                                     f"{MAX_DATAGRAM_BYTES}")
    header = parse_header(data[0])
    payload = data[1:]
    kind = payload[0] if payload else -1
    if header.port == PORT_COMMANDER_GENERIC and header.channel == CHANNEL_SETPOINT:
        if kind == TYPE_FULL_STATE:
            return _full_state(_unpack("full_state", _FULL_STATE, payload[1:]))
        if kind == TYPE_POSITION:
            return _position(_unpack("position", _POSITION, payload[1:]))
        if kind == TYPE_STOP:
            _expect_size("stop", payload[1:], 0)
            return StopSetpoint()
    elif header.port == PORT_COMMANDER_GENERIC and header.channel == CHANNEL_META:
        if kind == META_NOTIFY_SETPOINT_STOP:
            (remain_ms,) = _unpack("notify_setpoint_stop", _NOTIFY, payload[1:])
            return NotifySetpointStop(remain_valid_s=remain_ms / 1000.0)
    elif header.port == PORT_SETPOINT_HL and header.channel == 0:
        if kind == HL_STOP:
            _unpack("hl_stop", _HL_STOP, payload[1:])
            return HighLevelStop()
        if kind in (HL_TAKEOFF_2, HL_LAND_2):
            name = "hl_takeoff" if kind == HL_TAKEOFF_2 else "hl_land"
            _group_mask, height, yaw, use_current_yaw, duration = _unpack(name, _HL_TAKEOFF_LAND, payload[1:])
            _finite(f"{name}.height_m", height)
            _finite(f"{name}.yaw_rad", yaw)
            if not (math.isfinite(duration) and duration > 0.0):
                raise InputError(f"{name}.duration_s", duration, "must be finite and > 0")
            cls = HighLevelTakeoff if kind == HL_TAKEOFF_2 else HighLevelLand
            return cls(height_m=height, yaw_rad=yaw, use_current_yaw=bool(use_current_yaw), duration_s=duration)
    elif header.port == PORT_LOCALIZATION and header.channel == CHANNEL_LOCALIZATION_GENERIC:
        if kind == LOC_EXT_POSE:
            return _external_pose(_unpack("ext_pose", _EXT_POSE, payload[1:]))
    return UnsupportedPacket(header.port, header.channel, kind)


def _expect_size(name: str, body: bytes, size: int) -> None:
    if len(body) != size:
        raise InputError(f"{name}.payload", body[:40], f"{len(body)} bytes after the type byte, expected {size}")


def _unpack(name: str, layout: struct.Struct, body: bytes) -> tuple:
    _expect_size(name, body, layout.size)
    return layout.unpack(body)


def _finite(where: str, value: float) -> float:
    if not math.isfinite(value):
        raise InputError(where, value, "must be finite")
    return value


def _full_state(values: tuple) -> FullStateSetpoint:
    x, y, z, vx, vy, vz, ax, ay, az, quat, rate_roll, rate_pitch, rate_yaw = values
    return FullStateSetpoint(
        position_m=np.array([x, y, z]) / 1000.0,
        velocity_mps=np.array([vx, vy, vz]) / 1000.0,
        acceleration_mps2=np.array([ax, ay, az]) / 1000.0,
        orientation_xyzw=decompress_quaternion(quat),
        body_rate_radps=np.array([rate_roll, rate_pitch, rate_yaw]) / 1000.0)   # the firmware reads mrad/s


def _external_pose(values: tuple) -> ExternalPose:
    names = ("x", "y", "z", "qx", "qy", "qz", "qw")
    finite = [_finite(f"ext_pose.{name}", v) for name, v in zip(names, values)]
    if not any(finite[3:]):
        raise InputError("ext_pose.quaternion", finite[3:], "must not be zero")
    return ExternalPose(position_m=np.array(finite[:3]), orientation_xyzw=np.array(finite[3:]))


def _position(values: tuple) -> PositionSetpoint:
    x, y, z, yaw_deg = (_finite(f"position.{name}", v) for name, v in zip(("x", "y", "z", "yaw_deg"), values))
    return PositionSetpoint(position_m=np.array([x, y, z]), yaw_rad=math.radians(yaw_deg))
