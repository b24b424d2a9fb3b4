"""The streamer in closed loop with the simulated Crazyflie, in one process on a test clock: cflib's Commander
writes the packets (SimBackend) into a link that hands them to mocap_sim's simulator, whose motion capture feeds
the poses back. Flight sequence (takeoff, streaming, landing, resume in flight), tracking of an accepted plan,
fallback hover after the horizon, the health the Status reports."""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest

from hfmpc.common import runtime as rt
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Trajectory
from hfmpc.common.scene import load_scene
from hfmpc.common.trajectory import Segments
from hfmpc.services.crazyflie.backends import SimBackend
from hfmpc.services.crazyflie.flight_config import FlightConfig
from hfmpc.services.crazyflie.streamer import Streamer
from hfmpc.services.mocap_sim.mocap import MocapConfig, MotionCapture
from hfmpc.services.mocap_sim.service import VehicleSim
from hfmpc.services.mocap_sim.simulator import Simulator
from hfmpc.common.validate import ValidatorGeometry

WALL0_NS = 1_700_000_000_000_000_000
START = (0.5, 0.5, 0.8)
TICK_S = 0.01


class SimulatorLink:
    """A CRTP link driver (the part of cflib's UdpDriver the commanders use) that queues each packet for the
    in-process simulated vehicle, stamped with the loop's clock."""

    def __init__(self, loop: ClosedLoop):
        self._loop = loop
        self.pending: list[tuple[float, bytes]] = []

    def connect(self, uri, _link_statistics_cb, _link_error_cb) -> None:
        self.uri = uri

    def send_packet(self, pk) -> None:
        self.pending.append((self._loop.now_s, bytes([pk.header]) + bytes(pk.data)))

    def close(self) -> None:
        self.pending.clear()

    def take(self) -> list[tuple[float, bytes]]:
        out, self.pending = self.pending, []
        return out


class ClosedLoop:
    def __init__(self, initial=(0.5, 0.5, 0.0), hovering=False, geometry=None, **flight):
        self.now_s = 0.0
        self.link = SimulatorLink(self)
        self.counters = rt.Counters(logging.getLogger("hfmpc.test-streamer"))
        self.sim_counters = rt.Counters(logging.getLogger("hfmpc.test-streamer-sim"))
        backend = SimBackend("udp://127.0.0.1:19850", self.counters, link=self.link)
        backend.connect()
        simulator = Simulator(np.array(initial, float), 0.0, hovering=hovering)
        self.vsim = VehicleSim(simulator, MotionCapture(MocapConfig(seed=5)), self.sim_counters, 0.0)
        config = FlightConfig(**{"start_m": START, "takeoff_duration_s": 1.0, "land_duration_s": 1.5, **flight})
        self.streamer = Streamer(config, backend, self.counters, WALL0_NS, geometry=geometry)
        self.setpoints: list = []
        self.poses: list = []
        self.mocap_on = True

    def wall_ns(self, t_s: float | None = None) -> int:
        return WALL0_NS + round((self.now_s if t_s is None else t_s) * 1e9)

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds / TICK_S))):
            self.now_s = round(self.now_s + TICK_S, 9)
            pose = self.vsim.tick(self.now_s, self.wall_ns(), self.link.take())
            if pose is not None and self.mocap_on:
                self.poses.append(pose)
                self.streamer.on_pose(pose, self.now_s)
            setpoint = self.streamer.tick(self.now_s, self.wall_ns())
            if setpoint is not None:
                self.setpoints.append(setpoint)

    @property
    def position(self) -> np.ndarray:
        return self.vsim.simulator.vehicle.state.position_m

    def plan(self, x0, t0_s: float, jerks, plan_id=1, source="reference") -> Trajectory:
        return Trajectory(stamp_ns=self.wall_ns(), seq=plan_id, plan_id=plan_id, epoch_ns=WALL0_NS,
                           t0_ns=self.wall_ns(t0_s), dt_s=0.05, x0=np.asarray(x0, float),
                           jerk_mps3=np.asarray(jerks, float), committed_stages=2, method="hf", solve_ms=1.0,
                           x0_source=source)


def straight_move(j=1.0 / 0.45 ** 2) -> np.ndarray:
    """0.9 m along +x, rest to rest, peak speed 1 m/s, in 36 stages of 0.05 s."""
    return np.array([[j, 0, 0]] * 9 + [[-j, 0, 0]] * 18 + [[j, 0, 0]] * 9)


@pytest.fixture
def hovering_at_start() -> ClosedLoop:
    loop = ClosedLoop()
    loop.run(0.05)
    assert loop.streamer.phase == "takeoff" and loop.sim_counters.get("packets_hl_takeoff") == 1
    loop.run(1.0)
    assert loop.streamer.phase == "streaming"
    loop.run(1.5)
    return loop


def test_takeoff_then_hold_the_start(hovering_at_start):
    loop = hovering_at_start
    assert np.linalg.norm(loop.position - START) < 0.01
    assert all(s.mode == "hold" and s.plan_id == -1 and np.array_equal(s.position_m, START)
               for s in loop.setpoints)
    assert loop.streamer.health(loop.now_s, loop.wall_ns()) == ("ok", "")
    assert loop.vsim.supervisor_state == "tracking"


def test_an_accepted_plan_is_tracked_then_the_end_is_held(hovering_at_start):
    loop = hovering_at_start
    t0 = loop.now_s + 0.2
    msg = loop.plan(np.concatenate([START, np.zeros(6)]), t0, straight_move())
    assert loop.streamer.on_plan(msg, loop.wall_ns()).accepted
    first_setpoint = len(loop.setpoints)
    loop.run(0.2 + 1.8 + 2.0)
    reference = Segments.from_plan(msg.x0, t0, 0.05, msg.jerk_mps3)
    # the setpoints are the reference sampled analytically at their own time stamps
    tracked = [s for s in loop.setpoints[first_setpoint:] if s.mode == "track"]
    assert len(tracked) == pytest.approx(180, abs=2)
    for s in tracked:
        p, v, a, _ = reference.sample((s.t_ns - WALL0_NS) * 1e-9)
        assert np.array_equal(s.position_m, p) and np.array_equal(s.velocity_mps, v)
        assert np.array_equal(s.acceleration_mps2, a)
    # tracking error of the measured pose against the reference at capture time
    errors = np.array([np.linalg.norm(pose.position_m - reference.sample((pose.capture_ns - WALL0_NS) * 1e-9)[0])
                       for pose in loop.poses if reference.start_s <= (pose.capture_ns - WALL0_NS) * 1e-9
                       <= reference.end_s])
    rms, worst = float(np.sqrt((errors ** 2).mean())), float(errors.max())
    print(f"tracking a 1 m/s straight move: RMS {rms * 100:.2f} cm, max {worst * 100:.2f} cm")
    assert 0.002 < rms < 0.04 and worst < 0.06
    # after the horizon: hold the end position at rest, and say so
    end = reference.end_state()[:3]
    held = loop.setpoints[-1]
    assert held.mode == "hold" and held.plan_id == 1 and np.array_equal(held.position_m, end)
    assert np.array_equal(held.velocity_mps, np.zeros(3))
    assert np.linalg.norm(loop.position - end) < 0.015
    state, fault = loop.streamer.health(loop.now_s, loop.wall_ns())
    assert state == "degraded" and "plan 1 ran out" in fault and "1.4" in fault
    assert loop.counters.get("plans_accepted") == 1


def test_plans_before_streaming_are_refused():
    loop = ClosedLoop()
    loop.run(0.05)
    decision = loop.streamer.on_plan(loop.plan(np.concatenate([START, np.zeros(6)]), 0.3, straight_move()),
                                     loop.wall_ns())
    assert not decision.accepted and decision.reason == "not_streaming"
    assert loop.counters.get("plans_rejected_not_streaming") == 1


