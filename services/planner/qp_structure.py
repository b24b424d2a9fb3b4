"""The fixed structure of the HF-MPC QP (`qp.py` holds the method): sensitivities of states and control points to the
jerk deviations, the row blocks with A's explicit sparsity pattern and row scaling, and the fixed parts of the
Hessian. Built once per planner; `HfMpcQp` adds OSQP and the per-cycle data.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from hfmpc.common.dynamics import discrete_matrices, stage_control_points
from hfmpc.common.limits import VehicleLimits
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.polytope import inscribed_ball_polytope


class QpStructure:
    """What the QP of one planner fixes at construction, for (config, limits)."""

    def __init__(self, config: PlannerConfig, limits: VehicleLimits):
        self.config = config
        self.limits = limits
        self.n_stages = config.horizon_stages
        self.n_vars = 3 * self.n_stages
        self.polytopes = {name: inscribed_ball_polytope(r) for name, r in
                          (("speed", limits.v_max_mps), ("acceleration", limits.a_max_mps2),
                           ("jerk", limits.j_max_mps3))}
        self._tight_offsets = {name: poly.offsets * (1.0 - config.limit_margin_fraction)
                               for name, poly in self.polytopes.items()}
        self._build_maps()
        self._build_rows()
        self._build_cost()

    def _build_maps(self) -> None:
        """Scalar (per-axis) sensitivities of states and control points to the jerk sequence.

        The model is the same triple integrator on every axis, so with δ laid out as (stage i, axis a) every
        quantity's axis-a value is its nominal plus Σ_i T[i] δ_{i,a}.
        """
        n, dt = self.n_stages, self.config.dt_s
        a_d, b_d = discrete_matrices(dt)
        axis = [0, 3, 6]                                   # p_x, v_x, a_x
        a1, b1 = a_d[np.ix_(axis, axis)], b_d[axis, 0]
        # state_map[k, c, i]: d(component c of x_k) / d j_i  (c: p, v, a)
        state_map = np.zeros((n + 1, 3, n))
        for k in range(1, n + 1):
            state_map[k] = a1 @ state_map[k - 1]
            state_map[k, :, k - 1] += b1
        self._state_map = state_map
        # Control points are linear in (x, j): read their coefficients off hfmpc.common.dynamics on basis inputs.
        basis = np.zeros((4, 9))
        basis[[0, 1, 2], [0, 3, 6]] = 1.0                   # p_x, v_x, a_x
        jerk_basis = np.zeros((4, 3))
        jerk_basis[3, 0] = 1.0
        pos, vel, acc = stage_control_points(basis, jerk_basis, dt)
        # cp_map[kind][k, m, i]: d(control point m of stage k) / d j_i
        self._cp_map = {}
        for kind, cps in (("pos", pos), ("vel", vel), ("acc", acc)):
            coef = cps[..., 0].T                                             # (M, 4): p, v, a, j
            self._cp_map[kind] = (np.einsum("mc,kci->kmi", coef[:, :3], state_map[:n])
                                  + coef[None, :, 3:4] * np.eye(n)[:, None, :])

    def _build_rows(self) -> None:
        """Row blocks, the fixed sparsity pattern of A (explicit: entries that are zero now stay in it), and the
        row scaling."""
        c, n = self.config, self.n_stages
        depends = {kind: np.any(t != 0.0, axis=2) for kind, t in self._cp_map.items()}   # (N, M)
        # Shared points once: P0 of stage k (k >= 1) is P3 of stage k-1, Q0 is the previous Q2, the start
        # acceleration the previous end acceleration; points that do not depend on δ are fixed by x0.
        self._box_points = [(k, m) for k in range(n) for m in (1, 2, 3) if depends["pos"][k, m]]
        self._vel_points = [(k, m) for k in range(n) for m in (1, 2) if depends["vel"][k, m]]
        self._acc_points = [(k, 1) for k in range(n)]
        obstacle_points = [(k, m) for k in range(n) for m in range(4) if depends["pos"][k, m]]
        rows, cols, vals, tightening = [], [], [], []

        def add_row(t_row: np.ndarray, weights: np.ndarray, margin: float) -> None:
            """One row Σ_i Σ_a weights[a] T[i] δ_{i,a}: entries where T[i] != 0 on the axes weights can use."""
            scalars = np.flatnonzero(t_row != 0.0)
            for a in np.flatnonzero(weights != 0.0):
                rows.extend([len(tightening)] * len(scalars))
                cols.extend(3 * scalars + a)
                vals.extend(weights[a] * t_row[scalars])
            tightening.append(margin)

        eye = np.eye(3)
        self._box_rows = slice(0, 3 * len(self._box_points))
        for k, m in self._box_points:
            for a in range(3):
                add_row(self._cp_map["pos"][k, m], eye[a], c.position_margin_m)
        self._limit_rows = {}
        for name, t_rows in (("speed", [self._cp_map["vel"][k, m] for k, m in self._vel_points]),
                             ("acceleration", [self._cp_map["acc"][k, m] for k, m in self._acc_points]),
                             ("jerk", list(np.eye(n)))):
            poly, start = self.polytopes[name], len(tightening)
            for t_row in t_rows:
                for f in range(len(poly.normals)):
                    add_row(t_row, poly.normals[f], poly.offsets[f] * c.limit_margin_fraction)
            self._limit_rows[name] = slice(start, len(tightening))
        # Obstacle slots: all three axes are structural (the normals change every cycle); the entries start as
        # the normal (1, 1, 1)/√3 so that none is zero. Remember each entry's slot row, axis and scalar
        # coefficient, to scatter new normals with one vector operation.
        n_fixed = len(vals)
        self._obstacle_rows_start = len(tightening)
        slot_rows = []
        for k in range(n):
            for s in range(c.obstacle_slots):
                for m in [m for kk, m in obstacle_points if kk == k]:
                    slot_rows.append((k, s, m))
                    add_row(self._cp_map["pos"][k, m], np.full(3, 1.0 / np.sqrt(3.0)), c.position_margin_m)
        self.n_rows = len(tightening)
        self._obstacle_slot_rows = np.array(slot_rows, dtype=np.int64)            # (k, slot, m) of each row
        rows_arr, cols_arr, vals_arr = np.array(rows), np.array(cols), np.array(vals)
        # Row scaling. Physical sensitivities to jerk span four orders of magnitude (positions ~dt³, jerks 1), so
        # rows are brought to unit norm: one ρ then suits all of them. A row whose residual eps_abs·‖row‖ could
        # exceed half its tightening margin is scaled up further, so that an eps-accurate solution satisfies the
        # exact constraint.
        norm = np.sqrt(np.bincount(rows_arr, weights=vals_arr ** 2, minlength=self.n_rows))
        scaled_norm = np.maximum(1.0, 2.0 * c.osqp_eps_abs * norm / np.array(tightening))
        self._row_scale = scaled_norm / norm
        # CSC with an explicit pattern: build it with unique ids as data to learn where each entry lands.
        ids = np.arange(1, len(vals) + 1, dtype=np.float64)
        pattern = sp.csc_matrix((ids, (rows_arr, cols_arr)), shape=(self.n_rows, self.n_vars))
        pattern.sort_indices()
        order = pattern.data.astype(np.int64) - 1                       # CSC position -> entry number
        position = np.empty_like(order)
        position[order] = np.arange(len(order))                         # entry number -> CSC position
        self._a_indices, self._a_indptr = pattern.indices.copy(), pattern.indptr.copy()
        self._a_data = (vals_arr * self._row_scale[rows_arr])[order]
        obstacle_entries = np.arange(n_fixed, len(vals))
        self._obstacle_positions = position[obstacle_entries]
        self._obstacle_entry_row = rows_arr[obstacle_entries] - self._obstacle_rows_start
        self._obstacle_entry_axis = cols_arr[obstacle_entries] % 3
        self._obstacle_entry_coef = (vals_arr[obstacle_entries] * np.sqrt(3.0)
                                     * self._row_scale[rows_arr[obstacle_entries]])

    def _build_cost(self) -> None:
        """The fixed parts of the Hessian (scalar per-axis matrices) and the index map of P's upper triangle."""
        c, n = self.config, self.n_stages
        tp, tv, ta = (self._state_map[:, i, :] for i in range(3))            # (N+1, N) each
        self._tv_outer = np.einsum("ki,kj->kij", tv[1:], tv[1:])               # k = 1..N
        diff = np.eye(n) - np.eye(n, k=-1)        # rows: j_k − j_{k−1}; row 0 is j_0 (− j_{-1}, a constant)
        self._jerk_hessian = c.q_j * np.eye(n) + c.q_dj * diff.T @ diff
        self._h_fixed = (c.q_a * ta[1:].T @ ta[1:] + c.q_aN * np.outer(ta[n], ta[n])
                         + c.q_vN * np.outer(tv[n], tv[n]) + self._jerk_hessian)
        self._h_terminal_position = c.q_pN * np.outer(tp[n], tp[n])
        # Every stage's velocity depends on all earlier jerks and the d dᵀ terms couple the axes: P is dense.
        upper_r, upper_c = np.triu_indices(self.n_vars)
        by_column = np.lexsort((upper_r, upper_c))
        self._p_rows, self._p_cols = upper_r[by_column], upper_c[by_column]
        self._p_indptr = np.concatenate([[0], np.cumsum(np.bincount(self._p_cols, minlength=self.n_vars))])
