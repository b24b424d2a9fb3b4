"""A closed-loop flight of the whole stack in which every pose comes through the motion-capture bridge: mocap_sim
simulates the vehicle and streams it as an OptiTrack server (NatNet 3.1 over UDP on loopback, in a Y-up frame with
an offset origin, as Motive's default frame would be), `python -m hfmpc.services.mocap --type optitrack` reads it
through libmotioncapture and publishes the poses; the streamer forwards them to the simulated vehicle as extpose.
The paper's mocap path, on a real wire, in the loop (`deploy/run_all.sh --mocap motioncapture`)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fault_rig import assert_flight_succeeded, fly
from recording import Recording
from hfmpc.services.stack_config import MocapBridge

pytestmark = pytest.mark.process

VEHICLES = """schema = 1
[vehicles.cf1]
backend = "sim"
uri = "udp://127.0.0.1:19850"
rigid_body = "crazyflie-7"
[vehicles.cf1.mocap_to_scene]
translation_m = [2.0, -1.0, 0.0]
rotation_xyzw = [0.7071068, 0.0, 0.0, 0.7071068]
"""


def nothing(_stack, _watch, _log) -> None:
    return None


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("mocap_flight")
    vehicles = log_dir / "vehicles.toml"
    vehicles.write_text(VEHICLES)
    return fly(log_dir, nothing, vehicles_path=vehicles, mocap=MocapBridge(latency_ms=4.0))


def test_the_flight_through_the_bridge_reaches_the_goal_and_every_process_exits_0(flight):
    assert_flight_succeeded(flight)
    assert flight.ok, flight.describe()
    assert set(flight.summary["exit_codes"]) == {"recorder", "field", "validator", "mocap_sim", "mocap", "crazyflie",
                                                 "planner"}
    assert set(flight.summary["exit_codes"].values()) == {0}, flight.summary["exit_codes"]


def test_every_pose_came_through_the_bridge_in_scene_coordinates(flight):
    rec = Recording(flight.mcap)
    bridge = rec.statuses("mocap")
    assert bridge and bridge[-1].state == "stopping", [s.state for s in bridge[-3:]]
    published = bridge[-1].counters["poses_published"]
    assert len(rec.poses) >= 0.95 * published > 0, (len(rec.poses), published)
    # mocap_sim streamed over NatNet only: it published no pose of its own.
    assert all(p.stamp_ns - p.capture_ns == 4_000_000 for _t, p in rec.poses)
    refused = {k: v for k, v in bridge[-1].counters.items() if k in ("teleport", "non_monotone", "outside_workspace")}
    assert set(refused.values()) == {0}, refused
    # The vehicle took off from the scene's start: the first poses are at its floor point, in scene coordinates,
    # level (the Y-up frame and the offset undone).
    first = rec.poses[0][1]
    start = rec.statuses("crazyflie")
    assert start
    np.testing.assert_allclose(first.position_m[:2], [-1.5, -1.5], atol=0.01)
    assert abs(first.position_m[2]) < 0.02
    up = Rotation.from_quat(first.orientation_xyzw).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(up, [0.0, 0.0, 1.0], atol=0.02)
    # The bridge's velocity follows the motion: at cruise it agrees with the positions' own difference.
    capture, positions = rec.pose_array()
    velocities = np.array([p.velocity_mps for _t, p in rec.poses])
    moving = np.linalg.norm(velocities, axis=1) > 0.5
    assert moving.sum() > 100
    slope = np.gradient(positions, capture * 1e-9, axis=0)
    assert np.median(np.linalg.norm(velocities[moving] - slope[moving], axis=1)) < 0.1
