"""Reference samples → Setpoint messages → the arguments of cflib's `Commander.send_full_state_setpoint`.

Two traps of the full-state packet (`<BhhhhhhhhhIhhh`) are handled here:
- cflib packs int(value * 1000) into int16: values beyond ±32.767 (m, m/s, m/s², rad/s) raise `struct.error`
  deep inside cflib, and int() truncates toward zero. We refuse out-of-range values with an InputError naming
  the field, and shift each value by half a unit so that the truncation rounds to the nearest mm (mm/s, ...).
- The firmware decodes the body rates as milliradians/s (value / 1000 rad/s), whatever cflib's docstring says
  (degrees/s): we pass rad/s.
"""
from __future__ import annotations

import math

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.messages import Setpoint
from hfmpc.services.crazyflie.buffer import PACKABLE_LIMIT, ReferenceSample
from hfmpc.common.flatness import attitude_and_rates, body_frame, quaternion_from_matrix, thrust_vector

_HALF_UNIT = 0.0005             # half of the packet's 1/1000 resolution


def make_setpoint(sample: ReferenceSample, t_ns: int, seq: int, yaw_rad: float) -> Setpoint:
    """The Setpoint message of a reference sample at wall time t_ns, heading `yaw_rad` held constant."""
    _rotation, rates = attitude_and_rates(sample.acceleration_mps2, sample.jerk_mps3, yaw_rad)
    return Setpoint(stamp_ns=t_ns, seq=seq, t_ns=t_ns, plan_id=sample.plan_id, mode=sample.mode,
                    position_m=sample.position_m, velocity_mps=sample.velocity_mps,
                    acceleration_mps2=sample.acceleration_mps2, yaw_rad=yaw_rad, body_rate_radps=rates)


def orientation_xyzw(setpoint: Setpoint) -> np.ndarray:
    """The attitude the setpoint implies: thrust along a + g·e3, heading yaw_rad."""
    return quaternion_from_matrix(body_frame(thrust_vector(setpoint.acceleration_mps2), setpoint.yaw_rad))


def _packable(name: str, values: np.ndarray) -> list[float]:
    out = []
    for i, value in enumerate(values):
        units = round(float(value) * 1000.0)
        if abs(units) > 32767:
            raise InputError(f"{name}[{i}]", float(value),
                             f"beyond the ±{PACKABLE_LIMIT} range of the full-state packet (int16 in 1/1000)")
        out.append(float(value) + math.copysign(_HALF_UNIT, value))
    return out


def full_state_arguments(setpoint: Setpoint) -> dict:
    """Keyword arguments of `Commander.send_full_state_setpoint` for `setpoint` (rates in rad/s, see above)."""
    if not isinstance(setpoint, Setpoint):
        raise InputError("setpoint", type(setpoint).__name__, "must be a Setpoint message")
    roll_rate, pitch_rate, yaw_rate = _packable("Setpoint.body_rate_radps", setpoint.body_rate_radps)
    return {
        "pos": _packable("Setpoint.position_m", setpoint.position_m),
        "vel": _packable("Setpoint.velocity_mps", setpoint.velocity_mps),
        "acc": _packable("Setpoint.acceleration_mps2", setpoint.acceleration_mps2),
        "orientation": orientation_xyzw(setpoint).tolist(),
        "rollrate": roll_rate, "pitchrate": pitch_rate, "yawrate": yaw_rate,
    }
