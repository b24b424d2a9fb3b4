"""The motion-capture bridge as a process (`python -m hfmpc.services.mocap`) on loopback Zenoh:
- against libmotioncapture's `mock` backend: each vehicle of a vehicles file on its own key at the system's rate,
  at its start in scene coordinates, latency-corrected, one gated out for lying outside the workspace, each with its
  own Status and liveliness;
- against mocap_sim streaming its vehicle over NatNet (the paper's OptiTrack path on a real wire, read by
  libmotioncapture's optitrack backend): the pose in scene coordinates through a Y-up frame, the system's rate, and
  a blackout counted as tracking lost, never published.
"""
from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh
from scipy.spatial.transform import Rotation

from hfmpc.common.messages import Pose, Status
from hfmpc.common.resources import shipped_scene
from hfmpc.common.scene import load_scene
from hfmpc.services.stack_config import free_udp_port
from loopback import Received, free_endpoint, listening_session
from service_process import ServiceProcess, wait_for

pytestmark = pytest.mark.process

ARENA = load_scene(shipped_scene("arena"))
Y_UP = "[0.7071068, 0.0, 0.0, 0.7071068]"
VEHICLES = f"""schema = 1
[vehicles.cf1]
backend = "sim"
uri = "udp://127.0.0.1:19850"
rigid_body = "body-one"
yaw_deg = 45.0
[vehicles.cf1.mocap_to_scene]
translation_m = [0.5, -0.25, 0.0]
rotation_xyzw = {Y_UP}
[vehicles.cf2]
backend = "sim"
uri = "udp://127.0.0.1:19851"
rigid_body = "body-two"
start_m = [1.0, 1.5, 0.8]
"""


def test_mock_bodies_are_published_per_vehicle_at_their_starts_at_the_system_rate(tmp_path):
    vehicles = tmp_path / "vehicles.toml"
    vehicles.write_text(VEHICLES)
    at = free_endpoint()
    with listening_session(at) as session:
        poses = {v: Received(session, f"hfmpc/{v}/mocap/pose", Pose) for v in ("cf1", "cf2")}
        status = {v: Received(session, f"hfmpc/{v}/mocap/status", Status) for v in ("cf1", "cf2")}
        alive: list[str] = []
        session.liveliness().declare_subscriber(
            "hfmpc/*/mocap/alive", lambda s: s.kind == zenoh.SampleKind.PUT and alive.append(str(s.key_expr)))
        with ServiceProcess("mocap", ["--type", "mock", "--vehicles", str(vehicles), "--option", "frequency=120",
                                      "--latency-ms", "7", "--connect", at], tmp_path / "mocap.log") as bridge:
            wait_for(lambda: len(poses["cf1"].pull()) > 30 and len(poses["cf2"].pull()) > 30, "poses of both",
                     [bridge])
            t0 = time.time()
            n0 = {v: len(poses[v].pull()) for v in poses}
            time.sleep(2.0)
            rate = {v: (len(poses[v].pull()) - n0[v]) / (time.time() - t0) for v in poses}
            wait_for(lambda: any(s.state == "ok" for s in status["cf2"].pull()), "cf2's Status ok",
                     [bridge])
            assert bridge.stop() == 0, bridge.output()
        time.sleep(0.2)
        got = {v: poses[v].pull() for v in poses}
        final = [s for s in status["cf2"].pull() if s.state == "stopping"]
    assert sorted(alive) == ["hfmpc/cf1/mocap/alive", "hfmpc/cf2/mocap/alive"]
    for v in poses:
        # The mock paces itself by sleeping 1/frequency after each frame (below 120 Hz by its own work); the
        # NatNet test below holds the bridge to a system's absolute-deadline rate.
        assert 85 <= rate[v] <= 121, (v, rate[v])
        for pose in got[v]:
            assert pose.stamp_ns - pose.capture_ns == 7_000_000      # the configured latency, taken off
            assert not pose.velocity_mps.any()
    cf1, cf2 = got["cf1"][-1], got["cf2"][-1]
    np.testing.assert_allclose(cf1.position_m, ARENA.starts[0], atol=1e-5)     # through the Y-up frame
    assert Rotation.from_quat(cf1.orientation_xyzw).as_euler("zyx", degrees=True)[0] == pytest.approx(45.0, abs=1e-3)
    np.testing.assert_allclose(cf2.position_m, [1.0, 1.5, 0.8], atol=1e-6)
    assert [p.seq for p in got["cf1"]] == sorted(p.seq for p in got["cf1"])
    assert final and final[-1].counters["poses_published"] >= len(got["cf2"]) - 1
    assert final[-1].counters["awaiting_velocity"] == 1 and final[-1].counters["tracking_lost"] == 0


