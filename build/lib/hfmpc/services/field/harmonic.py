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
from typing import Callable

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.services.field import _harmonic_kernels as kernels

SOLVERS = ("fast", "reference")

Progress = Callable[[int, float], None]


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


@dataclass(frozen=True)
class FastConfig:
    """Tuning of the fast solver; the defaults were measured on structured3d and maze (bench/field_build.py)."""
    pre_sweeps: int = 4                 # smoothing sweeps before the coarse correction …
    post_sweeps: int = 4                # … and after it (4 + 4 visit all 8 fine-level octant orderings per cycle)
    coarsest_sweeps: int = 40           # Gauss-Seidel sweeps standing in for a direct solve at the coarsest level
    cycle_index: int = 2                # coarse-level cycles per visit: 1 = V-cycle, 2 = W-cycle
    alpha: float = 2.0                  # initial coarse-correction scaling (plain aggregation under-corrects by ~2)
    alpha_min: float = 1.0              # the unscaled Galerkin correction, an energy-norm projection
    correction_min: float = 1e-3        # a fine voxel's H changes by at most these factors per coarse correction
    correction_max: float = 1e3
    recenter_drift: float = 0.05        # rebuild the linear system when max |log w| exceeds this
    stall_cycles: int = 25              # cycles without a 5 % better max or sum of |r| before alpha backs off …
    growth_limit: int = 3               # … or this many cycles whose residual exceeds the previous one
    divergence_factor: float = 1e4      # a residual this many times the best one restores the checkpoint
    min_coarse_cells: int = 8           # aggregation stops below this many live coarse cells
    nested_tol: float = 1e-2            # tolerance of the geometric coarse problems of the initial guess
    nested_min_cells: int = 512         # a geometric coarse problem needs at least this many free cells …
    nested_min_fraction: float = 0.25   # … and this fraction of the finer problem's free volume


DEFAULT_FAST = FastConfig()
_REFERENCE_CHECK_EVERY = 100            # exact residual of the reference solver every this many sweeps
_REFERENCE_RECHECK = 5                  # … and this often once max |Δu| <= tol
_REFERENCE_STAGNATION_CHECKS = 20       # checks without a 1 % better residual end a reference solve
_POLISH_ATTEMPTS = 3                    # fast: extra cycles when rounding in u = s + log w fails the final check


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
        u, sweeps, max_du, history, residual = _solve_fast(val, free, tol, max_sweeps, progress, DEFAULT_FAST)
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


# ---------------------------------------------------------------------------------------------------------------
# Fast solver

class _CoarseLevel:
    """One aggregation level: its live cells, Galerkin operator, weights into the next level, e and f buffers."""

    def __init__(self, shape: tuple[int, int, int]):
        self.live = np.zeros(shape, dtype=np.bool_)
        self.log_s = np.full(shape, -np.inf)
        self.c = np.zeros(shape + (6,))
        self.dg = np.ones(shape)
        self.beta = np.zeros(shape)
        self.e = np.zeros(shape)
        self.f = np.zeros(shape)


