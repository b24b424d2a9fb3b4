"""The two backends. Radio: against MagicMock(spec=...) stand-ins of cflib's classes (no radio here) — connect
sequence, estimator wait, pose forwarding, commands, close. Sim: cflib's UdpDriver + Commander to a real UDP
socket of mocap_sim's receiver, including the link errors of a peer that is not there."""
from __future__ import annotations

import logging
import socket
import time
from unittest.mock import MagicMock, call

import numpy as np
import pytest
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.commander import Commander
from cflib.crazyflie.extpos import Extpos
from cflib.crazyflie.high_level_commander import HighLevelCommander
from cflib.crazyflie.log import Log, LogConfig
from cflib.crazyflie.param import Param
from cflib.crazyflie.supervisor import Supervisor
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie
from cflib.utils.callbacks import Caller

from hfmpc.common import runtime as rt
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Pose
from hfmpc.services.crazyflie.backends import (HAND_BACK_VALID_MS, RADIO_PARAMETERS, VARIANCE_VARIABLES, LinkError,
                                         RadioBackend, SimBackend, check_uri, make_backend)
from hfmpc.services.crazyflie.buffer import ReferenceSample
from hfmpc.services.crazyflie.setpoints import full_state_arguments, make_setpoint
from hfmpc.services.crazyflie.flight_config import FlightConfig
from hfmpc.services.crazyflie.streamer import Streamer
from hfmpc.services.mocap_sim.crtp import (FullStateSetpoint, HighLevelLand, HighLevelStop, HighLevelTakeoff,
                                     NotifySetpointStop, decode_datagram)
from hfmpc.services.mocap_sim.udp import DatagramReceiver

URI = "radio://0/80/2M/E7E7E7E7E7"


def counters() -> rt.Counters:
    return rt.Counters(logging.getLogger("hfmpc.test-backends"))


def setpoint():
    s = ReferenceSample(0.0, np.array([1.0, 0.5, 0.8]), np.array([0.3, 0.0, 0.0]), np.array([0.5, 0.0, 0.0]),
                        np.array([2.0, 0.0, 0.0]), "track", 3)
    return make_setpoint(s, 1_700_000_000_000_000_000, 0, 0.0)


class FakeRadio:
    """cflib's objects as spec'd mocks, wired the way Crazyflie and SyncCrazyflie hold them."""

    def __init__(self, open_error: Exception | None = None):
        self.cf = MagicMock(spec=Crazyflie)
        for name, cls in (("commander", Commander), ("high_level_commander", HighLevelCommander),
                          ("extpos", Extpos), ("param", Param), ("log", Log), ("supervisor", Supervisor)):
            setattr(self.cf, name, MagicMock(spec=cls))
        self.cf.connection_lost = Caller()
        self.scf = MagicMock(spec=SyncCrazyflie)
        self.scf.cf = self.cf
        if open_error is not None:
            self.scf.open_link.side_effect = open_error
        self.log_config = MagicMock(spec=LogConfig)
        self.log_config.data_received_cb = Caller()
        self.sync_factory = MagicMock(return_value=self.scf)
        self.crazyflie_factory = MagicMock(return_value=self.cf)
        self.log_config_factory = MagicMock(return_value=self.log_config)
        self.init_drivers = MagicMock()
        self.sleeps: list[float] = []

    def backend(self, c=None) -> RadioBackend:
        return RadioBackend(URI, c or counters(), cache_dir="/tmp/cf-cache", sync_factory=self.sync_factory,
                            crazyflie_factory=self.crazyflie_factory, log_config_factory=self.log_config_factory,
                            init_drivers=self.init_drivers, sleep=self.sleeps.append)

    def variances(self, values: dict[str, float], n: int = 1) -> None:
        for _ in range(n):
            self.log_config.data_received_cb.call(0, values, self.log_config)


