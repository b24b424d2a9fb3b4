"""HF-MPC planner parameters: paper Table I, the defaults docs/methods.md fixes, and the QP/OSQP settings we chose."""
from __future__ import annotations

from dataclasses import dataclass

from hfmpc.common.errors import InputError
from hfmpc.services.planner.numeric_fields import normalise_numeric_fields

_INTEGER_FIELDS = ("horizon_stages", "committed_stages", "obstacle_slots", "osqp_max_iter", "osqp_check_interval",
                   "screen_rounds")
# Weights may be zero (a term switched off); everything else must be strictly positive.
_NONNEGATIVE_FIELDS = ("q_par", "q_perp", "q_a", "q_j", "q_dj", "q_vN", "q_aN", "q_pN", "osqp_eps_rel")


@dataclass(frozen=True)
class PlannerConfig:
    # Horizon and replanning (Table I): N stages of dt; each cycle commits the first stages of the accepted plan.
    horizon_stages: int = 12
    dt_s: float = 0.05
    rate_hz: float = 10.0
    committed_stages: int = 2
    # Stage weights (q∥, q⊥, q_a, q_j, q_Δj) and terminal weights (q_v^N, q_a^N, q_p^N), Table I.
    q_par: float = 8.0
    q_perp: float = 4.0
    q_a: float = 0.15
    q_j: float = 0.04
    q_dj: float = 0.12
    q_vN: float = 2.0
    q_aN: float = 0.5
    q_pN: float = 3.0
    # Speed reference s_k and terminal position ramp (docs/methods.md defaults).
    cruise_speed_mps: float = 0.95
    speed_floor_mps: float = 0.18
    terminal_ramp_m: float = 0.75
    # Linearisation: trust region about the nominal rollout, replan-from-measurement threshold.
    trust_region_m: float = 0.3
    replan_threshold_m: float = 0.15
    # Obstacles: half-space slots per stage (fixed QP pattern) and the search distance from a stage's nominal
    # control-point hull to a raw box; PlannerCore requires it to cover inflation + √3·trust_region_m (the reach).
    obstacle_slots: int = 6
    obstacle_search_radius_m: float = 1.0
    # The QP is solved to eps; constraints are tightened by these margins so that an eps-accurate solution still
    # satisfies the exact constraints (the candidate is re-checked on the exact rollout before it is offered).
    position_margin_m: float = 1e-3
    limit_margin_fraction: float = 1e-2
    # OSQP: rows are normalised (qp.py), so eps_abs bounds a row's physical residual by eps_abs times its
    # sensitivity, kept inside the margins above (eps_rel would scale with the largest row value and void that);
    # the iteration cap bounds a cycle's work (all screening rounds: ≈4 ms on an idle core), and the time limit
    # guards against descheduling on a shared machine without discarding nearly finished solves (a discarded
    # solve is a lost cycle; 20 ms still leaves most of the 100 ms period).
    osqp_eps_abs: float = 1e-2
    osqp_eps_rel: float = 0.0
    osqp_rho: float = 1.0
    osqp_check_interval: int = 5
    osqp_max_iter: int = 150
    osqp_time_limit_s: float = 0.02
    # Row screening: rows whose scaled slack at the nominal is at least this are left out of the first solve;
    # rows a solution violates are added back, for at most screen_rounds solves per cycle.
    screen_slack: float = 0.2
    screen_rounds: int = 4

    def __post_init__(self) -> None:
        normalise_numeric_fields(self, integers=_INTEGER_FIELDS, nonnegative=_NONNEGATIVE_FIELDS)
        if self.committed_stages >= self.horizon_stages:
            raise InputError("committed_stages", self.committed_stages,
                             f"must be < horizon_stages ({self.horizon_stages})")
        # The next plan starts where the committed stages end, one replanning period later.
        period_s = 1.0 / self.rate_hz
        if abs(self.committed_stages * self.dt_s - period_s) > 1e-9:
            raise InputError("committed_stages", self.committed_stages,
                             f"committed_stages * dt_s must equal the replanning period 1/rate_hz = {period_s} s")
        if self.speed_floor_mps > self.cruise_speed_mps:
            raise InputError("speed_floor_mps", self.speed_floor_mps,
                             f"must be <= cruise_speed_mps ({self.cruise_speed_mps})")
        if self.limit_margin_fraction >= 0.5:
            raise InputError("limit_margin_fraction", self.limit_margin_fraction, "must be < 0.5")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz
