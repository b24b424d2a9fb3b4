"""One in-process episode (docs/reference.md): plan → validate → commit two stages, at the 10 Hz cycle, until the vehicle
succeeds, collides or times out.

The executed trajectory is the executing reference itself (perfect tracking, as in the paper's simulations,
`hfmpc.common.reference.ExecutingReference`: the rule the streamer flies): it is made of the same constant-jerk
stages the planner produced and the validator accepted, so every metric is computed exactly on what the validator
certified. When a candidate is rejected (or the QP fails) the vehicle keeps executing the future of the last
accepted plan and, once that runs out, its braking tail and then the hold where the tail ends; planning goes on
from there.

With events (`hfmpc sim --events`), goals and boxes change at their times (`episode_updates.py`): the planner and
the validator are made again on the scene they change to, a collision is judged against the boxes standing, and
the report gains `events` (each with its outcome) and `map_versions`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from hfmpc.common.braking import BrakingConfig
from hfmpc.common.errors import InputError
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.metrics import SuccessRule, episode_metrics, goal_dwell_end_s, min_clearance_m
from hfmpc.common.passage import passages_crossed
from hfmpc.common.reference import ExecutingReference
from hfmpc.common.scene import Scene
from hfmpc.common.trajectory import Segments
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.core import PlannerCore, aligned_previous
from hfmpc.services.planner.episode_updates import EpisodeUpdates, FieldBuilder
from hfmpc.services.planner.events import Events
from hfmpc.common.validate import ValidatorConfig, ValidatorGeometry, validate

DirectionsFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class EpisodeConfig:
    # Offline episodes are deterministic: OSQP's wall-clock limit (a real-time guard of the planner process) would
    # make outcomes depend on machine load; the iteration cap bounds every solve the same way.
    planner: PlannerConfig = field(default_factory=lambda: PlannerConfig(osqp_time_limit_s=1.0))
    limits: VehicleLimits = field(default_factory=VehicleLimits)
    # The paper's validator: the experiments reproduce its method. The braking-tail certificate (a runtime safety
    # addition of ours, on in the validator process) would reject Dijkstra-MPC's corner-cutting candidates and so
    # change the matched comparison; `ValidatorConfig(braking_tail=True)` runs episodes with it.
    validator: ValidatorConfig = field(default_factory=lambda: ValidatorConfig(braking_tail=False))
    success: SuccessRule = field(default_factory=SuccessRule)
    timeout_s: float | None = None          # None: the scene's own timeout


@dataclass(frozen=True)
class EpisodeResult:
    report: dict                # the docs/reference.md `--json` object
    trajectory: Segments      # executed, constant-jerk segments (the `--traj` arrays)
    cycle_log: dict             # per cycle: qp_ms, cycle_ms, iterations, accepted (numpy arrays, for benchmarks)


def run_episode(scene: Scene, directions_fn: DirectionsFn, start: np.ndarray, *, method: str,
                start_index: int | None = None, config: EpisodeConfig = EpisodeConfig(),
                progress: Callable[[float], None] | None = None, events: Events | None = None,
                build: FieldBuilder | None = None) -> EpisodeResult:
    """Fly from `start` (at rest) to the scene's goal with the given direction provider; with `events`, the goal
    and map changes they hold, the fields of the changed scenes made by `build`."""
    start = checked_start(start)
    if events is not None and build is None:
        raise InputError("build", None, "events need a field builder for the changed scenes")
    pc = config.planner
    timeout_s = scene.timeout_s if config.timeout_s is None else float(config.timeout_s)
    n, dt, commit = pc.horizon_stages, pc.dt_s, pc.committed_stages
    cycle_s = commit * dt
    core = PlannerCore(pc, config.limits, scene)
    geometry = ValidatorGeometry.from_scene(scene)
    clearance_geometry = _clearance_geometry(scene)
    updates = None if events is None else EpisodeUpdates(scene, events, build, directions_fn, dt, config.validator)
    goal_scene = scene
    reference = ExecutingReference(braking=BrakingConfig(config.limits))     # in episode seconds
    x, t = np.concatenate([start, np.zeros(6)]), 0.0
    applied_jerk = np.zeros(3)
    segments: list[Segments] = []
    log = CycleLog()
    counts = dict(cycles=0, rejected=0, failed_solves=0, fallback_cycles=0)
    outcome = "timeout"
    for cycle in range(1, int(math.ceil(timeout_s / cycle_s)) + 1):
        counts["cycles"] = cycle
        if updates is not None and updates.advance(t, reference):
            core = PlannerCore(pc, config.limits, updates.planning_scene)
            geometry, goal_scene, directions_fn = updates.geometry, updates.goal_scene, updates.directions
            clearance_geometry = _clearance_geometry(updates.present_scene)
        # A braking the map change started ahead of this cycle is what the vehicle flies now: the next cycle
        # plans from it (a plan from t would start before it).
        if updates is None or t >= updates.braking_from_s - 1e-9:
            tic = time.perf_counter()
            # The nominal is the executing plan's future aligned so that the core's shift by `commit` lands on x.
            # An executing plan used up exactly to its end leaves no future to shift: plan from a cold nominal.
            future = reference.plan_future(t)
            prev = None if future is None or len(future) == 0 else aligned_previous(future, n, commit)
            result = core.plan(x, prev, applied_jerk, directions_fn)
            accepted = result.ok and validate((x, t, dt, result.jerks), geometry, reference_state_at_t0=x, now_s=t,
                                              config=config.validator).accepted
            if accepted:
                reference.follow(Segments.from_plan(x, t, dt, result.jerks), cycle)
            elif result.ok:
                counts["rejected"] += 1
            else:
                counts["failed_solves"] += 1
            log.record(result.update_solve_ms, 1e3 * (time.perf_counter() - tic), result.iterations, accepted)

        if not reference.has_plan:
            outcome = "no_plan"
            break
        # past the plan's horizon, what the streamer flies: its braking tail, then the hold where it ends
        counts["fallback_cycles"] += reference.exhausted(t + cycle_s)
        piece = reference.segments(t, t + cycle_s)
        segments.append(piece)
        x, t = piece.end_state(), piece.end_s
        applied_jerk = piece.jerk[-1]
        if progress is not None:
            progress(t)
        if min_clearance_m(piece, **clearance_geometry) < 0.0:
            outcome = "collision"
            break
        if _dwell_possible(x, goal_scene) and _succeeded(segments, goal_scene, config.success):
            outcome = "success"
            break

    if not segments:
        raise InputError("start", start.tolist(), f"no plan could be made from it ({outcome})")
    traj = Segments.concatenate(segments)
    report = episode_report(goal_scene, traj, config.success, method=method, start_index=start_index, start=start,
                            outcome=outcome, counts=counts, log=log)
    if updates is not None:
        report["events"] = updates.log
        report["map_versions"] = [e["map_version"] for e in updates.log if "map_version" in e]
        report["collision"] = report["collision"] or outcome == "collision"
        report["success"] = report["success"] and outcome != "collision"
    return EpisodeResult(report, traj, {**log.arrays(), "accepted": np.array(log.accepted)})


def _clearance_geometry(scene: Scene) -> dict:
    return dict(obstacles_lo=scene.obstacles_lo, obstacles_hi=scene.obstacles_hi, workspace_min=scene.workspace_min,
                workspace_max=scene.workspace_max, body_radius_m=scene.vehicle.body_radius)


@dataclass
class CycleLog:
    """Per cycle of an episode: QP solve time, whole cycle time, QP iterations, whether the plan was taken."""
    qp_ms: list[float] = field(default_factory=list)
    cycle_ms: list[float] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)
    accepted: list[bool] = field(default_factory=list)

    def record(self, qp_ms: float, cycle_ms: float, iterations: int, accepted: bool) -> None:
        self.qp_ms.append(qp_ms)
        self.cycle_ms.append(cycle_ms)
        self.iterations.append(iterations)
        self.accepted.append(bool(accepted))

    def arrays(self) -> dict[str, np.ndarray]:
        return {"qp_ms": np.array(self.qp_ms), "cycle_ms": np.array(self.cycle_ms),
                "iterations": np.array(self.iterations)}


def episode_report(scene: Scene, traj: Segments, rule: SuccessRule, *, method: str, start_index: int | None,
                   start: np.ndarray, outcome: str, counts: dict[str, int], log: CycleLog) -> dict:
    """The docs/reference.md `--json` object of an episode that flew `traj` and ended in `outcome`; `counts`:
    cycles, rejected, failed_solves, fallback_cycles."""
    metrics = episode_metrics(traj, scene, rule)
    covered = traj if metrics["success_time_s"] is None else traj.truncate(metrics["success_time_s"])
    return {
        "scene": scene.name,
        "method": method,
        "start_index": start_index,
        "start": start.tolist(),
        "goal": np.asarray(scene.goal.center).tolist(),
        "success": bool(metrics["success"]),
        "collision": bool(metrics["collision"]),
        "timeout": outcome == "timeout",
        "outcome": outcome if not metrics["success"] else "success",
        "duration_s": float(metrics["duration_s"]),
        "path_length_m": float(metrics["path_length_m"]),
        "min_clearance_m": float(metrics["min_clearance_m"]),
        "rms_jerk": float(metrics["rms_jerk"]),
        "cycles": counts["cycles"],
        "rejected": counts["rejected"],
        "failed_solves": counts["failed_solves"],
        "fallback_cycles": counts["fallback_cycles"],
        "qp_ms": stats_ms(log.qp_ms),
        "cycle_ms": stats_ms(log.cycle_ms),
        "qp_iterations": {"median": float(np.median(log.iterations)), "max": int(max(log.iterations))},
        "passage": passage_class(covered, scene),
    }


def _dwell_possible(x: np.ndarray, scene: Scene) -> bool:
    return float(np.linalg.norm(x[0:3] - scene.goal.center)) <= scene.goal.radius


def _succeeded(segments: list[Segments], scene: Scene, rule: SuccessRule) -> bool:
    # Only the recent past can complete a dwell; collisions were checked stage by stage already.
    window_s = rule.dwell_s + 0.5
    recent = Segments.concatenate(segments[-int(math.ceil(window_s / segments[-1].duration_s)) - 1:])
    return goal_dwell_end_s(recent, goal_center=scene.goal.center, goal_radius_m=scene.goal.radius,
                            rule=rule) is not None


def passage_class(traj: Segments, scene: Scene) -> str | None:
    if not scene.passages:
        return None
    crossed = passages_crossed(traj, scene.passages)
    return crossed[0] if crossed else "none"


def stats_ms(values_ms: list[float]) -> dict[str, float]:
    a = np.asarray(values_ms, dtype=np.float64)
    if len(a) == 0:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def checked_start(start: object) -> np.ndarray:
    try:
        p = np.array(start, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError("start", start, "must be three numbers x,y,z") from None
    if p.shape != (3,) or not np.isfinite(p).all():
        raise InputError("start", start, "must be three finite numbers x,y,z")
    return p
