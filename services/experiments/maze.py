"""Maze tables (paper §IV-C): per start the reference route in metres and in prediction horizons, and each
method's outcome and metrics where it finishes."""
from __future__ import annotations

import numpy as np

from hfmpc.common.grid import VoxelGrid
from hfmpc.common.scene import Scene
from hfmpc.services.experiments.jobs import EpisodeRecord
from hfmpc.services.experiments.structured import METRICS, method_summary
from hfmpc.services.field.fieldfile import Field
from hfmpc.services.planner.config import PlannerConfig

PAPER_MAZE = {"starts": 10, "route_m": {"min": 28.4, "max": 92.8}, "horizons": {"min": 50, "max": 163},
              "horizon_m": 0.57, "hf_successes": 10}


def horizon_m(config: PlannerConfig = PlannerConfig()) -> float:
    """Distance one prediction horizon covers at cruise speed: N·Δt·v_cruise (0.57 m with Table I)."""
    return config.horizon_stages * config.dt_s * config.cruise_speed_mps


def route_lengths_m(dijkstra: Field, starts: np.ndarray) -> np.ndarray:
    """Shortest 26-connected grid route (the Dijkstra cost-to-goal) from the voxel of each start, in m."""
    grid = VoxelGrid(dijkstra.origin, dijkstra.h, dijkstra.shape)
    idx = grid.voxel_of(np.asarray(starts, dtype=np.float64).reshape(-1, 3), "starts")
    return np.asarray(dijkstra.cost)[idx[:, 0], idx[:, 1], idx[:, 2]]


def summarise_maze(records: list[EpisodeRecord], scene: Scene, dijkstra: Field) -> dict:
    starts = sorted({r.job.start_index for r in records})
    horizon = horizon_m()
    routes = route_lengths_m(dijkstra, scene.starts[starts]) if starts else np.zeros(0)
    by_method: dict[str, dict[int, EpisodeRecord]] = {}
    for record in records:
        by_method.setdefault(record.job.method, {})[record.job.start_index] = record
    rows = []
    for k, i in enumerate(starts):
        row = {"start_index": i, "route_m": float(routes[k]), "route_horizons": float(routes[k] / horizon),
               "methods": {}}
        for method, recs in by_method.items():
            report = recs[i].report if i in recs else None
            row["methods"][method] = None if report is None else {
                "success": bool(report["success"]), "outcome": report["outcome"],
                "duration_s": report["duration_s"],
                "path_horizons": report["path_length_m"] / horizon, **{m: report[m] for m in METRICS}}
        rows.append(row)
    return {"scene": scene.name, "scene_hash": scene.content_hash, "starts": starts, "horizon_m": horizon,
            "rows": rows, "methods": {m: method_summary(list(recs.values())) for m, recs in by_method.items()},
            "route_m": {"min": float(routes.min()), "max": float(routes.max())} if len(routes) else None,
            "paper": PAPER_MAZE}