def test_radio_connect_selects_estimator_controller_resets_kalman_logs_variances_and_arms():
    radio = FakeRadio()
    radio.backend().connect()
    radio.init_drivers.assert_called_once_with()
    radio.crazyflie_factory.assert_called_once_with(rw_cache="/tmp/cf-cache")
    radio.sync_factory.assert_called_once_with(URI, cf=radio.cf)
    radio.scf.open_link.assert_called_once_with()
    expected = [call(name, value) for name, value in RADIO_PARAMETERS] + [
        call("kalman.resetEstimation", "1"), call("kalman.resetEstimation", "0")]
    assert radio.cf.param.set_value.call_args_list == expected
    assert radio.sleeps == [0.1]
    radio.log_config_factory.assert_called_once()
    assert [c.args[0] for c in radio.log_config.add_variable.call_args_list] == list(VARIANCE_VARIABLES)
    radio.cf.log.add_config.assert_called_once_with(radio.log_config)
    radio.log_config.start.assert_called_once_with()
    radio.cf.supervisor.send_arming_request.assert_called_once_with(True)


def test_radio_estimator_is_ready_once_the_variances_settle():
    radio = FakeRadio()
    backend = radio.backend()
    backend.connect()
    assert not backend.estimator_ready()
    radio.variances({"kalman.varPX": 0.5, "kalman.varPY": 0.5, "kalman.varPZ": 0.5}, n=3)
    radio.variances({"kalman.varPX": 0.0002, "kalman.varPY": 0.0002, "kalman.varPZ": 0.0002}, n=9)
    assert not backend.estimator_ready()            # the 0.5 is still in the 10-sample window
    radio.variances({"kalman.varPX": 0.0001, "kalman.varPY": 0.0002, "kalman.varPZ": 0.0003})
    assert backend.estimator_ready()


def test_radio_forwards_poses_and_sends_commands_through_cflib():
    radio = FakeRadio()
    backend = radio.backend()
    backend.connect()
    pose = Pose(stamp_ns=1, seq=0, capture_ns=1, position_m=np.array([1.0, 2.0, 0.5]),
                orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]), velocity_mps=np.zeros(3))
    backend.forward_pose(pose)
    radio.cf.extpos.send_extpose.assert_called_once_with(1.0, 2.0, 0.5, 0.0, 0.0, 0.0, 1.0)
    backend.takeoff(0.8, 2.0)
    radio.cf.high_level_commander.takeoff.assert_called_once_with(0.8, 2.0)
    sp = setpoint()
    backend.send(sp)
    kwargs = radio.cf.commander.send_full_state_setpoint.call_args.kwargs
    assert kwargs == full_state_arguments(sp)
    assert kwargs["pitchrate"] == pytest.approx(sp.body_rate_radps[1], abs=6e-4)     # rad/s, not degrees
    backend.hand_back()
    radio.cf.commander.send_notify_setpoint_stop.assert_called_once_with(HAND_BACK_VALID_MS)
    backend.land(0.0, 2.0)
    radio.cf.high_level_commander.land.assert_called_once_with(0.0, 2.0)
    backend.stop_motors()
    radio.cf.high_level_commander.stop.assert_called_once_with()
    backend.close()
    radio.log_config.stop.assert_called_once_with()
    assert radio.cf.supervisor.send_arming_request.call_args_list == [call(True), call(False)]
    radio.scf.close_link.assert_called_once_with()
    backend.close()                                 # idempotent
    radio.scf.close_link.assert_called_once_with()


def test_radio_link_failures_are_link_errors():
    radio = FakeRadio(open_error=Exception("Too many packets lost!"))
    backend = radio.backend()
    with pytest.raises(LinkError, match="Too many packets lost"):
        backend.connect()
    with pytest.raises(LinkError, match="not connected"):
        backend.takeoff(1.0, 1.0)
    radio = FakeRadio()
    radio.cf.log.add_config.side_effect = KeyError("Variable kalman.varPX not in TOC")
    with pytest.raises(LinkError, match="Kalman"):
        radio.backend().connect()


def test_radio_connection_loss_becomes_the_link_fault():
    radio = FakeRadio()
    c = counters()
    backend = radio.backend(c)
    backend.connect()
    assert backend.link_fault == ""
    radio.cf.connection_lost.call(URI, "Too many packets lost")
    assert "connection lost" in backend.link_fault and c.get("link_errors") == 1


def test_uris_are_checked_per_backend():
    assert check_uri("sim", "udp://127.0.0.1:19850") == "udp://127.0.0.1:19850"
    for backend, uri in (("sim", URI), ("radio", "udp://127.0.0.1:1"), ("usb", "usb://0")):
        with pytest.raises(InputError):
            check_uri(backend, uri)
    assert isinstance(make_backend("radio", URI, counters()), RadioBackend)
    assert isinstance(make_backend("sim", "udp://127.0.0.1:1", counters()), SimBackend)


