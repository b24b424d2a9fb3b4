"""The log-space harmonic solvers (services/field/harmonic.py): analytic cases, the fast solver against the paper's
reference and against a sparse direct solve, H far below float64's range, the backoff, and input validation."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hfmpc.common.errors import InputError
from hfmpc.services.field import _harmonic_fast
from hfmpc.services.field.harmonic import HarmonicSolution, solve_harmonic, solve_log_laplace

SOLVERS = ("reference", "fast")
STEPS = ((-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1))


# ---------------------------------------------------------------------------------------------------------------
# Slow, obviously correct references and test geometry

def direct_log_solution(u0: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """log H from a sparse LU solve of 6 H_i − Σ_free nb H_j = Σ_fixed nb H_j (outside the array: H = 0)."""
    free = ~fixed
    index = -np.ones(fixed.shape, dtype=np.int64)
    cells = np.argwhere(free)
    index[free] = np.arange(len(cells))
    h_fixed = np.where(fixed, np.exp(u0), 0.0)
    rows, cols, vals = [], [], []
    rhs = np.zeros(len(cells))
    for n, (i, j, k) in enumerate(cells):
        rows.append(n), cols.append(n), vals.append(6.0)
        for dx, dy, dz in STEPS:
            a, b, c = i + dx, j + dy, k + dz
            if not (0 <= a < fixed.shape[0] and 0 <= b < fixed.shape[1] and 0 <= c < fixed.shape[2]):
                continue
            if free[a, b, c]:
                rows.append(n), cols.append(int(index[a, b, c])), vals.append(-1.0)
            else:
                rhs[n] += h_fixed[a, b, c]
    h = spla.spsolve(sp.csc_matrix((vals, (rows, cols)), shape=(len(cells),) * 2), rhs)
    u = np.where(fixed, u0, -np.inf)
    with np.errstate(divide="ignore"):
        u[free] = np.log(np.maximum(h, 0.0))
    return u


def room(shape=(36, 22, 14), seed=0) -> tuple[np.ndarray, np.ndarray]:
    """A scene-like mask: walls of the box unsafe, a partition wall with a high window, a pillar, a low beam,
    random small boxes, a goal ball near the far end."""
    nx, ny, nz = shape
    omega = np.zeros(shape, dtype=np.bool_)
    omega[1:-1, 1:-1, 1:-1] = True
    wall = nx // 3
    omega[wall:wall + 2, :, :] = False
    omega[wall:wall + 2, ny // 3:ny // 3 + 4, nz - 6:nz - 2] = True          # window near the ceiling
    omega[2 * nx // 3:2 * nx // 3 + 3, ny // 2 - 2:ny // 2 + 2, :] = False     # pillar
    omega[nx // 2:nx // 2 + 2, :, nz // 2:nz // 2 + 2] = False                # low beam
    rng = np.random.default_rng(seed)
    for _ in range(4):
        c = rng.integers([2, 2, 2], [nx - 4, ny - 4, nz - 4])
        omega[c[0]:c[0] + 2, c[1]:c[1] + 3, c[2]:c[2] + 2] = False
    x, y, z = np.indices(shape)
    goal = omega & ((x - (nx - 5)) ** 2 + (y - ny // 2) ** 2 + (z - nz // 2) ** 2 <= 4)
    return omega, goal


def directions(u: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Unit central-difference gradients of exp(u − u_i) (H rescaled by the local value) at interior voxels of
    `mask`, whose 6 neighbours must be finite."""
    centre = u[1:-1, 1:-1, 1:-1]
    with np.errstate(invalid="ignore"):
        g = np.stack([np.exp(u[2:, 1:-1, 1:-1] - centre) - np.exp(u[:-2, 1:-1, 1:-1] - centre),
                      np.exp(u[1:-1, 2:, 1:-1] - centre) - np.exp(u[1:-1, :-2, 1:-1] - centre),
                      np.exp(u[1:-1, 1:-1, 2:] - centre) - np.exp(u[1:-1, 1:-1, :-2] - centre)], axis=-1)
    g = g[mask[1:-1, 1:-1, 1:-1]]
    return g / np.linalg.norm(g, axis=-1, keepdims=True)


