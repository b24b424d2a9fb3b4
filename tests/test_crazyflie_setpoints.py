"""Reference samples → Setpoint messages → cflib's Commander → CRTP bytes → the firmware-layout decoder of
mocap_sim: values arrive rounded to the nearest 1/1000 (not truncated), body rates as rad/s (the firmware reads
mrad/s), the attitude of a + g·e3; out-of-range values are refused with the field named."""
from __future__ import annotations

import math

import numpy as np
import pytest
from cflib.crazyflie.commander import Commander
from hypothesis import given, settings
from hypothesis import strategies as st

from hfmpc.common.errors import InputError
from hfmpc.common.messages import Setpoint
from hfmpc.services.crazyflie.buffer import ReferenceSample
from hfmpc.common.flatness import attitude_and_rates, quaternion_from_matrix
from hfmpc.services.crazyflie.setpoints import full_state_arguments, make_setpoint, orientation_xyzw
from hfmpc.services.mocap_sim.crtp import FullStateSetpoint, decode_datagram

T_NS = 1_700_000_000_123_456_789


class PacketTap:
    def __init__(self):
        self.datagrams: list[bytes] = []

    def send_packet(self, pk) -> None:
        self.datagrams.append(bytes([pk.header]) + bytes(pk.data))


def sample(p=(1.0, 2.0, 0.5), v=(0.4, -0.2, 0.1), a=(0.5, 0.3, -0.2), j=(1.0, -2.0, 0.5), mode="track", plan_id=4):
    return ReferenceSample(0.0, np.array(p, float), np.array(v, float), np.array(a, float), np.array(j, float), mode,
                           plan_id)


def sent_through_cflib(setpoint: Setpoint) -> FullStateSetpoint:
    tap = PacketTap()
    Commander(tap).send_full_state_setpoint(**full_state_arguments(setpoint))
    packet = decode_datagram(tap.datagrams[-1])
    assert isinstance(packet, FullStateSetpoint)
    return packet


def test_setpoint_carries_the_sample_and_its_flatness_rates():
    s = sample()
    setpoint = make_setpoint(s, T_NS, 17, 0.3)
    assert (setpoint.t_ns, setpoint.stamp_ns, setpoint.seq, setpoint.plan_id, setpoint.mode) == (T_NS, T_NS, 17, 4,
                                                                                             "track")
    assert np.array_equal(setpoint.position_m, s.position_m) and np.array_equal(setpoint.velocity_mps, s.velocity_mps)
    assert np.array_equal(setpoint.acceleration_mps2, s.acceleration_mps2) and setpoint.yaw_rad == 0.3
    rotation, rates = attitude_and_rates(s.acceleration_mps2, s.jerk_mps3, 0.3)
    assert np.array_equal(setpoint.body_rate_radps, rates)
    assert np.allclose(orientation_xyzw(setpoint), quaternion_from_matrix(rotation))


def test_hold_setpoint_is_level_and_still():
    setpoint = make_setpoint(sample(v=(0, 0, 0), a=(0, 0, 0), j=(0, 0, 0), mode="hold", plan_id=-1), T_NS, 0, 0.0)
    packet = sent_through_cflib(setpoint)
    assert np.array_equal(packet.velocity_mps, np.zeros(3)) and np.array_equal(packet.body_rate_radps, np.zeros(3))
    assert np.array_equal(packet.orientation_xyzw, [0.0, 0.0, 0.0, 1.0])


@settings(max_examples=200, deadline=None)
@given(p=st.lists(st.floats(-32.7, 32.7), min_size=3, max_size=3),
       v=st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3),
       a=st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3),
       j=st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3),
       yaw=st.floats(-3.1, 3.1))
def test_values_arrive_rounded_to_the_nearest_unit(p, v, a, j, yaw):
    setpoint = make_setpoint(sample(p, v, a, j), T_NS, 0, yaw)
    packet = sent_through_cflib(setpoint)
    half = 0.0005 + 1e-12
    assert np.abs(packet.position_m - setpoint.position_m).max() <= half
    assert np.abs(packet.velocity_mps - setpoint.velocity_mps).max() <= half
    assert np.abs(packet.acceleration_mps2 - setpoint.acceleration_mps2).max() <= half
    # rad/s in, the firmware's mrad/s in the packet, rad/s out: not degrees anywhere
    assert np.abs(packet.body_rate_radps - setpoint.body_rate_radps).max() <= half
    angle = 2 * math.acos(min(1.0, abs(float(np.dot(packet.orientation_xyzw, orientation_xyzw(setpoint))))))
    assert angle < 0.005


def test_rounding_not_truncation_on_both_signs():
    setpoint = make_setpoint(sample(p=(1.2346, -1.2346, 0.0004), v=(-0.0006, 0.0, 0.0)), T_NS, 0, 0.0)
    packet = sent_through_cflib(setpoint)
    assert np.array_equal(packet.position_m, [1.235, -1.235, 0.0])      # truncation would give 1.234, -1.234
    assert packet.velocity_mps[0] == -0.001


@pytest.mark.parametrize("field, kwargs", [
    ("Setpoint.position_m[0]", dict(p=(32.768, 0.0, 1.0))),
    ("Setpoint.position_m[2]", dict(p=(0.0, 0.0, -33.0))),
    ("Setpoint.velocity_mps[1]", dict(v=(0.0, 40.0, 0.0))),
])
def test_values_beyond_the_int16_range_are_refused_naming_the_field(field, kwargs):
    setpoint = make_setpoint(sample(**kwargs), T_NS, 0, 0.0)
    with pytest.raises(InputError) as info:
        full_state_arguments(setpoint)
    assert info.value.field == field and "32.767" in str(info.value)


def test_the_range_edge_is_still_sent():
    packet = sent_through_cflib(make_setpoint(sample(p=(32.767, -32.767, 1.0)), T_NS, 0, 0.0))
    assert np.array_equal(packet.position_m[:2], [32.767, -32.767])


def test_a_body_rate_beyond_the_range_is_refused():
    """Huge jerk at low thrust: |ω| ~ |j| / |a + g| beyond 32.767 rad/s."""
    setpoint = make_setpoint(sample(a=(0.0, 0.0, -8.5), j=(50.0, 0.0, 0.0)), T_NS, 0, 0.0)
    with pytest.raises(InputError) as info:
        full_state_arguments(setpoint)
    assert info.value.field.startswith("Setpoint.body_rate_radps")


def test_only_setpoint_messages_are_packed():
    with pytest.raises(InputError):
        full_state_arguments(sample())
