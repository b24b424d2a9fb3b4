"""CRTP packets made by cflib's own Commander / HighLevelCommander, decoded by mocap_sim's firmware-layout decoder;
quaternion compression (cflib) ↔ decompression (firmware algorithm); malformed datagrams."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from cflib.crazyflie.commander import Commander
from cflib.crazyflie.high_level_commander import HighLevelCommander
from cflib.crtp.crtpstack import CRTPPacket
from cflib.utils.encoding import compress_quaternion
from cflib.utils.encoding import decompress_quaternion as cflib_decompress
from hypothesis import given, settings
from hypothesis import strategies as st

from hfmpc.common.errors import InputError
from hfmpc.services.mocap_sim import crtp


class PacketTap:
    """A CRTP link that keeps the datagrams cflib's UDP driver would send (header byte + payload)."""

    def __init__(self):
        self.datagrams: list[bytes] = []

    def send_packet(self, pk: CRTPPacket) -> None:
        self.datagrams.append(bytes([pk.header]) + bytes(pk.data))

    def last(self) -> bytes:
        return self.datagrams[-1]


def unit_quaternions():
    return st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
        lambda q: np.linalg.norm(q) > 0.1).map(lambda q: np.array(q) / np.linalg.norm(q))


# Each of the three sent components is off by at most half a 9-bit step of 1/sqrt(2); the implicit largest one by at
# most their sum: |q - q'| <= sqrt(3 + 9) * step, and the rotation angle is about twice that.
QUANTISATION_ANGLE_RAD = 2.0 * math.sqrt(12.0) * (1.0 / math.sqrt(2.0)) / 511 / 2


def rotation_angle(q_a: np.ndarray, q_b: np.ndarray) -> float:
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(q_a, q_b)))))


# ---------------------------------------------------------------------------------------------------- full state

@settings(max_examples=200, deadline=None)
@given(pos=st.lists(st.floats(-32.0, 32.0), min_size=3, max_size=3),
       vel=st.lists(st.floats(-30.0, 30.0), min_size=3, max_size=3),
       acc=st.lists(st.floats(-30.0, 30.0), min_size=3, max_size=3),
       quat=unit_quaternions(),
       rates=st.lists(st.floats(-30.0, 30.0), min_size=3, max_size=3))
def test_full_state_round_trip_through_cflib_commander(pos, vel, acc, quat, rates):
    tap = PacketTap()
    Commander(tap).send_full_state_setpoint(pos, vel, acc, quat, *rates)
    packet = crtp.decode_datagram(tap.last())
    assert isinstance(packet, crtp.FullStateSetpoint)
    # cflib packs int(value * 1000) (truncation); the firmware divides by 1000
    for got, sent in ((packet.position_m, pos), (packet.velocity_mps, vel), (packet.acceleration_mps2, acc),
                      (packet.body_rate_radps, rates)):
        expected = np.array([int(v * 1000) for v in sent]) / 1000.0
        assert np.array_equal(got, expected)
    assert abs(np.linalg.norm(packet.orientation_xyzw) - 1.0) < 1e-12
    assert rotation_angle(packet.orientation_xyzw, quat) <= QUANTISATION_ANGLE_RAD


def test_full_state_layout_is_the_firmware_struct():
    tap = PacketTap()
    Commander(tap).send_full_state_setpoint([1.0, -2.0, 0.5], [0.1, 0.2, -0.3], [0.0, 0.0, 9.0],
                                            [0.0, 0.0, 0.0, 1.0], 0.25, -0.5, 1.0)
    datagram = tap.last()
    assert datagram[0] >> 4 == 7 and datagram[0] & 0x03 == 0 and len(datagram) == 1 + 29
    fields = struct.unpack("<BhhhhhhhhhIhhh", datagram[1:])
    assert fields == (6, 1000, -2000, 500, 100, 200, -300, 0, 0, 9000, 3 << 30, 250, -500, 1000)
    packet = crtp.decode_datagram(datagram)
    assert np.array_equal(packet.body_rate_radps, [0.25, -0.5, 1.0])      # mrad/s in the packet: rad/s in


# ---------------------------------------------------------------------------------------------------- quaternions

@settings(max_examples=300, deadline=None)
@given(quat=unit_quaternions())
def test_decompression_matches_cflib_and_inverts_compression(quat):
    comp = compress_quaternion(quat)
    mine = crtp.decompress_quaternion(comp)
    assert np.allclose(mine, cflib_decompress(comp), atol=1e-12)
    assert rotation_angle(mine, quat) <= QUANTISATION_ANGLE_RAD
    # the largest component is sent implicitly and comes back positive: q itself, or -q when that was negative
    largest = comp >> 30
    aligned = quat if quat[largest] >= 0.0 else -quat
    assert mine[largest] >= 0.0
    assert np.linalg.norm(mine - aligned) <= QUANTISATION_ANGLE_RAD / 2 + 1e-12


@pytest.mark.parametrize("quat, expected", [
    ([0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]),
    ([0.0, 0.0, 0.0, -1.0], [0.0, 0.0, 0.0, 1.0]),                  # -q is the same rotation
    ([0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)], [0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)]),   # yaw 90°
    ([1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]),                   # roll 180°
])
def test_decompression_analytic_cases(quat, expected):
    assert np.allclose(crtp.decompress_quaternion(compress_quaternion(quat)), expected, atol=1e-12)


