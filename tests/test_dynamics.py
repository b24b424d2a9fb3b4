"""hfmpc.common.dynamics: the compiled rollout against `step` applied stage after stage (its reference), bit for bit, and
analytic cases of the triple integrator."""
from __future__ import annotations

import numpy as np
import pytest

from hfmpc.common import dynamics


def stepped(x0, jerks, dt):
    """The reference: `step` stage after stage."""
    out = [np.asarray(x0, dtype=np.float64)]
    for j in jerks:
        out.append(dynamics.step(out[-1], j, dt))
    return np.array(out)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("dt", [0.05, 0.1, 1 / 3, 0.0])
def test_rollout_is_step_after_step_bit_for_bit(seed, dt):
    rng = np.random.default_rng(seed)
    x0 = rng.normal(scale=3.0, size=9)
    jerks = rng.normal(scale=20.0, size=(12, 3))
    assert np.array_equal(dynamics.rollout(x0, jerks, dt), stepped(x0, jerks, dt))


def test_rollout_accepts_lists_and_no_stages():
    out = dynamics.rollout([1.0] * 9, np.zeros((0, 3)), 0.05)
    assert out.shape == (1, 9) and np.array_equal(out[0], np.ones(9))
    strided = np.arange(36.0).reshape(12, 3)[::-1].T.copy().T      # a non-contiguous view of jerks
    assert np.array_equal(dynamics.rollout(np.zeros(9), strided, 0.1), stepped(np.zeros(9), strided, 0.1))


def test_constant_jerk_from_rest_is_the_cubic():
    j = np.array([6.0, -3.0, 1.5])
    states = dynamics.rollout(np.zeros(9), np.tile(j, (4, 1)), 0.25)
    t = 1.0
    np.testing.assert_allclose(states[-1, 0:3], j * t ** 3 / 6.0, rtol=1e-14)
    np.testing.assert_allclose(states[-1, 3:6], j * t ** 2 / 2.0, rtol=1e-14)
    np.testing.assert_allclose(states[-1, 6:9], j * t, rtol=1e-14)


def test_the_discrete_matrices_are_the_step():
    rng = np.random.default_rng(7)
    x, j = rng.normal(size=9), rng.normal(size=3)
    a_d, b_d = dynamics.discrete_matrices(0.05)
    np.testing.assert_allclose(a_d @ x + b_d @ j, dynamics.rollout(x, j[None, :], 0.05)[1], rtol=1e-13, atol=1e-15)
