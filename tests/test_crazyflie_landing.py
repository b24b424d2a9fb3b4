"""Certified landings of the streamer in closed loop with the simulated Crazyflie (the rig of
test_crazyflie_streamer): a stop above a low box flies a certified leg before it comes down, a stop in flight
finishes the certified plan first, a mocap outage lands straight down where the column is clear and holds where
it is not, and a start above an obstacle is not taken off from."""
from __future__ import annotations

import numpy as np
import pytest

from hfmpc.common.landing import column_clearance
from hfmpc.common.validate import ValidatorGeometry
from test_crazyflie_streamer import START, ClosedLoop, straight_move

R = 0.15
BOX_LO, BOX_HI = np.array([1.2, 0.3, 0.0]), np.array([1.6, 0.7, 0.4])      # a low box 0.9 m east of START
GEOMETRY = ValidatorGeometry(np.array([-2.0, -2.0, 0.0]), np.array([2.0, 2.0, 2.0]), BOX_LO[None], BOX_HI[None], R)
ABOVE_BOX = np.array(START) + [0.9, 0.0, 0.0]         # where straight_move() ends: above the box's centre


def flown_above_the_box() -> ClosedLoop:
    """Take off at START, fly straight_move() to rest above the box."""
    loop = ClosedLoop(geometry=GEOMETRY)
    loop.run(2.5)
    assert loop.streamer.phase == "streaming"
    msg = loop.plan(np.concatenate([START, np.zeros(6)]), loop.now_s + 0.1, straight_move())
    assert loop.streamer.on_plan(msg, loop.wall_ns()).accepted
    loop.run(0.1 + 1.8 + 0.3)
    assert np.linalg.norm(loop.position - ABOVE_BOX) < 0.02
    return loop


def assert_landed_clear_of_the_box(loop: ClosedLoop) -> None:
    assert loop.streamer.done and not loop.vsim.simulator.vehicle.airborne
    final = loop.position
    assert final[2] == 0.0
    assert column_clearance(final + [0.0, 0.0, 0.8], GEOMETRY, 0.0) > 0.0        # beside the box, not on it
    assert loop.vsim.simulator.vehicle.last_impact_mps < 0.3


def test_a_stop_while_hovering_above_a_low_box_flies_a_certified_leg_then_lands_beside_it():
    loop = flown_above_the_box()
    before = len(loop.setpoints)
    loop.streamer.request_stop(loop.now_s)
    loop.run(0.05)
    assert loop.streamer.phase == "landing_leg" and loop.counters.get("landings_leg") == 1
    loop.run(4.0)
    leg = [s for s in loop.setpoints[before:] if s.mode == "land"]
    assert len(leg) > 50
    heights = np.array([s.position_m[2] for s in leg])
    assert np.ptp(heights) < 1e-9                     # the leg is level: it never descends over the box
    assert_landed_clear_of_the_box(loop)
    assert loop.sim_counters.get("packets_hl_land") == 1 and loop.sim_counters.get("packets_hl_stop") == 1


def test_a_stop_in_flight_finishes_the_certified_plan_before_landing():
    loop = ClosedLoop(geometry=GEOMETRY)
    loop.run(2.5)
    msg = loop.plan(np.concatenate([START, np.zeros(6)]), loop.now_s + 0.1, straight_move())
    assert loop.streamer.on_plan(msg, loop.wall_ns()).accepted
    loop.run(0.6)
    loop.streamer.request_stop(loop.now_s)
    later = loop.plan(np.concatenate([START, np.zeros(6)]), loop.now_s + 0.05, straight_move(), plan_id=2)
    assert not loop.streamer.on_plan(later, loop.wall_ns()).accepted         # no new plan once stopping
    before = len(loop.setpoints)
    loop.run(1.4)
    assert {s.mode for s in loop.setpoints[before:]} >= {"track"}              # the plan goes on to its end
    assert loop.streamer.phase in ("landing_leg", "landing")
    loop.run(5.0)
    assert_landed_clear_of_the_box(loop)


def test_a_mocap_outage_over_a_clear_floor_lands_straight_down_after_the_loss_time():
    loop = ClosedLoop(geometry=GEOMETRY)
    loop.run(2.5)
    loop.mocap_on = False
    loop.run(1.2)
    assert loop.streamer.phase == "streaming"                  # stale (0.25 s) for 1 s: not yet lost
    loop.run(0.1)
    assert loop.streamer.phase == "landing" and loop.counters.get("landings_column") == 1
    assert loop.counters.get("mocap_losses") == 1
    loop.run(0.7)
    loop.mocap_on = True                                        # back after 2 s: the landing goes on
    loop.run(1.0)
    assert loop.streamer.done and loop.streamer.landed_on_its_own and loop.position[2] == 0.0
    assert np.linalg.norm(loop.position[:2] - START[:2]) < 0.02


def test_a_mocap_outage_above_a_low_box_holds_and_says_why_then_resumes():
    loop = flown_above_the_box()
    loop.mocap_on = False
    loop.run(2.0)
    assert loop.streamer.phase == "holding" and loop.counters.get("landing_holds") == 1
    state, fault = loop.streamer.health(loop.now_s, loop.wall_ns())
    assert state == "degraded" and "no certified landing" in fault and "blocked" in fault and "stale" in fault
    assert np.linalg.norm(loop.position - ABOVE_BOX) < 0.02     # no blind descent onto the box
    assert loop.setpoints[-1].mode == "hold"
    loop.mocap_on = True
    loop.run(0.1)
    assert loop.streamer.phase == "streaming" and loop.counters.get("mocap_recovered") == 1
    loop.streamer.request_stop(loop.now_s)
    loop.run(5.0)
    assert_landed_clear_of_the_box(loop)
    assert not loop.streamer.landed_on_its_own          # it was asked to


def test_a_start_above_an_obstacle_is_not_taken_off_from():
    loop = ClosedLoop(initial=(1.4, 0.5, 0.0), geometry=GEOMETRY, start_m=tuple(ABOVE_BOX))
    loop.run(0.5)
    assert loop.streamer.phase == "wait_pose" and loop.sim_counters.get("packets_hl_takeoff") == 0
    state, fault = loop.streamer.health(loop.now_s, loop.wall_ns())
    assert state == "starting" and "takeoff column" in fault


@pytest.mark.parametrize("cause", ["stop", "mocap"])
def test_without_a_scene_the_landing_is_straight_down(cause):
    loop = ClosedLoop()
    loop.run(2.5)
    if cause == "stop":
        loop.streamer.request_stop(loop.now_s)
    else:
        loop.mocap_on = False
    loop.run(1.4)
    assert loop.streamer.phase in ("landing", "done")
    loop.run(2.0)
    assert loop.streamer.done and loop.position[2] == 0.0
