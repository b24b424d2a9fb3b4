"""The one dynamics model: a jerk-input triple integrator, exact under piecewise-constant jerk.

State x = [p, v, a] (9,), input j (3,). Shared by the planner, the validator, the simulator and the metrics.
Within a stage of length dt with constant jerk, position is a cubic, velocity a quadratic and acceleration a
linear polynomial in time; their Bézier control points bound them over the whole stage (convex hull property).
"""
from __future__ import annotations

import numba
import numpy as np

STATE_DIM = 9
INPUT_DIM = 3


def discrete_matrices(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A_d (9×9) and B_d (9×3) of x_{k+1} = A_d x_k + B_d j_k (paper eq. discrete-dynamics)."""
    eye = np.eye(3)
    a_d = np.block([
        [eye, dt * eye, 0.5 * dt * dt * eye],
        [0 * eye, eye, dt * eye],
        [0 * eye, 0 * eye, eye],
    ])
    b_d = np.vstack([dt ** 3 / 6.0 * eye, 0.5 * dt * dt * eye, dt * eye])
    return a_d, b_d


def step(x: np.ndarray, jerk: np.ndarray, dt: float) -> np.ndarray:
    """State after `dt` seconds of constant `jerk` from `x` (works for any dt >= 0, batched over leading axes)."""
    x = np.asarray(x, dtype=np.float64)
    j = np.asarray(jerk, dtype=np.float64)
    p, v, a = x[..., 0:3], x[..., 3:6], x[..., 6:9]
    return np.concatenate([
        p + v * dt + a * (dt * dt / 2.0) + j * (dt ** 3 / 6.0),
        v + a * dt + j * (dt * dt / 2.0),
        a + j * dt,
    ], axis=-1)


def rollout(x0: np.ndarray, jerks: np.ndarray, dt: float) -> np.ndarray:
    """States x_0..x_N, shape (N+1, 9), for jerks (N, 3): `step` applied stage after stage, bit for bit (one
    compiled loop: the planner and the validator roll out several horizons per cycle)."""
    jerks = np.ascontiguousarray(np.asarray(jerks, dtype=np.float64).reshape(-1, 3))
    out = np.empty((len(jerks) + 1, STATE_DIM))
    out[0] = x0
    dt = float(dt)
    # The coefficients as `step` computes them, so that every sum below is the same floating-point operation.
    _rollout(out, jerks, dt, dt * dt / 2.0, dt ** 3 / 6.0)
    return out


@numba.njit(cache=True)
def _rollout(out, jerks, dt, half_dt2, dt3_sixth):
    for k in range(jerks.shape[0]):
        x, y = out[k], out[k + 1]
        for i in range(3):
            p, v, a, j = x[i], x[3 + i], x[6 + i], jerks[k, i]
            y[i] = p + v * dt + a * half_dt2 + j * dt3_sixth
            y[3 + i] = v + a * dt + j * half_dt2
            y[6 + i] = a + j * dt


def stage_control_points(x: np.ndarray, jerk: np.ndarray, dt: float
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bézier control points of one stage starting at state x with constant jerk.

    Returns (position (4,3), velocity (3,3), acceleration (2,3)) for the cubic p(t), quadratic v(t) and linear
    a(t) on t in [0, dt]. Batched over leading axes of x and jerk.
    """
    x = np.asarray(x, dtype=np.float64)
    j = np.asarray(jerk, dtype=np.float64)
    p, v, a = x[..., 0:3], x[..., 3:6], x[..., 6:9]
    # Power basis p(t) = p + v t + a t²/2 + j t³/6  →  Bézier: P0 = c0, P1 = c0 + c1/3, P2 = c0 + 2c1/3 + c2/3,
    # P3 = c0 + c1 + c2 + c3 with c1 = v dt, c2 = a dt²/2, c3 = j dt³/6.
    c1, c2, c3 = v * dt, a * (dt * dt / 2.0), j * (dt ** 3 / 6.0)
    pos = np.stack([p, p + c1 / 3.0, p + 2.0 * c1 / 3.0 + c2 / 3.0, p + c1 + c2 + c3], axis=-2)
    # v(t) = v + a t + j t²/2: Q0 = v, Q1 = v + a dt/2, Q2 = v + a dt + j dt²/2.
    vel = np.stack([v, v + a * (dt / 2.0), v + a * dt + j * (dt * dt / 2.0)], axis=-2)
    acc = np.stack([a, a + j * dt], axis=-2)
    return pos, vel, acc
