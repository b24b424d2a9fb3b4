"""One Adapted IPC episode in process (docs/methods.md and docs/reference.md): A* → simplification → corridors once (static known map),
then the jerk MPC re-solved at 100 Hz until success, collision or timeout.

Execution: each solve's first-stage jerk is applied for one solve period (10 ms), so the executed trajectory is
made of constant-jerk segments and every metric is exact. After a failed solve the vehicle keeps flying the last
successful solution (its stages in time order); when that runs out the episode ends with `horizon_exhausted`.
The report has exactly the keys of `hfmpc.services.planner.episode.run_episode` (`rejected` is 0: IPC has no
validator in the loop). Deterministic: OSQP runs to its iteration cap, never to a wall-clock limit.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from hfmpc.common import dynamics
from hfmpc.common.errors import InputError
from hfmpc.common.geometry import clearance
from hfmpc.common.grid import Domain, build_domain
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.metrics import SuccessRule, goal_dwell_end_s, min_clearance_m
from hfmpc.common.scene import Scene, Vehicle
from hfmpc.common.trajectory import Segments
from hfmpc.services.planner.episode import CycleLog, EpisodeResult, checked_start, episode_report
from hfmpc.services.planner.ipc.astar import astar_route
from hfmpc.services.planner.ipc.config import IPC_REFERENCE_SPACING_M, IpcConfig
from hfmpc.services.planner.ipc.corridor import Corridor, build_corridors
from hfmpc.services.planner.ipc.mpc import IpcMpc, MpcSolution
from hfmpc.services.planner.ipc.simplify import route_polyline, shortcut, split_long


@dataclass(frozen=True)
class IpcEpisodeConfig:
    ipc: IpcConfig = field(default_factory=IpcConfig)
    limits: VehicleLimits = field(default_factory=VehicleLimits)
    success: SuccessRule = field(default_factory=SuccessRule)
    timeout_s: float | None = None          # None: the scene's own timeout

    def __post_init__(self) -> None:
        for name, kind in (("ipc", IpcConfig), ("limits", VehicleLimits), ("success", SuccessRule)):
            if not isinstance(getattr(self, name), kind):
                raise InputError(name, type(getattr(self, name)).__name__, f"must be a {kind.__name__}")
        if self.timeout_s is not None and (isinstance(self.timeout_s, bool) or not isinstance(
                self.timeout_s, (int, float)) or not (math.isfinite(self.timeout_s) and self.timeout_s > 0.0)):
            raise InputError("timeout_s", self.timeout_s, "must be None or a finite number > 0")


@dataclass(frozen=True)
class IpcPlan:
    """What the front end computes once per episode."""
    route_cost_m: float         # A* route length over voxel centres
    path: np.ndarray            # (K, 3) simplified path, start → goal centre
    corridors: list[Corridor]   # one per path segment


def plan_corridors(scene: Scene, start: np.ndarray, config: IpcConfig) -> IpcPlan:
    """A* on the scene's grid (with the extra A* margin where start and goal allow it), collinear pruning +
    exact line-of-sight shortcutting, long segments cut, one corridor per segment."""
    domain = build_domain(scene)
    goal = np.asarray(scene.goal.center, dtype=np.float64)
    domain.require_in_omega(start, "start")
    r = scene.vehicle.inflation
    start_clearance_m = float(clearance(start, scene.obstacles_lo, scene.obstacles_hi, scene.workspace_min,
                                        scene.workspace_max))
    if start_clearance_m <= r:
        # Its voxel's centre is free, but no corridor can hold a point inside an inflated obstacle.
        raise InputError("start", start.tolist(), f"within the inflation {r:g} m of an obstacle or workspace face "
                                                  f"(distance {start_clearance_m:.3f} m)")
    route = astar_route(_margin_domain(scene, config.astar_margin_m, start, goal) or domain, start, goal)
    geometry = (scene.obstacles_lo, scene.obstacles_hi, scene.workspace_min, scene.workspace_max)
    polyline = route_polyline(start, goal, route.voxels, domain.grid.origin, domain.grid.h)
    path = split_long(shortcut(polyline, *geometry, inflation_m=r, margin_m=config.los_margin_m),
                      config.max_segment_m)
    corridors = build_corridors(path, *geometry, inflation_m=r, box_margin_m=config.corridor_box_margin_m,
                                shrink_m=config.corridor_shrink_m)
    return IpcPlan(route_cost_m=route.cost_m, path=path, corridors=corridors)


def _margin_domain(scene: Scene, margin_m: float, start: np.ndarray, goal: np.ndarray) -> Domain | None:
    """The domain of the scene with the safety margin grown by `margin_m`, if start and goal are in its Ω."""
    if margin_m == 0.0:
        return None
    vehicle = Vehicle(scene.vehicle.body_radius, scene.vehicle.safety_margin + margin_m)
    try:
        domain = build_domain(dataclasses.replace(scene, vehicle=vehicle))
    except InputError:                      # the goal region is too narrow for the margin
        return None
    return domain if domain.in_omega(np.stack([start, goal])).all() else None


class PathReference:
    """Arc-length parametrisation of the path and the MPC's reference points along it.

    The reference starts at the vehicle's projection onto the path (never moving backwards) and advances at
    min(v_cruise, sqrt(2 a_max d)), d the path length left, so it slows into the goal like the HF speed profile.
    """

    def __init__(self, path: np.ndarray, cruise_mps: float, a_max_mps2: float):
        self.path = np.asarray(path, dtype=np.float64)
        self.lengths = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(self.lengths)])
        self.tangents = np.diff(self.path, axis=0) / self.lengths[:, None]
        self.total_m = float(self.cum[-1])
        self.cruise_mps, self.a_max_mps2 = cruise_mps, a_max_mps2

    def segment_of(self, s: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.lengths) - 1)

    def point(self, s: np.ndarray) -> np.ndarray:
        seg = self.segment_of(s)
        return self.path[seg] + (s - self.cum[seg])[..., None] * self.tangents[seg]

    def project(self, p: np.ndarray, segments: range) -> float:
        """Arc length of the point of the given segments closest to p."""
        best_d, best_s = np.inf, 0.0
        for seg in segments:
            u = float(np.clip((p - self.path[seg]) @ self.tangents[seg], 0.0, self.lengths[seg]))
            d = float(np.linalg.norm(self.path[seg] + u * self.tangents[seg] - p))
            if d < best_d:
                best_d, best_s = d, float(self.cum[seg]) + u
        return best_s

    def speed(self, s: np.ndarray) -> np.ndarray:
        return np.minimum(self.cruise_mps, np.sqrt(2.0 * self.a_max_mps2 * np.maximum(self.total_m - s, 0.0)))

    def ahead(self, s0: float, n: int, dt: float, v0_mps: float = math.inf, ramp_mps2: float = math.inf
              ) -> np.ndarray:
        """Arc lengths s_0..s_n of the reference points, one stage apart. The reference speed also ramps up from
        the vehicle's speed along the path, v0 + ramp·t, so that a slow vehicle is not asked to be in corridors it
        cannot reach within the horizon (from rest, a reference at cruise made the first QP infeasible)."""
        s = np.empty(n + 1)
        s[0] = s0
        for k in range(n):
            speed = min(float(self.speed(s[k])), v0_mps + ramp_mps2 * (k + 1) * dt)
            s[k + 1] = min(self.total_m, s[k] + dt * speed)
        return s


class IpcController:
    """The 100 Hz backend state between solves: progress along the path and the corridor holding the vehicle.

    Stage k of a solve is constrained to corridor c_k: c_0 is the corridor holding the vehicle (advanced to the
    next one once the vehicle is inside it and the reference has moved on), and c_k follows the segment of the
    stage's reference end point but advances by at most one corridor per stage, so consecutive stages in
    different corridors meet at a point of their overlap.
    """

    def __init__(self, plan: IpcPlan, config: IpcConfig, limits: VehicleLimits):
        self.plan, self.config = plan, config
        self.mpc = IpcMpc(config, limits, plan.corridors)
        self.reference = PathReference(plan.path, config.cruise_speed_mps, limits.a_max_mps2)
        self.current = 0            # corridor holding the vehicle
        self.s_done = 0.0           # arc length reached (never decreases)

    def solve(self, x: np.ndarray, applied_jerk: np.ndarray) -> tuple[MpcSolution, np.ndarray]:
        """One MPC solve from state x; returns the solution and the stage → corridor assignment it used."""
        n, ref, corridors = self.config.horizon_stages, self.reference, self.plan.corridors
        p = x[0:3]
        self.s_done = max(self.s_done, ref.project(p, range(self.current, min(self.current + 2, len(corridors)))))
        seg_now = ref.segment_of(np.array([self.s_done]))[0]
        if self.config.design == "ipc":
            # IPC's reference: the nearest path point for stage 1, then a fixed spacing along the path; the
            # velocities are the differences over the step (from the vehicle's position for stage 1).
            s_stages = np.minimum(self.s_done + IPC_REFERENCE_SPACING_M * np.arange(n), ref.total_m)
        else:
            v_along = max(0.0, float(x[3:6] @ ref.tangents[seg_now]))
            s_stages = ref.ahead(self.s_done, n, self.config.dt_s, v_along, self.config.reference_ramp_mps2)[1:]
        seg = ref.segment_of(s_stages)
        if self.current + 1 < len(corridors) and seg[0] > self.current and corridors[self.current + 1].contains(p):
            self.current += 1
        assignment = np.empty(n, dtype=np.int64)
        assignment[0] = self.current
        for k in range(1, n):
            assignment[k] = min(max(seg[k], assignment[k - 1]), assignment[k - 1] + 1)
        ref_pos = ref.point(s_stages)
        if self.config.design == "ipc":
            ref_vel = np.diff(np.vstack([p, ref_pos]), axis=0) / self.config.dt_s
        else:
            ref_speed = np.diff(np.concatenate([[self.s_done], s_stages])) / self.config.dt_s
            ref_vel = ref_speed[:, None] * ref.tangents[seg]
        solution = self.mpc.solve(x, ref_pos, ref_vel, applied_jerk, assignment)
        if not solution.ok and np.any(assignment != self.current):
            # Entering the next corridors in time may be impossible (e.g. a sharp turn taken fast): stay in the
            # corridor holding the vehicle for this solve; braking inside it is feasible from any state in it.
            assignment = np.full(n, self.current)
            solution = self.mpc.solve(x, ref_pos, ref_vel, applied_jerk, assignment)
        return solution, assignment


def run_ipc_episode(scene: Scene, start: np.ndarray, *, start_index: int | None = None,
                    config: IpcEpisodeConfig = IpcEpisodeConfig(),
                    progress: Callable[[float], None] | None = None) -> EpisodeResult:
    """Fly Adapted IPC from `start` (at rest) to the scene's goal; the report has run_episode's keys."""
    if not isinstance(scene, Scene):
        raise InputError("scene", type(scene).__name__, "must be a hfmpc.common.scene.Scene")
    if not isinstance(config, IpcEpisodeConfig):
        raise InputError("config", type(config).__name__, "must be an IpcEpisodeConfig")
    start = checked_start(start)
    c = config.ipc
    timeout_s = scene.timeout_s if config.timeout_s is None else float(config.timeout_s)
    plan = plan_corridors(scene, start, c)
    controller = IpcController(plan, c, config.limits)
    n, tick_s, per_stage = c.horizon_stages, c.period_s, c.ticks_per_stage
    clearance_geometry = dict(obstacles_lo=scene.obstacles_lo, obstacles_hi=scene.obstacles_hi,
                              workspace_min=scene.workspace_min, workspace_max=scene.workspace_max,
                              body_radius_m=scene.vehicle.body_radius)
    goal_center, goal_radius = np.asarray(scene.goal.center), float(scene.goal.radius)
    dwell_ticks = int(math.ceil((config.success.dwell_s + 0.5) / tick_s))

    x = np.concatenate([start, np.zeros(6)])
    states, jerks = [], []
    applied_jerk = np.zeros(3)
    executing: tuple[np.ndarray, int] | None = None          # (jerks of the last good solution, its tick)
    log = CycleLog()
    # no braking fallback: a failed solve flies on the last solution; no validator in the loop
    counts = dict(cycles=0, rejected=0, failed_solves=0, fallback_cycles=0)
    outcome = "timeout"

    for tick in range(int(math.ceil(timeout_s / tick_s - 1e-9))):
        counts["cycles"] += 1
        tic = time.perf_counter()
        solution, _ = controller.solve(x, applied_jerk)
        if solution.ok:
            executing = (solution.jerks, tick)
        else:
            counts["failed_solves"] += 1
        log.record(solution.solve_ms, 1e3 * (time.perf_counter() - tic), solution.iterations, solution.ok)

        if executing is None:
            outcome = "no_plan"
            break
        stage = (tick - executing[1]) // per_stage
        if stage >= n:
            outcome = "horizon_exhausted"
            break
        applied_jerk = executing[0][stage]
        states.append(x)
        jerks.append(applied_jerk)
        x = dynamics.step(x, applied_jerk, tick_s)
        if progress is not None:
            progress((tick + 1) * tick_s)
        if (tick + 1) % per_stage == 0 and _collides(states[-per_stage:], jerks[-per_stage:], tick + 1 - per_stage,
                                                     tick_s, clearance_geometry):
            outcome = "collision"
            break
        if np.linalg.norm(x[0:3] - goal_center) <= goal_radius and goal_dwell_end_s(
                _trajectory(states[-dwell_ticks:], jerks[-dwell_ticks:], len(states) - min(dwell_ticks,
                                                                                          len(states)), tick_s),
                goal_center=goal_center, goal_radius_m=goal_radius, rule=config.success) is not None:
            outcome = "success"
            break

    if not states:
        raise InputError("start", start.tolist(), f"no plan could be made from it ({outcome})")
    traj = _trajectory(states, jerks, 0, tick_s)
    report = episode_report(scene, traj, config.success, method="ipc", start_index=start_index, start=start,
                            outcome=outcome, counts=counts, log=log)
    return EpisodeResult(report, traj, {**log.arrays(), "path": plan.path, "route_cost_m": plan.route_cost_m})


def _trajectory(states: list[np.ndarray], jerks: list[np.ndarray], first_tick: int, tick_s: float) -> Segments:
    m = len(states)
    return Segments((first_tick + np.arange(m)) * tick_s, np.full(m, tick_s), np.array(states), np.array(jerks))


def _collides(states: list[np.ndarray], jerks: list[np.ndarray], first_tick: int, tick_s: float,
              geometry: dict) -> bool:
    return min_clearance_m(_trajectory(states, jerks, first_tick, tick_s), **geometry) < 0.0