def test_a_body_outside_the_workspace_is_gated_and_counted_not_published(tmp_path):
    at = free_endpoint()
    with listening_session(at) as session:
        poses = Received(session, "hfmpc/cf1/mocap/pose", Pose)
        status = Received(session, "hfmpc/cf1/mocap/status", Status)
        with ServiceProcess("mocap", ["--type", "mock", "--option", "rigid_bodies=cf1(9.0,0.0,1.0,1,0,0,0)",
                                      "--connect", at], tmp_path / "mocap.log") as bridge:
            wait_for(lambda: any(s.counters.get("outside_workspace", 0) > 50 for s in status.pull()),
                     "outside_workspace refusals", [bridge])
            states = {s.state for s in status.pull()}
            assert bridge.stop() == 0, bridge.output()
        got = poses.pull()
    assert got == [] and "degraded" in states


def test_bad_flags_are_one_line_errors(tmp_path):
    for args, needle in ((["--type", "optitrack"], "--host"),
                         (["--type", "mock", "--vehicles", str(tmp_path / "none.toml")], "vehicles="),
                         (["--type", "mock", "--option", "frequency"], "--option="),
                         (["--type", "mock", "--latency-ms", "-3"], "--latency-ms=")):
        with ServiceProcess("mocap", args, tmp_path / "bad.log") as bridge:
            code = bridge.proc.wait(timeout=30)
        lines = bridge.output().strip().splitlines()
        assert code == 2 and len(lines) == 1 and needle in lines[0], (args, bridge.output())
        (tmp_path / "bad.log").unlink()


def test_mocap_sim_over_natnet_is_read_back_by_the_optitrack_backend(tmp_path):
    vehicles = tmp_path / "vehicles.toml"
    vehicles.write_text(VEHICLES)
    at = free_endpoint()
    command_port, data_port = free_udp_port(), free_udp_port()
    initial = [0.2, -0.4, 0.0]
    with listening_session(at) as session:
        poses = Received(session, "hfmpc/cf1/mocap/pose", Pose)
        status = Received(session, "hfmpc/cf1/mocap/status", Status)
        sim_args = ["--udp", f"127.0.0.1:{free_udp_port()}", "--initial", ",".join(map(str, initial)),
                    "--natnet", f"127.0.0.1:{command_port}", "--natnet-data-port", str(data_port),
                    "--vehicles", str(vehicles), "--blackout", "5.0:0.5", "--connect", at]
        with ServiceProcess("mocap_sim", sim_args, tmp_path / "mocap_sim.log") as sim, \
                ServiceProcess("mocap", ["--type", "optitrack", "--host", "127.0.0.1", "--option",
                                         f"port_command={command_port}", "--vehicles", str(vehicles),
                                         "--latency-ms", "4", "--connect", at], tmp_path / "mocap.log") as bridge:
            wait_for(lambda: len(poses.pull()) > 120, "poses through NatNet", [sim, bridge])
            wait_for(lambda: any(s.counters.get("tracking_lost", 0) >= 40 for s in status.pull()),
                     "the blackout counted as tracking lost", [sim, bridge], timeout_s=20.0)
            time.sleep(0.5)
            assert bridge.stop() == 0, bridge.output()
            assert sim.stop() == 0, sim.output()
            got = poses.pull()
    assert all(p.stamp_ns - p.capture_ns == 4_000_000 for p in got)
    positions = np.array([p.position_m for p in got])
    np.testing.assert_allclose(positions.mean(axis=0), initial, atol=2e-3)     # scene frame, through Y-up
    level = Rotation.from_quat(got[-1].orientation_xyzw).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(level, [0.0, 0.0, 1.0], atol=0.02)
    stamps = np.array([p.stamp_ns for p in got]) * 1e-9
    gaps = np.diff(stamps)
    assert np.median(gaps) == pytest.approx(1 / 120, rel=0.15)
    assert 0.45 <= gaps.max() <= 0.7, gaps.max()        # the blackout, and nothing published through it