# ---------------------------------------------------------------------------------------------------- sim

def test_sim_backend_sends_the_flight_sequence_as_crtp_datagrams():
    receiver = DatagramReceiver("127.0.0.1", 0)
    host, port = receiver.address
    backend = SimBackend(f"udp://{host}:{port}", counters())
    backend.connect()
    try:
        assert backend.estimator_ready()
        backend.takeoff(0.8, 1.5)
        backend.send(setpoint())
        backend.hand_back()
        backend.land(0.0, 2.0)
        backend.stop_motors()
        got: list = []
        deadline = time.monotonic() + 2.0
        while len(got) < 5 and time.monotonic() < deadline:
            got += [decode_datagram(data) for _t, data in receiver.drain()]
            time.sleep(0.005)
    finally:
        backend.close()
        receiver.close()
    assert [type(p) for p in got] == [HighLevelTakeoff, FullStateSetpoint, NotifySetpointStop, HighLevelLand,
                                      HighLevelStop]
    assert np.allclose(got[1].position_m, [1.0, 0.5, 0.8]) and got[2].remain_valid_s == HAND_BACK_VALID_MS / 1000
    assert backend.link_fault == ""


def test_sim_backend_reports_a_peer_that_is_not_there():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]           # closed again below: nobody listens there
    c = counters()
    backend = SimBackend(f"udp://127.0.0.1:{port}", c)
    backend.connect()
    try:
        deadline = time.monotonic() + 3.0
        while c.get("link_errors") == 0 and time.monotonic() < deadline:
            backend.send(setpoint())            # ICMP port unreachable surfaces as ECONNREFUSED on the socket
            time.sleep(0.01)
        assert c.get("link_errors") >= 1 and backend.link_fault
    finally:
        backend.close()


def test_radio_flight_sequence_through_the_streamer():
    """connect → estimator settles (poses forwarded all along) → takeoff → stream → hand back → land → stop."""
    radio = FakeRadio()
    backend = radio.backend()
    backend.connect()
    streamer = Streamer(FlightConfig(start_m=(0.0, 0.0, 1.0), takeoff_duration_s=2.0, land_duration_s=2.0),
                        backend, counters(), 1_700_000_000_000_000_000)
    def on_floor(k: int) -> Pose:
        return Pose(stamp_ns=k + 1, seq=k, capture_ns=k + 1, position_m=np.array([0.05, -0.05, 0.0]),
                    orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]), velocity_mps=np.zeros(3))
    wall_ns = 1_700_000_000_000_000_000
    manager = MagicMock()
    manager.attach_mock(radio.cf.high_level_commander, "hl")
    manager.attach_mock(radio.cf.commander, "commander")
    for k in range(5):
        streamer.on_pose(on_floor(k), k * 0.01)
        assert streamer.tick(k * 0.01, wall_ns) is None
    assert streamer.phase == "wait_estimator" and radio.cf.extpos.send_extpose.call_count == 5
    radio.variances({"kalman.varPX": 1e-4, "kalman.varPY": 1e-4, "kalman.varPZ": 1e-4}, n=10)
    streamer.tick(0.05, wall_ns)
    assert streamer.phase == "takeoff"
    streamer.on_pose(on_floor(5), 2.05)                  # (its height aside: the streamer only forwards it now)
    assert streamer.tick(2.06, wall_ns) is not None      # takeoff over: streams in the same tick
    assert streamer.phase == "streaming"
    sent = streamer.tick(2.07, wall_ns + 10_000_000)
    assert sent.mode == "hold" and np.array_equal(sent.position_m, [0.0, 0.0, 1.0])
    streamer.request_stop(2.08)
    streamer.tick(2.09, wall_ns + 20_000_000)            # at rest at the hold already: lands at once
    assert streamer.phase == "landing"
    streamer.tick(4.10, wall_ns)
    assert streamer.done
    assert [c[0] for c in manager.mock_calls] == ["hl.takeoff", "commander.send_full_state_setpoint",
                                                 "commander.send_full_state_setpoint",
                                                 "commander.send_notify_setpoint_stop", "hl.land", "hl.stop"]
    assert manager.mock_calls[0] == call.hl.takeoff(1.0, 2.0) and manager.mock_calls[4] == call.hl.land(0.0, 2.0)