def winding_corridor(turns: int, run: int) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, int]]]:
    """A serpentine 1-voxel corridor (every voxel has exactly 2 corridor neighbours) with its voxels in path order;
    the goal is its first voxel. Along the path H_n = sinh(k (L − n)) / sinh(k L), cosh k = 3, exactly."""
    path = []
    x = 1
    for t in range(turns):
        ys = range(1, run + 1) if t % 2 == 0 else range(run, 0, -1)
        path += [(x, y, 1) for y in ys]
        if t < turns - 1:
            path += [(x + 1, ys[-1], 1)]
            x += 2
    shape = (x + 2, run + 2, 3)
    omega = np.zeros(shape, dtype=np.bool_)
    for p in path:
        omega[p] = True
    goal = np.zeros(shape, dtype=np.bool_)
    goal[path[0]] = True
    return omega, goal, path


def corridor_exact_u(length: int) -> np.ndarray:
    """log of sinh(k (L − n)) / sinh(k L) for n = 0 … L−1, evaluated in log space (L = path length + 1)."""
    k = math.acosh(3.0)
    n = np.arange(length - 1)
    log_sinh = lambda x: x - math.log(2.0) + np.log1p(-np.exp(-2.0 * x))
    return log_sinh(k * (length - 1 - n)) - log_sinh(k * (length - 1))


# ---------------------------------------------------------------------------------------------------------------
# Analytic cases

@pytest.mark.parametrize("solver", SOLVERS)
def test_linear_function_is_reproduced_to_solver_tolerance(solver):
    # H = a + b x + c y + d z is discrete harmonic for the 7-point stencil: fix it on the box's outer shell.
    shape = (10, 11, 12)
    x, y, z = np.indices(shape, dtype=np.float64)
    h = 1.0 + 0.3 * x + 0.1 * y + 0.05 * z
    fixed = np.ones(shape, dtype=np.bool_)
    fixed[1:-1, 1:-1, 1:-1] = False
    sol = solve_log_laplace(np.log(h), fixed, tol=1e-11, solver=solver)
    assert sol.converged and sol.residual <= 1e-11
    assert np.abs(sol.u - np.log(h)).max() < 1e-8
    assert np.array_equal(sol.u[fixed], np.log(h)[fixed])


def _sphere_grid(h: float, half: float):
    n = 2 * int(round(half / h))
    c = (np.arange(n) + 0.5) * h - half
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    return x, y, z, np.sqrt(x * x + y * y + z * z)


def test_spherical_annulus_converges_to_the_analytic_solution():
    r0, r1 = 0.35, 1.0
    errors = []
    for h in (0.1, 0.05, 0.025):
        _, _, _, r = _sphere_grid(h, 1.1)
        fixed = (r <= r0) | (r >= r1)
        sol = solve_harmonic(~(r >= r1), r <= r0, tol=1e-10)
        exact = (1.0 / r - 1.0 / r1) / (1.0 / r0 - 1.0 / r1)
        errors.append(np.sqrt(np.mean((np.exp(sol.u[~fixed]) - exact[~fixed]) ** 2)))
    assert errors[0] > errors[1] > errors[2]
    assert math.log2(errors[0] / errors[2]) / 2 > 0.8            # staircase boundaries: first order, roughly


def test_point_source_with_exact_boundary_data_converges_at_second_order():
    r0 = 0.35
    errors = []
    for h in (0.1, 0.05):
        x, y, z, r = _sphere_grid(h, 1.0)
        exact = r0 / r
        fixed = (r <= r0) | (np.maximum(np.maximum(abs(x), abs(y)), abs(z)) > 1.0 - h)
        sol = solve_log_laplace(np.log(exact), fixed, tol=1e-11)
        errors.append(np.abs(np.exp(sol.u[~fixed]) - exact[~fixed]).max())
    assert math.log2(errors[0] / errors[1]) > 1.7