def test_a_discontinuous_plan_is_counted_and_the_hold_goes_on(hovering_at_start):
    loop = hovering_at_start
    x0 = np.concatenate([np.array(START) + [0.05, 0, 0], np.zeros(6)])
    assert not loop.streamer.on_plan(loop.plan(x0, loop.now_s + 0.1, straight_move()), loop.wall_ns()).accepted
    loop.run(0.5)
    assert loop.counters.get("plans_rejected_discontinuous") == 1
    assert np.array_equal(loop.setpoints[-1].position_m, START)


def test_request_stop_hands_back_lands_and_stops_the_motors(hovering_at_start):
    loop = hovering_at_start
    loop.streamer.request_stop(loop.now_s)
    assert loop.streamer.phase == "settling"        # at rest already: the landing starts at the next tick
    loop.run(0.01)
    assert loop.streamer.phase == "landing"
    loop.run(1.6)
    assert loop.streamer.done
    assert loop.position[2] == 0.0 and not loop.vsim.simulator.vehicle.airborne
    for name in ("packets_notify_stop", "packets_hl_land", "packets_hl_stop"):
        assert loop.sim_counters.get(name) == 1
    assert loop.vsim.supervisor_state == "idle" and not loop.vsim.simulator.firmware.locked
    assert loop.vsim.simulator.vehicle.last_impact_mps < 0.3     # set down, not dropped


def test_a_vehicle_away_from_below_the_start_does_not_take_off():
    loop = ClosedLoop(initial=(1.5, 0.5, 0.0))
    loop.run(0.5)
    assert loop.streamer.phase == "wait_pose" and not loop.setpoints
    state, fault = loop.streamer.health(loop.now_s, loop.wall_ns())
    assert state == "starting" and "not below the start" in fault
    assert loop.sim_counters.get("packets_hl_takeoff") == 0
    loop.streamer.request_stop(loop.now_s)
    assert loop.streamer.done


def test_a_restarted_streamer_holds_the_vehicle_where_it_flies():
    loop = ClosedLoop(initial=(1.0, 1.0, 1.2), hovering=True)
    loop.run(0.05)
    assert loop.streamer.phase == "streaming" and loop.counters.get("resumed_in_flight") == 1
    loop.run(1.0)
    held = loop.setpoints[-1].position_m
    assert np.linalg.norm(held - [1.0, 1.0, 1.2]) < 0.005              # the first pose, mocap noise included
    assert np.linalg.norm(loop.position - [1.0, 1.0, 1.2]) < 0.01
    assert loop.sim_counters.get("packets_hl_takeoff") == 0 and loop.vsim.supervisor_state == "tracking"


def test_stale_mocap_is_reported(hovering_at_start):
    loop = hovering_at_start
    loop.mocap_on = False
    loop.run(0.3)
    state, fault = loop.streamer.health(loop.now_s, loop.wall_ns())
    assert state == "degraded" and "mocap stale" in fault
    loop.mocap_on = True
    loop.run(0.05)
    assert loop.streamer.health(loop.now_s, loop.wall_ns()) == ("ok", "")


