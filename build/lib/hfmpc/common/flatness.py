"""Attitude and body rates of a quadrotor following a flat-output reference (Mellinger & Kumar 2011).

The thrust axis z_B is the direction of a + g·e3; yaw fixes x_C = (cos ψ, sin ψ, 0), y_B = z_B × x_C / |…|,
x_B = y_B × z_B. Differentiating the frame along the reference gives the body rates exactly:
  ż_B = h = (j − (z_B·j) z_B) / |a + g e3|,  p = −h·y_B,  q = h·x_B,  r = −x_B·(h × x_C + z_B × ẋ_C) / |z_B × x_C|,
with ẋ_C = ψ̇ (−sin ψ, cos ψ, 0) (from Ṙ = R[ω]×: ż_B = q x_B − p y_B and ẋ_B·y_B = r).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from hfmpc.common.errors import InputError

GRAVITY_MPS2 = 9.81             # the firmware's value
MIN_THRUST_MPS2 = 1.0           # below this |a + g e3| the thrust axis (hence the attitude) is ill-defined
_MIN_HEADING_NORM = 1e-6        # |z_B × x_C|: the thrust axis lies (almost) along the heading


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b of two 3-vectors (np.cross costs ~40 µs a call in its axis handling; the streamer makes seven a tick)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _vector(name: str, value: object, size: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(name, value, "must be numeric") from None
    if arr.shape != (size,) or not np.isfinite(arr).all():
        raise InputError(name, value, f"must be {size} finite numbers")
    return arr


def _scalar(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(value):
        raise InputError(name, value, "must be a finite number")
    return float(value)


def body_frame(thrust_axis: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Rotation matrix world ← body (columns x_B, y_B, z_B) with body z along `thrust_axis` and heading `yaw_rad`."""
    z = _vector("thrust_axis", thrust_axis, 3)
    norm = np.linalg.norm(z)
    if norm == 0.0:
        raise InputError("thrust_axis", thrust_axis, "must not be zero")
    z = z / norm
    yaw = _scalar("yaw_rad", yaw_rad)
    x_c = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    y = _cross(z, x_c)
    y_norm = np.linalg.norm(y)
    if y_norm < _MIN_HEADING_NORM:
        raise InputError("thrust_axis", thrust_axis, f"lies along the heading yaw = {yaw} rad: frame undefined")
    y /= y_norm
    return np.column_stack([_cross(y, z), y, z])


def quaternion_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion [x, y, z, w] (w >= 0) of a rotation matrix."""
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.isfinite(r).all():
        raise InputError("rotation", rotation, "must be a finite 3x3 matrix")
    return Rotation.from_matrix(r).as_quat(canonical=True)


def thrust_vector(acceleration_mps2: np.ndarray) -> np.ndarray:
    """a + g·e3: the mass-normalised thrust a quadrotor needs for acceleration a."""
    f = _vector("acceleration_mps2", acceleration_mps2, 3) + np.array([0.0, 0.0, GRAVITY_MPS2])
    if np.linalg.norm(f) < MIN_THRUST_MPS2:
        raise InputError("acceleration_mps2", acceleration_mps2,
                         f"needs a thrust below {MIN_THRUST_MPS2} m/s² (near free fall): attitude undefined")
    return f


def attitude_and_rates(acceleration_mps2: np.ndarray, jerk_mps3: np.ndarray, yaw_rad: float,
                       yaw_rate_radps: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(rotation world ← body (3, 3), body rates [p, q, r] in rad/s) along a reference with this a, j, ψ, ψ̇."""
    f = thrust_vector(acceleration_mps2)
    j = _vector("jerk_mps3", jerk_mps3, 3)
    yaw, yaw_rate = _scalar("yaw_rad", yaw_rad), _scalar("yaw_rate_radps", yaw_rate_radps)
    rotation = body_frame(f, yaw)
    x_b, y_b, z_b = rotation[:, 0], rotation[:, 1], rotation[:, 2]
    f_norm = np.linalg.norm(f)
    h = (j - np.dot(z_b, j) * z_b) / f_norm
    x_c = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    x_c_dot = yaw_rate * np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    heading_norm = np.linalg.norm(_cross(z_b, x_c))
    r = -np.dot(x_b, _cross(h, x_c) + _cross(z_b, x_c_dot)) / heading_norm
    return rotation, np.array([-np.dot(h, y_b), np.dot(h, x_b), r])
