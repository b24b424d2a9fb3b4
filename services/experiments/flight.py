"""Flight table (paper §IV-D): distributed runs of the stack on the arena (hfmpc.services.launch), or existing run folders.

A run folder holds flight.mcap and summary.json (hfmpc.services.flight_summary, plus the launcher's exit codes). Runs made
here are OUT/flights/<k>/ and resumable: a folder whose summary records the same inputs (scene content hash,
method, field) is reused.
"""
from __future__ import annotations

import json
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

from hfmpc.common.errors import InputError
from hfmpc.common.scene import Scene
from hfmpc.services.experiments.jobs import ensure_field
from hfmpc.services.experiments.stats import quartiles

FLIGHT_METHOD = "hf"
# The paper's representative run (section IV-D); tracking and clearance in m here.
PAPER_FLIGHT = {"runs": 3, "successes": 3, "qp_ms": {"median": 23.8, "p95": 26.5, "max": 45.9},
                "tracking_error_m": {"rms": 0.0172, "max": 0.0292}, "min_planned_clearance_m": 0.0724,
                "rejected_updates": 0, "missed_deadlines": 0}


@dataclass(frozen=True)
class FlightRecord:
    folder: Path
    summary: dict
    reused: bool


def _inputs(scene: Scene, field_path: Path) -> dict:
    return {"scene": scene.name, "scene_hash": scene.content_hash, "method": FLIGHT_METHOD,
            "field": field_path.name}


def _read_summary(folder: Path) -> dict | None:
    try:
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return summary if isinstance(summary, dict) else None


def run_flights(out_dir: Path, scene: Scene, count: int) -> list[FlightRecord]:
    """`count` flights of the distributed stack, OUT/flights/<k>/, each reused when already flown with these inputs."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise InputError("--flights", count, "must be an integer >= 0")
    if count == 0:
        return []
    from hfmpc.services.launch import run_flight          # Zenoh: only when flights are actually flown
    from hfmpc.services.stack_config import StackConfig

    field_path = ensure_field(out_dir, scene, FLIGHT_METHOD)
    inputs = _inputs(scene, field_path)
    records = []
    for k in range(count):
        folder = Path(out_dir) / "flights" / str(k)
        summary = _read_summary(folder)
        if summary is not None and (folder / "flight.mcap").is_file() and summary.get("bench_inputs") == inputs:
            records.append(FlightRecord(folder, summary, reused=True))
            continue
        print(f"bench: flight {k + 1}/{count} on {scene.name} (real time, up to {scene.timeout_s:.0f} s)",
              file=sys.stderr)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "summary.json").unlink(missing_ok=True)
        config = StackConfig(scene_path=scene.source, scene=scene, field_path=field_path.resolve(),
                             log_dir=folder.resolve(), method=FLIGHT_METHOD, log_level="warning")
        ok, summary = run_flight(config, scene.timeout_s, threading.Event())
        summary.update(ok=ok, bench_inputs=inputs)
        (folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        records.append(FlightRecord(folder, summary, reused=False))
    return records


def read_flight_logs(folders: list[str], scene: Scene) -> list[FlightRecord]:
    """Existing run folders (deploy/run_all.sh --log DIR): their summary.json, else a summary computed from the
    MCAP; each must be a flight of `scene`."""
    from hfmpc.services.flight_summary import flight_summary

    records = []
    for name in folders:
        folder = Path(name)
        if not (folder / "flight.mcap").is_file():
            raise InputError("--flight-logs", name, "holds no flight.mcap")
        summary = _read_summary(folder) or flight_summary(folder / "flight.mcap", scene)
        if summary.get("scene") != scene.name:
            raise InputError("--flight-logs", name, f"is a flight of {summary.get('scene')!r}, not {scene.name!r}")
        records.append(FlightRecord(folder, summary, reused=True))
    return records


def _row(record: FlightRecord) -> dict:
    s = record.summary
    tracking = s.get("tracking_error_m") or {}
    missed = s.get("missed_deadlines") or {}
    return {"folder": str(record.folder), "success": bool(s.get("success")) and "failure" not in s,
            "failure": s.get("failure"), "qp_ms": s.get("qp_ms"), "tracking_rms_m": tracking.get("rms"),
            "tracking_max_m": tracking.get("max"), "min_planned_clearance_m": s.get("min_planned_clearance_m"),
            "rejected_updates": s.get("rejected_updates"), "missed_deadlines": sum(missed.values()),
            "missed_deadlines_by_service": missed, "duration_s": s.get("duration_s"), "reused": record.reused}


def summarise_flights(records: list[FlightRecord], scene: Scene) -> dict:
    rows = [_row(r) for r in records]
    finite = lambda key: [r[key] for r in rows if r[key] is not None]  # noqa: E731
    return {"scene": scene.name, "runs": len(rows), "successes": sum(r["success"] for r in rows), "rows": rows,
            "tracking_rms_m": quartiles(finite("tracking_rms_m")),
            "min_planned_clearance_m": quartiles(finite("min_planned_clearance_m")), "paper": PAPER_FLIGHT}
