"""What a plausible message looks like to a receiver (docs/architecture.md, "Inbound gate"): `EnvelopeConfig`, and
the time and value checks the inbound gate (`hfmpc.common.inbound`, whose docstring lists the bounds) runs on every
decoded message. The recorder runs the value checks on its own too.
"""
from __future__ import annotations

import numbers
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hfmpc.common.braking import braking_tail
from hfmpc.common.config_fields import store_finite_nonnegative
from hfmpc.common.errors import InputError
from hfmpc.common.geometry import checked_workspace
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.messages import DirectionQuery, Goal, Message, Pose, Setpoint, Trajectory
from hfmpc.common.trajectory import Segments

PACKET_LIMIT_M = 32.767         # int16 mm: the position range of a full-state setpoint packet


@dataclass(frozen=True)
class EnvelopeConfig:
    """What a plausible message looks like to this receiver. Without a workspace only the packet range bounds
    positions (a service that loads no scene)."""
    workspace_min_m: tuple[float, float, float] | None = None
    workspace_max_m: tuple[float, float, float] | None = None
    workspace_margin_m: float = 1.0
    limits: VehicleLimits = field(default_factory=VehicleLimits)
    limit_factor: float = 2.0           # values up to this multiple of the vehicle limits are plausible
    clock_skew_s: float = 0.5
    max_age_s: float = 1.0              # captures and plan starts older than this are of no use to anyone
    planner_period_s: float = 0.1
    min_dt_s: float = 1e-3
    max_dt_s: float = 1.0
    max_stages: int = 64
    max_window_entries: int = 65536     # per key
    flood_factor: float = 10.0          # messages a key may bring per second, in multiples of its nominal rate
    default_rate_hz: float = 20.0       # the nominal rate of topics sent on demand (goals, map updates)
    min_budget_hz: float = 50.0         # no key's budget is below this (status: 1 Hz and on every change)
    live: bool = True                   # False: recorded traffic replayed to a display; no time or replay checks

    def __post_init__(self) -> None:
        if (self.workspace_min_m is None) != (self.workspace_max_m is None):
            raise InputError("workspace_min_m", self.workspace_min_m, "give both workspace corners or neither")
        if self.workspace_min_m is not None:
            lo, hi = checked_workspace(self.workspace_min_m, self.workspace_max_m)
            object.__setattr__(self, "workspace_min_m", tuple(float(v) for v in lo))
            object.__setattr__(self, "workspace_max_m", tuple(float(v) for v in hi))
        if not isinstance(self.live, bool):
            raise InputError("live", self.live, "must be True or False")
        if not isinstance(self.limits, VehicleLimits):
            raise InputError("limits", self.limits, "must be a VehicleLimits")
        store_finite_nonnegative(self, ("workspace_margin_m", "limit_factor", "clock_skew_s", "max_age_s",
                                        "planner_period_s", "min_dt_s", "max_dt_s", "flood_factor",
                                        "default_rate_hz", "min_budget_hz"))
        if not 0.0 < self.min_dt_s <= self.max_dt_s:
            raise InputError("min_dt_s", self.min_dt_s, f"must lie in (0, max_dt_s = {self.max_dt_s}]")
        for name in ("max_stages", "max_window_entries"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise InputError(name, value, "must be an integer >= 1")

    @classmethod
    def for_scene(cls, scene, **changes) -> EnvelopeConfig:
        return cls(workspace_min_m=tuple(scene.workspace_min), workspace_max_m=tuple(scene.workspace_max),
                   **changes)

    @property
    def window_s(self) -> float:
        """How long a payload's digest and a (stamp, seq) pair are remembered: stamps up to clock_skew_s in the
        future stay in the window that long, so twice the skew."""
        return 2.0 * self.clock_skew_s

    @property
    def position_bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of a plausible position: the grown workspace, clipped to the packet range."""
        packet = np.full(3, PACKET_LIMIT_M)
        if self.workspace_min_m is None:
            return -packet, packet
        margin = self.workspace_margin_m
        return (np.maximum(np.asarray(self.workspace_min_m) - margin, -packet),
                np.minimum(np.asarray(self.workspace_max_m) + margin, packet))


# ------------------------------------------------------------------------------------------------------ values

def check_values(msg: Message, config: EnvelopeConfig) -> str:
    """'' when the values of `msg` are plausible (module docstring), else what is not, naming the field."""
    checker = _VALUE_CHECKS.get(type(msg))
    return checker(msg, config) if checker else ""


def _positions(name: str, points: np.ndarray, config: EnvelopeConfig) -> str:
    lo, hi = config.position_bounds_m
    bad = np.flatnonzero(((points < lo) | (points > hi)).any(axis=-1).reshape(-1))
    if len(bad):
        return f"{name} {np.round(points.reshape(-1, 3)[bad[0]], 3).tolist()} outside {lo.tolist()}..{hi.tolist()}"
    return ""


def _norm(name: str, vectors: np.ndarray, limit: float, unit: str) -> str:
    top = float(np.max(np.linalg.norm(vectors.reshape(-1, 3), axis=1))) if vectors.size else 0.0
    return f"|{name}| = {top:.4g} {unit} beyond {limit:.4g} {unit}" if not top <= limit else ""


def _check_pose(pose: Pose, config: EnvelopeConfig) -> str:
    limits, k = config.limits, config.limit_factor
    return (_positions("Pose.position_m", pose.position_m, config)
            or _norm("Pose.velocity_mps", pose.velocity_mps, k * limits.v_max_mps, "m/s"))


def _check_setpoint(sp: Setpoint, config: EnvelopeConfig) -> str:
    limits, k = config.limits, config.limit_factor
    return (_positions("Setpoint.position_m", sp.position_m, config)
            or _norm("Setpoint.velocity_mps", sp.velocity_mps, k * limits.v_max_mps, "m/s")
            or _norm("Setpoint.acceleration_mps2", sp.acceleration_mps2, k * limits.a_max_mps2, "m/s²"))


def _check_goal(goal: Goal, config: EnvelopeConfig) -> str:
    lo, hi = config.position_bounds_m
    if not goal.radius_m <= float(np.linalg.norm(hi - lo)):
        return f"Goal.radius_m {goal.radius_m:.4g} larger than the workspace"
    return _positions("Goal.center_m", goal.center_m, config)


def _check_query(query: DirectionQuery, config: EnvelopeConfig) -> str:
    return _positions("DirectionQuery.points_m", query.points_m, config)


def _check_trajectory(plan: Trajectory, config: EnvelopeConfig) -> str:
    limits, k = config.limits, config.limit_factor
    v_max, a_max, j_max = k * limits.v_max_mps, k * limits.a_max_mps2, k * limits.j_max_mps3
    if not config.min_dt_s <= plan.dt_s <= config.max_dt_s:
        return f"Trajectory.dt_s {plan.dt_s!r} outside [{config.min_dt_s}, {config.max_dt_s}] s"
    if plan.stages > config.max_stages:
        return f"Trajectory.jerk_mps3 has {plan.stages} stages, more than {config.max_stages}"
    problem = (_positions("Trajectory.x0[0:3]", plan.x0[0:3], config)
               or _norm("Trajectory.x0[3:6]", plan.x0[3:6], v_max, "m/s")
               or _norm("Trajectory.x0[6:9]", plan.x0[6:9], a_max, "m/s²")
               or _norm("Trajectory.jerk_mps3", plan.jerk_mps3, j_max, "m/s³"))
    if problem:
        return problem
    # With every input bounded the rollout is finite; its exact extrema must stay plausible too.
    traj = Segments.from_plan(plan.x0, 0.0, plan.dt_s, plan.jerk_mps3)
    problem = _rollout_problem("rollout", traj, config, v_max, a_max)
    if problem:
        return problem
    tail = braking_tail(traj.end_state())
    if tail.empty:
        return ""
    return _rollout_problem("braking tail", tail.trajectory(traj.end_s), config, v_max, a_max)


def _rollout_problem(what: str, traj: Segments, config: EnvelopeConfig, v_max: float, a_max: float) -> str:
    lo, hi = traj.position_bounds()
    problem = _positions(f"Trajectory {what} position", np.concatenate([lo, hi]), config)
    if problem:
        return problem
    speed = float(np.max(traj.max_speed_mps()))
    if not speed <= v_max:
        return f"Trajectory {what} reaches |v| = {speed:.4g} m/s beyond {v_max:.4g} m/s"
    accel = float(np.max(traj.max_acceleration_mps2()))
    if not accel <= a_max:
        return f"Trajectory {what} reaches |a| = {accel:.4g} m/s² beyond {a_max:.4g} m/s²"
    return ""


_VALUE_CHECKS: dict[type, Callable[[Message, EnvelopeConfig], str]] = {
    Pose: _check_pose, Setpoint: _check_setpoint, Goal: _check_goal, DirectionQuery: _check_query,
    Trajectory: _check_trajectory}


# -------------------------------------------------------------------------------------------------------- time

def check_time(msg: Message, now_ns: int, config: EnvelopeConfig) -> str:
    """'' when the stamps of `msg` are plausible at the receiver's wall time `now_ns`, else what is not."""
    skew_ns = round(config.clock_skew_s * 1e9)
    age_ns = round(config.max_age_s * 1e9)
    name = type(msg).__name__
    if abs(msg.stamp_ns - now_ns) > skew_ns:
        return f"{name}.stamp_ns is {(msg.stamp_ns - now_ns) * 1e-9:+.3f} s from now (skew ±{config.clock_skew_s} s)"
    if isinstance(msg, Pose):
        if msg.capture_ns > now_ns + skew_ns:
            return f"Pose.capture_ns is {(msg.capture_ns - now_ns) * 1e-9:+.3f} s in the future"
        if msg.capture_ns < now_ns - age_ns:
            return f"Pose.capture_ns is {(now_ns - msg.capture_ns) * 1e-9:.3f} s old (max {config.max_age_s} s)"
    if isinstance(msg, Trajectory):
        lead_ns = round(2 * config.planner_period_s * 1e9)
        if msg.t0_ns > now_ns + lead_ns:
            return (f"Trajectory.t0_ns is {(msg.t0_ns - now_ns) * 1e-9:+.3f} s ahead (at most two planner periods, "
                    f"{2 * config.planner_period_s} s)")
        if msg.t0_ns < now_ns - age_ns:
            return f"Trajectory.t0_ns is {(now_ns - msg.t0_ns) * 1e-9:.3f} s old (max {config.max_age_s} s)"
    return ""


def warm_up_value_checks(config: EnvelopeConfig) -> None:
    """Load the kernels the value checks use (compiled or from numba's cache) on a throwaway plan, so that the
    first real plan is not delayed by them inside a Zenoh callback or a writer thread."""
    lo, hi = config.position_bounds_m
    x0 = np.concatenate([0.5 * (lo + hi), [0.3, 0.0, 0.0, 0.1, 0.0, 0.0]])
    check_values(Trajectory(stamp_ns=0, seq=0, plan_id=0, epoch_ns=0, t0_ns=0, dt_s=0.05, x0=x0,
                            jerk_mps3=np.full((12, 3), 0.1), committed_stages=2, method="hf", solve_ms=0.0,
                            x0_source="reference"), config)
