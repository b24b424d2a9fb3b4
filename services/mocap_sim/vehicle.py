"""A quadrotor tracking model: point mass with a lagging thrust axis, motor lag and drag, flown by a Mellinger-like
position controller, on a floor.

Model (mass-normalised, world frame, z up):
  ṗ = v,  v̇ = T z_B − g e3 − c_drag v,  Ṫ = (T_cmd − T)/τ_T,
  ż_B = (q x_B − p y_B) + (z_cmd − (z_cmd·z_B) z_B)/τ_att   (rate feed-forward + first-order attitude loop),
  ψ̇ = wrap(ψ_cmd − ψ)/τ_ψ.
Controller (the firmware's Mellinger position part; its force gains divided by the 27 g mass):
  a_des = a_ref + K_p e_p + K_d e_v + K_i ∫e_p + g e3 (integral clamped per axis, tilt limited),
  z_cmd = a_des/|a_des|, T_cmd = a_des·z_B clamped to [0, T_max].
The attitude and motor lags and the drag the controller does not know give a finite tracking bandwidth and a
non-zero, measurable tracking error. The floor (z = floor_z) stops a falling vehicle dead (an inelastic impact).
Semi-implicit Euler steps of a fixed length (the simulator runs them at >= 500 Hz) in a numba kernel; the
tests hold a plain numpy reference of the same equations.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.flatness import GRAVITY_MPS2
from hfmpc.services.mocap_sim.firmware import ControlTarget

_E3 = np.array([0.0, 0.0, 1.0])
_MIN_VERTICAL_MPS2 = 0.5        # a_des never asks for less than this upward (thrust cannot pull down)
_G = GRAVITY_MPS2


def _positive(obj: object, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or value <= 0.0:
            raise InputError(name, value, "must be a finite number > 0")


@dataclass(frozen=True)
class VehicleParams:
    attitude_time_constant_s: float = 0.06      # closed-loop response of the onboard attitude controller
    yaw_time_constant_s: float = 0.15
    thrust_time_constant_s: float = 0.03        # propeller spin-up
    drag_per_s: float = 0.3                     # linear drag, (m/s²)/(m/s): ~0.3 N·s/m per kg for a Crazyflie
    max_thrust_to_weight: float = 1.9
    floor_z_m: float = 0.0

    def __post_init__(self) -> None:
        _positive(self, ("attitude_time_constant_s", "yaw_time_constant_s", "thrust_time_constant_s",
                         "drag_per_s", "max_thrust_to_weight"))
        if self.max_thrust_to_weight <= 1.0:
            raise InputError("max_thrust_to_weight", self.max_thrust_to_weight, "must exceed 1 to hover")
        if not math.isfinite(self.floor_z_m):
            raise InputError("floor_z_m", self.floor_z_m, "must be finite")

    @property
    def max_thrust_mps2(self) -> float:
        return self.max_thrust_to_weight * GRAVITY_MPS2


@dataclass(frozen=True)
class ControllerGains:
    """Firmware Mellinger defaults (kp_xy 0.4, kd_xy 0.2, ki_xy 0.05, kp_z 1.25, kd_z 0.4, ki_z 0.05 N/…) / 0.027 kg."""
    kp_xy: float = 14.8
    kd_xy: float = 7.4
    ki_xy: float = 1.85
    kp_z: float = 46.3
    kd_z: float = 14.8
    ki_z: float = 1.85
    i_range_xy_ms: float = 2.0                  # clamp of the integrated position error, m·s
    i_range_z_ms: float = 0.4
    max_tilt_rad: float = 0.6
    rate_feedforward: bool = True

    def __post_init__(self) -> None:
        _positive(self, ("kp_xy", "kd_xy", "ki_xy", "kp_z", "kd_z", "ki_z", "i_range_xy_ms", "i_range_z_ms",
                         "max_tilt_rad"))
        if self.max_tilt_rad >= math.pi / 2:
            raise InputError("max_tilt_rad", self.max_tilt_rad, "must be below pi/2")

    @property
    def kp(self) -> np.ndarray:
        return np.array([self.kp_xy, self.kp_xy, self.kp_z])

    @property
    def kd(self) -> np.ndarray:
        return np.array([self.kd_xy, self.kd_xy, self.kd_z])

    @property
    def ki(self) -> np.ndarray:
        return np.array([self.ki_xy, self.ki_xy, self.ki_z])

    @property
    def i_range(self) -> np.ndarray:
        return np.array([self.i_range_xy_ms, self.i_range_xy_ms, self.i_range_z_ms])


@dataclass
class VehicleState:
    position_m: np.ndarray
    velocity_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    thrust_axis: np.ndarray = field(default_factory=lambda: _E3.copy())
    yaw_rad: float = 0.0
    thrust_mps2: float = 0.0
    on_floor: bool = False


class Quadrotor:
    """One simulated vehicle: state, controller memory (the integral) and the last impact speed on the floor."""

    def __init__(self, position_m: np.ndarray, params: VehicleParams = VehicleParams(),
                 gains: ControllerGains = ControllerGains(), hovering: bool = False):
        p = np.asarray(position_m, dtype=np.float64)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise InputError("position_m", position_m, "must be 3 finite numbers")
        if p[2] < params.floor_z_m:
            raise InputError("position_m", position_m, f"below the floor z = {params.floor_z_m} m")
        self.params = params
        self.gains = gains
        self._packed_params = np.array([
            params.attitude_time_constant_s, params.yaw_time_constant_s, params.thrust_time_constant_s,
            params.drag_per_s, params.max_thrust_mps2, params.floor_z_m, *gains.kp, *gains.kd, *gains.ki,
            *gains.i_range, gains.max_tilt_rad, float(gains.rate_feedforward)])
        self._state = np.zeros(_STATE_SIZE)
        self._state[_P:_P + 3] = p
        self._state[_AXIS + 2] = 1.0
        self._state[_THRUST] = GRAVITY_MPS2 if hovering else 0.0
        self._state[_ON_FLOOR] = float(p[2] <= params.floor_z_m)
        self._integral = np.zeros(3)

    @property
    def state(self) -> VehicleState:
        """A copy of the current state."""
        s = self._state
        return VehicleState(s[_P:_P + 3].copy(), s[_V:_V + 3].copy(), s[_AXIS:_AXIS + 3].copy(), float(s[_YAW]),
                            float(s[_THRUST]), bool(s[_ON_FLOOR]))

    @property
    def airborne(self) -> bool:
        return not self._state[_ON_FLOOR]

    @property
    def last_impact_mps(self) -> float:
        """Downward speed at the last floor contact."""
        return float(self._state[_IMPACT])

    def step(self, target: ControlTarget, dt_s: float) -> None:
        if not (isinstance(dt_s, float) and 0.0 < dt_s <= 0.01):
            raise InputError("dt_s", dt_s, "a physics step must be a float in (0, 0.01] s")
        _step(self._state, self._integral, target.packed, self._packed_params, dt_s)


# Flat state vector of the kernel
_P, _V, _AXIS, _YAW, _THRUST, _ON_FLOOR, _IMPACT = 0, 3, 6, 9, 10, 11, 12
_STATE_SIZE = 13


@numba.njit(cache=True)
def _step(state, integral, target, prm, dt):
    """One semi-implicit Euler step of model + controller (module docstring); `target` is ControlTarget.packed,
    `prm` the packed VehicleParams and ControllerGains of Quadrotor.__init__."""
    g = _G
    tau_att, tau_yaw, tau_thrust, drag, thrust_max, floor_z = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
    feedforward = prm[19]
    zx, zy, zz = state[6], state[7], state[8]
    yaw = state[9]
    # body frame: y_B = z_B x x_C / |.|, x_B = y_B x z_B
    cx, cy = np.cos(yaw), np.sin(yaw)
    yx, yy, yz = -zz * cy, zz * cx, zx * cy - zy * cx
    yn = np.sqrt(yx * yx + yy * yy + yz * yz)
    yx, yy, yz = yx / yn, yy / yn, yz / yn
    xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx

    kind = target[0]
    rate_p, rate_q = 0.0, 0.0
    if kind == 0.0:                                  # off: no thrust, attitude left alone
        for i in range(3):
            integral[i] = 0.0
        ax_cmd, ay_cmd, az_cmd = zx, zy, zz
        thrust_cmd = 0.0
        yaw_cmd = yaw
    elif kind == 1.0:                                # level: upright, hold the target height
        integral[0] = 0.0
        integral[1] = 0.0
        ez = target[3] - state[2]
        integral[2] = min(max(integral[2] + ez * dt, -prm[17]), prm[17])
        a_z = prm[8] * ez - prm[11] * state[5] + prm[14] * integral[2] + g
        ax_cmd, ay_cmd, az_cmd = 0.0, 0.0, 1.0
        thrust_cmd = min(max(a_z / max(zz, _MIN_VERTICAL_MPS2), 0.0), thrust_max)
        yaw_cmd = target[10]
    else:                                            # track position, velocity, acceleration, yaw
        ax_cmd, ay_cmd, az_cmd, thrust_cmd = _track(state, integral, target, prm, dt, zx, zy, zz)
        yaw_cmd = target[10]
        if feedforward != 0.0:
            rate_p, rate_q = target[11], target[12]

    # attitude: first-order pull toward the commanded axis (tangential part) plus rate feed-forward
    dot = ax_cmd * zx + ay_cmd * zy + az_cmd * zz
    dzx = (ax_cmd - dot * zx) / tau_att + rate_q * xx - rate_p * yx
    dzy = (ay_cmd - dot * zy) / tau_att + rate_q * xy - rate_p * yy
    dzz = (az_cmd - dot * zz) / tau_att + rate_q * xz - rate_p * yz
    zx, zy, zz = zx + dzx * dt, zy + dzy * dt, zz + dzz * dt
    zn = np.sqrt(zx * zx + zy * zy + zz * zz)
    state[6], state[7], state[8] = zx / zn, zy / zn, zz / zn
    yaw_error = (yaw_cmd - yaw + np.pi) % (2.0 * np.pi) - np.pi
    state[9] = yaw + yaw_error * min(dt / tau_yaw, 1.0)
    state[10] += (thrust_cmd - state[10]) * min(dt / tau_thrust, 1.0)

    thrust = state[10]
    acc = np.empty(3)
    for i in range(3):
        acc[i] = thrust * state[6 + i] - drag * state[3 + i]
    acc[2] -= g
    if state[11] != 0.0 and acc[2] <= 0.0:           # resting on its legs: the floor holds it level and in place
        for i in range(3):
            state[3 + i] = 0.0
        state[6], state[7], state[8] = 0.0, 0.0, 1.0
        return
    state[11] = 0.0
    for i in range(3):
        state[3 + i] += acc[i] * dt
        state[i] += state[3 + i] * dt
    if state[2] <= floor_z:                          # inelastic impact; it comes to rest upright
        state[12] = max(-state[5], 0.0)
        state[2] = floor_z
        for i in range(3):
            state[3 + i] = 0.0
        state[6], state[7], state[8] = 0.0, 0.0, 1.0
        state[11] = 1.0


@numba.njit(cache=True, inline="always")
def _track(state, integral, target, prm, dt, zx, zy, zz):
    """The tracking controller of _step: (commanded thrust axis x, y, z, mass-normalised thrust) from the PID on
    position and velocity with acceleration feed-forward, the tilt limited to max_tilt; updates `integral`."""
    a_des = np.empty(3)
    for i in range(3):
        e = target[1 + i] - state[i]
        integral[i] = min(max(integral[i] + e * dt, -prm[15 + i]), prm[15 + i])
        a_des[i] = (target[7 + i] + prm[6 + i] * e + prm[9 + i] * (target[4 + i] - state[3 + i])
                    + prm[12 + i] * integral[i])
    a_des[2] = max(a_des[2] + _G, _MIN_VERTICAL_MPS2)
    horizontal = np.sqrt(a_des[0] * a_des[0] + a_des[1] * a_des[1])
    max_horizontal = a_des[2] * np.tan(prm[18])
    if horizontal > max_horizontal:
        a_des[0] *= max_horizontal / horizontal
        a_des[1] *= max_horizontal / horizontal
    norm = np.sqrt(a_des[0] ** 2 + a_des[1] ** 2 + a_des[2] ** 2)
    thrust = min(max(a_des[0] * zx + a_des[1] * zy + a_des[2] * zz, 0.0), prm[4])
    return a_des[0] / norm, a_des[1] / norm, a_des[2] / norm, thrust
