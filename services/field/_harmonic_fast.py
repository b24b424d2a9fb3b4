"""The fast multigrid solver of the log-space harmonic field (private: `services/field/harmonic.py` validates its input;
its module docstring gives the method). Grids are padded by one ghost layer fixed at H = 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from hfmpc.services.field import _galerkin_kernels as galerkin
from hfmpc.services.field import _guess_kernels as guess_kernels
from hfmpc.services.field import _harmonic_kernels as kernels

Progress = Callable[[int, float], None]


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
_POLISH_ATTEMPTS = 3                    # extra cycles when rounding in u = s + log w fails the final check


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
        galerkin._aggregate_fine(s, self.live, self.coef, self.beta, first.live, first.log_s, first.c, first.dg)
        if int(first.live.sum()) < self.cfg.min_coarse_cells:
            return
        self.levels.append(first)
        while True:
            fine = self.levels[-1]
            shape = _coarse_shape(fine.live.shape)
            if max(shape) <= 3:
                break
            coarse = _CoarseLevel(shape)
            galerkin._aggregate(fine.live, fine.log_s, fine.c, fine.dg, fine.beta, coarse.live, coarse.log_s,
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
            galerkin._coarse_smooth(level.e, level.f, level.c, level.dg, level.live, cfg.coarsest_sweeps, 0)
            return
        galerkin._coarse_smooth(level.e, level.f, level.c, level.dg, level.live, cfg.pre_sweeps, 0)
        coarse = self.levels[index + 1]
        coarse.f[:] = 0.0
        galerkin._coarse_residual(level.e, level.f, level.c, level.dg, level.live, level.beta, coarse.f)
        coarse.e[:] = 0.0
        for _ in range(cfg.cycle_index):
            self._cycle(index + 1, alpha)
        galerkin._coarse_prolong(coarse.e, level.e, level.live, alpha)
        galerkin._coarse_smooth(level.e, level.f, level.c, level.dg, level.live, cfg.post_sweeps, 1)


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
    guess_kernels._closure(s, free)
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


def solve_fast(val: np.ndarray, free: np.ndarray, tol: float, max_sweeps: int | None, progress: Progress | None,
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
        guess_kernels._coarsen_problem(fine_val, fine_free, coarse_val, coarse_free)
        n_free = int(coarse_free.sum())
        if n_free < cfg.nested_min_cells or 8 * n_free < cfg.nested_min_fraction * int(fine_free.sum()):
            break
        problems.append((coarse_val, coarse_free))
    s = None
    for level in range(len(problems) - 1, -1, -1):
        level_val, level_free = problems[level]
        guess = np.full(level_val.shape, -np.inf)
        if s is not None:
            guess_kernels._prolong_log(s, guess, level_free)
        if level == 0:
            result = _relax(level_val, level_free, guess, tol, max_sweeps, progress, cfg, True)
        else:
            result = _relax(level_val, level_free, guess, max(tol, cfg.nested_tol), None, None, cfg, False)
        s = result.s
    return s, result.sweeps, result.max_du, result.history, result.residual
