"""mocap_sim's tick without Zenoh: datagrams (made by cflib) into the simulated vehicle, the latency of the published
frame, counters for every packet kind and for malformed ones, the health reported through the watchdog stages;
and the UDP receiver fed by cflib's own UDP link driver."""
from __future__ import annotations

import logging
import socket
import time

import numpy as np
import pytest
from cflib.crazyflie.commander import Commander
from cflib.crazyflie.high_level_commander import HighLevelCommander
from cflib.crtp.udpdriver import UdpDriver

from hfmpc.common import runtime as rt
from hfmpc.common.errors import InputError
from hfmpc.services.mocap_sim.crtp import FullStateSetpoint, HighLevelTakeoff, decode_datagram
from hfmpc.services.mocap_sim.mocap import MocapConfig, MotionCapture
from hfmpc.services.mocap_sim.service import VehicleSim
from hfmpc.services.mocap_sim.simulator import Simulator
from hfmpc.services.mocap_sim.udp import DatagramReceiver, parse_host_port

WALL0_NS = 1_700_000_000_000_000_000
HOVER = np.array([1.0, 1.0, 1.0])


class Clocked:
    """Datagrams cflib writes, each stamped with the test's clock at the moment of sending."""

    def __init__(self):
        self.now_s = 0.0
        self.pending: list[tuple[float, bytes]] = []

    def send_packet(self, pk) -> None:
        self.pending.append((self.now_s, bytes([pk.header]) + bytes(pk.data)))

    def take(self) -> list[tuple[float, bytes]]:
        out, self.pending = self.pending, []
        return out


def make(latency_s: float = 0.0, hovering: bool = True) -> tuple[VehicleSim, rt.Counters]:
    counters = rt.Counters(logging.getLogger("hfmpc.test-mocap-sim"))
    sim = Simulator(HOVER, 0.0, hovering=hovering)
    config = MocapConfig(position_noise_m=0.0, orientation_noise_rad=0.0, velocity_noise_mps=0.0,
                         latency_s=latency_s)
    return VehicleSim(sim, MotionCapture(config), counters, 0.0), counters


def test_frames_show_the_vehicle_latency_seconds_ago():
    vsim, _ = make(latency_s=0.02)
    link = Clocked()
    commander = Commander(link)
    for k in range(100):                     # 1 s of setpoints pulling the vehicle toward +x
        link.now_s = k * 0.01
        commander.send_full_state_setpoint(HOVER + [0.5, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0, 1], 0, 0, 0)
        pose = vsim.tick(link.now_s + 0.005, WALL0_NS + k * 10_000_000, link.take())
    truth = vsim.simulator.truth_at(0.995 - 0.02)
    assert np.array_equal(pose.position_m, truth.position_m)
    assert pose.stamp_ns - pose.capture_ns == 20_000_000
    assert vsim.simulator.vehicle.state.position_m[0] > pose.position_m[0] > HOVER[0] + 0.1


def test_without_latency_the_frame_is_the_last_physics_step():
    vsim, _ = make(latency_s=0.0)
    pose = vsim.tick(0.1234, WALL0_NS, [])
    sim_t = vsim.simulator.t_s
    assert 0.1224 < sim_t <= 0.1234
    assert pose.stamp_ns - pose.capture_ns == round((0.1234 - sim_t) * 1e9)
    assert np.array_equal(pose.position_m, vsim.simulator.truth_at(sim_t).position_m)


def test_every_packet_kind_is_counted_and_malformed_ones_are_dropped():
    vsim, counters = make()
    link = Clocked()
    commander, hl = Commander(link), HighLevelCommander(link)
    commander.send_position_setpoint(1.0, 1.0, 1.2, 0.0)
    commander.send_full_state_setpoint(HOVER, [0, 0, 0], [0, 0, 0], [0, 0, 0, 1], 0, 0, 0)
    commander.send_notify_setpoint_stop(100)
    hl.takeoff(1.0, 1.0)
    hl.land(0.0, 1.0)
    hl.stop()
    commander.send_stop_setpoint()
    commander.send_setpoint(0, 0, 0, 0)
    datagrams = link.take() + [(0.0, b""), (0.0, b"\x7c\x06\x00")]
    vsim.tick(0.1, WALL0_NS, datagrams)
    snapshot = counters.snapshot()
    for name in ("packets_position", "packets_full_state", "packets_notify_stop", "packets_hl_takeoff",
                 "packets_hl_land", "packets_hl_stop", "packets_stop", "packets_unsupported"):
        assert snapshot[name] == 1, name
    assert snapshot["malformed"] == 2 and snapshot["poses"] == 1


