"""The direction-field-agnostic planner core (docs/methods.md steps 1–4): one HF-MPC cycle, no Zenoh.

`PlannerCore.plan` takes a direction provider `directions_fn(points (N,3)) -> (N,3)` (unit rows, zero rows where
there is no guidance) — harmonic or Dijkstra, in process or over Zenoh — so HF-MPC and Dijkstra-MPC are this same
code. Obstacles enter the QP as one supporting half-space per stage and nearby inflated obstacle, built about the
nominal rollout: the plane separating the convex hull of the stage's nominal control points from the raw box,
shifted by the inflation radius (so it supports the rounded inflated box; `halfspaces.py`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from hfmpc.common.dynamics import stage_control_points
from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.scene import Scene
from hfmpc.services.planner.arrays import finite_array
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.halfspaces import StageHalfspaces, hull_box_separation, stage_halfspaces
from hfmpc.services.planner.objective import goal_distances, speed_targets, terminal_position_weight
from hfmpc.services.planner.qp import HfMpcQp, QpInputs

START_SLACK_MARGINS = 5.0

DirectionsFn = Callable[[np.ndarray], np.ndarray]

_UNIT_TOLERANCE = 1e-6            # |‖d‖ − 1| allowed for a provider's direction row (as the wire messages)
_ZERO_DIRECTION_NORM = 1e-12      # at or below: the provider has no guidance there


# ------------------------------------------------------------------------------------------------------------------
# Step 1: the initial state

@dataclass(frozen=True)
class InitialState:
    state: np.ndarray       # (9,) x0 = [p, v, a]
    source: str             # "reference" or "measured"
    deviation_m: float      # ‖p_measured − p_reference‖


def select_initial_state(reference_state: np.ndarray, measured_state: np.ndarray, threshold_m: float
                         ) -> InitialState:
    """x0 for the next cycle: the reference state (where the committed stages end) unless the measured position
    deviates from it by more than `threshold_m`, then the measured state."""
    reference = finite_array("reference_state", reference_state, (9,))
    measured = finite_array("measured_state", measured_state, (9,))
    if not (math.isfinite(threshold_m) and threshold_m > 0.0):
        raise InputError("threshold_m", threshold_m, "must be finite and > 0")
    deviation = float(np.linalg.norm(measured[0:3] - reference[0:3]))
    if deviation > threshold_m:
        return InitialState(state=measured, source="measured", deviation_m=deviation)
    return InitialState(state=reference, source="reference", deviation_m=deviation)


def shifted_jerks(previous_jerks: np.ndarray | None, committed_stages: int, horizon_stages: int) -> np.ndarray:
    """Nominal jerk sequence: the previous one shifted by the committed stages, its last stage repeated; zeros at
    the very start (no previous plan)."""
    if previous_jerks is None:
        return np.zeros((horizon_stages, 3))
    previous = finite_array("prev_jerks", previous_jerks, (horizon_stages, 3))
    return np.concatenate([previous[committed_stages:], np.repeat(previous[-1:], committed_stages, axis=0)])


def aligned_previous(future: np.ndarray, n: int, commit: int) -> np.ndarray:
    """An (n, 3) sequence whose shift by `commit` (last stage repeated) is `future` padded with its last stage."""
    padded = np.concatenate([future, np.repeat(future[-1:], max(0, n - len(future)), axis=0)])[: n - commit]
    return np.concatenate([np.zeros((commit, 3)), padded])


# ------------------------------------------------------------------------------------------------------------------
# Steps 2–4: one cycle

@dataclass(frozen=True)
class PlanResult:
    status: str                     # "solved" / "solved_inaccurate" (a candidate), else why there is none
    ok: bool                        # a candidate is available
    jerks: np.ndarray | None        # (N, 3) candidate jerks (None without a candidate)
    states: np.ndarray | None       # (N+1, 9) their exact rollout from x0
    x0: np.ndarray                  # (9,)
    iterations: int
    osqp_solve_ms: float            # OSQP's own solve time
    update_solve_ms: float          # wall time of update + solve
    nominal_jerks: np.ndarray       # (N, 3)
    nominal_states: np.ndarray      # (N+1, 9)
    directions: np.ndarray          # (N, 3) at nominal positions 1..N (zero rows: no guidance)
    speeds_mps: np.ndarray          # (N,) s_1..s_N
    terminal_weight: float
    halfspaces: StageHalfspaces
    violations: dict[str, float]    # worst exact-constraint violation per family of the returned jerks


class PlannerCore:
    """HF-MPC for one scene: fixed QP structure, one `plan` per replanning cycle."""

    def __init__(self, config: PlannerConfig, limits: VehicleLimits, scene: Scene):
        if not isinstance(config, PlannerConfig):
            raise InputError("config", type(config).__name__, "must be a PlannerConfig")
        if not isinstance(limits, VehicleLimits):
            raise InputError("limits", type(limits).__name__, "must be a VehicleLimits")
        if not isinstance(scene, Scene):
            raise InputError("scene", type(scene).__name__, "must be a Scene")
        self.config, self.limits, self.scene = config, limits, scene
        self.inflation_m = scene.vehicle.inflation
        self.workspace_lo = np.asarray(scene.workspace_min, dtype=np.float64) + self.inflation_m
        self.workspace_hi = np.asarray(scene.workspace_max, dtype=np.float64) - self.inflation_m
        if np.any(self.workspace_lo >= self.workspace_hi):
            raise InputError("scene.workspace", (scene.workspace_min, scene.workspace_max),
                             f"nothing is left after shrinking by the inflation {self.inflation_m} m")
        self.obstacles_lo = np.asarray(scene.obstacles_lo, dtype=np.float64).reshape(-1, 3)
        self.obstacles_hi = np.asarray(scene.obstacles_hi, dtype=np.float64).reshape(-1, 3)
        # A QP solution moves each control point by at most ρ per axis, so a stage stays within √3 ρ of its
        # nominal hull: obstacles farther than that plus the inflation can never be touched.
        self.reach_m = self.inflation_m + math.sqrt(3.0) * config.trust_region_m
        if config.obstacle_search_radius_m < self.reach_m:
            raise InputError("obstacle_search_radius_m", config.obstacle_search_radius_m,
                             f"must be >= inflation + sqrt(3) * trust_region_m = {self.reach_m:.3f} m")
        self.goal_center = np.asarray(scene.goal.center, dtype=np.float64)
        self.goal_radius_m = float(scene.goal.radius)
        self.qp = HfMpcQp(config, limits)
        # Load the numba kernel now (compiled or from its cache), not in the first cycle near an obstacle.
        hull_box_separation(np.zeros((1, 1, 3)), np.ones((1, 3)), np.full((1, 3), 2.0))

    def plan(self, x0: np.ndarray, prev_jerks: np.ndarray | None, prev_applied_jerk: np.ndarray | None,
             directions_fn: DirectionsFn, *, unstick: bool = False) -> PlanResult:
        """One cycle from x0: nominal rollout, directions along it, half-spaces, QP.

        prev_jerks: the previous plan's (N, 3) jerks whose first committed stages end at x0 (None: no plan yet);
        prev_applied_jerk: the jerk applied just before x0 (None: zero). unstick: loosen the planes the start
        itself breaks (`_offsets_from`; the node asks after failed solves in a row).
        """
        c = self.config
        n = c.horizon_stages
        x0 = finite_array("x0", x0, (9,))
        previous_jerk = (np.zeros(3) if prev_applied_jerk is None
                         else finite_array("prev_applied_jerk", prev_applied_jerk, (3,)))
        nominal_jerks, nominal_states, query_points = self._nominal(x0, prev_jerks)
        positions = nominal_states[1:, 0:3]
        directions = _checked_directions(directions_fn(query_points), n)
        goal_distance = goal_distances(positions, self.goal_center, self.goal_radius_m)
        speeds = speed_targets(goal_distance, c, self.limits.a_max_mps2)
        terminal_weight = terminal_position_weight(float(goal_distance[-1]), c)
        cps = stage_control_points(nominal_states[:-1], nominal_jerks, c.dt_s)[0]
        halfspaces = stage_halfspaces(cps, self.obstacles_lo, self.obstacles_hi, self.inflation_m,
                                      c.obstacle_search_radius_m, self.reach_m, c.obstacle_slots)
        offsets = self._offsets_from(x0, halfspaces) if unstick else halfspaces.offsets
        solution = self.qp.solve(QpInputs(
            x0=x0, nominal_jerks=nominal_jerks, directions=directions, speeds_mps=speeds,
            terminal_weight=terminal_weight, goal_position=self.goal_center, previous_jerk=previous_jerk,
            workspace_lo=self.workspace_lo, workspace_hi=self.workspace_hi,
            halfspace_normals=halfspaces.normals, halfspace_offsets=offsets,
            halfspace_active=halfspaces.active))
        return PlanResult(
            status=solution.status, ok=solution.accepted,
            jerks=solution.jerks if solution.accepted else None,
            states=solution.states if solution.accepted else None, x0=x0,
            iterations=solution.iterations, osqp_solve_ms=solution.osqp_solve_ms,
            update_solve_ms=solution.update_solve_ms, nominal_jerks=nominal_jerks, nominal_states=nominal_states,
            directions=directions, speeds_mps=speeds, terminal_weight=terminal_weight, halfspaces=halfspaces,
            violations=solution.violations)

    def _offsets_from(self, x0: np.ndarray, halfspaces: StageHalfspaces) -> np.ndarray:
        """The half-space offsets, loosened where the start lies on an inflated box's boundary.

        A certified braking tail may come to rest exactly at distance r from a box (the validator's tolerance is a
        micrometre), closer than the QP's planes tightened by position_margin_m: from there every plan would be
        infeasible and the vehicle would stay. (In flight, a start pressed against a plane is the previous
        solution's, within OSQP's eps of it: those solve as they are, which is why this is asked for only after
        failed solves.) For the boxes the start is that close to, no plane may ask more than the start itself
        satisfies where it breaks (or all but meets) the tightened plane, with START_SLACK_MARGINS margins of room:
        plans may barely go deeper along a plane's normal than where they start, and the validator still certifies
        what they do."""
        # Measured on a start at rest on a wall's boundary: planes through it left OSQP at its iteration cap;
        # five margins of room solve in the usual ~40 iterations.
        slack_m = START_SLACK_MARGINS * self.config.position_margin_m
        offsets = halfspaces.offsets.copy()
        if not len(self.obstacles_lo):
            return offsets
        near = box_distances(x0[None, 0:3], self.obstacles_lo, self.obstacles_hi)[0] <= self.inflation_m + slack_m
        start_side = np.einsum("nkd,d->nk", halfspaces.normals, x0[0:3])
        # the start breaks the tightened plane, or meets it with less than the room: at rest on the plane
        # itself the QP's row holds only with equality, which OSQP does not reach within its cap
        tight = start_side < offsets + self.config.position_margin_m + slack_m
        slots = halfspaces.active & near[np.maximum(halfspaces.obstacle, 0)] & tight
        offsets[slots] = np.minimum(offsets[slots], start_side[slots] - slack_m)
        return offsets

    def _nominal(self, x0: np.ndarray, prev_jerks: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(nominal jerks, nominal states, query points) of a cycle from x0."""
        c = self.config
        nominal_jerks = shifted_jerks(prev_jerks, c.committed_stages, c.horizon_stages)
        nominal_states = self.qp.nominal(x0, nominal_jerks)
        # A nominal that leaves the workspace (a stale plan from a measured replan, say) is queried at its
        # projection onto the workspace box: there the field gives no guidance (boundary), and the QP's workspace
        # and trust-region rows do the rest. Querying outside the field's grid would be an error.
        query_points = np.clip(nominal_states[1:, 0:3], self.scene.workspace_min, self.scene.workspace_max)
        return nominal_jerks, nominal_states, query_points


def _checked_directions(raw: object, n_stages: int) -> np.ndarray:
    """The provider's answer as (N, 3): unit rows renormalised exactly, near-zero rows set to zero."""
    directions = finite_array("directions", raw, (n_stages, 3))
    norms = np.linalg.norm(directions, axis=1)
    zero = norms <= _ZERO_DIRECTION_NORM
    unit = np.abs(norms - 1.0) <= _UNIT_TOLERANCE
    if np.any(~zero & ~unit):
        row = int(np.flatnonzero(~zero & ~unit)[0])
        raise InputError(f"directions[{row}]", directions[row], "must be a unit vector or zero")
    out = np.zeros_like(directions)
    out[unit] = directions[unit] / norms[unit, None]
    return out
