"""hfmpc.services.flight_summary on synthetic MCAP logs written by the real recorder (McapRecorder): known plans (a
constant-velocity reference, p(t) = p0 + v·t, chained plan to plan), poses displaced from it by known errors, known
verdicts, QP times and Status counters → exact tracking error, rejected counts, QP stats, missed deadlines; a pose
inside an obstacle → collision."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hfmpc.common.geometry import clearance
from hfmpc.common.messages import Pose, Status, Trajectory, Verdict, encode
from hfmpc.common.reference import plan_tail
from hfmpc.common.scene import Scene, load_scene
from hfmpc.common.topics import render, status_key
from hfmpc.services.flight_summary import flight_summary
from hfmpc.services.recorder.recorder import McapRecorder

ARENA = Path(__file__).resolve().parents[1] / "scenes" / "arena.toml"
EPOCH_NS = 1_800_000_000_000_000_000
PERIOD_NS = 100_000_000
DT_S = 0.05
STAGES = 12
PLANS = 10
VELOCITY = np.array([0.2, 0.0, 0.0])            # slow enough for the goal dwell (≤ 0.3 m/s)
POSE_PERIOD_NS = 8_333_333
SOLVE_MS = np.arange(1.0, 14.0)                 # 13 candidates: 10 accepted, 3 rejected
REJECTED = 3
# Errors of the poses, cycled: magnitudes along a fixed set of unit directions.
ERRORS_M = np.array([0.01, 0.02, 0.04, 0.0, 0.03])
DIRECTIONS = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [0.6, 0.8, 0.0], [0.0, -0.6, 0.8]])


@pytest.fixture(scope="module")
def scene() -> Scene:
    return load_scene(ARENA)


def p0(scene: Scene) -> np.ndarray:
    """The reference starts 0.2 m before the goal centre and crosses it: inside the goal ball throughout."""
    return np.asarray(scene.goal.center, dtype=float) - np.array([0.2, 0.0, 0.0])


def reference_position(scene: Scene, t_ns: int) -> np.ndarray:
    return p0(scene) + VELOCITY * (t_ns - EPOCH_NS) * 1e-9


def plan(scene: Scene, k: int, seq: int) -> Trajectory:
    t0 = EPOCH_NS + k * PERIOD_NS
    x0 = np.concatenate([reference_position(scene, t0), VELOCITY, np.zeros(3)])
    return Trajectory(stamp_ns=t0 - PERIOD_NS, seq=seq, plan_id=1000 + seq, epoch_ns=EPOCH_NS, t0_ns=t0, dt_s=DT_S,
                      x0=x0, jerk_mps3=np.zeros((STAGES, 3)), committed_stages=2, method="hf",
                      solve_ms=float(SOLVE_MS[seq]), x0_source="reference")


def pose(capture_ns: int, position: np.ndarray, seq: int) -> Pose:
    return Pose(stamp_ns=capture_ns + 4_000_000, seq=seq, capture_ns=capture_ns, position_m=position,
                orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]), velocity_mps=VELOCITY.copy())


def status(service: str, stamp_ns: int, seq: int, **counters: int) -> Status:
    return Status(stamp_ns=stamp_ns, seq=seq, service=service, state="ok", counters=counters, fault="")


T_LAST_NS = EPOCH_NS + (PLANS - 1) * PERIOD_NS + round(STAGES * DT_S * 1e9)     # end of the last plan


def pose_times() -> np.ndarray:
    return np.arange(EPOCH_NS, T_LAST_NS + 1, POSE_PERIOD_NS, dtype=np.int64)


def write_flight(path: Path, scene: Scene, intruder: np.ndarray | None = None,
                 teleport: np.ndarray | None = None, landed_at: np.ndarray | None = None) -> None:
    """The synthetic flight: 13 candidates (the 3rd, 7th and 11th rejected), their verdicts, the 10 accepted plans,
    poses on the reference plus ERRORS_M (and far-off poses outside the planned span, which must not count),
    Status of planner and streamer. `intruder`: from the middle of the span the poses drift at 2.5 m/s from the
    reference to this position and stay there (a crash into what is there: continuous, so the pose gate takes it).
    `landed_at`: the last pose (after the planned span) is there instead of the far-off landing pose."""
    v = "cf1"
    rejected_seqs = {2, 6, 10}
    with McapRecorder(path, scene) as rec:
        k = 0
        for seq in range(len(SOLVE_MS)):
            candidate = plan(scene, k, seq)
            log_ns = candidate.stamp_ns + 1_000_000
            rec.record(render("candidate", vehicle=v), encode(candidate), log_ns)
            accepted = seq not in rejected_seqs
            rec.record(render("verdict", vehicle=v), encode(Verdict(
                stamp_ns=log_ns + 1_000_000, seq=seq, plan_id=candidate.plan_id, accepted=accepted,
                failed=() if accepted else ("obstacle",), worst={}, check_ms=0.5)), log_ns + 2_000_000)
            if accepted:
                rec.record(render("accepted", vehicle=v), encode(candidate), log_ns + 2_000_000)
                k += 1
        assert k == PLANS
        # take-off and landing: seconds away, so that the pose gate takes them up again (no teleport)
        before, after = EPOCH_NS - 2 * 10 ** 9, T_LAST_NS + 2 * 10 ** 9
        far = np.array([-1.8, -1.8, 0.3])       # take-off / landing: far from the reference, outside the span
        times = pose_times()
        middle = len(times) // 2
        for i, t in enumerate([before, *times, after]):
            if t == after and landed_at is not None:
                position = landed_at
            elif t in (before, after):
                position = far
            elif teleport is not None and i - 1 == middle:
                position = teleport
            elif intruder is not None and i - 1 >= middle:
                on_reference = reference_position(scene, int(t))
                drift_m = 2.5 * (i - 1 - middle) * POSE_PERIOD_NS * 1e-9
                reach = min(1.0, drift_m / np.linalg.norm(intruder - on_reference))
                position = on_reference + reach * (intruder - on_reference)
            else:
                j = (i - 1) % len(ERRORS_M)
                position = reference_position(scene, int(t)) + ERRORS_M[j] * DIRECTIONS[j]
            rec.record(render("pose", vehicle=v), encode(pose(int(t), position, i)), int(t) + 5_000_000)
        end_ns = T_LAST_NS + 1_000_000_000
        rec.record(status_key(v, "planner"), encode(status("planner", EPOCH_NS, 0, missed_deadlines=7)), EPOCH_NS)
        rec.record(status_key(v, "planner"), encode(status("planner", end_ns, 1, missed_deadlines=2,
                                                            missions_completed=1)), end_ns)
        rec.record(status_key(v, "crazyflie"), encode(status("crazyflie", end_ns, 0, missed_deadlines=5)), end_ns)


@pytest.fixture(scope="module")
def clean_summary(scene, tmp_path_factory) -> dict:
    path = tmp_path_factory.mktemp("summary") / "flight.mcap"
    write_flight(path, scene)
    return flight_summary(path, scene)


def expected_errors() -> np.ndarray:
    n = len(pose_times())
    return ERRORS_M[np.arange(n) % len(ERRORS_M)]


def test_tracking_error_is_exact_over_the_planned_span(clean_summary):
    errors = expected_errors()
    tracking = clean_summary["tracking_error_m"]
    assert tracking["poses"] == len(errors)       # the far-off poses before and after the span are not counted
    assert tracking["rms"] == pytest.approx(float(np.sqrt(np.mean(errors ** 2))), abs=1e-12)
    assert tracking["max"] == pytest.approx(0.04, abs=1e-12)


def test_counts_qp_stats_and_deadlines(clean_summary):
    s = clean_summary
    assert s["candidates"] == len(SOLVE_MS) and s["accepted_plans"] == PLANS
    assert s["rejected_updates"] == REJECTED
    # 1..13 ms: median 7, p95 by linear interpolation 1 + 0.95·12, max 13
    assert s["qp_ms"] == pytest.approx({"median": 7.0, "p95": 12.4, "max": 13.0}, abs=1e-12)
    assert s["missed_deadlines"] == {"planner": 2, "crazyflie": 5}      # the last Status of each, not the first
    assert s["missions_completed"] == 1
    assert s["poses"] == len(pose_times()) + 2


def test_success_duration_and_planned_geometry(clean_summary, scene):
    s = clean_summary
    assert s["success"] is True and s["collision"] is False
    # The reference is inside the goal, slow and unaccelerated from its first instant: the dwell ends after 0.3 s.
    assert s["duration_s"] == pytest.approx(0.3, abs=1e-9)
    assert s["planned_path_length_m"] == pytest.approx(0.3 * np.linalg.norm(VELOCITY), abs=1e-9)
    t = np.linspace(EPOCH_NS, T_LAST_NS, 20001)
    line = p0(scene) + VELOCITY * ((t - EPOCH_NS) * 1e-9)[:, None]
    # past the last plan's horizon the reference is its braking tail (what the streamer flies), then rest
    tail = plan_tail(plan(scene, PLANS - 1, len(SOLVE_MS) - 1)).trajectory(0.0)
    assert tail.duration_s > 0.1
    braking = tail.sample(np.linspace(0.0, tail.end_s, 2001))[0]
    body = scene.vehicle.body_radius
    planned = clearance(np.concatenate([line, braking]), scene.obstacles_lo, scene.obstacles_hi,
                        scene.workspace_min, scene.workspace_max) - body
    assert s["min_planned_clearance_m"] == pytest.approx(float(planned.min()), abs=1e-6)
    assert s["min_measured_clearance_m"] > 0.0


def test_a_pose_inside_an_obstacle_is_a_collision(scene, tmp_path):
    box = 1      # straw-box-2
    centre = 0.5 * (scene.obstacles_lo[box] + scene.obstacles_hi[box])
    path = tmp_path / "flight.mcap"
    write_flight(path, scene, intruder=centre)
    s = flight_summary(path, scene)
    depth = float(np.min(0.5 * (scene.obstacles_hi[box] - scene.obstacles_lo[box])))
    assert s["collision"] is True and s["success"] is False
    assert s["min_measured_clearance_m"] == pytest.approx(-depth - scene.vehicle.body_radius, abs=1e-12)
    assert s["tracking_error_m"]["max"] > 1.0 and "pose_teleport" not in s["refused_in_log"]


def test_a_single_pose_teleported_into_an_obstacle_is_refused_and_reported(scene, tmp_path):
    """One pose in a box amid poses on the reference is no crash but a hostile (or broken) measurement: the pose
    gate refuses it, and the summary says so."""
    box = 1
    path = tmp_path / "flight.mcap"
    write_flight(path, scene, teleport=0.5 * (scene.obstacles_lo[box] + scene.obstacles_hi[box]))
    s = flight_summary(path, scene)
    assert s["collision"] is False and s["refused_in_log"].get("pose_teleport") == 1


def test_the_landing_is_summarised_and_one_onto_a_box_is_no_success(clean_summary, scene, tmp_path):
    landing = clean_summary["landing"]
    assert landing["final_position_m"] == [-1.8, -1.8, 0.3] and landing["on_floor"] is False
    assert landing["collision"] is False and landing["min_box_clearance_m"] > 0.0
    box = 1      # straw-box-2: down on its top
    top = np.array([*(0.5 * (scene.obstacles_lo[box] + scene.obstacles_hi[box]))[:2], scene.obstacles_hi[box][2]])
    path = tmp_path / "flight.mcap"
    write_flight(path, scene, landed_at=top)
    s = flight_summary(path, scene)
    assert s["landing"]["collision"] is True and s["success"] is False and s["collision"] is False
    assert s["landing"]["min_box_clearance_m"] == pytest.approx(-scene.vehicle.body_radius)
    floor = np.array([1.5, -1.5, 0.0])
    write_flight(path, scene, landed_at=floor)
    s = flight_summary(path, scene)
    assert s["landing"]["on_floor"] is True and s["landing"]["collision"] is False and s["success"] is True


def test_no_accepted_plan_is_no_success(scene, tmp_path):
    path = tmp_path / "flight.mcap"
    with McapRecorder(path, scene) as rec:
        rec.record(render("pose", vehicle="cf1"), encode(pose(EPOCH_NS, p0(scene), 0)), EPOCH_NS)
    s = flight_summary(path, scene)
    assert s["success"] is False and s["accepted_plans"] == 0 and s["poses"] == 1
    assert "no accepted plan" in s["reason"]
