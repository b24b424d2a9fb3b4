"""Planner benchmark: QP update+solve time, full cycle time and OSQP iterations over complete in-process
episodes on structured3d, for HF-MPC and Dijkstra-MPC, plus success counts.

    .venv/bin/python bench/planner.py [--starts 0,10,20,30,40 | --starts all] [--out FILE]

JSON on stdout. Fields are built once (not timed here: see bench/field_build.py). Targets (docs/architecture.md): QP median
≤ 1 ms, max ≤ 5 ms per episode; the paper's flight computer: 23.8 ms median.
"""
from __future__ import annotations

import argparse
import platform
import sys
import time

import numpy as np


from hfmpc.common.scene import load_scene  # noqa: E402
from hfmpc.services.experiments.stats import percentiles  # noqa: E402
from hfmpc.services.field.build import build_field  # noqa: E402
from hfmpc.services.planner.episode import run_episode  # noqa: E402
from hfmpc.common.resources import shipped_scene
from report_output import emit

METHODS = {"hf": "harmonic", "dijkstra": "dijkstra"}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(shipped_scene("structured3d")))
    parser.add_argument("--starts", default="0,10,20,30,40", help="comma-separated indices, or 'all'")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args()
    scene = load_scene(args.scene)
    starts = list(range(len(scene.starts))) if args.starts == "all" else [int(s) for s in args.starts.split(",")]
    result: dict = {"benchmark": "planner", "scene": scene.name, "starts": starts, "machine": platform.machine(),
                    "python": platform.python_version(), "methods": {}}
    for method, field_method in METHODS.items():
        field = build_field(scene, field_method)
        run_episode(scene, field.directions, scene.starts[starts[0]], method=method)      # warm numba + OSQP
        logs, episodes, tic = [], [], time.perf_counter()
        for i in starts:
            episode = run_episode(scene, field.directions, scene.starts[i], method=method, start_index=i)
            logs.append(episode.cycle_log)
            r = episode.report
            episodes.append({k: r[k] for k in ("start_index", "success", "collision", "outcome", "duration_s",
                                               "path_length_m", "min_clearance_m", "rms_jerk", "rejected",
                                               "failed_solves", "passage", "qp_ms")})
            print(f"{method} start {i}: {r['outcome']}, qp max {r['qp_ms']['max']:.2f} ms", file=sys.stderr)
        qp = np.concatenate([log["qp_ms"] for log in logs])
        cycle = np.concatenate([log["cycle_ms"] for log in logs])
        iterations = np.concatenate([log["iterations"] for log in logs])
        per_episode_max = np.array([log["qp_ms"].max() for log in logs])
        result["methods"][method] = {
            "episodes": len(starts),
            "successes": int(sum(e["success"] for e in episodes)),
            "collisions": int(sum(e["collision"] for e in episodes)),
            "cycles": int(len(qp)),
            "qp_update_solve_ms": percentiles(qp),
            "qp_max_ms_per_episode_median": float(np.median(per_episode_max)),
            "cycle_ms": percentiles(cycle),
            "iterations": {"median": float(np.median(iterations)), "p95": float(np.percentile(iterations, 95)),
                           "max": int(iterations.max())},
            "episodes_wall_s": time.perf_counter() - tic,
            "targets": {"qp_median_le_1ms": bool(np.median(qp) <= 1.0), "qp_max_le_5ms": bool(qp.max() <= 5.0)},
            "per_episode": episodes,
        }
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
