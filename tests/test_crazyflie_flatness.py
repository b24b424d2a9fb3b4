"""Attitude and body rates from the flat outputs: analytic cases, body rates against finite differences of the
attitude along a reference, quaternions against scipy."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from hfmpc.common.errors import InputError
from hfmpc.common.flatness import (GRAVITY_MPS2, attitude_and_rates, body_frame, quaternion_from_matrix,
                                         thrust_vector)

G = GRAVITY_MPS2


def test_hover_is_level_with_no_rates():
    rotation, rates = attitude_and_rates(np.zeros(3), np.zeros(3), 0.0)
    assert np.allclose(rotation, np.eye(3)) and np.allclose(rates, 0.0)
    assert np.allclose(quaternion_from_matrix(rotation), [0.0, 0.0, 0.0, 1.0])


def test_heading_ninety_degrees():
    rotation, _ = attitude_and_rates(np.zeros(3), np.zeros(3), math.pi / 2)
    assert np.allclose(quaternion_from_matrix(rotation), [0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)])


def test_accelerating_forward_by_g_pitches_forty_five_degrees():
    rotation, _ = attitude_and_rates(np.array([G, 0.0, 0.0]), np.zeros(3), 0.0)
    s = math.sqrt(0.5)
    assert np.allclose(rotation[:, 2], [s, 0.0, s]) and np.allclose(rotation[:, 0], [s, 0.0, -s])
    assert np.allclose(rotation, Rotation.from_euler("y", 45, degrees=True).as_matrix())


def test_rates_of_a_constant_jerk_start_are_pitch_only():
    """From hover, jerk along x tips the thrust axis toward +x at j/g rad/s about body y."""
    _, rates = attitude_and_rates(np.zeros(3), np.array([3.0, 0.0, 0.0]), 0.0)
    assert np.allclose(rates, [0.0, 3.0 / G, 0.0])
    _, rates = attitude_and_rates(np.zeros(3), np.array([0.0, 3.0, 0.0]), 0.0)
    assert np.allclose(rates, [-3.0 / G, 0.0, 0.0])         # +y needs a negative roll


def vee(m: np.ndarray) -> np.ndarray:
    return np.array([m[2, 1], m[0, 2], m[1, 0]])


@settings(max_examples=60, deadline=None)
@given(coeffs=st.lists(st.floats(-2.0, 2.0), min_size=9, max_size=9), yaw0=st.floats(-3.0, 3.0),
       yaw_rate=st.floats(-1.0, 1.0), t=st.floats(0.0, 1.0))
def test_body_rates_equal_the_derivative_of_the_attitude(coeffs, yaw0, yaw_rate, t):
    """a(t) quadratic per axis, j = a'(t), ψ = ψ0 + ψ̇ t: ω from the formula vs vee(Rᵀ dR/dt) by central
    differences (the reference)."""
    c = np.array(coeffs).reshape(3, 3)          # a_i(t) = c0 + c1 t + c2 t²

    def a_of(time):
        return c[:, 0] + c[:, 1] * time + c[:, 2] * time ** 2

    def r_of(time):
        return attitude_and_rates(a_of(time), np.zeros(3), yaw0 + yaw_rate * time)[0]

    jerk = c[:, 1] + 2 * c[:, 2] * t
    rotation, rates = attitude_and_rates(a_of(t), jerk, yaw0 + yaw_rate * t, yaw_rate)
    h = 1e-5
    numeric = vee(rotation.T @ (r_of(t + h) - r_of(t - h)) / (2 * h))
    assert np.allclose(rates, numeric, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1))
def test_quaternion_from_matrix_is_the_rotation_with_w_not_negative(quat):
    rotation = Rotation.from_quat(quat).as_matrix()
    q = quaternion_from_matrix(rotation)
    assert q[3] >= 0.0 and np.isclose(np.linalg.norm(q), 1.0)
    # the same rotation, applied to the unit vectors by the quaternion sandwich q v q*
    w, xyz = q[3], q[:3]
    for v in np.eye(3):
        turned = v + 2.0 * np.cross(xyz, np.cross(xyz, v) + w * v)
        assert np.allclose(turned, rotation @ v, atol=1e-9)


@pytest.mark.parametrize("axis", ["x", "y", "z"])
def test_quaternion_of_half_turns(axis):
    rotation = Rotation.from_euler(axis, 180, degrees=True).as_matrix()
    expected = {"x": [1, 0, 0, 0], "y": [0, 1, 0, 0], "z": [0, 0, 1, 0]}[axis]
    assert np.allclose(np.abs(quaternion_from_matrix(rotation)), expected, atol=1e-12)


def test_ill_defined_inputs_are_refused():
    with pytest.raises(InputError) as info:
        thrust_vector(np.array([0.0, 0.0, -G]))                # free fall: no thrust axis
    assert info.value.field == "acceleration_mps2"
    with pytest.raises(InputError) as info:
        body_frame(np.array([1.0, 0.0, 0.0]), 0.0)            # thrust along the heading
    assert info.value.field == "thrust_axis"
    with pytest.raises(InputError):
        body_frame(np.zeros(3), 0.0)
    with pytest.raises(InputError):
        attitude_and_rates(np.zeros(2), np.zeros(3), 0.0)
    with pytest.raises(InputError):
        attitude_and_rates(np.zeros(3), np.zeros(3), float("nan"))
    with pytest.raises(InputError):
        quaternion_from_matrix(np.eye(2))