@pytest.mark.parametrize("step_s", [-0.5, 0.5, -5.0, 5.0, 3600.0])
def test_a_wall_clock_step_never_steps_the_setpoints(hovering_at_start, step_s):
    loop = hovering_at_start
    msg = loop.plan(np.concatenate([START, np.zeros(6)]), loop.now_s, straight_move())
    assert loop.streamer.on_plan(msg, loop.wall_ns()).accepted
    before = loop.streamer.tick(loop.now_s, loop.wall_ns())
    loop.now_s += 0.01
    after = loop.streamer.tick(loop.now_s, loop.wall_ns(loop.now_s + step_s))
    step = float(np.linalg.norm(after.position_m - before.position_m))
    assert step <= 1.4 * 0.01 + 0.005, step
    assert loop.counters.get("wall_clock_steps") == 1
    state, fault = loop.streamer.health(loop.now_s, loop.wall_ns(loop.now_s + step_s))
    assert state == "degraded" and "wall clock" in fault
    # the next plan stamped by the stepped clock: a small step waits until it is slewed away (at 5 %), a large one
    # was taken at once, so that the plan is flown now (no hold for the hours a slew would take)
    loop.now_s += 0.01
    large = abs(step_s) > 1.0
    x0 = np.concatenate([START, np.zeros(6)])           # (a small step refuses the plan for its time first)
    if large:       # the reference in the new time base: braking from the last setpoint
        sample = loop.streamer.buffer.sample(loop.streamer.buffer.seconds(loop.wall_ns(loop.now_s + step_s)))
        x0 = np.concatenate([sample.position_m, sample.velocity_mps, sample.acceleration_mps2])
    stamped = Trajectory(stamp_ns=loop.wall_ns(loop.now_s + step_s), seq=2, plan_id=2, epoch_ns=WALL0_NS - 10 ** 10,
                          t0_ns=loop.wall_ns(loop.now_s + step_s), dt_s=0.05, x0=x0, jerk_mps3=straight_move(),
                          committed_stages=2, method="hf", solve_ms=1.0, x0_source="reference")
    decision = loop.streamer.on_plan(stamped, loop.wall_ns(loop.now_s + step_s), loop.now_s)
    assert decision.accepted == large, decision
    if large:       # taken up: the health no longer speaks of the clock
        assert "wall clock" not in loop.streamer.health(loop.now_s, loop.wall_ns(loop.now_s + step_s))[1]


def test_flight_config_is_validated():
    with pytest.raises(InputError) as info:
        FlightConfig(start_m=(0.0, 0.0, 0.05))
    assert info.value.field == "start_m"
    with pytest.raises(InputError):
        FlightConfig(start_m=(0.0, float("nan"), 1.0))
    with pytest.raises(InputError):
        FlightConfig(start_m=START, takeoff_duration_s=0.0)
    with pytest.raises(InputError):
        Streamer("config", None, None, WALL0_NS)


def test_the_plan_held_already_said_again_changes_nothing(hovering_at_start):
    """The validator repeats its accepted record after a continuity refusal; by then the plan may be stale."""
    loop = hovering_at_start
    msg = loop.plan(np.concatenate([START, np.zeros(6)]), loop.now_s + 0.2, straight_move())
    assert loop.streamer.on_plan(msg, loop.wall_ns()).accepted
    loop.run(1.0)
    before = loop.streamer.buffer.sample(loop.now_s + 0.5)
    assert loop.streamer.on_plan(msg, loop.wall_ns()).accepted
    after = loop.streamer.buffer.sample(loop.now_s + 0.5)
    assert np.array_equal(before.position_m, after.position_m) and before.plan_id == after.plan_id
    assert loop.counters.get("repeated_plans") == 1 and loop.counters.get("plans_accepted") == 1
    assert loop.counters.get("plans_rejected_stale") == 0


def test_a_plan_for_the_far_future_is_refused_and_the_next_real_plan_flies(hovering_at_start):
    loop = hovering_at_start
    hostile = loop.plan(np.concatenate([START, np.zeros(6)]), loop.now_s + 3600.0, straight_move(), plan_id=9)
    decision = loop.streamer.on_plan(hostile, loop.wall_ns())
    assert not decision.accepted and decision.reason == "future"
    real = loop.plan(np.concatenate([START, np.zeros(6)]), loop.now_s + 0.1, straight_move(), plan_id=10)
    assert loop.streamer.on_plan(real, loop.wall_ns()).accepted        # no latch


