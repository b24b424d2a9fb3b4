"""`python -m hfmpc.services.mocap_sim` and `python -m hfmpc.services.crazyflie --backend sim` as real processes on loopback
Zenoh (scouting off, explicit free ports) and a free UDP port: the test publishes an accepted plan and watches the
poses — the simulated vehicle takes off, follows the plan, hovers when its horizon runs out — then kills the
streamer with SIGKILL and watches the simulated firmware level out after 0.5 s and cut the motors after 2 s."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hfmpc.common.messages import Pose, Setpoint, Status, Trajectory, encode
from hfmpc.common.trajectory import Segments
from hfmpc.services.stack_config import free_udp_port
from loopback import Received, free_endpoint, listening_session
from service_process import REPO, ServiceProcess, wait_for

START = (-1.5, 1.5, 0.8)      # clear of the arena's boxes, along the whole test move
# At rest at the start, as the plan's x0 assumes: within the hover's own jitter once the takeoff has settled
# (measured at 0.5 s and later: <= 2.6 mm, <= 17 mm/s, a median 8 mm/s).
HOVER_TOLERANCE_M = 0.0025
HOVER_SPEED_MPS = 0.015


class Vehicle:
    """The two processes and the test's view of the keys."""

    def __init__(self, tmp_path: Path, takeoff_s: float = 1.0, land_s: float = 2.0):
        self.endpoint = free_endpoint()
        sim_endpoint = free_endpoint()
        udp = free_udp_port()
        self.session = listening_session(self.endpoint)
        self.poses = Received(self.session, "hfmpc/cf1/mocap/pose", Pose)
        self.setpoints = Received(self.session, "hfmpc/cf1/crazyflie/setpoint", Setpoint)
        self.sim_status = Received(self.session, "hfmpc/cf1/mocap_sim/status", Status)
        self.cf_status = Received(self.session, "hfmpc/cf1/crazyflie/status", Status)
        common = ["--log-level", "info"]
        self.mocap_sim = ServiceProcess(
            "mocap_sim", ["--udp", f"127.0.0.1:{udp}", "--initial=-1.5,1.5,0", "--listen", sim_endpoint,
                          "--connect", self.endpoint, *common], tmp_path / "mocap_sim.log")
        self.crazyflie = ServiceProcess(
            "crazyflie", ["--backend", "sim", "--scene", str(REPO / "scenes" / "arena.toml"),
                          "--uri", f"udp://127.0.0.1:{udp}", f"--start={','.join(map(str, START))}",
                          "--takeoff-duration", str(takeoff_s), "--land-duration", str(land_s),
                          "--connect", self.endpoint, "--connect", sim_endpoint, *common], tmp_path / "crazyflie.log")

    def wait_for(self, predicate, what: str, timeout_s: float = 10.0) -> None:
        """Until `predicate()` holds, both processes running."""
        wait_for(predicate, what, [self.mocap_sim, self.crazyflie], timeout_s)

    def first_setpoint(self) -> Setpoint:
        self.wait_for(self.setpoints.pull, "a streamed setpoint", timeout_s=40.0)
        return self.setpoints.pull()[0]

    def wait_hovering(self) -> None:
        """Until the newest pose is at rest at the start (the takeoff's end settled into the streamed hold)."""
        def hovering() -> bool:
            poses = self.poses.pull()
            return bool(poses) and np.linalg.norm(poses[-1].position_m - START) < HOVER_TOLERANCE_M \
                and np.linalg.norm(poses[-1].velocity_mps) < HOVER_SPEED_MPS
        self.wait_for(hovering, "a settled hover at the start")

    def wait_pose_after(self, t_s: float, what: str, processes: list[ServiceProcess]) -> None:
        """Until a pose captured after wall time `t_s` has come (every earlier one has: one publisher, in order)."""
        wait_for(lambda: any(seconds(p.capture_ns) > t_s for p in self.poses.pull()[-1:]), what, processes,
                 max(0.0, t_s - time.time()) + 10.0)

    def close(self) -> None:
        self.crazyflie.close()
        self.mocap_sim.close()
        self.session.close()


