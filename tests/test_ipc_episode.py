"""Adapted IPC episodes end to end: structured3d sample starts succeed, the report has run_episode's keys, and
`hfmpc sim --method ipc` writes the docs/reference.md json/traj (metrics recomputable from the traj file alone)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.metrics import episode_metrics
from hfmpc.common.scene import load_scene
from hfmpc.common.trajectory import Segments
from hfmpc.services import cli_sim
from hfmpc.services.field.build import build_field
from hfmpc.services.planner.episode import run_episode
from hfmpc.services.planner.ipc.episode import IpcEpisodeConfig, run_ipc_episode

SCENES = Path(__file__).resolve().parents[1] / "scenes"
STRUCTURED_SAMPLE = (0, 21, 49)         # by index: spread over zone A in y and z


@pytest.fixture(scope="module")
def structured():
    return load_scene(SCENES / "structured3d.toml")


@pytest.fixture(scope="module")
def structured_reports(structured):
    return {i: run_ipc_episode(structured, structured.starts[i], start_index=i) for i in STRUCTURED_SAMPLE}


@pytest.mark.parametrize("index", STRUCTURED_SAMPLE)
def test_structured3d_sample_succeeds(structured, structured_reports, index):
    result = structured_reports[index]
    report = result.report
    assert report["success"] and report["outcome"] == "success", report
    assert not report["collision"] and not report["timeout"]
    assert report["method"] == "ipc" and report["start_index"] == index
    assert report["min_clearance_m"] > 0.0
    assert report["passage"] in ("gate-neg-y", "gate-pos-y")
    assert report["rejected"] == 0
    assert report["failed_solves"] <= 0.05 * report["cycles"]
    # 100 Hz: one solve per 10 ms executed; the executed path is no shorter than the straight line to the goal.
    assert report["cycles"] == pytest.approx(100 * report["duration_s"], abs=2)
    straight = np.linalg.norm(structured.starts[index] - structured.goal.center) - structured.goal.radius
    assert straight <= report["path_length_m"] <= 1.5 * result.cycle_log["route_cost_m"]
    assert report["duration_s"] < structured.timeout_s
    traj = result.trajectory
    assert traj.is_continuous(1e-12)
    np.testing.assert_allclose(traj.dt_s, 0.01)


def test_report_keys_are_those_of_run_episode(structured, structured_reports):
    field = build_field(structured, "dijkstra")
    hf_keys = set(run_episode(structured, field.directions, structured.starts[0], method="dijkstra").report)
    for result in structured_reports.values():
        assert set(result.report) == hf_keys
        assert set(result.report["qp_ms"]) == {"median", "p95", "max"}


def test_timeout_is_reported_and_episodes_are_deterministic(structured):
    runs = [run_ipc_episode(structured, structured.starts[5], config=IpcEpisodeConfig(timeout_s=1.0))
            for _ in range(2)]
    report = runs[0].report
    assert report["timeout"] and not report["success"] and report["outcome"] == "timeout"
    assert report["cycles"] == 100
    assert report["duration_s"] == pytest.approx(1.0)
    for key in ("t0_s", "x0", "jerk"):
        np.testing.assert_array_equal(getattr(runs[0].trajectory, key), getattr(runs[1].trajectory, key))


def sim_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli_sim.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_cli_writes_the_json_and_traj_contract(tmp_path):
    out, traj_path = tmp_path / "arena.json", tmp_path / "arena.npz"
    scene_path = str(SCENES / "arena.toml")
    assert cli_sim.run(sim_args(scene_path, "--method", "ipc", "--json", str(out), "--traj", str(traj_path))) == 0
    report = json.loads(out.read_text())
    assert report["method"] == "ipc" and report["success"] and report["start_index"] == 0
    with np.load(traj_path) as arrays:
        assert set(arrays.files) == {"t0", "dt", "x0", "jerk"}
        traj = Segments.from_npz_arrays(arrays)
    again = episode_metrics(traj, load_scene(scene_path))
    for key in ("duration_s", "path_length_m", "min_clearance_m", "rms_jerk"):
        assert again[key] == pytest.approx(report[key], rel=1e-9, abs=1e-9), key
    assert again["success"] is True


def test_cli_refuses_a_field_and_bad_starts(tmp_path):
    scene_path = str(SCENES / "arena.toml")
    with pytest.raises(InputError, match="--field"):
        cli_sim.run(sim_args(scene_path, "--method", "ipc", "--field", "x.npz", "--json", str(tmp_path / "a.json")))
    with pytest.raises(InputError, match="start"):
        cli_sim.run(sim_args(scene_path, "--method", "ipc", "--from", "0.5,0.5,0.5", "--json",
                             str(tmp_path / "b.json")))
    with pytest.raises(InputError, match="--start"):
        cli_sim.run(sim_args(scene_path, "--method", "ipc", "--start", "3", "--json", str(tmp_path / "c.json")))
    assert not list(tmp_path.iterdir())


def test_run_ipc_episode_rejects_bad_input(structured):
    with pytest.raises(InputError, match="start"):
        run_ipc_episode(structured, [np.nan, 0.0, 1.0])
    with pytest.raises(InputError, match="start"):
        run_ipc_episode(structured, [3.1, 0.0, 1.0])          # inside the zone B wall
    with pytest.raises(InputError, match="within the inflation"):
        run_ipc_episode(structured, [2.87, 0.0, 1.0])         # its voxel is free, the point is 0.13 m from a wall
    with pytest.raises(InputError, match="config"):
        run_ipc_episode(structured, structured.starts[0], config="fast")
    with pytest.raises(InputError, match="timeout_s"):
        IpcEpisodeConfig(timeout_s=-1.0)


def _maze_first_solve(config: "IpcConfig"):
    from hfmpc.services.planner.ipc.episode import IpcController, plan_corridors
    scene = load_scene(SCENES / "maze.toml")
    start = np.asarray(scene.starts[0], dtype=np.float64)
    controller = IpcController(plan_corridors(scene, start, config), config, IpcEpisodeConfig().limits)
    return controller, controller.solve(np.concatenate([start, np.zeros(6)]), np.zeros(3))


def test_from_rest_the_reference_ramps_up_and_the_first_solve_is_feasible():
    """Maze start 0: the path turns 1.24 m from the start. A reference at cruise from the first instant put the
    last stages in the next corridor, out of reach from rest (OSQP: primal infeasible, no plan at all)."""
    from hfmpc.services.planner.ipc.config import IpcConfig
    config = IpcConfig()
    controller, (solution, assignment) = _maze_first_solve(config)
    assert solution.ok, solution.status
    s = controller.reference.ahead(0.0, config.horizon_stages, config.dt_s, 0.0, config.reference_ramp_mps2)
    t = config.dt_s * np.arange(config.horizon_stages + 1)
    assert np.all(s <= 0.5 * config.reference_ramp_mps2 * t * (t + config.dt_s) + 1e-12)
    assert s[-1] > 1.0


def test_a_solve_that_cannot_reach_its_next_corridor_stays_in_the_current_one():
    from hfmpc.services.planner.ipc.config import IpcConfig
    unramped = IpcConfig(reference_ramp_mps2=1e9)           # the reference runs at cruise from rest
    controller, (solution, assignment) = _maze_first_solve(unramped)
    intended = controller.reference.segment_of(controller.reference.ahead(0.0, 15, 0.1)[1:])
    assert intended.max() >= 1                              # the reference asks for the next corridor ...
    assert solution.ok and np.all(assignment == 0)          # ... the fallback solve stays in corridor 0


@pytest.mark.slow
def test_maze_start_0_succeeds():
    scene = load_scene(SCENES / "maze.toml")
    report = run_ipc_episode(scene, scene.starts[0], start_index=0).report
    assert report["success"] and not report["collision"], report
