"""The HF-MPC QP: objective against the term-by-term reference, rows against exact control points, solutions
against an unconstrained minimiser and a fresh full solve, the fixed sparsity pattern, statuses, validation."""
import dataclasses

import numpy as np
import osqp
import pytest

from hfmpc.common.dynamics import rollout, stage_control_points
from hfmpc.common.errors import InputError
from hfmpc.common.limits import VehicleLimits
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.polytope import inscribed_ball_polytope
from hfmpc.services.planner.objective import (goal_distances, objective_reference, speed_targets,
                                        terminal_position_weight)
from hfmpc.services.planner.qp import HfMpcQp, QpInputs

N, K = 12, PlannerConfig().obstacle_slots
HUGE = 1e9
TIGHT = dict(osqp_eps_abs=1e-7, osqp_max_iter=20000, osqp_time_limit_s=5.0)
# A time limit makes outcomes depend on machine load; tests keep only the (deterministic) iteration cap.
CONFIG = PlannerConfig(osqp_time_limit_s=1.0)


def make_inputs(rng=None, **overrides) -> QpInputs:
    """A feasible cycle: x0 mid-workspace, moderate nominal, random unit directions, no obstacles."""
    rng = rng or np.random.default_rng(0)
    directions = rng.normal(size=(N, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    fields = dict(
        x0=np.r_[5.0, 0.0, 1.5, 0.3, -0.2, 0.1, 0.2, 0.1, -0.1], nominal_jerks=rng.uniform(-1, 1, (N, 3)),
        directions=directions, speeds_mps=rng.uniform(0.2, 0.95, N), terminal_weight=0.4,
        goal_position=np.array([6.0, 0.5, 1.5]), previous_jerk=rng.uniform(-1, 1, 3),
        workspace_lo=np.array([0.15, -2.85, 0.15]), workspace_hi=np.array([11.85, 2.85, 2.85]),
        halfspace_normals=np.tile([1.0, 0.0, 0.0], (N, K, 1)), halfspace_offsets=np.zeros((N, K)),
        halfspace_active=np.zeros((N, K), dtype=bool))
    fields.update(overrides)
    return QpInputs(**fields)


def full_matrices(qp, inp):
    p, q, a, lo, hi = qp.matrices(inp)
    dense_p = p.toarray()
    return dense_p + np.triu(dense_p, 1).T, q, a, lo, hi


def cps_of(inp, jerks, dt=0.05):
    states = rollout(inp.x0, jerks, dt)
    return stage_control_points(states[:-1], jerks, dt)


# ---------------------------------------------------------------------------------------------------- objective

def test_quadratic_model_equals_the_reference_objective():
    rng = np.random.default_rng(1)
    config = CONFIG
    qp = HfMpcQp(config, VehicleLimits())
    directions = make_inputs(rng).directions.copy()
    directions[[3, 7]] = 0.0                                         # stages without guidance
    inp = make_inputs(rng, directions=directions, terminal_weight=0.7)
    p, q, *_ = full_matrices(qp, inp)
    base = objective_reference(inp.x0, inp.nominal_jerks, inp, config)
    for _ in range(5):
        delta = rng.normal(size=(N, 3)) * 3
        z = delta.reshape(-1)
        predicted = 0.5 * z @ p @ z + q @ z
        assert predicted == pytest.approx(objective_reference(inp.x0, inp.nominal_jerks + delta, inp, config)
                                          - base, rel=1e-9, abs=1e-9)


def test_unconstrained_solution_is_the_reference_minimiser():
    """Limits, workspace and trust region out of reach: OSQP must land on the minimiser of the reference J,
    found here from its exact (quadratic) finite-difference Hessian."""
    config = PlannerConfig(trust_region_m=HUGE, **TIGHT)
    qp = HfMpcQp(config, VehicleLimits(HUGE, HUGE, HUGE))
    inp = make_inputs(workspace_lo=np.full(3, -HUGE), workspace_hi=np.full(3, HUGE))
    solution = qp.solve(inp)
    assert solution.status == "solved"

    def cost(z):
        return objective_reference(inp.x0, inp.nominal_jerks + z.reshape(N, 3), inp, config)

    n = 3 * N
    eye = np.eye(n)
    base = cost(np.zeros(n))
    single = np.array([cost(eye[i]) for i in range(n)])
    gradient = np.array([(single[i] - cost(-eye[i])) / 2 for i in range(n)])
    hessian = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            hessian[i, j] = hessian[j, i] = cost(eye[i] + eye[j]) - single[i] - single[j] + base
    best = np.linalg.solve(hessian, -gradient).reshape(N, 3)
    np.testing.assert_allclose(solution.jerks, inp.nominal_jerks + best, atol=1e-4)
    assert solution.objective_change == pytest.approx(cost(best.reshape(-1)) - base, rel=1e-6)


# ---------------------------------------------------------------------------------------------------- rows

def reference_feasible(inp, jerks, config, polytopes) -> bool:
    """The tightened constraint set, evaluated directly on exact control points (stage 0's fixed ones are
    strictly feasible in these cases, as the QP assumes)."""
    pos, vel, acc = cps_of(inp, jerks)
    pos_nom, _, _ = cps_of(inp, inp.nominal_jerks)
    margin = config.position_margin_m
    ok = np.all(pos >= inp.workspace_lo + margin) and np.all(pos <= inp.workspace_hi - margin)
    ok &= np.all(np.abs(pos - pos_nom) <= config.trust_region_m)
    slack = np.einsum("ska,spa->skp", inp.halfspace_normals, pos) - inp.halfspace_offsets[..., None] - margin
    ok &= np.all(slack[np.broadcast_to(inp.halfspace_active[..., None], slack.shape)] >= 0)
    for points, poly in zip((vel, acc, jerks), polytopes):
        ok &= np.all(points @ poly.normals.T <= poly.offsets * (1 - config.limit_margin_fraction))
    return bool(ok)


def random_halfspaces(rng, inp):
    """Two active planes per stage, each a little outside the nominal control points' hull."""
    pos, _, _ = cps_of(inp, inp.nominal_jerks)
    normals = rng.normal(size=(N, K, 3))
    normals /= np.linalg.norm(normals, axis=2, keepdims=True)
    offsets = np.einsum("ska,spa->skp", normals, pos).min(axis=2) - rng.uniform(0.01, 0.1, (N, K))
    active = np.zeros((N, K), dtype=bool)
    active[:, :2] = True
    return normals, offsets, active


@pytest.mark.parametrize("family", ["speed", "acceleration", "jerk", "box", "obstacle"])
def test_rows_accept_exactly_the_tightened_constraint_set(family):
    """Each family alone binding: a random δ satisfies l <= Aδ <= u iff the exact control points satisfy it."""
    rng = np.random.default_rng(hash(family) % 2 ** 32)
    limits = VehicleLimits(*(1.4 if family == "speed" else HUGE, 2.5 if family == "acceleration" else HUGE,
                             6.0 if family == "jerk" else HUGE))
    config = PlannerConfig(trust_region_m=0.3 if family == "box" else HUGE, osqp_time_limit_s=1.0)
    qp = HfMpcQp(config, limits)
    inp = make_inputs(rng, nominal_jerks=rng.uniform(-0.5, 0.5, (N, 3)))
    if family == "obstacle":
        normals, offsets, active = random_halfspaces(rng, inp)
        inp = dataclasses.replace(inp, halfspace_normals=normals, halfspace_offsets=offsets, halfspace_active=active)
    if family != "box":
        inp = dataclasses.replace(inp, workspace_lo=np.full(3, -HUGE), workspace_hi=np.full(3, HUGE))
    _, _, a, lo, hi = full_matrices(qp, inp)
    polytopes = [inscribed_ball_polytope(r) for r in (limits.v_max_mps, limits.a_max_mps2, limits.j_max_mps3)]
    outcomes = []
    for _ in range(300):
        delta = rng.normal(size=(N, 3)) * 10 ** rng.uniform(-1.5, 2)
        by_rows = bool(np.all(a @ delta.reshape(-1) <= hi) and np.all(a @ delta.reshape(-1) >= lo))
        by_points = reference_feasible(inp, inp.nominal_jerks + delta, config, polytopes)
        assert by_rows == by_points
        outcomes.append(by_rows)
    assert 30 < sum(outcomes) < 270                                 # both sides of the boundary were probed


# ---------------------------------------------------------------------------------------------------- solving

def test_constrained_solution_satisfies_exact_constraints_and_matches_a_fresh_full_solve():
    """Limits and obstacle planes binding. The screened, warm-started, in-place updated solver must agree with a
    fresh OSQP solve of the full problem, and its control points satisfy every exact constraint."""
    rng = np.random.default_rng(7)
    config = PlannerConfig(osqp_eps_abs=1e-6, osqp_max_iter=20000, osqp_time_limit_s=5.0)
    limits = VehicleLimits()
    qp = HfMpcQp(config, limits)
    for cycle in range(4):                                          # several cycles: updates land in place
        inp = make_inputs(rng, x0=np.r_[5.0, 0.0, 1.5, 0.7, 0.3, 0.0, 0.8, 0.0, 0.0],
                          speeds_mps=np.full(N, 0.95), directions=np.tile([1.0, 0.0, 0.0], (N, 1)))
        normals, offsets, active = random_halfspaces(rng, inp)
        offsets[8:, :2] += 0.03                                     # late planes cut into the nominal: they bind
        inp = dataclasses.replace(inp, halfspace_normals=normals, halfspace_offsets=offsets, halfspace_active=active)
        solution = qp.solve(inp)
        assert solution.accepted, solution.status
        pos, vel, acc = cps_of(inp, solution.jerks)
        assert np.all(np.linalg.norm(vel, axis=-1) <= limits.v_max_mps)
        assert np.all(np.linalg.norm(acc, axis=-1) <= limits.a_max_mps2)
        assert np.all(np.linalg.norm(solution.jerks, axis=-1) <= limits.j_max_mps3)
        slack = np.einsum("ska,spa->skp", normals, pos) - offsets[..., None]
        assert np.all(slack[:, :2] >= 0)
        assert np.min(slack[:, :2]) < 2 * config.position_margin_m  # a plane is actually binding
        assert np.all(pos >= inp.workspace_lo) and np.all(pos <= inp.workspace_hi)
        assert np.max(np.abs(pos - cps_of(inp, inp.nominal_jerks)[0])) <= config.trust_region_m + 1e-6
        p, q, a, lo, hi = qp.matrices(inp)
        fresh = osqp.OSQP()
        fresh.setup(p, q, a, lo, hi, verbose=False, polishing=True, eps_abs=1e-9, eps_rel=1e-9, max_iter=200000)
        reference = fresh.solve(raise_error=False)
        assert reference.info.status == "solved"
        np.testing.assert_allclose(solution.jerks, inp.nominal_jerks + reference.x.reshape(N, 3), atol=2e-3)


def test_sparsity_pattern_is_fixed_across_updates():
    rng = np.random.default_rng(11)
    qp = HfMpcQp(CONFIG, VehicleLimits())
    indices, indptr = qp.a_pattern
    seen = []
    for cycle in range(5):
        inp = make_inputs(rng)
        if cycle % 2:
            normals, offsets, active = random_halfspaces(rng, inp)
            normals[:, 0] = [0.0, 1.0, 0.0]                         # axis-aligned: explicit zeros in A
            inp = dataclasses.replace(inp, halfspace_normals=normals, halfspace_offsets=offsets,
                                      halfspace_active=active)
        qp.solve(inp)
        p, _, a, _, _ = qp.matrices(inp)
        np.testing.assert_array_equal(a.indices, indices)
        np.testing.assert_array_equal(a.indptr, indptr)
        assert p.nnz == 3 * N * (3 * N + 1) // 2
        seen.append(np.count_nonzero(a.data == 0.0))
        now_indices, now_indptr = qp.a_pattern
        np.testing.assert_array_equal(now_indices, indices)
        np.testing.assert_array_equal(now_indptr, indptr)
    assert max(seen) > 0                                            # zeros are stored, not dropped


def test_no_guidance_brakes_without_nan():
    qp = HfMpcQp(CONFIG, VehicleLimits())
    inp = make_inputs(directions=np.zeros((N, 3)), nominal_jerks=np.zeros((N, 3)),
                      x0=np.r_[5.0, 0.0, 1.5, 0.8, 0.0, 0.0, 0.0, 0.0, 0.0], terminal_weight=0.0)
    solution = qp.solve(inp)
    assert solution.accepted and np.all(np.isfinite(solution.jerks))
    speeds = np.linalg.norm(solution.states[:, 3:6], axis=1)
    assert speeds[-1] < 0.5 * speeds[0]


def test_statuses_without_a_candidate():
    limits = VehicleLimits()
    qp = HfMpcQp(CONFIG, limits)
    too_fast = make_inputs(x0=np.r_[5.0, 0.0, 1.5, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    result = qp.solve(too_fast)
    assert (result.status, result.accepted) == ("infeasible_initial_state", False)
    assert result.violations["speed"] == pytest.approx(0.1)
    outside = make_inputs(workspace_lo=np.array([6.0, -2.85, 0.15]))   # x0 (x = 5) itself is outside
    assert qp.solve(outside).status == "infeasible_initial_state"
    drifting = make_inputs(x0=np.r_[11.8, 0.0, 1.5, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0], nominal_jerks=np.zeros((N, 3)))
    assert qp.solve(drifting).status == "infeasible_trust_region"   # nominal leaves the workspace by > ρ
    capped_config = PlannerConfig(osqp_max_iter=1, osqp_check_interval=1, osqp_time_limit_s=1.0)
    capped = HfMpcQp(capped_config, limits).solve(make_inputs())
    assert capped.status == "maximum_iterations_reached" and not capped.accepted
    np.testing.assert_array_equal(capped.jerks, make_inputs().nominal_jerks)


# ---------------------------------------------------------------------------------------------------- parameters

def test_speed_targets_and_terminal_weight():
    config, a_max = PlannerConfig(), 2.5
    d = np.array([0.0, 1e-4, 0.02, 0.1, 0.2, 10.0])
    expected = [0.0, 0.18, np.sqrt(0.1), np.sqrt(0.5), 0.95, 0.95]     # sqrt(2 a_max d) between floor and cruise
    np.testing.assert_allclose(speed_targets(d, config, a_max), expected)
    assert [terminal_position_weight(x, config) for x in (0.0, 0.375, 0.75, 2.0)] == [1.0, 0.5, 0.0, 0.0]
    np.testing.assert_allclose(goal_distances(np.array([[0, 0, 0], [1.0, 0, 0], [0, 3.0, 0]]),
                                              np.zeros(3), 0.5), [0.0, 0.5, 2.5])


@pytest.mark.parametrize("field, value", [
    ("x0", np.zeros(8)), ("x0", np.full(9, np.nan)), ("directions", np.full((N, 3), 0.5)),
    ("directions", np.zeros((N - 1, 3))), ("speeds_mps", -np.ones(N)), ("terminal_weight", 1.5),
    ("workspace_hi", np.zeros(3)), ("halfspace_active", np.zeros((N, K + 1), dtype=bool)),
])
def test_bad_inputs_name_the_field(field, value):
    with pytest.raises(InputError) as err:
        make_inputs(**{field: value})
    assert err.value.field == field


def test_inputs_of_another_horizon_are_refused():
    qp = HfMpcQp(CONFIG, VehicleLimits())
    short = dict(nominal_jerks=np.zeros((N - 2, 3)), directions=np.zeros((N - 2, 3)), speeds_mps=np.zeros(N - 2),
                 halfspace_normals=np.zeros((N - 2, K, 3)), halfspace_offsets=np.zeros((N - 2, K)),
                 halfspace_active=np.zeros((N - 2, K), dtype=bool))
    with pytest.raises(InputError) as err:
        qp.solve(make_inputs(**short))
    assert err.value.field == "nominal_jerks"