@pytest.mark.parametrize("solver", SOLVERS)
def test_winding_corridor_far_below_float64_underflow(solver):
    omega, goal, path = winding_corridor(turns=11, run=48)
    sol = solve_harmonic(omega, goal, tol=1e-10, solver=solver)
    exact = corridor_exact_u(len(path) + 1)
    got = np.array([sol.u[p] for p in path])
    assert np.isfinite(sol.u[omega]).all()
    assert got.min() < math.log(1e-308) - 200                  # H < 1e-395: 0 in float64
    assert np.abs(got - exact).max() < 1e-6
    assert np.isneginf(sol.u[~omega]).all()
    assert sol.converged and not np.isnan(sol.u).any()


def wide_serpentine(turns: int, run: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """A serpentine corridor of square cross-section width × width, goal across its first end."""
    pitch = width + 2
    omega = np.zeros((turns * pitch + 2, run + 2 * width + 4, width + 2), dtype=np.bool_)
    x = 1
    for t in range(turns):
        omega[x:x + width, 1 + width:1 + width + run, 1:1 + width] = True
        if t < turns - 1:
            y = 1 + width + run if t % 2 == 0 else 1
            omega[x:x + pitch + width, y:y + width, 1:1 + width] = True
        x += pitch
    goal = np.zeros_like(omega)
    goal[1:1 + width, 1 + width, 1:1 + width] = True
    return omega, goal


def test_wide_corridor_below_underflow_where_the_initial_guess_is_off_by_hundreds_of_log_units():
    # The max-plus fill decays by log 6 per voxel, the solution by ~1.03 in a 3×3 corridor: the fast solver's
    # sweeps must raise H by ~e^500 along the way (folded into the scale as they go) and still agree.
    omega, goal = wide_serpentine(turns=11, run=60, width=3)
    fast = solve_harmonic(omega, goal, tol=1e-10)
    ref = solve_harmonic(omega, goal, tol=1e-10, solver="reference")
    assert np.isfinite(fast.u[omega]).all() and fast.u[omega].min() < math.log(1e-308)
    assert fast.converged and ref.converged
    assert np.abs(fast.u[omega] - ref.u[omega]).max() < 1e-7


# ---------------------------------------------------------------------------------------------------------------
# Fast solver vs the paper's reference and a direct solve

@pytest.mark.parametrize("seed", [0, 1])
def test_fast_reaches_the_reference_fixed_point_on_scene_like_masks(seed):
    omega, goal = room(seed=seed)
    fast = solve_harmonic(omega, goal, tol=1e-10)
    ref = solve_harmonic(omega, goal, tol=1e-10, solver="reference")
    direct = direct_log_solution(np.where(goal, 0.0, -np.inf), ~(omega & ~goal))
    assert fast.solver == "fast" and ref.solver == "reference"
    assert fast.converged and ref.converged
    assert fast.sweeps < ref.sweeps / 5
    free = omega & ~goal
    assert np.abs(fast.u[free] - ref.u[free]).max() < 1e-7
    assert np.abs(fast.u[free] - direct[free]).max() < 1e-7
    interior = free.copy()                                # free voxels whose 6 neighbours are all in Ω
    for axis in range(3):
        for shift in (1, -1):
            interior &= np.roll(omega, shift, axis=axis)
    interior[[0, -1], :, :] = interior[:, [0, -1], :] = interior[:, :, [0, -1]] = False
    cosine = np.sum(directions(fast.u, interior) * directions(ref.u, interior), axis=-1)
    assert np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))).max() < 1e-4


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 31), shape=st.tuples(st.integers(3, 12), st.integers(3, 12), st.integers(3, 9)),
       p_fixed=st.floats(0.05, 0.5))
