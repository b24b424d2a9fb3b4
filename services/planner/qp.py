"""The HF-MPC quadratic program (paper eq. mpc-objective, docs/methods.md step 4), set up once and updated in place.

Formulation: condensed over the jerk *deviations* δ_k = j_k − j̄_k from the nominal rollout (36 variables).
- Condensed: the states are an exact function of the jerks (no dynamics residual — what OSQP returns is what the
  vehicle flies), and in jerk variables P is well conditioned (cond ≈ 10). A sparse formulation (states as
  variables, 144 variables, 108 equality rows, half the nonzeros) was measured on the closed loops of
  bench/planner_qp.py: 2–5× more ADMM iterations and a slower cycle overall.
- Deviation variables: every row measures a change about the nominal (centimetres, not the world frame's metres),
  and the previous solution shifted — the nominal itself — is the warm start δ = 0.

Rows (each linear in δ; shared control points appear once; stage 0's P0..P2, Q0, Q1 and a_0 depend on x0 alone):
- box: position control points P1, P2, P3 of every stage inside the inflated workspace ∩ the trust region
  |P − P̄|∞ ≤ ρ (one row per axis; P0 of stage k is P3 of stage k−1);
- obstacle slots: per stage K half-spaces n·P ≥ b, each on all 4 control points of the stage (half-spaces differ
  between stages, so the shared point carries both); unused slots are free rows (±inf);
- velocity control points Q1, Q2, end accelerations and jerks inside inscribed polytopes of the limit balls.

Numerics. Rows are scaled to unit norm (their physical sensitivities to jerk span four orders of magnitude) and
OSQP's own scaling is off. Constraints are tightened by margins (config) and eps_abs is chosen so that an
eps-accurate solution satisfies the exact constraints. Each cycle leaves rows far from binding at the nominal out
of the solve (±inf: OSQP gives them ρ_min) and adds back any the solution violates: hundreds of inactive,
nearly parallel rows otherwise slow ADMM several-fold through their ρAᵀA term.

Statuses: "solved", and "solved_inaccurate" when the exact re-check passes, are candidates. Every candidate is
re-checked on the exact rollout (`hfmpc.common.dynamics`): its control points inside the inflated workspace, on the safe
side of every half-space, and — those the QP controls — inside the untightened polytopes (hence within the limit
balls over the whole stage). An inaccurate optimum that passes is a usable, slightly suboptimal plan (the validator
certifies it again). Anything else (infeasible, iteration cap, time limit, a failed re-check) yields no candidate.

The fixed structure (sensitivities, row pattern and scaling, fixed Hessian parts) is built by `qp_structure.py`; the
objective's parameters and its slow term-by-term reference are in `objective.py`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from hfmpc.common.dynamics import rollout, stage_control_points
from hfmpc.common.errors import InputError
from hfmpc.common.limits import VehicleLimits
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.objective import ZERO_DIRECTION_NORM
from hfmpc.services.planner.qp_structure import QpStructure

_UNIT_TOLERANCE = 1e-6            # |‖d‖ − 1| allowed for a guidance direction (as the wire messages)
_RECHECK_TOLERANCE = 1e-9         # rounding slack of the exact re-check (the margins are >= 1e-3)
_ACCEPTED_OSQP = {osqp.SolverStatus.OSQP_SOLVED: "solved",
                  osqp.SolverStatus.OSQP_SOLVED_INACCURATE: "solved_inaccurate"}


# ------------------------------------------------------------------------------------------------------------------
# One cycle's data

@dataclass(frozen=True)
class QpInputs:
    """Everything one QP solve depends on. Constructing it validates shapes and values."""
    x0: np.ndarray                  # (9,) initial state [p, v, a]
    nominal_jerks: np.ndarray       # (N, 3) j̄_0..j̄_{N-1}, the linearisation point
    directions: np.ndarray          # (N, 3) d_1..d_N at the nominal positions: unit rows, or zero rows (no guidance)
    speeds_mps: np.ndarray          # (N,) s_1..s_N
    terminal_weight: float          # w in [0, 1] on q_pN ‖p_N − p_g‖²
    goal_position: np.ndarray       # (3,) p_g
    previous_jerk: np.ndarray       # (3,) j_{-1}, the jerk applied just before x0
    workspace_lo: np.ndarray        # (3,) inflated workspace
    workspace_hi: np.ndarray        # (3,)
    halfspace_normals: np.ndarray   # (N, K, 3) unit normals: stage k must satisfy n·P >= b at its control points
    halfspace_offsets: np.ndarray   # (N, K) b
    halfspace_active: np.ndarray    # (N, K) bool; inactive slots constrain nothing

    def __post_init__(self) -> None:
        n_stages = np.shape(self.nominal_jerks)[0] if np.ndim(self.nominal_jerks) == 2 else -1
        slots = np.shape(self.halfspace_offsets)[1] if np.ndim(self.halfspace_offsets) == 2 else -1
        shapes = {"x0": (9,), "nominal_jerks": (n_stages, 3), "directions": (n_stages, 3),
                  "speeds_mps": (n_stages,), "goal_position": (3,), "previous_jerk": (3,), "workspace_lo": (3,),
                  "workspace_hi": (3,), "halfspace_normals": (n_stages, slots, 3),
                  "halfspace_offsets": (n_stages, slots), "halfspace_active": (n_stages, slots)}
        for name, shape in shapes.items():
            dtype = bool if name == "halfspace_active" else np.float64
            value = np.asarray(getattr(self, name), dtype=dtype)
            if value.shape != shape or min(shape) < 0:
                raise InputError(name, np.shape(getattr(self, name)), f"expected shape {shape}")
            if dtype is np.float64 and not np.all(np.isfinite(value)):
                raise InputError(name, value, "must be finite")
            object.__setattr__(self, name, value)
        norms = np.linalg.norm(self.directions, axis=1)
        bad = ~((norms <= ZERO_DIRECTION_NORM) | (np.abs(norms - 1.0) <= _UNIT_TOLERANCE))
        if bad.any():
            raise InputError("directions", self.directions[bad][0], "rows must be unit vectors or zero")
        if np.any(self.speeds_mps < 0.0):
            raise InputError("speeds_mps", self.speeds_mps, "must be >= 0")
        if not (np.isfinite(self.terminal_weight) and 0.0 <= self.terminal_weight <= 1.0):
            raise InputError("terminal_weight", self.terminal_weight, "must be in [0, 1]")
        if np.any(self.workspace_lo >= self.workspace_hi):
            raise InputError("workspace_hi", self.workspace_hi, f"must exceed workspace_lo {self.workspace_lo}")
        normal_norms = np.linalg.norm(self.halfspace_normals[self.halfspace_active], axis=-1)
        if np.any(np.abs(normal_norms - 1.0) > _UNIT_TOLERANCE):
            raise InputError("halfspace_normals", self.halfspace_normals, "active normals must be unit vectors")


@dataclass(frozen=True)
class QpSolution:
    status: str                     # "solved", "solved_inaccurate", or why there is no candidate
    accepted: bool                  # a candidate: OSQP solved it and the exact re-check passed
    jerks: np.ndarray               # (N, 3) OSQP's answer (the nominal when it never ran)
    states: np.ndarray              # (N+1, 9) exact rollout of `jerks`
    iterations: int
    osqp_solve_ms: float            # OSQP's own solve time
    update_solve_ms: float          # wall time of update + warm start + solve
    objective_change: float         # J(jerks) − J(nominal) according to the QP (nan when it never ran)
    violations: dict[str, float]    # worst violation of each exact constraint family by `jerks` (0: satisfied);
                                    # limits: the polytopes for points the QP controls, the balls for fixed ones


# ------------------------------------------------------------------------------------------------------------------
# The problem

class HfMpcQp(QpStructure):
    """The QP of one planner: structure built and OSQP set up once; `solve` updates the data in place."""

    def __init__(self, config: PlannerConfig, limits: VehicleLimits):
        super().__init__(config, limits)
        self._setup_osqp()

    def _setup_osqp(self) -> None:
        """Set up OSQP once, with representative values (every entry of the pattern nonzero)."""
        c, n = self.config, self.n_stages
        hessian = self._hessian(np.tile([1.0, 0.0, 0.0], (n, 1)), 0.5)
        p_matrix = sp.csc_matrix((2.0 * hessian[self._p_rows, self._p_cols], self._p_rows, self._p_indptr),
                                 shape=(self.n_vars, self.n_vars))
        a_matrix = sp.csc_matrix((self._a_data, self._a_indices, self._a_indptr), shape=(self.n_rows, self.n_vars))
        self._solver = osqp.OSQP()
        # scaling=0: the rows are equilibrated above, and OSQP's own (Ruiz) scaling, fixed at setup, measured
        # 2–10x more iterations on the closed-loop problems of bench/planner_qp.py.
        self._solver.setup(p_matrix, np.zeros(self.n_vars), a_matrix, np.full(self.n_rows, -np.inf),
                           np.full(self.n_rows, np.inf), warm_starting=True, polishing=False, verbose=False,
                           scaling=0, rho=c.osqp_rho, eps_abs=c.osqp_eps_abs, eps_rel=c.osqp_eps_rel,
                           check_termination=c.osqp_check_interval, max_iter=c.osqp_max_iter,
                           time_limit=c.osqp_time_limit_s)
        self._zeros_x, self._zeros_y = np.zeros(self.n_vars), np.zeros(self.n_rows)
        self._a_matrix = a_matrix.copy()            # A as OSQP holds it, to check screened rows against
        self._last_px = p_matrix.data.copy()
        self._rho_adapted = False

    # -- per-cycle data -----------------------------------------------------------------------------------------

    def _velocity_weights(self, directions: np.ndarray) -> np.ndarray:
        """M_k (N, 3, 3) of v_kᵀ M_k v_k: q∥ d dᵀ + q⊥ (I − d dᵀ); with no guidance q∥ I (brake, no split)."""
        c = self.config
        outer = np.einsum("ka,kb->kab", directions, directions)
        weights = c.q_par * outer + c.q_perp * (np.eye(3) - outer)
        unguided = np.linalg.norm(directions, axis=1) <= ZERO_DIRECTION_NORM
        weights[unguided] = c.q_par * np.eye(3)
        return weights

    def _hessian(self, directions: np.ndarray, terminal_weight: float) -> np.ndarray:
        """H (3N, 3N) of the objective as δᵀ H δ + …, δ laid out (stage, axis)."""
        coupled = np.einsum("kij,kab->iajb", self._tv_outer, self._velocity_weights(directions))
        scalar = self._h_fixed + terminal_weight * self._h_terminal_position
        return coupled.reshape(self.n_vars, self.n_vars) + np.kron(scalar, np.eye(3))

    def _a_with_normals(self, normals: np.ndarray) -> np.ndarray:
        """A's data (CSC order) with the obstacle rows carrying `normals` (N, K, 3)."""
        data = self._a_data.copy()
        slot_rows = self._obstacle_slot_rows
        row_normals = normals[slot_rows[:, 0], slot_rows[:, 1]]                  # (obstacle rows, 3)
        data[self._obstacle_positions] = (row_normals[self._obstacle_entry_row, self._obstacle_entry_axis]
                                          * self._obstacle_entry_coef)
        return data

    def nominal(self, x0: np.ndarray, nominal_jerks: np.ndarray) -> np.ndarray:
        """Nominal states x̄_0..x̄_N (N+1, 9), from the same sensitivities the QP uses."""
        free = np.einsum("kci,ia->kca", self._state_map, nominal_jerks)         # (N+1, 3, 3) [component, axis]
        t = self.config.dt_s * np.arange(self.n_stages + 1)[:, None]
        p0, v0, a0 = x0[0:3], x0[3:6], x0[6:9]
        drift = np.stack([p0 + v0 * t + a0 * t * t / 2.0, v0 + a0 * t, np.broadcast_to(a0, t.shape[:1] + (3,))],
                         axis=1)
        return (drift + free).reshape(self.n_stages + 1, 9)

    def _gradient(self, inp: QpInputs, states: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """q: gradient of the objective at δ = 0, laid out (stage, axis)."""
        c, n = self.config, self.n_stages
        tp, tv, ta = (self._state_map[:, i, :] for i in range(3))
        v, acc = states[1:, 3:6], states[1:, 6:9]
        g_v = 2.0 * np.einsum("kab,kb->ka", weights, v) - 2.0 * c.q_par * inp.speeds_mps[:, None] * inp.directions
        g_v[-1] += 2.0 * c.q_vN * (v[-1] - inp.speeds_mps[-1] * inp.directions[-1])
        g_a = 2.0 * c.q_a * acc
        g_a[-1] += 2.0 * c.q_aN * acc[-1]
        grad = tv[1:].T @ g_v + ta[1:].T @ g_a
        grad += np.outer(tp[n], 2.0 * inp.terminal_weight * c.q_pN * (states[n, 0:3] - inp.goal_position))
        grad += 2.0 * self._jerk_hessian @ inp.nominal_jerks
        grad[0] -= 2.0 * c.q_dj * inp.previous_jerk
        return grad.reshape(-1)

    def _bounds(self, inp: QpInputs, nominal_cps: tuple[np.ndarray, np.ndarray, np.ndarray]
                ) -> tuple[np.ndarray, np.ndarray]:
        """l, u (scaled rows) about the nominal control points."""
        c = self.config
        pos, vel, acc = nominal_cps
        lower, upper = np.full(self.n_rows, -np.inf), np.full(self.n_rows, np.inf)
        box = np.array([pos[k, m] for k, m in self._box_points])                 # (points, 3)
        lo = np.maximum(inp.workspace_lo + c.position_margin_m, box - c.trust_region_m) - box
        hi = np.minimum(inp.workspace_hi - c.position_margin_m, box + c.trust_region_m) - box
        lower[self._box_rows], upper[self._box_rows] = lo.reshape(-1), hi.reshape(-1)
        nominal_points = {"speed": np.array([vel[k, m] for k, m in self._vel_points]),
                          "acceleration": np.array([acc[k, m] for k, m in self._acc_points]),
                          "jerk": inp.nominal_jerks}
        for name, points in nominal_points.items():
            g = self.polytopes[name].normals
            upper[self._limit_rows[name]] = (self._tight_offsets[name] - points @ g.T).reshape(-1)
        k, s, m = self._obstacle_slot_rows.T
        active = inp.halfspace_active[k, s]
        slack = inp.halfspace_offsets[k, s] + c.position_margin_m - np.einsum(
            "ra,ra->r", inp.halfspace_normals[k, s], pos[k, m])
        lower[self._obstacle_rows_start + np.flatnonzero(active)] = slack[active]
        return lower * self._row_scale, upper * self._row_scale

    def _repeated_rows(self, inp: QpInputs) -> np.ndarray:
        """Rows on P0 of stage k that repeat a row of stage k−1 on its P3 — the same point — because both stages
        carry the same half-space (typically a box face): they need not be in the solve (duplicate rows make the
        duals degenerate and slow ADMM)."""
        n, a, b = inp.halfspace_normals, inp.halfspace_active, inp.halfspace_offsets
        same = (np.all(np.abs(n[1:, :, None] - n[:-1, None]) <= 1e-12, axis=-1)
                & (np.abs(b[1:, :, None] - b[:-1, None]) <= 1e-12) & a[1:, :, None] & a[:-1, None]).any(axis=2)
        k, s, m = self._obstacle_slot_rows.T
        repeated = np.zeros(self.n_rows, dtype=bool)
        repeated[self._obstacle_rows_start:] = (m == 0) & (k >= 1) & same[np.maximum(k - 1, 0), s]
        return repeated

    def _problem(self, inp: QpInputs) -> dict[str, np.ndarray]:
        """This cycle's nominal and the OSQP data (Px, q, Ax, l, u) about it."""
        if inp.nominal_jerks.shape[0] != self.n_stages:
            raise InputError("nominal_jerks", inp.nominal_jerks.shape, f"expected {self.n_stages} stages")
        if inp.halfspace_offsets.shape[1] != self.config.obstacle_slots:
            raise InputError("halfspace_offsets", inp.halfspace_offsets.shape,
                             f"expected {self.config.obstacle_slots} slots per stage")
        states = self.nominal(inp.x0, inp.nominal_jerks)
        cps = stage_control_points(states[:-1], inp.nominal_jerks, self.config.dt_s)
        lower, upper = self._bounds(inp, cps)
        hessian = self._hessian(inp.directions, inp.terminal_weight)
        # Inactive slots keep a unit normal: their rows are free (±inf) and the values stay well scaled.
        normals = np.where(inp.halfspace_active[..., None], inp.halfspace_normals, np.array([1.0, 0.0, 0.0]))
        return {"states": states, "pos": cps[0], "vel": cps[1], "acc": cps[2], "l": lower, "u": upper,
                "repeated": self._repeated_rows(inp),
                "Px": 2.0 * hessian[self._p_rows, self._p_cols], "Ax": self._a_with_normals(normals),
                "q": self._gradient(inp, states, self._velocity_weights(inp.directions))}

    # -- solve --------------------------------------------------------------------------------------------------

    def solve(self, inp: QpInputs) -> QpSolution:
        dt = self.config.dt_s
        data = self._problem(inp)

        def no_candidate(status: str, violations: dict[str, float]) -> QpSolution:
            return QpSolution(status=status, accepted=False, jerks=inp.nominal_jerks.copy(),
                              states=data["states"], iterations=0, osqp_solve_ms=0.0, update_solve_ms=0.0,
                              objective_change=float("nan"), violations=violations)

        # Stage 0's first control points depend on x0 alone: no jerk can repair them.
        fixed = self.violations(data["pos"][:1, :3], np.zeros(1, dtype=np.int64),
                                {"speed": data["vel"][0, :2], "acceleration": data["acc"][0, :1]}, inp,
                                in_polytopes=False)
        if max(fixed.values()) > _RECHECK_TOLERANCE:
            return no_candidate("infeasible_initial_state", fixed)
        if np.any(data["l"] > data["u"]):
            return no_candidate("infeasible_trust_region", fixed)

        started = time.perf_counter()
        result, iterations, osqp_ms, unresolved = self._solve_screened(data)
        update_solve_ms = (time.perf_counter() - started) * 1e3

        osqp_status = osqp.SolverStatus(result.info.status_val)
        solved = osqp_status in _ACCEPTED_OSQP and not unresolved
        jerks = inp.nominal_jerks.copy()
        if solved:
            jerks += np.asarray(result.x, dtype=np.float64).reshape(self.n_stages, 3)
        states = rollout(inp.x0, jerks, dt)
        pos, vel, acc = stage_control_points(states[:-1], jerks, dt)
        violations = self.violations(pos, np.arange(self.n_stages), {
            "speed": np.array([vel[k, m] for k, m in self._vel_points]),
            "acceleration": np.array([acc[k, m] for k, m in self._acc_points]), "jerk": jerks}, inp,
            in_polytopes=True)
        if unresolved:
            status = "screening_unresolved"
        elif not solved:
            status = result.info.status.lower().replace(" ", "_")
        elif max(violations.values()) > _RECHECK_TOLERANCE:
            # With OSQP "solved" the margins make this impossible (a bug if seen); "solved inaccurate" means
            # 10x looser residuals, which the margins need not cover.
            status = ("constraint_violation" if osqp_status == osqp.SolverStatus.OSQP_SOLVED
                      else "inaccurate_rejected")
        else:
            status = _ACCEPTED_OSQP[osqp_status]
        return QpSolution(status=status, accepted=status in _ACCEPTED_OSQP.values(), jerks=jerks, states=states,
                          iterations=iterations, osqp_solve_ms=osqp_ms, update_solve_ms=update_solve_ms,
                          objective_change=float(result.info.obj_val) if solved else float("nan"),
                          violations=violations)

    def _solve_screened(self, data: dict[str, np.ndarray]) -> tuple[object, int, float, bool]:
        """Solve with only the rows that can matter, add any other row the solution violates, and re-solve.

        ADMM pays for every bounded row: the ρAᵀA term of hundreds of inactive, nearly parallel rows (polytope
        facets of neighbouring control points, one obstacle's plane on 45 points) makes it crawl. Rows far from
        binding at the nominal (scaled slack >= screen_slack) get ±inf bounds, which OSQP treats as free (ρ_min);
        each solution is checked against every row. The warm start is the nominal (δ = 0: the previous solution
        shifted), duals zero — shifted duals measured no better, as eps-accurate duals are noisy.
        Returns (OSQP result, total iterations, OSQP solve ms, True if rows were still violated at the end).
        """
        c = self.config
        deadline = time.perf_counter() + c.osqp_time_limit_s
        if self._rho_adapted:
            # Start every cycle from the configured ρ, so that a plan depends on its inputs only.
            self._solver.update_settings(rho=c.osqp_rho)
            self._rho_adapted = False
        lower, upper = data["l"], data["u"]
        enabled = ((upper < c.screen_slack) | (lower > -c.screen_slack)) & ~data["repeated"]
        self._solver.update(q=data["q"], l=np.where(enabled, lower, -np.inf), u=np.where(enabled, upper, np.inf))
        # Changing P or A costs a KKT refactorisation: skip it when neither changed (no guidance change, no
        # obstacle nearby).
        if not (np.array_equal(data["Px"], self._last_px) and np.array_equal(data["Ax"], self._a_matrix.data)):
            self._solver.update(Px=data["Px"], Ax=data["Ax"])
            self._last_px = data["Px"]
            self._a_matrix.data[:] = data["Ax"]
        self._solver.warm_start(x=self._zeros_x, y=self._zeros_y)
        iterations, osqp_ms = 0, 0.0
        for _round in range(c.screen_rounds):
            self._solver.update_settings(time_limit=max(deadline - time.perf_counter(), 1e-6),
                                         max_iter=max(c.osqp_max_iter - iterations, 1))
            result = self._solver.solve(raise_error=False)
            self._rho_adapted |= result.info.rho_updates > 0
            iterations += int(result.info.iter)
            osqp_ms += float(result.info.solve_time) * 1e3
            if osqp.SolverStatus(result.info.status_val) not in _ACCEPTED_OSQP:
                return result, iterations, osqp_ms, False
            values = self._a_matrix @ result.x
            violated = ~enabled & ((values > upper + c.osqp_eps_abs) | (values < lower - c.osqp_eps_abs))
            if not violated.any():
                return result, iterations, osqp_ms, False
            enabled |= violated
            # OSQP warm starts from its last iterate; the newly bounded rows start with zero duals.
            self._solver.update(l=np.where(enabled, lower, -np.inf), u=np.where(enabled, upper, np.inf))
        return result, iterations, osqp_ms, True

    def violations(self, pos: np.ndarray, stages: np.ndarray, limit_points: dict[str, np.ndarray], inp: QpInputs,
                   in_polytopes: bool) -> dict[str, float]:
        """Worst violation of each exact constraint family (0: satisfied).

        pos (S, P, 3): position control points of `stages` — inflated workspace, and every active half-space of
        the point's stage. limit_points: "speed", "acceleration", "jerk" → (M, 3) points, checked against the
        untightened polytopes (`in_polytopes`: what the QP guarantees for points it controls) or else the
        Euclidean balls (points fixed by x0, for which only the limit itself matters).
        """
        out = {"workspace": max(0.0, float(np.max(inp.workspace_lo - pos, initial=0.0)),
                                float(np.max(pos - inp.workspace_hi, initial=0.0)))}
        normals = inp.halfspace_normals[stages]                                 # (S, K, 3)
        slack = np.einsum("ska,spa->skp", normals, pos) - inp.halfspace_offsets[stages][..., None]
        active = np.broadcast_to(inp.halfspace_active[stages][..., None], slack.shape)
        out["obstacle"] = float(np.max(-slack[active], initial=0.0))
        for name, points in limit_points.items():
            poly = self.polytopes[name]
            excess = (points @ poly.normals.T - poly.offsets if in_polytopes
                      else np.linalg.norm(points, axis=-1) - poly.radius)
            out[name] = float(np.max(excess, initial=0.0))
        return out

    # -- introspection for tests and benchmarks ------------------------------------------------------------------

    @property
    def a_pattern(self) -> tuple[np.ndarray, np.ndarray]:
        """(indices, indptr) of A's fixed CSC pattern."""
        return self._a_indices.copy(), self._a_indptr.copy()

    def matrices(self, inp: QpInputs) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
        """(P, q, A, l, u) of this cycle's full problem in δ (every row bounded; P upper triangle)."""
        data = self._problem(inp)
        p_matrix = sp.csc_matrix((data["Px"], self._p_rows, self._p_indptr), shape=(self.n_vars, self.n_vars))
        a_matrix = sp.csc_matrix((data["Ax"], self._a_indices, self._a_indptr), shape=(self.n_rows, self.n_vars))
        return p_matrix, data["q"], a_matrix, data["l"], data["u"]
