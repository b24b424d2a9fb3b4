"""Episodes end to end (in process): HF-MPC and Dijkstra-MPC on the shipped scenes, the --json/--traj contract, and
bad input. These are the acceptance runs of the planner + validator + metrics chain."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hfmpc.common.braking import braking_tail
from hfmpc.common.errors import InputError
from hfmpc.common.metrics import episode_metrics
from hfmpc.common.scene import load_scene
from hfmpc.common.trajectory import Segments
from hfmpc.services.cli import main
from hfmpc.services.field.build import build_field
from hfmpc.services.field.fieldfile import save_field
from hfmpc.common.limits import VehicleLimits
from hfmpc.services.planner.episode import EpisodeConfig, run_episode
from hfmpc.common.validate import ValidatorConfig
from scene_texts import scene_text

SCENES = Path(__file__).resolve().parents[1] / "scenes"
STRUCTURED_SAMPLE = (0, 21, 49)
DOCUMENTED_JSON_KEYS = {"scene", "method", "start_index", "start", "goal", "success", "collision", "timeout", "duration_s",
                  "path_length_m", "min_clearance_m", "rms_jerk", "cycles", "rejected", "failed_solves", "qp_ms",
                  "passage"}


@pytest.fixture(scope="module")
def structured():
    scene = load_scene(SCENES / "structured3d.toml")
    return scene, {"hf": build_field(scene, "harmonic"), "dijkstra": build_field(scene, "dijkstra")}


def _assert_clean_success(report: dict) -> None:
    assert report["success"], report
    assert not report["collision"] and not report["timeout"]
    assert report["min_clearance_m"] > 0.0
    assert report["failed_solves"] == 0


@pytest.mark.parametrize("method", ["hf", "dijkstra"])
@pytest.mark.parametrize("index", STRUCTURED_SAMPLE)
def test_structured3d_sample_succeeds(structured, method, index):
    scene, fields = structured
    result = run_episode(scene, fields[method].directions, scene.starts[index], method=method, start_index=index)
    report = result.report
    _assert_clean_success(report)
    assert report["passage"] in ("gate-neg-y", "gate-pos-y")
    # The executed path cannot be shorter than the straight line to the goal region.
    straight = np.linalg.norm(scene.starts[index] - scene.goal.center) - scene.goal.radius
    assert report["path_length_m"] >= straight
    assert report["duration_s"] < scene.timeout_s


def test_harmonic_guidance_keeps_more_clearance_than_dijkstra(structured):
    """The paper's central ordering, on the sample: larger clearance, lower RMS jerk, longer path for HF."""
    scene, fields = structured
    reports = {m: [run_episode(scene, fields[m].directions, scene.starts[i], method=m).report
                   for i in STRUCTURED_SAMPLE] for m in ("hf", "dijkstra")}
    hf_clear = np.median([r["min_clearance_m"] for r in reports["hf"]])
    dij_clear = np.median([r["min_clearance_m"] for r in reports["dijkstra"]])
    assert hf_clear > dij_clear
    assert np.median([r["rms_jerk"] for r in reports["hf"]]) < np.median([r["rms_jerk"] for r in reports["dijkstra"]])


def test_guidance_decides_the_gate_from_a_positive_y_start(structured):
    """The scene's purpose (paper, passage choice): from a +y start the shortest route takes the small gate-pos-y,
    while the harmonic field, whose flux mostly passes the larger gate-neg-y, takes the other opening."""
    scene, fields = structured
    index = 45
    passages = {m: run_episode(scene, fields[m].directions, scene.starts[index], method=m).report["passage"]
                for m in ("hf", "dijkstra")}
    assert passages == {"hf": "gate-neg-y", "dijkstra": "gate-pos-y"}


def test_a_plan_used_to_its_last_stage_is_followed_by_its_braking_tail_and_a_hold():
    """A validator stricter than the planner (v_max 0.7 m/s) accepts the first plan and rejects the candidates
    made at speed: the vehicle flies that plan's 12 stages, 2 per cycle, to their very end, then its braking tail
    as the streamer does; planning goes on (from a cold nominal: the plan has no future left) and, once slow
    enough, candidates pass again."""
    scene = load_scene(SCENES / "arena.toml")
    strict = EpisodeConfig(validator=ValidatorConfig(limits=VehicleLimits(v_max_mps=0.7), braking_tail=False),
                           timeout_s=3.0)
    result = run_episode(scene, build_field(scene, "harmonic").directions, scene.starts[0], method="hf",
                         config=strict)
    report, traj, accepted = result.report, result.trajectory, result.cycle_log["accepted"].tolist()
    assert not report["collision"] and report["fallback_cycles"] >= 1
    assert accepted[:6] == [True] + [False] * 5
    resumed_cycle = accepted.index(True, 1)
    plan_end_s, resumed_s = 12 * 0.05, resumed_cycle * 0.1
    assert np.linalg.norm(traj.sample(plan_end_s)[1]) > 0.1               # the plan ended at speed ...
    tail = braking_tail(np.concatenate(traj.sample(plan_end_s)[:3])).trajectory(plan_end_s)
    t = np.linspace(plan_end_s, min(resumed_s, tail.end_s), 200)
    np.testing.assert_allclose(traj.sample(t)[0], tail.sample(t)[0], atol=1e-9)   # ... then its braking tail
    assert traj.is_continuous() and traj.max_speed_mps().max() <= 1.4


