"""The Adapted IPC backend: a linear jerk MPC that tracks path reference points inside Safe Flight Corridors.

Condensed over the jerks j_0..j_{N−1} (3N variables laid out stage-major, axis-minor): every state is the exact
free response of x0 plus a linear map of the jerks (`hfmpc.common.dynamics`), so what OSQP returns is what the vehicle
flies. The cost is constant in the jerks (P fixed); each solve changes q (x0 and the references), the bounds and,
only when the stage → corridor assignment changes, A's values — all in place on a pattern fixed at construction.

Objective: Σ_k wp_k ‖p_k − r_k‖² + wv_k ‖v_k − ṙ_k‖² + wa_k ‖a_k‖² + wj_k ‖j_k‖² + q_dj ‖j_k − j_{k−1}‖². The
adapted design: wp = q_p, wv = q_v (both × terminal_factor at stage N), wa = q_a, wj = q_j, cost scaled by
_COST_SCALE. IPC's own (IpcConfig.design = "ipc", hfmpc.services.planner.ipc.config.IPC_WEIGHTS): wp = R_p
(R_pN at N), wv and wa only at N (R_vN, R_aN), wj = R_u_con·(1, 2, ..., 2, 1), no jerk change, the cost scaled
to HF-MPC's magnitude (its largest stage weight).
Constraints, on every Bézier control point that the jerks move (those fixed by x0 alone are left out, as in the
HF QP):
- the 4 position control points of stage k inside stage k's corridor (F row slots per point; a consecutive pair
  of stages in corridors c and c + 1 share a point, which therefore lies in their overlap);
- velocity control points, end accelerations and jerks inside the inscribed polytopes of the v/a/j balls.
Rows are scaled to unit norm and tightened by margins; an answer is a candidate only if its exact rollout meets
the untightened rows (so the corridors, and the limit balls over each whole stage).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from hfmpc.common.dynamics import discrete_matrices, rollout, stage_control_points
from hfmpc.common.errors import InputError
from hfmpc.common.limits import VehicleLimits
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.ipc.config import IPC_WEIGHTS, IpcConfig
from hfmpc.services.planner.ipc.corridor import Corridor
from hfmpc.services.planner.polytope import inscribed_ball_polytope

_ACCEPTED = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
_RECHECK_TOL = 1e-9
# OSQP's termination tests are absolute: with rows at unit norm, a cost whose gradient is O(1) too converges in
# several times fewer iterations than the raw weights (measured on structured3d: p95 ~400 → ~250).
_COST_SCALE = 1e-2


@dataclass(frozen=True)
class MpcSolution:
    ok: bool                    # OSQP solved and the exact rollout meets every untightened constraint
    status: str
    jerks: np.ndarray           # (N, 3)
    states: np.ndarray          # (N+1, 9) exact rollout from x0
    iterations: int
    solve_ms: float             # wall time of update + solve
    worst_violation: float      # max over rows of the exact rollout's violation (<= 0: all met)


class IpcMpc:
    """One episode's MPC over a fixed list of corridors (the slot count F is the largest corridor's row count)."""

    def __init__(self, config: IpcConfig, limits: VehicleLimits, corridors: list[Corridor]):
        if not isinstance(config, IpcConfig):
            raise InputError("config", type(config).__name__, "must be an IpcConfig")
        if not isinstance(limits, VehicleLimits):
            raise InputError("limits", type(limits).__name__, "must be a VehicleLimits")
        if not corridors or not all(isinstance(c, Corridor) for c in corridors):
            raise InputError("corridors", corridors, "must be a non-empty list of Corridor")
        self.config, self.limits, self.corridors = config, limits, corridors
        self.n_stages = n = config.horizon_stages
        self.n_slots = max(len(c.offsets) for c in corridors)
        self._corridor_tables()
        self._maps()
        self._rows()
        self._cost()
        self._assignment = None
        # IPC's own solver runs OSQP's defaults, Ruiz scaling among them (its cost is far from unit scale: a
        # position weight 5000 times its jerk weight); the adapted design's rows are unit-scaled already.
        self._solver = osqp.OSQP()
        self._solver.setup(self._p_upper, np.zeros(3 * n), self._a_matrix, np.full(self.n_rows, -np.inf),
                           np.full(self.n_rows, np.inf), warm_starting=True, polishing=False, verbose=False,
                           scaling=10 if config.design == "ipc" else 0, rho=config.osqp_rho,
                           eps_abs=config.osqp_eps_abs, eps_rel=0.0,
                           max_iter=config.osqp_max_iter, check_termination=10, adaptive_rho=True)

    # -- structure ---------------------------------------------------------------------------------------------

    def _corridor_tables(self) -> None:
        """Corridor rows padded to F slots: padding rows get a harmless unit normal and +inf offset."""
        c, f = len(self.corridors), self.n_slots
        self._normals = np.tile(np.full(3, 1.0 / np.sqrt(3.0)), (c, f, 1))
        self._offsets = np.full((c, f), np.inf)
        for i, corridor in enumerate(self.corridors):
            self._normals[i, :len(corridor.offsets)] = corridor.normals
            self._offsets[i, :len(corridor.offsets)] = corridor.offsets

    def _maps(self) -> None:
        """Per-axis sensitivities to the jerks (the model is the same triple integrator on every axis)."""
        n, dt = self.n_stages, self.config.dt_s
        a_d, b_d = discrete_matrices(dt)
        axis = [0, 3, 6]
        a1, b1 = a_d[np.ix_(axis, axis)], b_d[axis, 0]
        state_map = np.zeros((n + 1, 3, n))             # d(p, v, a of x_k, one axis) / d j_i (same axis)
        for k in range(1, n + 1):
            state_map[k] = a1 @ state_map[k - 1]
            state_map[k, :, k - 1] += b1
        self._state_map = state_map
        self._free = np.stack([np.linalg.matrix_power(a_d, k) for k in range(n + 1)])        # (N+1, 9, 9)
        basis = np.zeros((4, 9))
        basis[[0, 1, 2], [0, 3, 6]] = 1.0
        jerk_basis = np.zeros((4, 3))
        jerk_basis[3, 0] = 1.0
        self._cp_map = {}
        for kind, cps in zip(("pos", "vel", "acc"), stage_control_points(basis, jerk_basis, dt)):
            coef = cps[..., 0].T                                          # (M, 4): d cp / d (p, v, a, j)
            self._cp_map[kind] = (np.einsum("mc,kci->kmi", coef[:, :3], state_map[:n])
                                  + coef[None, :, 3:4] * np.eye(n)[:, None, :])

    def _rows(self) -> None:
        n, f = self.n_stages, self.n_slots
        moves = {kind: np.any(t != 0.0, axis=2) for kind, t in self._cp_map.items()}
        # Points the jerks move; shared ones once for the limits (Q0 of stage k is Q2 of stage k−1), but every
        # stage's own 4 position points for the corridors (neighbouring stages may use different corridors).
        self._pos_points = [(k, m) for k in range(n) for m in range(4) if moves["pos"][k, m]]
        limit_points = {"speed": [self._cp_map["vel"][k, m] for k in range(n) for m in (1, 2) if moves["vel"][k, m]],
                        "acceleration": [self._cp_map["acc"][k, 1] for k in range(n)],
                        "jerk": list(np.eye(n))}
        self._pos_k, self._pos_m = (np.array(v, dtype=np.int64) for v in zip(*self._pos_points))
        self._vel_k, self._vel_m = (np.array(v, dtype=np.int64) for v in
                                    zip(*[(k, m) for k in range(n) for m in (1, 2) if moves["vel"][k, m]]))
        self._polytopes = {name: inscribed_ball_polytope(radius) for name, radius in
                           (("speed", self.limits.v_max_mps), ("acceleration", self.limits.a_max_mps2),
                            ("jerk", self.limits.j_max_mps3))}
        rows, cols, coefs, norms = [], [], [], []
        # Corridor rows (point p, slot s): entries n_a · T[i] on columns 3i + a; n comes from the assignment.
        self._corr_entry = {"stage": [], "slot": [], "axis": []}
        for k, m in self._pos_points:
            t_row = self._cp_map["pos"][k, m]
            nz = np.flatnonzero(t_row)
            for s in range(f):
                r = len(norms)
                for a in range(3):
                    rows.extend([r] * len(nz))
                    cols.extend(3 * nz + a)
                    coefs.extend(t_row[nz])
                    self._corr_entry["stage"].extend([k] * len(nz))
                    self._corr_entry["slot"].extend([s] * len(nz))
                    self._corr_entry["axis"].extend([a] * len(nz))
                norms.append(np.linalg.norm(t_row))
        self._n_corr_entries = len(coefs)
        self._n_corr_rows = len(norms)
        self._corr_stage = np.repeat([k for k, _ in self._pos_points], f)
        self._corr_point = np.repeat(np.arange(len(self._pos_points)), f)
        self._corr_slot = np.tile(np.arange(f), len(self._pos_points))
        self._limit_slices, limit_offsets = {}, []
        for name, t_rows in limit_points.items():
            poly, start = self._polytopes[name], len(norms)
            for t_row in t_rows:
                nz = np.flatnonzero(t_row)
                for g, h in zip(poly.normals, poly.offsets):
                    r = len(norms)
                    for a in np.flatnonzero(g):
                        rows.extend([r] * len(nz))
                        cols.extend(3 * nz + a)
                        coefs.extend(g[a] * t_row[nz])
                    norms.append(np.linalg.norm(g) * np.linalg.norm(t_row))
                    limit_offsets.append(h * (1.0 - self.config.limit_margin_fraction)
                                         - 2.0 * self.config.osqp_eps_abs * norms[-1])
            self._limit_slices[name] = slice(start, len(norms))
        self.n_rows = len(norms)
        self._scale = 1.0 / np.array(norms)
        # An eps-accurate answer may violate a unit-scaled row by eps_abs, i.e. by eps_abs·‖row‖ physically:
        # rows are tightened by twice that on top of the fixed margins, so such an answer meets the exact rows.
        self._corr_tightening = (self.config.position_margin_m
                                 + 2.0 * self.config.osqp_eps_abs * np.array(norms[:self._n_corr_rows]))
        self._limit_offsets = np.array(limit_offsets)
        rows_arr, cols_arr = np.array(rows), np.array(cols)
        self._coefs = np.array(coefs) * self._scale[rows_arr]
        for key in self._corr_entry:
            self._corr_entry[key] = np.array(self._corr_entry[key], dtype=np.int64)
        # Fixed CSC pattern; perm maps CSC slots to entries (every entry is structural, even when its value is 0).
        order = sp.csc_matrix((np.arange(1.0, len(rows) + 1.0), (rows_arr, cols_arr)),
                              shape=(self.n_rows, 3 * self.n_stages))
        order.sort_indices()
        self._perm = order.data.astype(np.int64) - 1
        self._a_matrix = sp.csc_matrix((self._entry_values(np.zeros(self.n_stages, dtype=np.int64)),
                                        order.indices, order.indptr), shape=order.shape)

    def _entry_values(self, assignment: np.ndarray) -> np.ndarray:
        """A's values in CSC order for a stage → corridor assignment (N,)."""
        e = self._corr_entry
        values = self._coefs.copy()
        values[:self._n_corr_entries] *= self._normals[assignment[e["stage"]], e["slot"], e["axis"]]
        return values[self._perm]

    def _cost(self) -> None:
        """Per-stage weights of the position, velocity and acceleration terms and of the jerks (stages 1..N),
        and of the jerk change, by design (IpcConfig.design)."""
        c, n = self.config, self.n_stages
        if c.design == "ipc":
            last = np.eye(n)[-1]
            self._wp = IPC_WEIGHTS["R_p"] * (1.0 - last) + IPC_WEIGHTS["R_pN"] * last
            self._wv, self._wa = IPC_WEIGHTS["R_vN"] * last, IPC_WEIGHTS["R_aN"] * last
            wj = np.full(n, 2.0 * IPC_WEIGHTS["R_u_con"])
            wj[[0, -1]] = IPC_WEIGHTS["R_u_con"]
            # A minimiser does not change with the cost's scale, OSQP's termination does: scaled so that its
            # largest stage weight is HF-MPC's (q∥), the same eps_abs asks the same relative accuracy of both.
            self._q_dj, self._cost_scale = 0.0, PlannerConfig().q_par / IPC_WEIGHTS["R_p"]
        else:
            w = np.ones(n)
            w[-1] = c.terminal_factor
            self._wp, self._wv, self._wa = c.q_p * w, c.q_v * w, np.full(n, c.q_a)
            wj = np.full(n, c.q_j)
            self._q_dj, self._cost_scale = c.q_dj, _COST_SCALE
        tp, tv, ta = (self._state_map[1:, i, :] for i in range(3))           # (N, N): stage k+1 row k
        diff = np.eye(n) - np.eye(n, k=-1)
        h1 = (tp.T @ (self._wp[:, None] * tp) + tv.T @ (self._wv[:, None] * tv) + ta.T @ (self._wa[:, None] * ta)
              + np.diag(wj) + self._q_dj * diff.T @ diff)
        self._tp, self._tv, self._ta = tp, tv, ta
        self._p_upper = sp.triu(sp.kron(sp.csc_matrix(2.0 * self._cost_scale * h1), sp.eye(3)), format="csc")

    # -- one solve ---------------------------------------------------------------------------------------------

    def solve(self, x0: np.ndarray, ref_pos: np.ndarray, ref_vel: np.ndarray, previous_jerk: np.ndarray,
              assignment: np.ndarray) -> MpcSolution:
        """Track ref_pos/ref_vel (N, 3) at stages 1..N from x0 (9,), stage k inside corridor assignment[k]."""
        tic = time.perf_counter()
        x0, q, upper, assignment = self._data(x0, ref_pos, ref_vel, previous_jerk, assignment)
        if self._assignment is None or not np.array_equal(assignment, self._assignment):
            self._solver.update(Ax=self._entry_values(assignment))
            self._assignment = assignment.copy()
        self._solver.update(q=q, u=upper)
        result = self._solver.solve(raise_error=False)
        solve_ms = 1e3 * (time.perf_counter() - tic)
        status = osqp.SolverStatus(result.info.status_val)
        n = self.n_stages
        jerks = np.zeros((n, 3)) if result.x is None or not np.all(np.isfinite(result.x)) else result.x.reshape(n, 3)
        states = rollout(x0, jerks, self.config.dt_s)
        worst = self.worst_violation(states, jerks, assignment)
        return MpcSolution(ok=status in _ACCEPTED and worst <= _RECHECK_TOL, status=status.name.lower(),
                           jerks=jerks, states=states, iterations=int(result.info.iter), solve_ms=solve_ms,
                           worst_violation=worst)

    def problem(self, x0: np.ndarray, ref_pos: np.ndarray, ref_vel: np.ndarray, previous_jerk: np.ndarray,
                assignment: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray]:
        """(P upper triangle, q, A, u) of one solve in the scaled jerk variables (for tests): the QP is
        min ½ jᵀPj + qᵀj subject to A j <= u, with j the (N, 3) jerks flattened."""
        _, q, upper, assignment = self._data(x0, ref_pos, ref_vel, previous_jerk, assignment)
        a_matrix = sp.csc_matrix((self._entry_values(assignment), self._a_matrix.indices, self._a_matrix.indptr),
                                 shape=self._a_matrix.shape)
        return self._p_upper.copy(), q, a_matrix, upper

    def _data(self, x0, ref_pos, ref_vel, previous_jerk, assignment):
        n = self.n_stages
        x0 = _finite("x0", x0, (9,))
        ref_pos, ref_vel = _finite("ref_pos", ref_pos, (n, 3)), _finite("ref_vel", ref_vel, (n, 3))
        previous_jerk = _finite("previous_jerk", previous_jerk, (3,))
        assignment = np.asarray(assignment)
        if (assignment.shape != (n,) or not np.issubdtype(assignment.dtype, np.integer) or np.any(assignment < 0)
                or np.any(assignment >= len(self.corridors))):
            raise InputError("assignment", assignment, f"must be {n} corridor indices in 0..{len(self.corridors) - 1}")
        free = self._free @ x0                                                 # (N+1, 9)
        grad = 2.0 * (self._tp.T @ (self._wp[:, None] * (free[1:, 0:3] - ref_pos))
                      + self._tv.T @ (self._wv[:, None] * (free[1:, 3:6] - ref_vel))
                      + self._ta.T @ (self._wa[:, None] * free[1:, 6:9]))
        grad[0] -= 2.0 * self._q_dj * previous_jerk
        return (x0, self._cost_scale * grad.reshape(-1), self._upper_bounds(free, assignment),
                assignment.astype(np.int64))

    def _upper_bounds(self, free: np.ndarray, assignment: np.ndarray) -> np.ndarray:
        n, c = self.n_stages, self.config
        pos, vel, acc = stage_control_points(free[:-1], np.zeros((n, 3)), c.dt_s)
        upper = np.empty(self.n_rows)
        points = pos[self._pos_k, self._pos_m]                                            # (P, 3)
        corridor = assignment[self._corr_stage]
        normals = self._normals[corridor, self._corr_slot]                               # (R, 3)
        upper[:self._n_corr_rows] = (self._offsets[corridor, self._corr_slot] - self._corr_tightening
                                     - np.einsum("ri,ri->r", normals, points[self._corr_point]))
        free_points = {"speed": vel[self._vel_k, self._vel_m], "acceleration": acc[:, 1], "jerk": np.zeros((n, 3))}
        start = self._n_corr_rows
        for name, pts in free_points.items():
            poly = self._polytopes[name]
            rows = self._limit_slices[name]
            upper[rows] = (self._limit_offsets[rows.start - start:rows.stop - start]
                           - (pts @ poly.normals.T).reshape(-1))
        return upper * self._scale

    def worst_violation(self, states: np.ndarray, jerks: np.ndarray, assignment: np.ndarray) -> float:
        """Largest violation of an untightened row by an exact rollout (<= 0: every corridor and limit met)."""
        pos, vel, acc = stage_control_points(states[:-1], jerks, self.config.dt_s)
        corridor = assignment[self._pos_k]
        slack = (np.einsum("pfi,pi->pf", self._normals[corridor], pos[self._pos_k, self._pos_m])
                 - self._offsets[corridor])
        worst = float(np.max(slack))
        for name, pts in (("speed", vel[self._vel_k, self._vel_m]), ("acceleration", acc[:, 1]), ("jerk", jerks)):
            poly = self._polytopes[name]
            worst = max(worst, float(np.max(pts @ poly.normals.T - poly.offsets)))
        return worst


def _finite(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(name, value, "must be numeric") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise InputError(name, value, f"must be finite with shape {shape}")
    return arr
