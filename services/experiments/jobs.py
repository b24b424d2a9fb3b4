"""Episode jobs (suite, scene, method, start index), run in worker processes and stored resumably.

Each finished episode is OUT/episodes/<suite>/<method>/start_<i>.json (the docs/reference.md report plus a `bench` entry
recording the job's inputs and wall time) and start_<i>.npz (the `--traj` arrays). A later run reuses an episode
when both files exist and the recorded inputs — scene content hash, method, configuration fingerprint — equal the
job's; otherwise it runs the episode again. Fields are built once by the parent into OUT/fields/ (reused while they
match the scene) and loaded by the workers.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing
import os
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hfmpc.common.errors import InputError
from hfmpc.common.scene import Scene, load_scene
from hfmpc.common.trajectory import Segments
from hfmpc.services.field.build import build_field
from hfmpc.services.field.fieldfile import Field, load_field, save_field
from hfmpc.services.planner.ipc.episode import IpcEpisodeConfig, run_ipc_episode
from hfmpc.services.planner.episode import EpisodeConfig, run_episode

METHODS = ("hf", "dijkstra", "ipc")
FIELD_METHOD = {"hf": "harmonic", "dijkstra": "dijkstra"}
INPUTS_VERSION = 1


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything besides the scene that decides an HF/Dijkstra episode's outcome (IPC uses its own defaults)."""
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)


@dataclass(frozen=True)
class Job:
    suite: str              # "structured" | "maze"
    scene_path: str         # absolute path of the scene TOML
    method: str             # "hf" | "dijkstra" | "ipc"
    start_index: int
    field_path: str | None  # the field file of hf / dijkstra jobs
    inputs: str             # canonical JSON of what the stored result must have been computed from

    @property
    def key(self) -> tuple[str, str, int]:
        return self.suite, self.method, self.start_index


@dataclass(frozen=True)
class EpisodeRecord:
    job: Job
    report: dict | None     # the docs/reference.md report; None when the episode raised
    wall_s: float
    reused: bool            # read back from an earlier run instead of run now
    error: str = ""


def _ipc_config_fingerprint_source() -> dict:
    return {"ipc_config": _jsonable(dataclasses.asdict(IpcEpisodeConfig()))}


# ---------------------------------------------------------------------------------------------------- inputs

def _jsonable(value: object) -> object:
    return json.loads(json.dumps(value, default=repr, sort_keys=True, allow_nan=True))


def config_fingerprint(method: str, config: ExperimentConfig) -> str:
    source = _ipc_config_fingerprint_source() if method == "ipc" else \
        {"episode": _jsonable(dataclasses.asdict(config.episode)), "field": FIELD_METHOD[method]}
    return hashlib.sha256(json.dumps(source, sort_keys=True).encode()).hexdigest()


def job_inputs(scene: Scene, method: str, start_index: int, config: ExperimentConfig) -> dict:
    return {"version": INPUTS_VERSION, "scene": scene.name, "scene_hash": scene.content_hash, "method": method,
            "start_index": start_index, "start": np.asarray(scene.starts[start_index]).tolist(),
            "config_sha256": config_fingerprint(method, config)}


def episode_paths(out_dir: Path, suite: str, method: str, start_index: int) -> tuple[Path, Path]:
    folder = Path(out_dir) / "episodes" / suite / method
    return folder / f"start_{start_index}.json", folder / f"start_{start_index}.npz"


