"""The simulated firmware's setpoint handling on an injected clock: watchdog timings (level-out after 0.5 s, motors
off after 2 s, locked after falling), priorities between low-level setpoints and the high-level planner, the
hand-back (notify-setpoint-stop) followed by a high-level land, and the planner's rest-to-rest polynomial."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.services.mocap_sim.crtp import (FullStateSetpoint, HighLevelLand, HighLevelStop, HighLevelTakeoff,
                                     NotifySetpointStop, PositionSetpoint, StopSetpoint, UnsupportedPacket)
from hfmpc.services.mocap_sim.firmware import Firmware, FirmwareTimings, HighLevelPlan, smooth_step7

HOVER = np.array([1.0, 2.0, 1.5])


def full_state(position=HOVER, velocity=(0.0, 0.0, 0.0), yaw_quat=(0.0, 0.0, 0.0, 1.0)) -> FullStateSetpoint:
    return FullStateSetpoint(np.array(position, float), np.array(velocity, float), np.zeros(3),
                             np.array(yaw_quat, float), np.zeros(3))


def streaming(fw: Firmware, until_s: float, period_s: float = 0.01) -> None:
    for k in range(int(round(until_s / period_s)) + 1):
        fw.receive(full_state(), k * period_s, HOVER, 0.0)


def test_timings_are_validated():
    with pytest.raises(InputError):
        FirmwareTimings(level_out_after_s=2.0, motors_off_after_s=1.0)
    with pytest.raises(InputError):
        FirmwareTimings(level_out_after_s=float("nan"))


def test_fresh_setpoints_are_tracked():
    fw = Firmware()
    streaming(fw, 1.0)
    target = fw.target(1.005, airborne=True)
    assert target.kind == "track" and np.array_equal(target.position_m, HOVER)
    assert fw.state(1.005) == "tracking"


def test_watchdog_levels_out_after_half_a_second_then_cuts_the_motors_after_two():
    fw = Firmware()
    streaming(fw, 1.0)                                  # last setpoint at t = 1.0
    assert fw.target(1.0 + 0.499, True).kind == "track"
    level = fw.target(1.0 + 0.501, True)
    assert level.kind == "level" and level.position_m[2] == HOVER[2]     # holds the setpoint's height
    assert fw.state(1.0 + 0.501) == "level_out"
    assert fw.target(1.0 + 1.999, True).kind == "level"
    assert fw.target(1.0 + 2.001, True).kind == "off"
    assert fw.state(1.0 + 2.001) == "motors_off" and not fw.locked
    # it falls; on touching the floor it is locked and ignores everything from the cut on
    fw.receive(full_state(), 3.1, HOVER, 0.0)
    assert fw.target(3.2, airborne=True).kind == "off" and fw.ignored_after_cut == 1
    assert fw.target(3.4, airborne=False).kind == "off" and fw.locked and fw.state(3.4) == "locked"
    fw.receive(full_state(), 3.5, HOVER, 0.0)
    assert fw.target(3.51, airborne=False).kind == "off" and fw.ignored_after_cut == 2


def test_setpoints_resuming_within_the_level_out_window_resume_tracking():
    fw = Firmware()
    streaming(fw, 1.0)
    assert fw.target(2.0, True).kind == "level"
    fw.receive(full_state(), 2.0, HOVER, 0.0)          # a restarted streamer, 1 s after the last setpoint
    assert fw.target(2.01, True).kind == "track"


def test_motors_cut_on_the_floor_do_not_lock():
    fw = Firmware()
    streaming(fw, 0.1)
    assert fw.target(2.5, airborne=False).kind == "off"
    assert not fw.locked
    fw.receive(full_state(), 2.6, HOVER, 0.0)
    assert fw.target(2.61, airborne=False).kind == "track"


def test_position_and_stop_setpoints():
    fw = Firmware()
    fw.receive(PositionSetpoint(np.array([0.5, 0.5, 1.0]), math.pi / 4), 0.0, HOVER, 0.0)
    target = fw.target(0.01, True)
    assert target.kind == "track" and target.yaw_rad == pytest.approx(math.pi / 4)
    assert np.array_equal(target.velocity_mps, np.zeros(3))
    fw.receive(StopSetpoint(), 0.02, HOVER, 0.0)
    assert fw.target(0.03, True).kind == "off"
    assert fw.target(5.0, True).kind == "off" and not fw.locked       # a commanded stop is not a watchdog cut


def test_full_state_yaw_comes_from_the_quaternion():
    fw = Firmware()
    fw.receive(full_state(yaw_quat=(0.0, 0.0, math.sin(0.3), math.cos(0.3))), 0.0, HOVER, 0.0)
    assert fw.target(0.001, True).yaw_rad == pytest.approx(0.6)


def test_hand_back_then_land_is_taken_over_by_the_high_level_planner():
    fw = Firmware()
    streaming(fw, 1.0)
    fw.receive(NotifySetpointStop(remain_valid_s=0.1), 1.001, HOVER, 0.0)
    assert fw.target(1.002, True).kind == "level"      # aged to 1.9 s: levelling, 0.1 s left
    fw.receive(HighLevelLand(height_m=0.0, yaw_rad=0.0, use_current_yaw=True, duration_s=2.0), 1.003, HOVER, 0.0)
    start = fw.target(1.003, True)
    assert start.kind == "track" and np.allclose(start.position_m, HOVER) and fw.state(1.003) == "high_level"
    middle = fw.target(2.003, True)
    assert middle.position_m[2] == pytest.approx(HOVER[2] / 2) and middle.velocity_mps[2] < 0.0
    end = fw.target(3.5, True)
    assert np.allclose(end.position_m, [HOVER[0], HOVER[1], 0.0]) and np.allclose(end.velocity_mps, 0.0)
    fw.receive(HighLevelStop(), 3.6, HOVER, 0.0)
    assert fw.target(3.7, airborne=False).kind == "off" and not fw.locked


def test_hand_back_without_a_high_level_command_stops_the_motors_without_locking():
    fw = Firmware()
    streaming(fw, 1.0)
    fw.receive(NotifySetpointStop(remain_valid_s=0.0), 1.0, HOVER, 0.0)
    assert fw.target(1.001, True).kind == "off"
    assert fw.target(1.5, airborne=False).kind == "off" and not fw.locked


def test_low_level_setpoints_preempt_the_high_level_planner():
    fw = Firmware()
    fw.hover_at(HOVER, 0.0, 0.0)
    assert fw.state(0.5) == "high_level" and np.allclose(fw.target(0.5, True).position_m, HOVER)
    fw.receive(full_state(position=HOVER + [0.5, 0.0, 0.0]), 1.0, HOVER, 0.0)
    assert np.allclose(fw.target(1.01, True).position_m, HOVER + [0.5, 0.0, 0.0])
    # a takeoff sent while low-level setpoints are fresh is planned but waits for the priority to drop
    fw.receive(HighLevelTakeoff(height_m=2.0, yaw_rad=0.0, use_current_yaw=False, duration_s=1.0), 1.2, HOVER, 0.0)
    assert fw.state(1.3) == "tracking"
    assert fw.state(1.6) == "high_level" and fw.target(3.0, True).position_m[2] == pytest.approx(2.0)


def test_a_low_level_setpoint_disables_the_planned_takeoff():
    fw = Firmware()
    fw.receive(HighLevelTakeoff(height_m=1.0, yaw_rad=0.0, use_current_yaw=False, duration_s=2.0), 0.0,
               np.array([0.0, 0.0, 0.0]), 0.0)
    assert fw.target(1.0, False).kind == "track"
    fw.receive(full_state(), 1.0, HOVER, 0.0)
    assert fw.target(2.0, True).kind == "level"        # stale low-level setpoint; the takeoff was forgotten


def test_unsupported_packets_change_nothing_and_foreign_objects_are_refused():
    fw = Firmware()
    fw.receive(UnsupportedPacket(port=3, channel=0, kind=0), 0.0, HOVER, 0.0)
    assert fw.target(0.1, False).kind == "off" and fw.state(0.1) == "idle"
    with pytest.raises(InputError):
        fw.receive("full state, please", 0.0, HOVER, 0.0)


# ---------------------------------------------------------------------------------------------------- planner

def test_smooth_step_analytic_properties():
    assert smooth_step7(0.0) == (0.0, 0.0, 0.0) and smooth_step7(1.0) == (1.0, 0.0, 0.0)
    assert smooth_step7(-1.0) == (0.0, 0.0, 0.0) and smooth_step7(2.0) == (1.0, 0.0, 0.0)
    s, ds, dds = smooth_step7(0.5)
    assert s == pytest.approx(0.5) and ds == pytest.approx(35.0 / 16.0) and dds == pytest.approx(0.0, abs=1e-12)
    h = 1e-6
    for tau in np.linspace(0.05, 0.95, 19):
        s_lo, ds_lo, _ = smooth_step7(tau - h)
        s_hi, ds_hi, _ = smooth_step7(tau + h)
        _, ds, dds = smooth_step7(tau)
        assert ds == pytest.approx((s_hi - s_lo) / (2 * h), rel=1e-6, abs=1e-8)
        assert dds == pytest.approx((ds_hi - ds_lo) / (2 * h), rel=1e-5, abs=1e-6)
    # zero jerk at both ends: s'' grows quadratically from 0
    assert smooth_step7(1e-3)[2] == pytest.approx(420.0 * 1e-6, rel=1e-2)


def test_high_level_plan_moves_rest_to_rest_with_yaw_the_short_way():
    plan = HighLevelPlan(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), 3.0, -3.0, 10.0, 2.0)
    first, last = plan.at(10.0), plan.at(12.0)
    assert np.allclose(first.position_m, 0.0) and np.allclose(last.position_m, [0.0, 0.0, 1.0])
    assert np.allclose(first.velocity_mps, 0.0) and np.allclose(last.velocity_mps, 0.0)
    assert plan.at(11.0).velocity_mps[2] == pytest.approx(35.0 / 16.0 / 2.0)
    assert last.yaw_rad == pytest.approx(3.0 + (2 * math.pi - 6.0))  # +0.28 rad across ±pi, not -6 rad