def test_fast_matches_a_sparse_direct_solve_on_random_problems(seed, shape, p_fixed):
    rng = np.random.default_rng(seed)
    fixed = rng.random(shape) < p_fixed
    u0 = np.where(rng.random(shape) < 0.5, -np.inf, rng.normal(0.0, 2.0, shape))
    anchor = rng.integers(fixed.size)
    fixed.flat[anchor], u0.flat[anchor] = True, rng.normal()      # some Dirichlet data with H > 0 …
    fixed.flat[(anchor + 1) % fixed.size] = False                 # … and something to solve for
    sol = solve_log_laplace(u0, fixed, tol=1e-11)
    want = direct_log_solution(u0, fixed)
    np.testing.assert_array_equal(np.isneginf(sol.u), np.isneginf(want))
    finite = np.isfinite(want)
    assert np.abs(sol.u[finite] - want[finite]).max() < 1e-8
    assert sol.residual <= 1e-11


@pytest.mark.parametrize("solver", SOLVERS)
def test_free_voxels_cut_off_from_dirichlet_data_are_exactly_zero(solver):
    omega, goal = room(shape=(20, 14, 10))
    pocket = np.zeros_like(omega)
    pocket[2:5, 2:5, 2:5] = True
    omega[1:6, 1:6, 1:6] = False
    omega |= pocket                                       # a sealed pocket: free, but no path to the goal
    sol = solve_harmonic(omega, goal, tol=1e-10, solver=solver)
    assert np.isneginf(sol.u[pocket]).all()
    rest = omega & ~pocket
    assert np.isfinite(sol.u[rest]).all() and sol.converged


# ---------------------------------------------------------------------------------------------------------------
# Robustness: backoff, stopping rules, reporting

@pytest.mark.parametrize("divergence_factor", [1e4, 10.0])      # 10: also take the checkpoint-restore path
def test_backoff_recovers_from_an_over_correcting_alpha(divergence_factor):
    omega, goal = room(shape=(40, 24, 14))
    wild = dataclasses.replace(_harmonic_fast.DEFAULT_FAST, alpha=10.0, correction_min=1e-6, correction_max=1e6,
                               divergence_factor=divergence_factor)
    val = np.pad(np.where(goal, 0.0, -np.inf), 1, constant_values=-np.inf)
    free = np.pad(omega & ~goal, 1, constant_values=False)
    u, sweeps, max_du, history, residual = _harmonic_fast.solve_fast(val, free, 1e-9, None, None, wild)
    assert max(history) > 10 * history[0]                 # alpha = 10 does diverge at first …
    assert residual <= 1e-9 and np.isfinite(u[free]).all()  # … and the backoff still reaches the fixed point
    good = solve_harmonic(omega, goal, tol=1e-9)
    assert np.abs(u[1:-1, 1:-1, 1:-1][omega] - good.u[omega]).max() < 1e-6


@pytest.mark.parametrize("solver", SOLVERS)
def test_max_sweeps_stops_early_and_progress_reports(solver):
    omega, goal = room(shape=(30, 20, 12))
    calls = []
    sol = solve_harmonic(omega, goal, tol=1e-12, solver=solver, max_sweeps=20,
                         progress=lambda sweep, res: calls.append((sweep, res)))
    assert 20 <= sol.sweeps < 20 + _harmonic_fast.DEFAULT_FAST.pre_sweeps + _harmonic_fast.DEFAULT_FAST.post_sweeps
    assert not sol.converged and sol.residual > 1e-12
    assert calls and [c[0] for c in calls] == sorted(c[0] for c in calls)
    assert all(isinstance(r, float) and r >= 0 for _, r in calls)
    assert len(sol.history) == len(calls) and sol.history[-1] == pytest.approx(calls[-1][1])