def test_health_follows_the_watchdog_after_the_streamer_goes_silent():
    vsim, counters = make()
    link = Clocked()
    commander = Commander(link)
    seen = []
    for k in range(500):                     # 0.3 s of setpoints, then silence
        link.now_s = k * 0.01
        if k < 30:
            commander.send_full_state_setpoint(HOVER, [0, 0, 0], [0, 0, 0], [0, 0, 0, 1], 0, 0, 0)
        vsim.tick(link.now_s + 0.001, WALL0_NS, link.take())
        health = vsim.health()
        if not seen or seen[-1][1:] != health:
            seen.append((link.now_s, *health))
    assert [state for _, state, _ in seen] == ["ok", "degraded", "degraded", "fault"]
    last_setpoint_s = 0.29
    (level_s, _, level), (off_s, _, off), (locked_s, _, locked) = seen[1:]
    assert level_s == pytest.approx(last_setpoint_s + 0.5, abs=0.015) and "level-out" in level
    assert off_s == pytest.approx(last_setpoint_s + 2.0, abs=0.015) and "motors off" in off
    assert locked_s == pytest.approx(off_s + 0.45, abs=0.05) and "locked" in locked   # a 1 m fall takes ~0.45 s
    snapshot = counters.snapshot()
    assert snapshot["entered_level_out"] == snapshot["entered_motors_off"] == snapshot["entered_locked"] == 1
    link.now_s += 0.01
    commander.send_full_state_setpoint(HOVER, [0, 0, 0], [0, 0, 0], [0, 0, 0, 1], 0, 0, 0)
    vsim.tick(link.now_s + 0.001, WALL0_NS, link.take())
    assert counters.get("packets_ignored_after_cut") == 1 and vsim.health()[0] == "fault"
    assert vsim.simulator.vehicle.state.position_m[2] == 0.0 and vsim.simulator.vehicle.last_impact_mps > 3.0


# ---------------------------------------------------------------------------------------------------- UDP

def test_host_port_parsing():
    assert parse_host_port("--udp", "127.0.0.1:19850") == ("127.0.0.1", 19850)
    for bad in ("127.0.0.1", ":19850", "host:0", "host:99999", "host:x"):
        with pytest.raises(InputError) as info:
            parse_host_port("--udp", bad)
        assert info.value.field == "--udp"


def test_cflib_udp_driver_reaches_the_receiver():
    receiver = DatagramReceiver("127.0.0.1", 0)
    host, port = receiver.address
    driver = UdpDriver()
    errors = []
    driver.connect(f"udp://{host}:{port}", None, errors.append)
    try:
        Commander(driver).send_full_state_setpoint([0.5, -0.25, 1.0], [0.1, 0, 0], [0, 0, 0.5], [0, 0, 0, 1],
                                                   0, 0.2, 0)
        HighLevelCommander(driver).takeoff(0.7, 1.25)
        deadline = time.monotonic() + 2.0
        got: list = []
        while len(got) < 2 and time.monotonic() < deadline:
            got += receiver.drain()
            time.sleep(0.005)
    finally:
        driver.close()
        receiver.close()
    assert len(got) == 2 and not errors
    full, takeoff = (decode_datagram(data) for _t, data in got)
    assert isinstance(full, FullStateSetpoint) and np.array_equal(full.position_m, [0.5, -0.25, 1.0])
    assert isinstance(takeoff, HighLevelTakeoff) and takeoff.duration_s == 1.25
    assert got[0][0] <= got[1][0] <= time.monotonic()


def test_a_taken_port_is_a_clear_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        with pytest.raises(InputError) as info:
            DatagramReceiver("127.0.0.1", taken.getsockname()[1])
    assert info.value.field == "--udp" and "cannot bind" in str(info.value)
