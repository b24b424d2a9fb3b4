"""The quadrotor tracking model: the numba step against a plain numpy reference of the same equations, hover
equilibrium, step responses (finite bandwidth, convergence, bounded overshoot), tracking at 1 m/s (a non-zero,
centimetre-level error), free fall against the analytic solution, the floor, and the tilt limit."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hfmpc.common.errors import InputError
from hfmpc.services.mocap_sim.firmware import ControlTarget
from hfmpc.services.mocap_sim.vehicle import ControllerGains, Quadrotor, VehicleParams

G = 9.81
DT = 0.001


def target(kind="track", p=(0.0, 0.0, 1.0), v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0), yaw=0.0, rates=(0.0, 0.0, 0.0)):
    return ControlTarget(kind, np.array(p, float), np.array(v, float), np.array(a, float), yaw,
                         np.array(rates, float))


def reference_step(s: dict, integral: np.ndarray, t: ControlTarget, prm: VehicleParams, gains: ControllerGains,
                   dt: float) -> None:
    """The module docstring's equations, written the obvious way (numpy, no packing)."""
    e3 = np.array([0.0, 0.0, 1.0])
    z = s["axis"]
    x_c = np.array([math.cos(s["yaw"]), math.sin(s["yaw"]), 0.0])
    y_b = np.cross(z, x_c)
    y_b /= np.linalg.norm(y_b)
    x_b = np.cross(y_b, z)
    rates = np.zeros(3)
    if t.kind == "off":
        integral[:] = 0.0
        axis_cmd, thrust_cmd, yaw_cmd = z, 0.0, s["yaw"]
    elif t.kind == "level":
        integral[:2] = 0.0
        e_z = t.position_m[2] - s["p"][2]
        integral[2] = np.clip(integral[2] + e_z * dt, -gains.i_range_z_ms, gains.i_range_z_ms)
        a_z = gains.kp_z * e_z - gains.kd_z * s["v"][2] + gains.ki_z * integral[2] + G
        axis_cmd = e3
        thrust_cmd = float(np.clip(a_z / max(z[2], 0.5), 0.0, prm.max_thrust_mps2))
        yaw_cmd = t.yaw_rad
    else:
        e_p = t.position_m - s["p"]
        integral[:] = np.clip(integral + e_p * dt, -gains.i_range, gains.i_range)
        a_des = t.acceleration_mps2 + gains.kp * e_p + gains.kd * (t.velocity_mps - s["v"]) + gains.ki * integral
        a_des[2] = max(a_des[2] + G, 0.5)
        horizontal, limit = np.linalg.norm(a_des[:2]), a_des[2] * math.tan(gains.max_tilt_rad)
        if horizontal > limit:
            a_des[:2] *= limit / horizontal
        axis_cmd = a_des / np.linalg.norm(a_des)
        thrust_cmd = float(np.clip(a_des @ z, 0.0, prm.max_thrust_mps2))
        yaw_cmd = t.yaw_rad
        if gains.rate_feedforward:
            rates = t.body_rate_radps
    axis_dot = (axis_cmd - (axis_cmd @ z) * z) / prm.attitude_time_constant_s + rates[1] * x_b - rates[0] * y_b
    axis = z + axis_dot * dt
    s["axis"] = axis / np.linalg.norm(axis)
    s["yaw"] += math.remainder(yaw_cmd - s["yaw"], 2 * math.pi) * min(dt / prm.yaw_time_constant_s, 1.0)
    s["thrust"] += (thrust_cmd - s["thrust"]) * min(dt / prm.thrust_time_constant_s, 1.0)
    acc = s["thrust"] * s["axis"] - G * e3 - prm.drag_per_s * s["v"]
    if s["on_floor"] and acc[2] <= 0.0:
        s["v"] = np.zeros(3)
        s["axis"] = e3.copy()
        return
    s["on_floor"] = False
    s["v"] = s["v"] + acc * dt
    s["p"] = s["p"] + s["v"] * dt
    if s["p"][2] <= prm.floor_z_m:
        s["p"][2] = prm.floor_z_m
        s["v"] = np.zeros(3)
        s["axis"] = e3.copy()
        s["on_floor"] = True


def reference_state(q: Quadrotor) -> dict:
    st_ = q.state
    return {"p": st_.position_m, "v": st_.velocity_mps, "axis": st_.thrust_axis, "yaw": st_.yaw_rad,
            "thrust": st_.thrust_mps2, "on_floor": st_.on_floor}


