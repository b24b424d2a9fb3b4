"""`hfmpc bench structured|maze|flight|all`: run the suites, then write OUT/results.json, OUT/report.md and the
figures in OUT/figures/."""
from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

from hfmpc.common.errors import InputError
from hfmpc.common.resources import shipped_scene
from hfmpc.common.scene import load_scene
from hfmpc.services.experiments import figures
from hfmpc.services.experiments.flight import read_flight_logs, run_flights, summarise_flights
from hfmpc.services.experiments.jobs import (METHODS, ExperimentConfig, config_fingerprint, ensure_field,
                                       make_jobs, run_jobs)
from hfmpc.services.experiments.maze import summarise_maze
from hfmpc.services.experiments.report import build_report
from hfmpc.services.experiments.structured import summarise_structured
from hfmpc.services.field.fieldfile import load_field

SCENES = {"structured": shipped_scene("structured3d"), "maze": shipped_scene("maze"), "flight": shipped_scene("arena")}
COMMANDS = {"structured": ("structured",), "maze": ("maze",), "flight": ("flight",),
            "all": ("structured", "maze", "flight")}
VERSIONED = ("numpy", "scipy", "numba", "osqp", "eclipse-zenoh", "matplotlib", "mcap", "msgpack")


@dataclass(frozen=True)
class BenchOptions:
    command: str                                # a key of COMMANDS
    out_dir: Path
    workers: int = 2
    starts: tuple[int, ...] | None = None       # structured starts; None: all of the scene's
    maze_starts: tuple[int, ...] | None = None
    methods: tuple[str, ...] = ("hf", "dijkstra", "ipc")
    flights: int = 3
    flight_logs: tuple[str, ...] = ()           # existing run folders instead of new flights
    config: ExperimentConfig = field(default_factory=ExperimentConfig)

    def __post_init__(self) -> None:
        if self.command not in COMMANDS:
            raise InputError("command", self.command, f"must be one of {', '.join(COMMANDS)}")
        for name, low in (("workers", 1), ("flights", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InputError(name, value, f"must be an integer >= {low}")
        unknown = [m for m in self.methods if m not in METHODS]
        if not self.methods or unknown:
            raise InputError("methods", self.methods, f"must be a non-empty subset of {', '.join(METHODS)}")


def versions() -> dict[str, str]:
    found = {}
    for name in VERSIONED:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found


def run_bench(options: BenchOptions) -> dict:
    """Run the suites of `options.command` and write results.json, report.md and the figures; returns the results."""
    tic = time.perf_counter()
    out_dir = Path(options.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results: dict = {"schema": 1, "command": options.command,
                     "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                     "machine": {"platform": platform.platform(), "machine": platform.machine(),
                                 "cpus": os.cpu_count(), "python": platform.python_version()},
                     "versions": versions(),
                     "options": {"workers": options.workers, "methods": list(options.methods),
                                 "starts": None if options.starts is None else list(options.starts),
                                 "maze_starts": None if options.maze_starts is None else list(options.maze_starts),
                                 "flights": options.flights, "flight_logs": list(options.flight_logs)},
                     "notes": [], "errors": [], "figures": {}, "suite_wall_s": {}}
    suites = COMMANDS[options.command]
    methods = options.methods
    results["options"]["methods_run"] = list(methods)
    results["options"]["config_sha256"] = {m: config_fingerprint(m, options.config) for m in methods}
    for suite in ("structured", "maze"):
        if suite in suites:
            suite_tic = time.perf_counter()
            results[suite] = _episode_suite(suite, options, methods, out_dir, results)
            results["suite_wall_s"][suite] = time.perf_counter() - suite_tic
    if "flight" in suites:
        suite_tic = time.perf_counter()
        scene = load_scene(SCENES["flight"])
        records = read_flight_logs(list(options.flight_logs), scene) if options.flight_logs \
            else run_flights(out_dir, scene, options.flights)
        results["flight"] = summarise_flights(records, scene)
        results["figures"].update(figures.flight_figures(out_dir, scene, [r.folder for r in records]))
        results["suite_wall_s"]["flight"] = time.perf_counter() - suite_tic
    results["wall_s"] = time.perf_counter() - tic
    (out_dir / "results.json").write_text(json.dumps(results, indent=2, allow_nan=True) + "\n")
    (out_dir / "report.md").write_text(build_report(results, out_dir))
    return results


def _episode_suite(suite: str, options: BenchOptions, methods: tuple[str, ...], out_dir: Path,
                   results: dict) -> dict:
    scene = load_scene(SCENES[suite])
    chosen = options.starts if suite == "structured" else options.maze_starts
    starts = list(range(len(scene.starts))) if chosen is None else list(chosen)
    jobs = make_jobs(suite, scene, list(methods), starts, options.config, out_dir)
    records = run_jobs(jobs, out_dir, workers=options.workers, config=options.config, label=suite)
    results["errors"] += [{"suite": suite, "method": r.job.method, "start_index": r.job.start_index,
                           "error": r.error} for r in records if r.report is None]
    for r in records:
        if r.report is None:
            print(f"bench: {suite} {r.job.method} start {r.job.start_index} failed: {r.error}", file=sys.stderr)
    if suite == "structured":
        summary = summarise_structured(records, scene)
        results["figures"].update(figures.structured_figures(out_dir, scene, summary))
    else:
        summary = summarise_maze(records, scene, load_field(ensure_field(out_dir, scene, "dijkstra")))
        results["figures"].update(figures.maze_figures(out_dir, scene, summary))
    summary["episodes_reused"] = sum(r.reused for r in records)
    summary["episodes_run"] = len(records) - summary["episodes_reused"]
    return summary