def test_solution_record():
    omega, goal = room(shape=(24, 16, 10))
    sol = solve_harmonic(omega, goal)
    assert isinstance(sol, HarmonicSolution)
    assert sol.u.shape == omega.shape and sol.u.dtype == np.float64
    assert sol.tol == 1e-8 and sol.converged and 0 < sol.residual <= 1e-8
    assert 0 < sol.max_du < 2e-8 and sol.seconds > 0 and sol.sweeps > 0
    assert sol.history.dtype == np.float64 and 0 < sol.history.size < 100
    assert (sol.u[goal] == 0).all() and (sol.u[omega & ~goal] < 0).all()


def test_reference_reports_the_max_du_of_its_last_sweep():
    omega, goal = room(shape=(16, 12, 8))
    sol = solve_harmonic(omega, goal, tol=1e-9, solver="reference")
    assert 0 < sol.max_du <= 1e-9 * 5 and sol.residual <= 1e-9


# ---------------------------------------------------------------------------------------------------------------
# Input validation

def _ok():
    u0 = np.full((4, 4, 4), -np.inf)
    u0[0] = 0.0
    fixed = np.zeros((4, 4, 4), dtype=np.bool_)
    fixed[0] = True
    return u0, fixed


@pytest.mark.parametrize("change, field", [
    (lambda u0, f: (u0.astype(np.float32), f), "u0"),
    (lambda u0, f: (u0.tolist(), f), "u0"),
    (lambda u0, f: (u0[0], f[0]), "u0"),
    (lambda u0, f: (u0, f.astype(np.int8)), "fixed"),
    (lambda u0, f: (u0, f[:, :, :3]), "fixed"),
    (lambda u0, f: (np.where(f, u0, np.nan), f), "u0[1, 0, 0]"),
    (lambda u0, f: (np.where(f, np.inf, u0), f), "u0[0, 0, 0]"),
    (lambda u0, f: (u0, np.ones_like(f)), "fixed"),
    (lambda u0, f: (np.full_like(u0, -np.inf), f), "u0"),
])
def test_invalid_arrays_raise_input_error_naming_the_field(change, field):
    u0, fixed = change(*_ok())
    with pytest.raises(InputError) as err:
        solve_log_laplace(u0, fixed)
    assert err.value.field == field


@pytest.mark.parametrize("kwargs, field", [
    ({"tol": 0.0}, "tol"), ({"tol": -1e-3}, "tol"), ({"tol": float("nan")}, "tol"), ({"tol": 1.0}, "tol"),
    ({"tol": True}, "tol"), ({"tol": "1e-8"}, "tol"),
    ({"solver": "multigrid"}, "solver"), ({"solver": None}, "solver"),
    ({"max_sweeps": 0}, "max_sweeps"), ({"max_sweeps": 2.5}, "max_sweeps"), ({"max_sweeps": True}, "max_sweeps"),
    ({"progress": "stderr"}, "progress"),
])
def test_invalid_options_raise_input_error(kwargs, field):
    u0, fixed = _ok()
    with pytest.raises(InputError) as err:
        solve_log_laplace(u0, fixed, **kwargs)
    assert err.value.field == field


def test_solve_harmonic_validates_its_masks():
    omega, goal = room(shape=(12, 10, 8))
    with pytest.raises(InputError) as err:
        solve_harmonic(omega, np.zeros_like(goal))
    assert err.value.field == "goal"
    outside = goal.copy()
    outside[0, 0, 0] = True
    with pytest.raises(InputError) as err:
        solve_harmonic(omega, outside)
    assert err.value.field == "goal" and err.value.value == (0, 0, 0)
    with pytest.raises(InputError) as err:
        solve_harmonic(omega.astype(np.uint8), goal)
    assert err.value.field == "omega"
    with pytest.raises(InputError) as err:
        solve_harmonic(omega, goal[:-1])
    assert err.value.field == "goal"
    with pytest.raises(InputError) as err:
        solve_harmonic(goal.copy(), goal)                 # Ω is the goal alone: nothing to solve
    assert err.value.field == "fixed"