vec3 = st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3)


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(["off", "level", "track"]), p=vec3, v=vec3, a=vec3, rates=vec3,
       yaw=st.floats(-3.0, 3.0), start_z=st.floats(0.0, 2.0), hovering=st.booleans())
def test_kernel_matches_the_numpy_reference(kind, p, v, a, rates, yaw, start_z, hovering):
    q = Quadrotor(np.array([0.1, -0.2, start_z]), hovering=hovering)
    ref, integral = reference_state(q), np.zeros(3)
    goal = target(kind, p=np.array(p) + [0, 0, 1.0], v=v, a=a, yaw=yaw, rates=rates)
    for _ in range(300):
        q.step(goal, DT)
        reference_step(ref, integral, goal, q.params, q.gains, DT)
    got = q.state
    assert np.allclose(got.position_m, ref["p"], atol=1e-9) and np.allclose(got.velocity_mps, ref["v"], atol=1e-9)
    assert np.allclose(got.thrust_axis, ref["axis"], atol=1e-9)
    assert got.yaw_rad == pytest.approx(ref["yaw"], abs=1e-9) and got.on_floor == ref["on_floor"]
    assert got.thrust_mps2 == pytest.approx(ref["thrust"], abs=1e-9)


def run(q: Quadrotor, goal: ControlTarget, seconds: float) -> np.ndarray:
    """Positions after every step."""
    out = np.empty((int(round(seconds / DT)), 3))
    for k in range(len(out)):
        q.step(goal, DT)
        out[k] = q.state.position_m
    return out


def test_hover_is_an_equilibrium():
    q = Quadrotor(np.array([1.0, 2.0, 1.5]), hovering=True)
    path = run(q, target(p=(1.0, 2.0, 1.5)), 2.0)
    assert np.abs(path - [1.0, 2.0, 1.5]).max() < 1e-9


@pytest.mark.parametrize("axis, step_m", [(0, 0.3), (2, 0.3)])
def test_step_response_has_finite_bandwidth_converges_and_overshoots_little(axis, step_m):
    start = np.array([0.0, 0.0, 1.0])
    q = Quadrotor(start, hovering=True)
    goal = start.copy()
    goal[axis] += step_m
    path = run(q, target(p=goal), 20.0)[:, axis] - start[axis]
    t = np.arange(1, len(path) + 1) * DT
    rise = t[np.argmax(path >= 0.9 * step_m)] - t[np.argmax(path >= 0.1 * step_m)]
    overshoot = path.max() / step_m - 1.0
    error_5s, error_20s = abs(path[4999] - step_m), abs(path[-1] - step_m)
    print(f"axis {axis}: 10-90% rise {rise * 1e3:.0f} ms, overshoot {overshoot * 100:.1f}%, "
          f"error after 5 s {error_5s * 1e3:.2f} mm, after 20 s {error_20s * 1e3:.2f} mm")
    assert rise > 0.1                   # not an instantaneous jump: finite bandwidth
    assert rise < 1.0
    assert 0.0 <= overshoot < 0.15
    # the firmware's small integral gain (ki/kp ~ 1/8 s) pays off its wind-up slowly, but it converges
    assert error_5s < 0.02 and error_20s < 0.003


def test_tracking_at_one_metre_per_second_has_a_centimetre_level_error():
    """Cruise along x at 1 m/s with the right feed-forward: drag (unknown to the controller) leaves an error the
    integral removes only slowly."""
    q = Quadrotor(np.array([0.0, 0.0, 1.0]), hovering=True)
    q.step(target(p=(0.0, 0.0, 1.0)), DT)
    errors = []
    for k in range(3000):
        t = (k + 1) * DT
        ramp = min(t, 1.0)              # reach 1 m/s with a 1 m/s² ramp, then cruise
        x = 0.5 * t * t if t < 1.0 else 0.5 + (t - 1.0)
        goal = target(p=(x, 0.0, 1.0), v=(ramp, 0.0, 0.0), a=(1.0 if t < 1.0 else 0.0, 0.0, 0.0))
        q.step(goal, DT)
        errors.append(np.linalg.norm(q.state.position_m - goal.position_m))
    cruise = np.array(errors[1500:])
    print(f"1 m/s cruise: error mean {cruise.mean() * 100:.2f} cm, max {max(errors) * 100:.2f} cm")
    assert 0.002 < cruise.mean() < 0.05 and max(errors) < 0.08