def test_arena_cli_writes_the_json_and_traj_contract(tmp_path):
    out, traj_path = tmp_path / "arena.json", tmp_path / "arena.npz"
    assert main(["sim", str(SCENES / "arena.toml"), "--method", "hf", "--json", str(out), "--traj",
                 str(traj_path)]) == 0
    report = json.loads(out.read_text())
    assert DOCUMENTED_JSON_KEYS <= set(report)
    assert set(report["qp_ms"]) == {"median", "p95", "max"}
    _assert_clean_success(report)
    # Anyone can recompute every metric from the --traj file alone.
    with np.load(traj_path) as arrays:
        assert set(arrays.files) == {"t0", "dt", "x0", "jerk"}
        traj = Segments.from_npz_arrays(arrays)
    assert traj.is_continuous(1e-9)
    again = episode_metrics(traj, load_scene(SCENES / "arena.toml"))
    for key in ("duration_s", "path_length_m", "min_clearance_m", "rms_jerk"):
        assert again[key] == pytest.approx(report[key], rel=1e-9, abs=1e-9), key
    assert again["success"] is True


@pytest.mark.parametrize("index", [0, 3])
def test_maze_starts_succeed_far_beyond_one_horizon(index):
    scene = load_scene(SCENES / "maze.toml")
    field = build_field(scene, "harmonic")
    report = run_episode(scene, field.directions, scene.starts[index], method="hf", start_index=index).report
    _assert_clean_success(report)
    horizon_m = 0.95 * 12 * 0.05
    assert report["path_length_m"] > 40 * horizon_m


def test_field_file_of_another_scene_is_refused(tmp_path, capsys):
    arena = load_scene(SCENES / "arena.toml")
    field_path = tmp_path / "arena.npz"
    save_field(field_path, build_field(arena, "dijkstra"))
    code = main(["sim", str(SCENES / "structured3d.toml"), "--method", "dijkstra", "--field", str(field_path),
                 "--json", str(tmp_path / "x.json")])
    assert code == 2
    assert "--field" in capsys.readouterr().err


@pytest.mark.parametrize("point, needle", [
    ("nan,0,1", "--from"),
    ("1,2", "--from"),
    ("0.5,0.5,0.5", "start"),        # inside an arena obstacle
    ("-1.5,-1.5,0.05", "start"),     # below the inflated floor
])
def test_bad_starts_exit_2_naming_the_start(tmp_path, capsys, point, needle):
    code = main(["sim", str(SCENES / "arena.toml"), "--method", "hf", f"--from={point}", "--json",
                 str(tmp_path / "x.json")])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("hfmpc: error:") and needle in err
    assert not (tmp_path / "x.json").exists()


def test_start_index_out_of_range(tmp_path, capsys):
    assert main(["sim", str(SCENES / "arena.toml"), "--method", "hf", "--start", "5", "--json",
                 str(tmp_path / "x.json")]) == 2
    assert "--start" in capsys.readouterr().err


def test_unreachable_goal_is_a_clear_error(tmp_path, capsys):
    """A start sealed off from the goal by a wall is outside Ω: refused before any planning."""
    scene = tmp_path / "sealed.toml"
    scene.write_text(scene_text(name="sealed", workspace={"min": [0.0, 0.0, 0.0], "max": [4.0, 2.0, 2.0]},
                                goal={"center": [3.5, 1.0, 1.0]}, passages=None, starts=[[0.5, 1.0, 1.0]],
                                obstacles=[{"name": "wall", "min": [1.9, 0.0, 0.0], "max": [2.1, 2.0, 2.0]}]))
    assert main(["sim", str(scene), "--method", "dijkstra", "--json", str(tmp_path / "x.json")]) == 2
    assert "start[0]" in capsys.readouterr().err


def test_run_episode_rejects_a_nan_start(structured):
    scene, fields = structured
    with pytest.raises(InputError, match="start"):
        run_episode(scene, fields["hf"].directions, [np.nan, 0.0, 1.0], method="hf")
