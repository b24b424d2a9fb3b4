"""Micro-benchmark of the HF-MPC QP: update + solve time and iterations over closed planning loops.

Each scenario flies plan → commit 2 stages with an analytic direction field (no real field needed) in a small
scene, with the default PlannerConfig (its real time limit). A cycle without a candidate executes the previous plan
flown on, as the streamer would. Output: JSON (stdout, or --out PATH) with median / p95 / max of update+solve wall
time, OSQP's own solve time, the whole `plan` call, and iterations, per scenario and over all cycles.
Targets (docs/architecture.md): update+solve median <= 1 ms, max <= 5 ms.

    .venv/bin/python bench/planner_qp.py [--out results.json] [--repeat 3]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from hfmpc.common.dynamics import rollout
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.scene import GoalRegion, Scene, Vehicle
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.core import PlannerCore
from report_output import emit

TARGET_MEDIAN_MS, TARGET_MAX_MS = 1.0, 5.0


def scene(name, obstacles, goal, ws_max=(14.0, 3.0, 3.0)) -> Scene:
    lo = np.array([o[0] for o in obstacles], float).reshape(-1, 3)
    hi = np.array([o[1] for o in obstacles], float).reshape(-1, 3)
    return Scene(name=name, workspace_min=np.array([0.0, -3.0, 0.0]), workspace_max=np.array(ws_max, float),
                 vehicle=Vehicle(0.10, 0.05), resolution=0.1, goal=GoalRegion(np.array(goal, float), 0.3),
                 obstacle_names=tuple(f"box{i}" for i in range(len(lo))), obstacles_lo=lo, obstacles_hi=hi,
                 starts=np.zeros((1, 3)))


def via(waypoints, switch_m=0.4):
    """Unit directions toward the next waypoint (waypoints ordered in x; one counts as passed within switch_m of
    its x), the last one being the goal."""
    waypoints = np.asarray(waypoints, float)

    def directions(points):
        passed = np.sum(points[:, 0:1] >= waypoints[None, :-1, 0] - switch_m, axis=1)
        gap = waypoints[passed] - points
        norm = np.linalg.norm(gap, axis=1, keepdims=True)
        return np.where(norm > 1e-9, gap / np.maximum(norm, 1e-300), 0.0)
    return directions


def constant(direction):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    return lambda points: np.tile(d, (len(points), 1))


def window_wall(x, y_lo, y_hi, z_lo, z_hi, thickness=0.2):
    """A wall across the workspace at x with one rectangular window."""
    x0, x1 = x, x + thickness
    return [((x0, -3.0, 0.0), (x1, y_lo, 3.0)), ((x0, y_hi, 0.0), (x1, 3.0, 3.0)),
            ((x0, y_lo, 0.0), (x1, y_hi, z_lo)), ((x0, y_lo, z_hi), (x1, y_hi, 3.0))]


SCENARIOS = {
    # name: (scene, start state, direction field, cycles)
    "free_zigzag": (scene("free", [], (13.0, 0.0, 1.5)), np.r_[1.0, 0.0, 1.2, 0, 0, 0, 0, 0, 0],
                    via([(4.0, 2.0, 2.0), (8.0, -2.0, 0.8), (13.0, 0.0, 1.5)]), 200),
    "wall_slide": (scene("wall", [((2.0, -3.0, 0.0), (13.0, -1.0, 3.0))], (13.0, 0.0, 1.5)),
                   np.r_[1.0, 0.5, 1.5, 0, 0, 0, 0, 0, 0], constant((1.0, -0.25, 0.05)), 120),
    "wall_stop": (scene("wall", [((2.0, -3.0, 0.0), (13.0, -1.0, 3.0))], (13.0, 0.0, 1.5)),
                  np.r_[5.0, 2.5, 1.5, 0, 0, 0, 0, 0, 0], constant((0.0, -1.0, 0.0)), 60),
    "windows": (scene("windows", window_wall(4.0, -0.4, 0.4, 1.6, 2.4) + window_wall(8.0, 1.2, 2.0, 0.4, 1.2),
                      (12.5, 0.0, 1.5)), np.r_[1.0, -1.0, 1.0, 0, 0, 0, 0, 0, 0],
                via([(3.5, 0.0, 2.0), (4.7, 0.0, 2.0), (7.5, 1.6, 0.8), (8.7, 1.6, 0.8), (12.5, 0.0, 1.5)]), 200),
    "pillars_goal": (scene("pillars", [((3.0, 0.25, 0.0), (3.4, 0.85, 3.0)), ((6.0, 0.35, 0.0), (6.4, 1.0, 3.0)),
                                       ((6.0, -1.0, 0.0), (6.4, -0.35, 3.0))], (9.0, 0.0, 1.5)),
                     np.r_[1.0, 0.1, 1.5, 0, 0, 0, 0, 0, 0], via([(9.0, 0.0, 1.5)]), 150),
}


def fly(core, x0, directions_fn, cycles):
    """Closed loop; without a candidate the rest of the last accepted plan is flown (it was validated), and when
    that is used up the vehicle holds its position at rest, as the streamer does."""
    n, committed, dt = core.config.horizon_stages, core.config.committed_stages, core.config.dt_s
    x, prev, applied, remaining = x0.copy(), None, None, None    # prev: the plan whose first stages led to x
    rows = []
    for _ in range(cycles):
        started = time.perf_counter()
        result = core.plan(x, prev, applied, directions_fn)
        plan_ms = (time.perf_counter() - started) * 1e3
        rows.append((result.status, result.ok, result.update_solve_ms, result.osqp_solve_ms, result.iterations,
                     plan_ms))
        if result.ok:
            remaining = result.jerks                             # validated jerks from x on
        if remaining is None or len(remaining) < committed:
            x, prev, applied, remaining = np.concatenate([x[0:3], np.zeros(6)]), None, None, None  # hold at rest
            continue
        prev = np.concatenate([remaining, np.repeat(remaining[-1:], n - len(remaining), axis=0)])
        x = rollout(x, remaining[:committed], dt)[-1]
        applied, remaining = remaining[committed - 1], remaining[committed:]
    return rows


def stats(values):
    v = np.asarray(values, float)
    return {"median": round(float(np.median(v)), 4), "p95": round(float(np.percentile(v, 95)), 4),
            "max": round(float(v.max()), 4)} if len(v) else {}


def summarise(rows):
    solved = [r for r in rows if r[4] > 0]                 # cycles that ran OSQP
    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r[0]] = statuses.get(r[0], 0) + 1
    return {"cycles": len(rows), "no_candidate": sum(not r[1] for r in rows), "statuses": statuses,
            "update_solve_ms": stats([r[2] for r in solved]), "osqp_solve_ms": stats([r[3] for r in solved]),
            "iterations": stats([r[4] for r in solved]), "plan_ms": stats([r[5] for r in rows])}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="write the JSON here (default: stdout)")
    parser.add_argument("--repeat", type=int, default=1, help="fly every scenario this many times")
    args = parser.parse_args(argv)
    config, limits = PlannerConfig(), VehicleLimits()
    report, every = {"scenarios": {}}, []
    for name, (sc, x0, directions_fn, cycles) in SCENARIOS.items():
        core = PlannerCore(config, limits, sc)
        fly(core, x0, directions_fn, 3)                    # warm-up: numba kernels loaded, OSQP factorised
        rows = []
        for _ in range(args.repeat):
            core = PlannerCore(config, limits, sc)
            rows += fly(core, x0, directions_fn, cycles)
        report["scenarios"][name] = summarise(rows)
        every += rows
    report["all"] = summarise(every)
    report["targets_ms"] = {"update_solve_median": TARGET_MEDIAN_MS, "update_solve_max": TARGET_MAX_MS}
    report["meets_targets"] = bool(report["all"]["update_solve_ms"]["median"] <= TARGET_MEDIAN_MS
                                   and report["all"]["update_solve_ms"]["max"] <= TARGET_MAX_MS)
    report["config"] = {k: getattr(config, k) for k in ("horizon_stages", "obstacle_slots", "osqp_eps_abs",
                                                        "osqp_rho", "osqp_max_iter", "osqp_time_limit_s",
                                                        "screen_slack", "screen_rounds")}
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
