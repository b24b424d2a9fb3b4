"""The simulated Crazyflie: firmware (setpoint handling, watchdog) + quadrotor model, advanced in fixed physics
steps on an injected clock, with a short state history so that motion capture can look into the recent past
(latency). Received datagrams are applied at their arrival time, between physics steps.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.flatness import body_frame, quaternion_from_matrix
from hfmpc.services.mocap_sim.crtp import Packet, decode_datagram
from hfmpc.services.mocap_sim.firmware import Firmware, FirmwareTimings
from hfmpc.services.mocap_sim.vehicle import ControllerGains, Quadrotor, VehicleParams

MIN_PHYSICS_RATE_HZ = 500.0


@dataclass(frozen=True)
class SimConfig:
    physics_rate_hz: float = 1000.0
    vehicle: VehicleParams = VehicleParams()
    gains: ControllerGains = ControllerGains()
    timings: FirmwareTimings = FirmwareTimings()
    history_s: float = 0.5              # how far back `truth_at` can look (bounds the mocap latency)

    def __post_init__(self) -> None:
        rate = self.physics_rate_hz
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) \
                or rate < MIN_PHYSICS_RATE_HZ:
            raise InputError("physics_rate_hz", rate, f"must be a finite number >= {MIN_PHYSICS_RATE_HZ}")
        if not (isinstance(self.history_s, (int, float)) and math.isfinite(self.history_s)
                and self.history_s > 0.0):
            raise InputError("history_s", self.history_s, "must be a finite number > 0")
        for name, cls in (("vehicle", VehicleParams), ("gains", ControllerGains), ("timings", FirmwareTimings)):
            if not isinstance(getattr(self, name), cls):
                raise InputError(name, getattr(self, name), f"must be a {cls.__name__}")

    @property
    def step_s(self) -> float:
        return 1.0 / self.physics_rate_hz


@dataclass(frozen=True, eq=False)
class TruthSample:
    t_s: float
    position_m: np.ndarray
    velocity_mps: np.ndarray
    orientation_xyzw: np.ndarray


class Simulator:
    def __init__(self, initial_position_m: np.ndarray, t_start_s: float, *, hovering: bool = False,
                 config: SimConfig = SimConfig()):
        if not isinstance(config, SimConfig):
            raise InputError("config", config, "must be a SimConfig")
        if not (isinstance(t_start_s, (int, float)) and math.isfinite(t_start_s)):
            raise InputError("t_start_s", t_start_s, "must be a finite number")
        self.config = config
        self.vehicle = Quadrotor(initial_position_m, config.vehicle, config.gains, hovering=hovering)
        self.firmware = Firmware(config.timings)
        if hovering:
            if not self.vehicle.airborne:
                raise InputError("initial_position_m", initial_position_m, "cannot hover on the floor")
            self.firmware.hover_at(self.vehicle.state.position_m, self.vehicle.state.yaw_rad, t_start_s)
        self.t_s = float(t_start_s)
        self._history: deque = deque(maxlen=int(math.ceil(config.history_s * config.physics_rate_hz)) + 2)
        self._record()

    def receive(self, datagram: bytes, t_s: float) -> Packet:
        """Decode a datagram that arrived at t_s (>= the simulation time) and hand it to the firmware.
        InputError for a malformed datagram (the state is then advanced but otherwise untouched)."""
        self.advance_to(t_s)
        packet = decode_datagram(datagram)
        s = self.vehicle.state
        self.firmware.receive(packet, t_s, s.position_m, s.yaw_rad)
        return packet

    def advance_to(self, t_s: float) -> None:
        """Run whole physics steps up to t_s (what remains of a step is run later)."""
        step = self.config.step_s
        while self.t_s + step <= t_s + 1e-12:
            target = self.firmware.target(self.t_s, self.vehicle.airborne)
            self.vehicle.step(target, step)
            self.t_s += step
            self._record()

    def supervisor_state(self) -> str:
        return self.firmware.state(self.t_s)

    @property
    def truth_window_start_s(self) -> float:
        """The earliest time `truth_at` can answer for."""
        return self._history[0][0]

    def truth_at(self, t_s: float) -> TruthSample:
        """The vehicle's state at t_s within the recorded history (linear in time between physics steps)."""
        times = self._history
        if not times[0][0] - 1e-9 <= t_s <= times[-1][0] + 1e-9:
            raise InputError("t_s", t_s, f"outside the recorded history [{times[0][0]}, {times[-1][0]}] s")
        k = len(times) - 1
        while k > 0 and times[k - 1][0] >= t_s:
            k -= 1
        t1, p1, v1, axis1, yaw1 = times[k]
        if k == 0 or t1 == t_s:
            p, v, axis, yaw = p1, v1, axis1, yaw1
        else:
            t0, p0, v0, axis0, yaw0 = times[k - 1]
            w = (t_s - t0) / (t1 - t0)
            p, v = p0 + w * (p1 - p0), v0 + w * (v1 - v0)
            axis = axis0 + w * (axis1 - axis0)
            yaw = yaw0 + w * math.remainder(yaw1 - yaw0, 2.0 * math.pi)
        return TruthSample(float(t_s), p.copy(), v.copy(), quaternion_from_matrix(body_frame(axis, yaw)))

    def _record(self) -> None:
        s = self.vehicle.state
        self._history.append((self.t_s, s.position_m.copy(), s.velocity_mps.copy(), s.thrust_axis.copy(),
                              s.yaw_rad))
