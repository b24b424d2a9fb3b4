"""Padded test problems for the harmonic kernel tests: arrays with one ghost layer, as the kernels expect
(interior [1, n] per axis, ghost = H 0), their neighbour stacks, and random free masks."""
from __future__ import annotations

import numpy as np

from hfmpc.services.field import _guess_kernels as N
from hfmpc.services.field import _harmonic_kernels as K

STEPS = ((-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1))   # kernel direction order d = 0..5


def pad(a: np.ndarray, value) -> np.ndarray:
    return np.pad(a, 1, constant_values=value)


def neighbours(a: np.ndarray) -> np.ndarray:
    """(6, ...) the 6 face neighbours of every interior cell of a padded array, in kernel direction order."""
    nx, ny, nz = a.shape
    return np.stack([a[1 + dx:nx - 1 + dx, 1 + dy:ny - 1 + dy, 1 + dz:nz - 1 + dz] for dx, dy, dz in STEPS])


def interior(a: np.ndarray) -> np.ndarray:
    return a[1:-1, 1:-1, 1:-1]


def random_problem(rng: np.random.Generator, shape=(7, 6, 5), p_free=0.75):
    """Padded (u, free): free voxels hold a finite guess, fixed ones a finite value or −inf."""
    free = pad(rng.random(shape) < p_free, False)
    u = pad(np.where(rng.random(shape) < 0.3, -np.inf, rng.normal(0.0, 3.0, shape)), -np.inf)
    u[free] = rng.normal(-2.0, 3.0, int(free.sum()))
    return u, free


def fine_setup(seed: int, shape=(6, 7, 8)):
    rng = np.random.default_rng(seed)
    s, free = random_problem(rng, shape, p_free=0.8)
    N._closure(s, free)
    live = free & np.isfinite(s)
    coef = np.zeros(s.shape + (6,))
    K._fine_coefficients(s, live, coef)
    return s, live, coef