def straight_move(j: float = 1.0 / 0.45 ** 2) -> np.ndarray:
    """0.9 m along +x, rest to rest, peak speed 1 m/s, 36 stages of 0.05 s."""
    return np.array([[j, 0, 0]] * 9 + [[-j, 0, 0]] * 18 + [[j, 0, 0]] * 9)


def seconds(ns: int) -> float:
    return ns * 1e-9


def tilt_rad(q: np.ndarray) -> float:
    x, y, _z, _w = q
    return float(np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0)))   # angle of body z from world z


@pytest.mark.process
def test_simulated_vehicle_follows_a_plan_hovers_and_falls_when_the_streamer_dies(tmp_path):
    vehicle = Vehicle(tmp_path)
    try:
        first = vehicle.first_setpoint()
        assert first.mode == "hold" and first.plan_id == -1 and np.allclose(first.position_m, START)
        vehicle.wait_hovering()
        now_ns = time.time_ns()
        t0_ns = now_ns + 200_000_000
        x0 = np.concatenate([START, np.zeros(6)])
        plan = Trajectory(stamp_ns=now_ns, seq=0, plan_id=1, epoch_ns=now_ns - 5 * 10 ** 9, t0_ns=t0_ns, dt_s=0.05,
                          x0=x0, jerk_mps3=straight_move(), committed_stages=2, method="hf", solve_ms=1.0,
                          x0_source="reference")
        vehicle.session.put("hfmpc/cf1/validator/accepted", encode(plan))
        reference = Segments.from_plan(x0, seconds(t0_ns), 0.05, plan.jerk_mps3)
        end = reference.end_state()[:3]
        vehicle.wait_pose_after(reference.end_s + 1.3, "poses 1.3 s past the plan's horizon",
                                [vehicle.mocap_sim, vehicle.crazyflie])

        # --- it followed the plan
        poses = vehicle.poses.pull()
        during = [p for p in poses if reference.start_s <= seconds(p.capture_ns) <= reference.end_s]
        errors = np.array([np.linalg.norm(p.position_m - reference.sample(seconds(p.capture_ns))[0]) for p in during])
        rms, worst = float(np.sqrt((errors ** 2).mean())), float(errors.max())
        print(f"\nprocess-level tracking of a 1 m/s move: RMS {rms * 100:.2f} cm, max {worst * 100:.2f} cm "
              f"over {len(errors)} poses")
        assert len(errors) > 150                         # 1.8 s of 120 Hz poses, a few may be late
        assert rms < 0.04 and worst < 0.08
        # --- and hovers at the end of the horizon, streaming the hold
        setpoints = vehicle.setpoints.pull()
        tracked = [s for s in setpoints if s.plan_id == 1 and s.mode == "track"]
        assert len(tracked) > 150
        hold = [s for s in setpoints if seconds(s.t_ns) > reference.end_s + 0.05]
        assert hold and all(s.mode == "hold" and np.array_equal(s.position_m, end) for s in hold)
        settled = [p for p in poses if seconds(p.capture_ns) > reference.end_s + 0.9]
        assert settled and max(np.linalg.norm(p.position_m - end) for p in settled) < 0.02
        statuses = vehicle.cf_status.pull()
        assert any(s.state == "degraded" and "plan 1 ran out" in s.fault for s in statuses), statuses[-3:]
        intervals_ms = np.diff([s.t_ns for s in setpoints]) * 1e-6
        print(f"setpoint period: median {np.median(intervals_ms):.3f} ms, "
              f"p99 |period - 10 ms| {np.percentile(np.abs(intervals_ms - 10.0), 99):.3f} ms")

        # --- the streamer dies: level-out after 0.5 s, motors off after 2 s, it falls
        last_setpoint_s = seconds(setpoints[-1].t_ns)
        vehicle.crazyflie.send_signal(signal.SIGKILL)
        killed_s = time.time()

        def first_status(fragment: str) -> float | None:
            return min((seconds(s.stamp_ns) for s in vehicle.sim_status.pull() if fragment in s.fault), default=None)
        wait_for(lambda: all(first_status(f) is not None for f in ("level-out", "motors off", "locked")),
                 "the simulator's level-out, motors-off and on-the-floor reports", [vehicle.mocap_sim], timeout_s=10.0)
        vehicle.wait_pose_after(first_status("locked") + 0.6, "half a second of poses on the floor",
                                [vehicle.mocap_sim])

        level_out_s, motors_off_s, locked_s = first_status("level-out"), first_status("motors off"), \
            first_status("locked")
        print(f"after the kill: level-out +{level_out_s - last_setpoint_s:.3f} s, motors off "
              f"+{motors_off_s - last_setpoint_s:.3f} s, on the floor +{locked_s - last_setpoint_s:.3f} s "
              f"(after the last setpoint)")
        # lower bounds are the firmware's timings; the upper ones leave room for a loaded machine
        assert 0.5 <= level_out_s - last_setpoint_s < 0.75
        assert 2.0 <= motors_off_s - last_setpoint_s < 2.25
        assert motors_off_s < locked_s < motors_off_s + 0.8
        poses = vehicle.poses.pull()
        levelled = [p for p in poses if level_out_s + 0.3 <= seconds(p.capture_ns) <= motors_off_s - 0.05]
        assert levelled
        assert all(abs(p.position_m[2] - end[2]) < 0.03 and tilt_rad(p.orientation_xyzw) < 0.03 for p in levelled)
        down = [p for p in poses if seconds(p.capture_ns) > locked_s + 0.1]
        assert down and all(abs(p.position_m[2]) < 0.005 for p in down)
        assert killed_s < level_out_s
        assert vehicle.mocap_sim.alive()                 # the simulator itself keeps running
    finally:
        vehicle.close()