def _coarse_shape(shape: tuple[int, ...]) -> tuple[int, int, int]:
    """Padded shape of the 2×2×2-coarsened grid of a padded shape."""
    return tuple((n - 2 + 1) // 2 + 2 for n in shape)  # type: ignore[return-value]


class _LinearSystem:
    """The fine-level linear system for w at fixed scale s, with its aggregation hierarchy."""

    def __init__(self, s: np.ndarray, live: np.ndarray, cfg: FastConfig):
        x, y, z = s.shape
        self.cfg = cfg
        self.live = live
        self.coef = np.zeros((x, y, z, 6))
        self.beta = np.zeros((x, y, z), dtype=np.float32)
        self.levels: list[_CoarseLevel] = []
        self.rebuild(s)

    def rebuild(self, s: np.ndarray) -> None:
        kernels._fine_coefficients(s, self.live, self.coef)
        self.levels = []
        shape = _coarse_shape(s.shape)
        if max(shape) <= 3:
            return
        first = _CoarseLevel(shape)
        kernels._aggregate_fine(s, self.live, self.coef, self.beta, first.live, first.log_s, first.c, first.dg)
        if int(first.live.sum()) < self.cfg.min_coarse_cells:
            return
        self.levels.append(first)
        while True:
            fine = self.levels[-1]
            shape = _coarse_shape(fine.live.shape)
            if max(shape) <= 3:
                break
            coarse = _CoarseLevel(shape)
            kernels._aggregate(fine.live, fine.log_s, fine.c, fine.dg, fine.beta, coarse.live, coarse.log_s,
                               coarse.c, coarse.dg)
            if int(coarse.live.sum()) < self.cfg.min_coarse_cells:
                break
            self.levels.append(coarse)

    def coarse_rhs(self) -> np.ndarray:
        """The level-1 right-hand side buffer, zeroed (a dummy when there is no coarse level)."""
        if not self.levels:
            return np.zeros((1, 1, 1))
        self.levels[0].f[:] = 0.0
        return self.levels[0].f

    def solve_coarse(self, alpha: float) -> np.ndarray | None:
        """Multigrid cycle over the aggregation levels for the relative correction; returns level-1 e (None: no
        levels)."""
        if not self.levels:
            return None
        self.levels[0].e[:] = 0.0
        self._cycle(0, alpha)
        return self.levels[0].e

    def _cycle(self, index: int, alpha: float) -> None:
        """Improve levels[index].e for its f: smooth, then `cycle_index` coarse cycles (1: V, 2: W), smooth."""
        level = self.levels[index]
        cfg = self.cfg
        if index == len(self.levels) - 1:
            kernels._coarse_smooth(level.e, level.f, level.c, level.dg, level.live, cfg.coarsest_sweeps, 0)
            return
        kernels._coarse_smooth(level.e, level.f, level.c, level.dg, level.live, cfg.pre_sweeps, 0)
        coarse = self.levels[index + 1]
        coarse.f[:] = 0.0
        kernels._coarse_residual(level.e, level.f, level.c, level.dg, level.live, level.beta, coarse.f)
        coarse.e[:] = 0.0
        for _ in range(cfg.cycle_index):
            self._cycle(index + 1, alpha)
        kernels._coarse_prolong(coarse.e, level.e, level.live, alpha)
        kernels._coarse_smooth(level.e, level.f, level.c, level.dg, level.live, cfg.post_sweeps, 1)


@dataclass
class _RelaxResult:
    s: np.ndarray               # padded solution u
    sweeps: int
    max_du: float
    history: list[float]
    residual: float             # exact log-space residual of s when computed, else the w-space one


def _backoff(alpha: float, cfg: FastConfig) -> float:
    """Halve the over-correction alpha − alpha_min, snapping to alpha_min once it is small."""
    excess = 0.5 * (alpha - cfg.alpha_min)
    return cfg.alpha_min + (excess if excess >= 0.05 else 0.0)


def _relax(val: np.ndarray, free: np.ndarray, s: np.ndarray, tol: float, max_sweeps: int | None,
           progress: Progress | None, cfg: FastConfig, exact_check: bool) -> _RelaxResult:
    """Multigrid solve of one (padded) problem from the guess s (free voxels; −inf allowed) to residual <= tol.
    With `exact_check` the stop also needs the log-space residual of s itself (rounding of s + log w)."""
    s = np.where(free, s, val)
    kernels._closure(s, free)
    live = free & (s > -np.inf)
    s[free & ~live] = -np.inf
    w = np.isfinite(s).astype(np.float64)
    if not live.any():
        return _RelaxResult(s, 0, 0.0, [], 0.0)
    system = _LinearSystem(s, live, cfg)
    checkpoint, checkpoint_residual = s.copy(), math.inf
    alpha = cfg.alpha
    best = best_sum = math.inf      # progress is a 5 % better max or sum of |r|: the sum falls while a front
    cycles_since_best, growths = 0, 0   # of corrections travels down a long corridor and the max stays put
    history: list[float] = []
    sweeps = polish = 0
    rebuild = False
    while True:
        if rebuild:
            kernels._recenter(s, w, live)
            if residual < checkpoint_residual:
                checkpoint[:] = s
                checkpoint_residual = residual
            system.rebuild(s)
            rebuild = False
        folded = kernels._fine_smooth(s, w, system.coef, live, cfg.pre_sweeps, sweeps % 8)
        sweeps += cfg.pre_sweeps
        residual, r_sum, w_min, w_max = kernels._fine_residual(w, system.coef, system.beta, live, system.coarse_rhs())
        history.append(residual)
        if progress is not None:
            progress(sweeps, residual)
        if not (math.isfinite(residual) and w_min > 0.0) or (
                residual > cfg.divergence_factor * best and residual > 1.0):
            s[:] = checkpoint                           # back to the best state recentred so far
            np.copyto(w, 1.0, where=live)
            if alpha <= cfg.alpha_min:
                break                                   # diverging without over-correction: give up there
            alpha = _backoff(alpha, cfg)
            best, best_sum, cycles_since_best, growths = checkpoint_residual, math.inf, 0, 0
            system.rebuild(s)
            continue
        if residual <= tol:
            kernels._recenter(s, w, live)
            if not exact_check:
                break
            residual = float(kernels._log_residual(s, free))
            if residual <= tol or polish >= _POLISH_ATTEMPTS:
                return _RelaxResult(s, sweeps, _max_du(residual), history, residual)
            polish += 1
            system.rebuild(s)
            continue
        growths += len(history) > 1 and residual > history[-2]
        if residual < 0.95 * best or r_sum < 0.95 * best_sum:
            best, best_sum, cycles_since_best = min(best, residual), min(best_sum, r_sum), 0
        else:
            cycles_since_best += 1
        if cycles_since_best >= cfg.stall_cycles or growths >= cfg.growth_limit:
            if alpha <= cfg.alpha_min and cycles_since_best >= cfg.stall_cycles:
                break                                   # no over-correction left to remove: give up
            alpha, cycles_since_best, growths = _backoff(alpha, cfg), 0, 0
        if max_sweeps is not None and sweeps >= max_sweeps:
            break
        e1 = system.solve_coarse(alpha)
        if e1 is not None:
            kernels._fine_prolong(e1, w, live, alpha, cfg.correction_min, cfg.correction_max)
        folded += kernels._fine_smooth(s, w, system.coef, live, cfg.post_sweeps, sweeps % 8)
        sweeps += cfg.post_sweeps
        rebuild = folded > 0 or (w_max > 0.0 and max(-math.log(w_min), math.log(w_max)) > cfg.recenter_drift)
    kernels._recenter(s, w, live)
    if exact_check:
        residual = float(kernels._log_residual(s, free))
    return _RelaxResult(s, sweeps, _max_du(residual), history, residual)


def _max_du(residual: float) -> float:
    """Bound on |Δu| = |log(1 + r)| of one more Gauss-Seidel update when every |r| <= residual."""
    return -math.log1p(-residual) if residual < 1.0 else math.inf


def _solve_fast(val: np.ndarray, free: np.ndarray, tol: float, max_sweeps: int | None, progress: Progress | None,
                cfg: FastConfig) -> tuple[np.ndarray, int, float, list[float], float]:
    """Nested iteration over geometric coarsenings, then the fine multigrid solve."""
    problems = [(val, free)]
    while True:
        fine_val, fine_free = problems[-1]
        shape = _coarse_shape(fine_val.shape)
        if min(shape) < 4 + 2:
            break
        coarse_val = np.full(shape, -np.inf)
        coarse_free = np.zeros(shape, dtype=np.bool_)
        kernels._coarsen_problem(fine_val, fine_free, coarse_val, coarse_free)
        n_free = int(coarse_free.sum())
        if n_free < cfg.nested_min_cells or 8 * n_free < cfg.nested_min_fraction * int(fine_free.sum()):
            break
        problems.append((coarse_val, coarse_free))
    s = None
    for level in range(len(problems) - 1, -1, -1):
        level_val, level_free = problems[level]
        guess = np.full(level_val.shape, -np.inf)
        if s is not None:
            kernels._prolong_log(s, guess, level_free)
        if level == 0:
            result = _relax(level_val, level_free, guess, tol, max_sweeps, progress, cfg, True)
        else:
            result = _relax(level_val, level_free, guess, max(tol, cfg.nested_tol), None, None, cfg, False)
        s = result.s
    return s, result.sweeps, result.max_du, result.history, result.residual