def test_decompression_rejects_non_unit_bits():
    all_max = (3 << 30) | (0x1FF << 20) | (0x1FF << 10) | 0x1FF      # three components of 1/sqrt(2)
    with pytest.raises(InputError, match="not a unit quaternion"):
        crtp.decompress_quaternion(all_max)
    with pytest.raises(InputError):
        crtp.decompress_quaternion(1 << 32)


# ---------------------------------------------------------------------------------------------------- other packets

def test_position_stop_and_notify_packets():
    tap = PacketTap()
    commander = Commander(tap)
    commander.send_position_setpoint(1.25, -0.5, 0.75, 90.0)
    position = crtp.decode_datagram(tap.last())
    assert isinstance(position, crtp.PositionSetpoint)
    assert np.array_equal(position.position_m, [1.25, -0.5, 0.75]) and position.yaw_rad == pytest.approx(math.pi / 2)
    commander.send_stop_setpoint()
    assert isinstance(crtp.decode_datagram(tap.last()), crtp.StopSetpoint)
    commander.send_notify_setpoint_stop(250)
    assert crtp.decode_datagram(tap.last()) == crtp.NotifySetpointStop(remain_valid_s=0.25)
    commander.send_notify_setpoint_stop()
    assert crtp.decode_datagram(tap.last()) == crtp.NotifySetpointStop(remain_valid_s=0.0)


def test_high_level_packets():
    tap = PacketTap()
    hl = HighLevelCommander(tap)
    hl.takeoff(0.8, 1.5)
    assert crtp.decode_datagram(tap.last()) == crtp.HighLevelTakeoff(
        height_m=pytest.approx(0.8), yaw_rad=0.0, use_current_yaw=False, duration_s=1.5)
    hl.takeoff(1.0, 2.0, yaw=None)
    assert crtp.decode_datagram(tap.last()).use_current_yaw is True
    hl.land(0.0, 2.5, yaw=0.5)
    land = crtp.decode_datagram(tap.last())
    assert isinstance(land, crtp.HighLevelLand)
    assert (land.height_m, land.yaw_rad, land.duration_s) == (0.0, pytest.approx(0.5), 2.5)
    hl.stop()
    assert isinstance(crtp.decode_datagram(tap.last()), crtp.HighLevelStop)


def test_well_formed_packets_the_simulator_does_not_emulate():
    tap = PacketTap()
    Commander(tap).send_setpoint(1.0, 2.0, 3.0, 30000)              # legacy roll/pitch/yaw-rate/thrust, port 3
    assert crtp.decode_datagram(tap.last()) == crtp.UnsupportedPacket(port=3, channel=0, kind=0)
    HighLevelCommander(tap).set_group_mask(1)
    assert crtp.decode_datagram(tap.last()) == crtp.UnsupportedPacket(port=8, channel=0, kind=0)
    assert crtp.decode_datagram(b"\xff") == crtp.UnsupportedPacket(port=15, channel=3, kind=-1)   # udp scan probe


def test_header_parsing_agrees_with_cflib():
    for header in range(256):
        ours, theirs = crtp.parse_header(header), CRTPPacket(header)
        assert (ours.port, ours.channel) == (theirs.port, theirs.channel)


# ---------------------------------------------------------------------------------------------------- malformed

def full_state_datagram() -> bytes:
    tap = PacketTap()
    Commander(tap).send_full_state_setpoint([0, 0, 1], [0, 0, 0], [0, 0, 0], [0, 0, 0, 1], 0, 0, 0)
    return tap.last()


@pytest.mark.parametrize("datagram, field", [
    (b"", "crtp.datagram"),
    (bytes(32), "crtp.datagram"),
    (full_state_datagram()[:-1], "full_state.payload"),
    (full_state_datagram() + b"\x00", "full_state.payload"),
    (bytes([0x7C, 7]) + struct.pack("<ffff", 0.0, float("nan"), 1.0, 0.0), "position.y"),
    (bytes([0x7C, 0, 1]), "stop.payload"),
    (bytes([0x7D, 0]) + b"\x01\x00", "notify_setpoint_stop.payload"),
    (bytes([0x8C, 7]) + struct.pack("<Bff?f", 0, 1.0, 0.0, False, 0.0), "hl_takeoff.duration_s"),
    (bytes([0x8C, 8]) + struct.pack("<Bff?f", 0, float("inf"), 0.0, False, 1.0), "hl_land.height_m"),
])
def test_malformed_datagrams_raise_input_error_naming_the_field(datagram, field):
    with pytest.raises(InputError) as info:
        crtp.decode_datagram(datagram)
    assert info.value.field == field


@settings(max_examples=500, deadline=None)
@given(st.binary(min_size=0, max_size=40))
def test_any_bytes_decode_or_raise_input_error(data):
    try:
        packet = crtp.decode_datagram(data)
    except InputError:
        return
    assert isinstance(packet, (crtp.FullStateSetpoint, crtp.PositionSetpoint, crtp.StopSetpoint,
                               crtp.NotifySetpointStop, crtp.HighLevelTakeoff, crtp.HighLevelLand,
                               crtp.HighLevelStop, crtp.UnsupportedPacket))