def stored_report(job: Job, out_dir: Path) -> dict | None:
    """The stored report of `job` when both of its files exist and were computed from the job's inputs."""
    json_path, npz_path = episode_paths(out_dir, *job.key)
    if not (json_path.is_file() and npz_path.is_file()):
        return None
    try:
        stored = json.loads(json_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    bench = stored.get("bench") if isinstance(stored, dict) else None
    if not isinstance(bench, dict) or not isinstance(bench.get("wall_s"), (int, float)):
        return None
    return stored if bench.get("inputs") == json.loads(job.inputs) else None


def load_trajectory(out_dir: Path, suite: str, method: str, start_index: int) -> Segments:
    _, npz_path = episode_paths(out_dir, suite, method, start_index)
    try:
        with np.load(npz_path, allow_pickle=False) as npz:
            return Segments.from_npz_arrays({k: npz[k] for k in npz.files})
    except OSError as exc:
        raise InputError("trajectory file", str(npz_path), f"cannot read: {exc}") from None


# ---------------------------------------------------------------------------------------------------- fields

def field_path(out_dir: Path, scene: Scene, method: str) -> Path:
    return Path(out_dir) / "fields" / f"{scene.name}.{FIELD_METHOD[method]}.npz"


def ensure_field(out_dir: Path, scene: Scene, method: str) -> Path:
    """OUT/fields/<scene>.<harmonic|dijkstra>.npz, built now unless a file for this exact scene is there."""
    path = field_path(out_dir, scene, method)
    if path.is_file():
        try:
            existing = load_field(path)
            if existing.meta.get("scene_hash") == scene.content_hash and existing.method == FIELD_METHOD[method]:
                return path
        except InputError:
            pass        # damaged or foreign: rebuilt below
    path.parent.mkdir(parents=True, exist_ok=True)
    print(f"bench: building the {FIELD_METHOD[method]} field of {scene.name}", file=sys.stderr)
    save_field(path, build_field(scene, FIELD_METHOD[method]))
    return path


# ---------------------------------------------------------------------------------------------------- jobs

def make_jobs(suite: str, scene: Scene, methods: list[str], starts: list[int], config: ExperimentConfig,
              out_dir: Path) -> list[Job]:
    if scene.source is None:
        raise InputError("scene", scene.name, "must be loaded from a file (workers reload it)")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise InputError("methods", unknown[0], f"must be among {', '.join(METHODS)}")
    bad = [i for i in starts if not 0 <= i < len(scene.starts)]
    if bad:
        raise InputError("starts", bad[0], f"scene {scene.name!r} has starts 0..{len(scene.starts) - 1}")
    return [Job(suite=suite, scene_path=str(scene.source), method=m, start_index=i,
                field_path=str(field_path(out_dir, scene, m)) if m in FIELD_METHOD else None,
                inputs=json.dumps(job_inputs(scene, m, i, config), sort_keys=True))
            for m in methods for i in starts]


def run_jobs(jobs: list[Job], out_dir: Path, *, workers: int, config: ExperimentConfig,
             label: str = "episodes") -> list[EpisodeRecord]:
    """Every job's record, in job order: reused from OUT when stored with the same inputs, else run now."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError("workers", workers, "must be an integer >= 1")
    out_dir = Path(out_dir)
    records: dict[tuple, EpisodeRecord] = {}
    pending = []
    for job in jobs:
        stored = stored_report(job, out_dir)
        if stored is None:
            pending.append(job)
        else:
            records[job.key] = EpisodeRecord(job, stored, float(stored["bench"]["wall_s"]), reused=True)
    scenes = {job.scene_path: load_scene(job.scene_path) for job in pending if job.field_path}
    for job in pending:
        if job.field_path:
            ensure_field(out_dir, scenes[job.scene_path], job.method)
    pending.sort(key=lambda job: job.method != "ipc")  # the slowest episodes first: less idle tail on the workers
    bar = tqdm(total=len(pending), desc=f"{label} ({len(jobs) - len(pending)} reused)", unit="episode",
               file=sys.stderr, dynamic_ncols=True)
    if workers == 1 or len(pending) <= 1:
        for job in pending:
            records[job.key] = run_job(job, out_dir, config)
            bar.set_postfix_str(_note(records[job.key]), refresh=False)
            bar.update()
    else:
        context = multiprocessing.get_context("spawn")     # workers start clean: no inherited threads or caches
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=context)
        try:
            futures = [pool.submit(run_job, job, out_dir, config) for job in pending]
            for future in as_completed(futures):
                record = future.result()
                records[record.job.key] = record
                bar.set_postfix_str(_note(record), refresh=False)
                bar.update()
        finally:
            # On Ctrl-C (or a dead worker) drop the queued episodes instead of waiting for them; finished ones are
            # stored already and a rerun resumes from there.
            pool.shutdown(wait=True, cancel_futures=True)
    bar.close()
    return [records[job.key] for job in jobs]


def _note(record: EpisodeRecord) -> str:
    suite, method, i = record.job.key
    outcome = record.report["outcome"] if record.report else "ERROR"
    return f"{suite} {method} {i}: {outcome}"


# The worker side: each field file loaded once per process (keyed by its identity on disk: a rebuilt file reloads).
_FIELDS: dict[tuple[str, int, int], Field] = {}


def _field_of(path: str, scene: Scene) -> Field:
    stat = os.stat(path)
    key = (path, stat.st_mtime_ns, stat.st_size)
    if key not in _FIELDS:
        _FIELDS[key] = load_field(path)
    if _FIELDS[key].meta.get("scene_hash") != scene.content_hash:
        raise InputError("field file", path, f"was built for another version of scene {scene.name!r}")
    return _FIELDS[key]


def run_job(job: Job, out_dir: Path, config: ExperimentConfig) -> EpisodeRecord:
    """Run one episode and store it; an exception becomes the record's error (the run goes on, nothing stored)."""
    tic = time.perf_counter()
    try:
        scene = load_scene(job.scene_path)
        if scene.content_hash != json.loads(job.inputs)["scene_hash"]:
            raise InputError("scene", job.scene_path, "changed on disk while the benchmark was running")
        start = np.asarray(scene.starts[job.start_index], dtype=np.float64)
        if job.method == "ipc":
            result = run_ipc_episode(scene, start, start_index=job.start_index)
        else:
            result = run_episode(scene, _field_of(job.field_path, scene).directions, start, method=job.method,
                                 start_index=job.start_index, config=config.episode)
    except Exception as exc:  # noqa: BLE001 - one bad episode must not end a 150-episode benchmark
        detail = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return EpisodeRecord(job, None, time.perf_counter() - tic, reused=False, error=detail)
    wall_s = time.perf_counter() - tic
    report = dict(result.report)
    report["bench"] = {"inputs": json.loads(job.inputs), "wall_s": wall_s}
    _store(job, out_dir, report, result.trajectory)
    return EpisodeRecord(job, report, wall_s, reused=False)


def _store(job: Job, out_dir: Path, report: dict, trajectory: Segments) -> None:
    json_path, npz_path = episode_paths(out_dir, *job.key)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    # The npz first and the json last, each atomically: a json on disk means the episode is complete.
    partial = npz_path.with_name(npz_path.name + ".partial")
    with open(partial, "wb") as f:
        np.savez(f, **trajectory.to_npz_arrays())
    os.replace(partial, npz_path)
    partial = json_path.with_name(json_path.name + ".partial")
    partial.write_text(json.dumps(report, indent=2, allow_nan=True) + "\n")
    os.replace(partial, json_path)
