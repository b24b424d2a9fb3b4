"""Episode jobs: stored results are reused only while their recorded inputs (scene content, method, config) match.

Real HF-MPC episodes on the arena (a short flight)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.metrics import path_length_m
from hfmpc.common.scene import load_scene
from hfmpc.services.experiments.jobs import (ExperimentConfig, Job, episode_paths, load_trajectory, make_jobs, run_job,
                                       run_jobs)
from hfmpc.services.planner.episode import EpisodeConfig

ROOT = Path(__file__).resolve().parents[1]
ARENA = ROOT / "scenes" / "arena.toml"
CONFIG = ExperimentConfig()


@pytest.fixture()
def scene_copy(tmp_path):
    path = tmp_path / "arena.toml"
    shutil.copy(ARENA, path)
    return path


def _run(scene_path: Path, out: Path, config: ExperimentConfig = CONFIG):
    scene = load_scene(scene_path)
    jobs = make_jobs("structured", scene, ["hf"], [0], config, out)
    return run_jobs(jobs, out, workers=1, config=config)[0]


def test_first_run_stores_report_and_trajectory_second_run_reuses(scene_copy, tmp_path):
    out = tmp_path / "out"
    first = _run(scene_copy, out)
    assert not first.reused and first.report is not None and first.report["success"]
    json_path, npz_path = episode_paths(out, "structured", "hf", 0)
    stored = json.loads(json_path.read_text())
    assert stored["path_length_m"] == first.report["path_length_m"]
    assert stored["bench"]["inputs"]["scene_hash"] == load_scene(scene_copy).content_hash
    # The npz is the executed trajectory; the report's metrics cover it up to the success time.
    executed = load_trajectory(out, "structured", "hf", 0)
    assert path_length_m(executed.truncate(first.report["duration_s"])) == pytest.approx(
        first.report["path_length_m"], rel=1e-9)
    mtime = npz_path.stat().st_mtime_ns
    second = _run(scene_copy, out)
    assert second.reused and second.report == stored and npz_path.stat().st_mtime_ns == mtime


def test_changed_config_or_scene_or_missing_file_redoes(scene_copy, tmp_path):
    out = tmp_path / "out"
    base = _run(scene_copy, out)
    shorter = ExperimentConfig(episode=EpisodeConfig(timeout_s=2.0))
    redone = _run(scene_copy, out, shorter)
    assert not redone.reused and redone.report["outcome"] == "timeout"
    assert redone.report["duration_s"] <= 2.0 + 1e-9 < base.report["duration_s"]
    assert _run(scene_copy, out, shorter).reused
    # Another scene content (a different goal radius) under the same file name.
    text = scene_copy.read_text().replace("radius = 0.25", "radius = 0.26")
    assert text != scene_copy.read_text()
    scene_copy.write_text(text)
    changed = _run(scene_copy, out, shorter)
    assert not changed.reused, changed.error
    assert changed.report["bench"]["inputs"]["scene_hash"] == load_scene(scene_copy).content_hash
    json_path, npz_path = episode_paths(out, "structured", "hf", 0)
    npz_path.unlink()
    assert not _run(scene_copy, out, shorter).reused
    json_path.write_text(json_path.read_text()[:-20])      # a damaged report (e.g. cut short) is redone
    assert not _run(scene_copy, out, shorter).reused
    assert _run(scene_copy, out, shorter).reused


def test_a_failing_episode_is_recorded_not_stored(scene_copy, tmp_path):
    out = tmp_path / "out"
    scene = load_scene(scene_copy)
    job = make_jobs("structured", scene, ["hf"], [0], CONFIG, out)[0]
    bad_field = tmp_path / "garbage.npz"
    bad_field.write_bytes(b"not a field")
    record = run_job(Job(job.suite, job.scene_path, job.method, job.start_index, str(bad_field), job.inputs), out,
                     CONFIG)
    assert record.report is None and "not an npz file" in record.error
    assert not any(p.exists() for p in episode_paths(out, "structured", "hf", 0))


def test_make_jobs_rejects_unknown_methods_and_starts(tmp_path):
    scene = load_scene(ARENA)
    with pytest.raises(InputError) as err:
        make_jobs("structured", scene, ["rrt"], [0], CONFIG, tmp_path)
    assert err.value.field == "methods"
    with pytest.raises(InputError) as err:
        make_jobs("structured", scene, ["hf"], [1], CONFIG, tmp_path)
    assert err.value.field == "starts"
    with pytest.raises(InputError):
        run_jobs([], tmp_path, workers=0, config=CONFIG)


def test_jobs_cover_methods_times_starts_with_distinct_inputs(tmp_path):
    scene = load_scene(ROOT / "scenes" / "structured3d.toml")
    jobs = make_jobs("structured", scene, ["hf", "dijkstra"], [0, 7], CONFIG, tmp_path)
    assert [j.key for j in jobs] == [("structured", "hf", 0), ("structured", "hf", 7),
                                     ("structured", "dijkstra", 0), ("structured", "dijkstra", 7)]
    inputs = [json.loads(j.inputs) for j in jobs]
    assert inputs[0]["config_sha256"] == inputs[1]["config_sha256"] != inputs[2]["config_sha256"]
    assert np.allclose(inputs[1]["start"], scene.starts[7])
