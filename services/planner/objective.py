"""The HF-MPC objective (paper eq. mpc-objective, docs/methods.md step 4): its per-cycle parameters (distance to the
goal region, speed targets, terminal position weight) and the objective itself term by term, the slow reference the
QP (`qp.py`) is tested against.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from hfmpc.common.dynamics import rollout
from hfmpc.services.planner.config import PlannerConfig

if TYPE_CHECKING:                   # qp.py imports this module
    from hfmpc.services.planner.qp import QpInputs

ZERO_DIRECTION_NORM = 1e-12       # a direction row at or below this norm means "no guidance"


def goal_distances(points: np.ndarray, goal_center: np.ndarray, goal_radius_m: float) -> np.ndarray:
    """d_G: distance from each point to the goal ball (0 inside): shape (...)."""
    return np.maximum(np.linalg.norm(np.asarray(points, dtype=np.float64) - goal_center, axis=-1) - goal_radius_m,
                      0.0)


def speed_targets(goal_distance_m: np.ndarray, config: PlannerConfig, a_max_mps2: float) -> np.ndarray:
    """s_k = 0 inside the goal region, else max(floor, min(cruise, sqrt(2 a_max d_G,k)))."""
    d = np.asarray(goal_distance_m, dtype=np.float64)
    s = np.maximum(config.speed_floor_mps, np.minimum(config.cruise_speed_mps, np.sqrt(2.0 * a_max_mps2 * d)))
    return np.where(d > 0.0, s, 0.0)


def terminal_position_weight(goal_distance_m: float, config: PlannerConfig) -> float:
    """w: 0 at terminal_ramp_m from the goal region or farther, rising linearly to 1 inside it."""
    return float(np.clip(1.0 - goal_distance_m / config.terminal_ramp_m, 0.0, 1.0))


def objective_reference(x0: np.ndarray, jerks: np.ndarray, inp: QpInputs, config: PlannerConfig) -> float:
    """The paper's objective J, term by term over an exact rollout: the slow reference the QP is tested against."""
    states = rollout(x0, jerks, config.dt_s)
    n = len(jerks)
    total = 0.0
    for k in range(1, n + 1):
        v, a = states[k, 3:6], states[k, 6:9]
        d, s = inp.directions[k - 1], inp.speeds_mps[k - 1]
        if np.linalg.norm(d) <= ZERO_DIRECTION_NORM:
            total += config.q_par * float(v @ v)
        else:
            perp = np.eye(3) - np.outer(d, d)
            total += config.q_par * (float(d @ v) - s) ** 2 + config.q_perp * float(v @ perp @ v)
        total += config.q_a * float(a @ a)
    previous = inp.previous_jerk
    for k in range(n):
        total += config.q_j * float(jerks[k] @ jerks[k]) + config.q_dj * float(np.sum((jerks[k] - previous) ** 2))
        previous = jerks[k]
    v_n, a_n, p_n = states[n, 3:6], states[n, 6:9], states[n, 0:3]
    total += config.q_vN * float(np.sum((v_n - inp.speeds_mps[-1] * inp.directions[-1]) ** 2))
    total += config.q_aN * float(a_n @ a_n)
    total += inp.terminal_weight * config.q_pN * float(np.sum((p_n - inp.goal_position) ** 2))
    return total