def test_a_measured_start_far_from_the_vehicle_is_refused(hovering_at_start):
    loop = hovering_at_start
    far = loop.plan(np.concatenate([np.add(START, [0.3, 0.0, 0.0]), np.zeros(6)]), loop.now_s + 0.1, straight_move(),
                    source="measured")
    decision = loop.streamer.on_plan(far, loop.wall_ns())
    assert not decision.accepted and decision.reason == "measured_start"
    near = loop.plan(np.concatenate([loop.position, np.zeros(6)]), loop.now_s + 0.1, straight_move(), plan_id=2,
                     source="measured")
    assert loop.streamer.on_plan(near, loop.wall_ns()).accepted


def test_teleported_poses_reach_neither_the_vehicle_nor_the_streamer(hovering_at_start):
    loop = hovering_at_start
    latest = loop.poses[-1]
    teleport = dataclasses.replace(latest, capture_ns=latest.capture_ns + 1, seq=latest.seq + 1,
                                   position_m=latest.position_m + [1.0, 0.0, 0.0])
    sent = len(loop.link.pending)
    loop.streamer.on_pose(teleport, loop.now_s)
    assert loop.counters.get("poses_refused_teleport") == 1 and len(loop.link.pending) == sent
    loop.streamer.on_pose(latest, loop.now_s)                           # a replay
    assert loop.counters.get("poses_refused_non_monotone") == 1
    loop.run(0.1)
    assert loop.streamer.health(loop.now_s, loop.wall_ns()) == ("ok", "")


def test_a_setpoint_step_the_limits_cannot_make_is_refused_and_the_reference_brakes(hovering_at_start):
    loop = hovering_at_start
    msg = loop.plan(np.concatenate([START, np.zeros(6)]), loop.now_s, straight_move())
    assert loop.streamer.on_plan(msg, loop.wall_ns()).accepted
    loop.run(0.3)
    before = loop.setpoints[-1]
    # corrupt the buffered future behind the buffer's checks: the last line must still hold
    buffer = loop.streamer.buffer
    seg = buffer._segments
    buffer._segments = type(seg)(seg.t0_s, seg.dt_s, seg.x0 + np.array([0.5] + [0.0] * 8), seg.jerk)
    loop.run(0.01)
    after = loop.setpoints[-1]
    assert loop.counters.get("setpoint_steps_refused") == 1
    assert np.linalg.norm(after.position_m - before.position_m) <= 1.4 * 0.01 + 0.005
    assert after.mode == "brake"


def test_a_plan_the_validator_would_refuse_is_not_flown():
    """The streamer certifies every plan itself (limits, workspace, obstacles, braking tail): an accepted record
    that the validator never issued, through a box of the arena, is refused."""
    arena = load_scene(Path(__file__).resolve().parents[1] / "scenes" / "arena.toml")
    start = np.array([1.5, 1.5, 0.8])          # clear of the arena's boxes (the other tests' START is in one)
    loop = ClosedLoop(initial=(1.5, 1.5, 0.0), geometry=ValidatorGeometry.from_scene(arena), start_m=tuple(start))
    loop.run(2.5)
    assert loop.streamer.phase == "streaming"
    box_centre = 0.5 * (arena.obstacles_lo[0] + arena.obstacles_hi[0])
    toward = np.zeros((36, 3))
    into_box = loop.plan(np.concatenate([start, np.zeros(6)]), loop.now_s + 0.1, toward, plan_id=3)
    into_box = dataclasses.replace(into_box, x0=np.concatenate([box_centre, np.zeros(6)]))
    decision = loop.streamer.on_plan(into_box, loop.wall_ns())
    assert not decision.accepted and decision.reason == "uncertified" and "obstacles" in decision.detail
    fine = loop.plan(np.concatenate([start, np.zeros(6)]), loop.now_s + 0.1, -straight_move(), plan_id=4)
    assert loop.streamer.on_plan(fine, loop.wall_ns()).accepted
