"""Log-space harmonic field solvers (docs/methods.md): the paper's reference Gauss-Seidel and a fast multigrid solver.

Problem: on a 3-D grid, `fixed` voxels keep u = log H from `u0` (−inf allowed: H = 0; values at free voxels are
ignored); every other voxel solves the 7-point Laplace equation H_i = mean of its 6 neighbours, neighbours outside
the array counting as H = 0. Both solvers stop on the relative residual max |H_i − mean(H_nb)| / H_i over free
voxels, evaluated in log space, so it means the same where H is 1e-300 or below float64's range. Free voxels with
no path to finite Dirichlet data have H = 0 exactly: they get u = −inf and are left out of the residual.

`reference`: the paper's naive lexicographic log-space Gauss-Seidel, u_i ← logsumexp(u_nb) − log 6 in place.

`fast` (default) reaches the same fixed point without a transcendental in its inner loop:
1. Scale: u = s + log w with a per-voxel log scale s (the current estimate) and an O(1) factor w. For fixed s the
   equations are linear in w with coefficients c_ij = exp(s_j − s_i) / 6, i.e. the H-space system in relative
   units: no overflow or underflow wherever H lives, and a w-space residual is the relative residual.
2. Solve that linear system by multigrid cycles (W by default): Gauss-Seidel smoothing, lexicographic in an
   ordering that cycles through the 8 octant directions (a sweep carries a correction down a whole corridor segment
   running its way), and a coarse correction whose operator is the Galerkin product P^T A P over 2×2×2 aggregates,
   with the current solution shape as each aggregate's basis function (red-black smoothing on those levels). A is
   symmetric in H space, so the unscaled coarse correction is an energy-norm projection whatever the geometry (no
   coarse grid leaks through a wall or opens a closed window), and in relative units the coarse equations put the
   goal's Dirichlet condition exactly where it is. Over-relaxation happens only there: the correction is scaled by
   alpha (plain aggregation under-corrects by about 2), and alpha backs off when the residual grows repeatedly or
   stalls; a divergence also restores the last checkpoint.
3. Recenter (s ← s + log w, w ← 1, rebuild coefficients and coarse operators) whenever w drifts from 1, so the
   linearisation stays accurate while s travels hundreds of log units (Newton-like early on); a single cell whose w
   leaves [1e-60, 1e60] during a sweep is updated in log space on the spot.
4. Initial guess by nested iteration: the problem coarsened geometrically (a block is free only when all 8 children
   are), solved loosely, interpolated (in H space near walls, in u where it is smooth), then a max-plus closure
   s_i ≥ max_nb s_j − log 6 fills what the coarse grid lost (narrow corridors and windows) with a lower bound.
Plain SOR is deliberately absent: in relative units a long corridor is an advection problem (bias b = the
difference of the up- and downstream neighbour weights), and over-relaxed Gauss-Seidel amplifies downstream waves
there unless omega < 2 / (1 + b) — the divergence for omega ≳ 1.8 that docs/methods.md reports.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.services.field import _harmonic_kernels as kernels
from hfmpc.services.field._harmonic_fast import DEFAULT_FAST, Progress, solve_fast

SOLVERS = ("fast", "reference")


@dataclass(frozen=True, eq=False)
class HarmonicSolution:
    u: np.ndarray               # (nx, ny, nz) float64 log H, −inf where H = 0
    solver: str                 # "fast" | "reference"
    tol: float                  # requested relative-residual tolerance
    sweeps: int                 # Gauss-Seidel sweeps over the full grid (fast: finest-grid smoothing sweeps only)
    residual: float             # final max |H_i − mean(H_nb)| / H_i over free voxels with H > 0, from u itself
    max_du: float               # reference: max |Δu| of the last sweep; fast: max |Δu| one more sweep would make
    seconds: float              # wall time of the solve
    history: np.ndarray         # residual per cycle (fast) or per check (reference), float64

    @property
    def converged(self) -> bool:
        return self.residual <= self.tol


_REFERENCE_CHECK_EVERY = 100            # exact residual of the reference solver every this many sweeps
_REFERENCE_RECHECK = 5                  # … and this often once max |Δu| <= tol
_REFERENCE_STAGNATION_CHECKS = 20       # checks without a 1 % better residual end a reference solve


# ---------------------------------------------------------------------------------------------------------------
# Public API

def solve_harmonic(omega: np.ndarray, goal: np.ndarray, *, tol: float = 1e-8, solver: str = "fast",
                   max_sweeps: int | None = None, progress: Progress | None = None) -> HarmonicSolution:
    """H on Ω with H = 1 on goal voxels and H = 0 outside Ω (u = 0 fixed on goal, −inf fixed outside Ω)."""
    omega = _bool_grid("omega", omega)
    goal = _bool_grid("goal", goal)
    if goal.shape != omega.shape:
        raise InputError("goal", goal.shape, f"shape must equal omega's {omega.shape}")
    if not goal.any():
        raise InputError("goal", "no voxel", "the goal region has no voxel")
    outside = goal & ~omega
    if outside.any():
        raise InputError("goal", tuple(int(x) for x in np.argwhere(outside)[0]), "goal voxel outside omega")
    u0 = np.where(goal, 0.0, -np.inf)
    return solve_log_laplace(u0, ~(omega & ~goal), tol=tol, solver=solver, max_sweeps=max_sweeps,
                             progress=progress)


def solve_log_laplace(u0: np.ndarray, fixed: np.ndarray, *, tol: float = 1e-8, solver: str = "fast",
                      max_sweeps: int | None = None, progress: Progress | None = None) -> HarmonicSolution:
    """Dirichlet problem for the 7-point Laplacian in log space; see the module docstring."""
    u0, fixed = _validate(u0, fixed, tol, solver, max_sweeps, progress)
    start = time.perf_counter()
    val = np.pad(np.where(fixed, u0, -np.inf), 1, constant_values=-np.inf)
    free = np.pad(~fixed, 1, constant_values=False)
    if solver == "reference":
        u, sweeps, max_du, history, residual = _solve_reference(val, free, tol, max_sweeps, progress)
    else:
        u, sweeps, max_du, history, residual = solve_fast(val, free, tol, max_sweeps, progress, DEFAULT_FAST)
    inner = u[1:-1, 1:-1, 1:-1].copy()
    return HarmonicSolution(u=inner, solver=solver, tol=float(tol), sweeps=int(sweeps), residual=residual,
                            max_du=float(max_du), seconds=time.perf_counter() - start,
                            history=np.asarray(history, dtype=np.float64))


# ---------------------------------------------------------------------------------------------------------------
# Validation

def _bool_grid(name: str, a: object) -> np.ndarray:
    if not isinstance(a, np.ndarray):
        raise InputError(name, type(a).__name__, "must be a numpy array")
    if a.dtype != np.bool_:
        raise InputError(name, str(a.dtype), "must have dtype bool")
    if a.ndim != 3 or min(a.shape) < 1:
        raise InputError(name, a.shape, "must be a non-empty 3-D grid")
    return a


def _validate(u0: object, fixed: object, tol: object, solver: object, max_sweeps: object,
              progress: object) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(u0, np.ndarray):
        raise InputError("u0", type(u0).__name__, "must be a numpy array")
    if u0.dtype != np.float64:
        raise InputError("u0", str(u0.dtype), "must have dtype float64")
    if u0.ndim != 3 or min(u0.shape) < 1:
        raise InputError("u0", u0.shape, "must be a non-empty 3-D grid")
    fixed = _bool_grid("fixed", fixed)
    if fixed.shape != u0.shape:
        raise InputError("fixed", fixed.shape, f"shape must equal u0's {u0.shape}")
    bad = np.isnan(u0) | (u0 == np.inf)
    if bad.any():
        index = tuple(int(x) for x in np.argwhere(bad)[0])
        raise InputError(f"u0{list(index)}", float(u0[index]), "must be finite or -inf (log H with H >= 0)")
    if fixed.all():
        raise InputError("fixed", "all voxels", "no free voxel to solve for")
    if not np.isfinite(u0[fixed]).any():
        raise InputError("u0", "-inf on every fixed voxel", "no fixed voxel has H > 0, so H = 0 everywhere")
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (math.isfinite(tol) and 0.0 < tol < 1.0):
        raise InputError("tol", tol, "must be a number in (0, 1)")
    if solver not in SOLVERS:
        raise InputError("solver", solver, f"must be one of {list(SOLVERS)}")
    if max_sweeps is not None and (isinstance(max_sweeps, bool) or not isinstance(max_sweeps, (int, np.integer))
                                   or max_sweeps < 1):
        raise InputError("max_sweeps", max_sweeps, "must be None or an integer >= 1")
    if progress is not None and not callable(progress):
        raise InputError("progress", type(progress).__name__, "must be None or a callable(sweep, residual)")
    return u0, fixed


# ---------------------------------------------------------------------------------------------------------------
# Reference solver

def _solve_reference(u: np.ndarray, free: np.ndarray, tol: float, max_sweeps: int | None,
                     progress: Progress | None) -> tuple[np.ndarray, int, float, list[float], float]:
    """Sweeps in place on the padded u (free voxels start at H = 0) until the exact residual <= tol; the run
    always ends on a check, so the returned residual is that of the returned u."""
    history: list[float] = []
    best = math.inf
    checks_since_best = 0
    sweeps = 0
    last_check = 0
    max_du = residual = math.inf
    while max_sweeps is None or sweeps < max_sweeps:
        max_du = kernels._reference_sweep(u, free)
        sweeps += 1
        due = sweeps % _REFERENCE_CHECK_EVERY == 0 or (max_du <= tol and sweeps - last_check >= _REFERENCE_RECHECK)
        if not due and sweeps != max_sweeps:
            continue
        last_check = sweeps
        residual = float(kernels._log_residual(u, free))
        history.append(residual)
        if progress is not None:
            progress(sweeps, residual)
        if residual <= tol:
            break
        if residual < 0.99 * best:
            best, checks_since_best = residual, 0
        else:
            checks_since_best += 1
            if checks_since_best >= _REFERENCE_STAGNATION_CHECKS:
                break
    return u, sweeps, max_du, history, residual