@pytest.mark.process
def test_sigterm_lands_the_vehicle_and_exits_cleanly(tmp_path):
    vehicle = Vehicle(tmp_path, takeoff_s=0.5, land_s=1.0)
    try:
        vehicle.first_setpoint()
        # the stop comes while the vehicle still rises into the hold after its fast takeoff (~5 cm below, 0.2 m/s)
        vehicle.wait_for(lambda: len(vehicle.setpoints.pull()) >= 30, "0.3 s of streamed setpoints")
        terminated_ns = time.time_ns()
        assert vehicle.crazyflie.stop(timeout_s=15) == 0, vehicle.crazyflie.output()
        vehicle.wait_pose_after(time.time(), "a pose after the streamer's exit", [vehicle.mocap_sim])
        poses = vehicle.poses.pull()
        assert abs(poses[-1].position_m[2]) < 0.005                 # on the floor ...
        low = [p for p in poses if p.capture_ns > terminated_ns and 0.005 < p.position_m[2] < 0.3]
        assert low and low[-1].velocity_mps[2] > -0.6              # ... set down by the land, not dropped (~ -4 m/s)
        statuses = vehicle.sim_status.pull()
        assert statuses and not any("locked" in s.fault for s in statuses)
        assert any(s.state == "stopping" for s in vehicle.cf_status.pull())
    finally:
        vehicle.close()


@pytest.mark.process
@pytest.mark.parametrize("module, argv, fragment", [
    ("hfmpc.services.crazyflie", ["--backend", "sim", "--scene", "scenes/arena.toml", "--start", "1,2"], "--start"),
    ("hfmpc.services.crazyflie", ["--backend", "sim", "--scene", "scenes/arena.toml", "--start", "0,0,1", "--uri", "radio://0/80/2M"], "--uri"),
    ("hfmpc.services.mocap_sim", ["--initial", "0,0,-1"], "floor"),
    ("hfmpc.services.mocap_sim", ["--blackout", "3"], "--blackout"),
])
def test_bad_flags_exit_2_with_one_line(module, argv, fragment):
    proc = subprocess.run([sys.executable, "-m", module, *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], lines