def test_free_fall_follows_the_analytic_drag_solution_and_stops_on_the_floor():
    params = VehicleParams(thrust_time_constant_s=1e-6)        # thrust gone within the first step
    z0 = 2.0
    q = Quadrotor(np.array([0.0, 0.0, z0]), params=params, hovering=True)
    c = params.drag_per_s
    off = target("off")
    for k in range(1, 401):
        q.step(off, DT)
        t = k * DT
        z_exact = z0 - (G / c) * (t - (1.0 - math.exp(-c * t)) / c)
        assert q.state.position_m[2] == pytest.approx(z_exact, abs=5e-3)
    assert q.airborne
    run(q, off, 0.5)
    assert not q.airborne and q.state.position_m[2] == 0.0 and np.array_equal(q.state.velocity_mps, np.zeros(3))
    fall_time = 0.65                      # sqrt(2 z0 / g) = 0.639 s, a little longer with drag
    assert q.last_impact_mps == pytest.approx(G * fall_time, rel=0.1)
    run(q, off, 0.5)
    assert q.state.position_m[2] == 0.0  # it stays down


def test_vehicle_on_the_floor_rests_then_lifts_off_when_asked():
    q = Quadrotor(np.array([0.5, 0.5, 0.0]))
    assert not q.airborne
    run(q, target("off"), 0.5)
    assert np.array_equal(q.state.position_m, [0.5, 0.5, 0.0])
    run(q, target(p=(0.5, 0.5, 1.0)), 3.0)
    assert q.airborne and q.state.position_m[2] == pytest.approx(1.0, abs=0.02)


def test_level_target_holds_height_and_levels_the_attitude():
    q = Quadrotor(np.array([0.0, 0.0, 1.0]), hovering=True)
    run(q, target(p=(3.0, 0.0, 1.0)), 0.4)          # pitched, accelerating toward +x
    tilted = math.acos(q.state.thrust_axis[2])
    assert tilted > 0.3
    run(q, target("level", p=(0.0, 0.0, 1.0)), 1.0)
    s = q.state
    assert math.acos(min(s.thrust_axis[2], 1.0)) < 0.01 and s.position_m[2] == pytest.approx(1.0, abs=0.05)
    assert s.velocity_mps[0] > 0.3                  # no horizontal control: it coasts


def test_tilt_stays_within_the_limit():
    gains = ControllerGains(max_tilt_rad=0.4)
    q = Quadrotor(np.array([0.0, 0.0, 1.0]), gains=gains, hovering=True)
    worst = 0.0
    for _ in range(1500):
        q.step(target(p=(10.0, 0.0, 1.0)), DT)
        worst = max(worst, math.acos(min(q.state.thrust_axis[2], 1.0)))
    assert 0.35 < worst < 0.4 + 1e-3


def test_rate_feed_forward_reduces_the_tracking_lag():
    """A tilting manoeuvre: with the body rates of the reference fed forward, the axis follows more closely."""
    lags = {}
    for feedforward in (False, True):
        q = Quadrotor(np.array([0.0, 0.0, 1.0]), gains=ControllerGains(rate_feedforward=feedforward),
                      hovering=True)
        j = 4.0                                     # a_x = j t: the thrust axis pitches at ~ j / g rad/s
        worst = 0.0
        for k in range(300):
            t = (k + 1) * DT
            goal = target(p=(j * t ** 3 / 6, 0.0, 1.0), v=(j * t * t / 2, 0.0, 0.0), a=(j * t, 0.0, 0.0),
                          rates=(0.0, j / G, 0.0))
            q.step(goal, DT)
            wanted = math.atan2(j * t, G)
            worst = max(worst, abs(wanted - math.atan2(q.state.thrust_axis[0], q.state.thrust_axis[2])))
        lags[feedforward] = worst
    assert lags[True] < 0.5 * lags[False]


def test_bad_construction_and_steps_are_refused():
    with pytest.raises(InputError):
        Quadrotor(np.array([0.0, 0.0, -0.1]))
    with pytest.raises(InputError):
        Quadrotor(np.array([0.0, np.nan, 1.0]))
    with pytest.raises(InputError):
        VehicleParams(max_thrust_to_weight=0.9)
    with pytest.raises(InputError):
        ControllerGains(max_tilt_rad=2.0)
    with pytest.raises(InputError):
        Quadrotor(np.array([0.0, 0.0, 1.0])).step(target(), 0.5)
    with pytest.raises(InputError):
        target("sideways")
    with pytest.raises(InputError):
        target(p=(0.0, float("inf"), 1.0))
