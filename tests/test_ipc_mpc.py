"""Adapted IPC's jerk MPC: its QP objective against a rollout reference, its optimum against scipy on a small
instance, and in closed loop: every solution keeps each stage inside its corridor and within the v/a/j limits."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize

from hfmpc.common.dynamics import rollout, stage_control_points, step
from hfmpc.common.errors import InputError
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.scene import load_scene
from hfmpc.services.planner.ipc import mpc as mpc_module
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.ipc.config import IPC_WEIGHTS, IpcConfig
from hfmpc.services.planner.ipc.episode import IpcController, plan_corridors

SCENES = Path(__file__).resolve().parents[1] / "scenes"
LIMITS = VehicleLimits()


@pytest.fixture(scope="module")
def arena_plan():
    scene = load_scene(SCENES / "arena.toml")
    return scene, plan_corridors(scene, scene.starts[0], IpcConfig())


def reference_cost(x0, jerks, ref_pos, ref_vel, previous_jerk, c: IpcConfig) -> float:
    """The MPC objective term by term over an exact rollout."""
    states = rollout(x0, jerks, c.dt_s)
    total, prev = 0.0, previous_jerk
    for k in range(1, len(jerks) + 1):
        w = c.terminal_factor if k == len(jerks) else 1.0
        p, v, a = states[k, 0:3], states[k, 3:6], states[k, 6:9]
        total += w * (c.q_p * np.sum((p - ref_pos[k - 1]) ** 2) + c.q_v * np.sum((v - ref_vel[k - 1]) ** 2))
        total += c.q_a * a @ a
    for j in jerks:
        total += c.q_j * j @ j + c.q_dj * np.sum((j - prev) ** 2)
        prev = j
    return float(total)


def instance(plan, config, rng):
    n = config.horizon_stages
    x0 = np.concatenate([plan.path[0] + rng.normal(scale=0.02, size=3), rng.normal(scale=0.3, size=3),
                         rng.normal(scale=0.5, size=3)])
    ref_pos = plan.path[0] + np.outer(np.arange(1, n + 1) * 0.09, plan.corridors[0].segment[1] - plan.path[0])
    return x0, ref_pos, rng.normal(scale=0.5, size=(n, 3)), rng.normal(size=3), np.zeros(n, dtype=np.int64)


def assert_objective_is(plan, config, seed, cost) -> None:
    """The QP's objective ½ jᵀPj + qᵀj equals `cost(x0, jerks, ref_pos, ref_vel, previous_jerk)` on random jerks,
    up to the constant the QP drops (so differences are compared)."""
    mpc = mpc_module.IpcMpc(config, LIMITS, plan.corridors)
    rng = np.random.default_rng(seed)
    x0, ref_pos, ref_vel, prev, assignment = instance(plan, config, rng)
    p_upper, q, _, _ = mpc.problem(x0, ref_pos, ref_vel, prev, assignment)
    p_full = (p_upper + p_upper.T).toarray() - np.diag(p_upper.diagonal())
    jerk_sets = [rng.normal(scale=2.0, size=(config.horizon_stages, 3)) for _ in range(4)]
    qp = [0.5 * j.ravel() @ p_full @ j.ravel() + q @ j.ravel() for j in jerk_sets]
    ref = [cost(x0, j, ref_pos, ref_vel, prev) for j in jerk_sets]
    np.testing.assert_allclose(np.diff(qp), np.diff(ref), rtol=1e-9, atol=1e-9)


def test_objective_matches_the_rollout_cost(arena_plan):
    config = IpcConfig()
    assert_objective_is(arena_plan[1], config, 0, lambda x0, j, rp, rv, prev: mpc_module._COST_SCALE
                        * reference_cost(x0, j, rp, rv, prev, config))


def ipc_reference_cost(x0, jerks, ref_pos, ref_vel, c: IpcConfig) -> float:
    """IPC's own objective built as IPC/include/mpc.cpp builds it: Q̄ = blkdiag(Q, ..., Q, F) over the stacked
    states, R̄_con the jerk band (R at the ends, 2R inside, −2R below the diagonal), H = C'Q̄C + R̄_con, read by
    OSQP through its upper triangle (hence the band's lower blocks never count)."""
    n = len(jerks)
    states = rollout(x0, jerks, c.dt_s)
    q = np.diag([IPC_WEIGHTS["R_p"]] * 3 + [0.0] * 6)
    f = np.diag([IPC_WEIGHTS["R_pN"]] * 3 + [IPC_WEIGHTS["R_vN"]] * 3 + [IPC_WEIGHTS["R_aN"]] * 3)
    total = 0.0
    for k in range(1, n + 1):
        x_ref = np.concatenate([ref_pos[k - 1], ref_vel[k - 1], np.zeros(3)])
        e = states[k] - x_ref
        total += e @ (f if k == n else q) @ e
    band = np.zeros((n, n))
    r = IPC_WEIGHTS["R_u_con"]
    for i in range(n):
        band[i, i] = r if i in (0, n - 1) else 2 * r
        if i:
            band[i, i - 1] = -2 * r
    upper = np.triu(band)
    seen = upper + upper.T - np.diag(np.diag(upper))         # what OSQP takes the Hessian to be
    j = np.asarray(jerks)
    return float(total + sum(j[:, a] @ seen @ j[:, a] for a in range(3)))


def test_ipcs_own_objective_is_the_one_ipcs_code_solves(arena_plan):
    config = IpcConfig.ipc_own()
    assert (config.design, config.osqp_max_iter) == ("ipc", 4000)
    scale = PlannerConfig().q_par / IPC_WEIGHTS["R_p"]
    assert_objective_is(arena_plan[1], config, 4, lambda x0, j, rp, rv, _prev: scale
                        * ipc_reference_cost(x0, j, rp, rv, config))
    with pytest.raises(InputError, match="design"):
        IpcConfig(design="paper")


def test_optimum_matches_scipy_on_a_small_instance(arena_plan):
    _, plan = arena_plan
    config = IpcConfig(horizon_stages=4, osqp_eps_abs=1e-6, osqp_max_iter=20000)
    mpc = mpc_module.IpcMpc(config, LIMITS, plan.corridors)
    x0, ref_pos, ref_vel, prev, assignment = instance(plan, config, np.random.default_rng(3))
    ref_vel = np.tile([0.9, 0.0, 0.0], (4, 1))                     # demands more than the limits allow soon
    solution = mpc.solve(x0, ref_pos, ref_vel, prev, assignment)
    assert solution.ok, solution.status
    p_upper, q, a_matrix, upper = mpc.problem(x0, ref_pos, ref_vel, prev, assignment)
    p_full = (p_upper + p_upper.T).toarray() - np.diag(p_upper.diagonal())
    rows = np.isfinite(upper)
    a_dense, u = a_matrix.toarray()[rows], upper[rows]
    result = minimize(lambda z: 0.5 * z @ p_full @ z + q @ z, np.zeros(12), jac=lambda z: p_full @ z + q,
                      constraints=[{"type": "ineq", "fun": lambda z: u - a_dense @ z, "jac": lambda z: -a_dense}],
                      method="SLSQP", options={"maxiter": 500, "ftol": 1e-12})
    assert result.success
    osqp_value = 0.5 * solution.jerks.ravel() @ p_full @ solution.jerks.ravel() + q @ solution.jerks.ravel()
    assert osqp_value == pytest.approx(result.fun, rel=1e-4, abs=1e-6)
    np.testing.assert_allclose(solution.jerks.ravel(), result.x, atol=2e-2)


def test_closed_loop_stays_in_its_corridors_and_limits(arena_plan):
    """2.5 s of the arena flight at 100 Hz: every accepted solution, checked on its own exact rollout."""
    scene, plan = arena_plan
    config = IpcConfig()
    controller = IpcController(plan, config, LIMITS)
    x, applied = np.concatenate([scene.starts[0], np.zeros(6)]), np.zeros(3)
    used_corridors, accepted, last_good = set(), 0, None
    for tick in range(250):
        solution, assignment = controller.solve(x, applied)
        if not solution.ok:                                  # fly on along the last good solution
            applied = last_good[0][(tick - last_good[1]) // config.ticks_per_stage]
            x = step(x, applied, config.period_s)
            continue
        accepted += 1
        last_good = (solution.jerks, tick)
        pos, vel, acc = stage_control_points(solution.states[:-1], solution.jerks, config.dt_s)
        for k in range(config.horizon_stages):
            corridor = plan.corridors[assignment[k]]
            points = pos[k, 3:] if k == 0 else pos[k]          # stage 0's first three are fixed by x0
            assert corridor.contains(points, tol=1e-9).all(), k
        used_corridors.update(assignment.tolist())
        assert np.linalg.norm(vel[:, 1:], axis=-1).max() <= LIMITS.v_max_mps + 1e-9
        assert np.linalg.norm(acc[:, 1], axis=-1).max() <= LIMITS.a_max_mps2 + 1e-9
        assert np.linalg.norm(solution.jerks, axis=-1).max() <= LIMITS.j_max_mps3 + 1e-9
        assert np.all(np.diff(assignment) >= 0) and np.all(np.diff(assignment) <= 1)
        applied = solution.jerks[0]
        x = step(x, applied, config.period_s)
    assert accepted >= 225                                   # ≥ 90 % of the solves succeed
    assert len(used_corridors) >= 3                          # it really passed corridor transitions
    assert controller.s_done > 1.5                           # and made progress along the path


def test_bad_inputs_are_named(arena_plan):
    _, plan = arena_plan
    mpc = mpc_module.IpcMpc(IpcConfig(), LIMITS, plan.corridors)
    x0 = np.concatenate([plan.path[0], np.zeros(6)])
    good = dict(x0=x0, ref_pos=np.zeros((15, 3)), ref_vel=np.zeros((15, 3)), previous_jerk=np.zeros(3),
                assignment=np.zeros(15, dtype=np.int64))
    for name, bad in (("x0", np.full(9, np.nan)), ("ref_pos", np.zeros((14, 3))),
                      ("assignment", np.full(15, len(plan.corridors)))):
        with pytest.raises(InputError, match=name):
            mpc.solve(**{**good, name: bad})
    with pytest.raises(InputError, match="corridors"):
        mpc_module.IpcMpc(IpcConfig(), LIMITS, [])
    with pytest.raises(InputError, match="rate_hz"):
        IpcConfig(rate_hz=25.0)
    with pytest.raises(InputError, match="q_p"):
        IpcConfig(q_p=-1.0)
