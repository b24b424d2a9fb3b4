"""The executing reference (`hfmpc.common.reference`): `plan_state_at` against the closed-form polynomials, the braking
tail and then the hold at rest after the horizon, and exactness at stage boundaries; `ExecutingReference` following
each plan until the next starts, braking, holding, cutting spans and forgetting old plans (its streamed modes:
test_crazyflie_buffer.py)."""
from __future__ import annotations

import numpy as np
import pytest

from hfmpc.common import dynamics
from hfmpc.common.braking import braking_tail
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Trajectory
from hfmpc.common.reference import ExecutingReference, plan_state_at

EPOCH_NS = 1_700_000_000_000_000_000
DT_S = 0.05
STAGE_NS = 50_000_000
START = np.array([-1.5, -1.5, 0.5])


def analytic_state(x0: np.ndarray, jerks: np.ndarray, t_s: float) -> np.ndarray:
    """Piecewise-constant jerk, integrated stage by stage with the closed-form polynomials."""
    p, v, a = x0[0:3].copy(), x0[3:6].copy(), x0[6:9].copy()
    remaining = t_s
    for j in jerks:
        tau = min(remaining, DT_S)
        p, v, a = (p + v * tau + a * tau ** 2 / 2 + j * tau ** 3 / 6, v + a * tau + j * tau ** 2 / 2, a + j * tau)
        remaining -= tau
        if remaining <= 0.0:
            break
    return np.concatenate([p, v, a])


def gentle_jerks(stages: int = 12) -> np.ndarray:
    """Speed up along +x+y, then slow down: well inside every limit."""
    j = np.zeros((stages, 3))
    j[:3] = [2.0, 2.0, 0.0]
    j[3:6] = [-2.0, -2.0, 0.0]
    return j


def plan(plan_id: int, t0_ns: int, x0, jerks) -> Trajectory:
    return Trajectory(stamp_ns=t0_ns, seq=0, plan_id=plan_id, epoch_ns=EPOCH_NS, t0_ns=t0_ns, dt_s=DT_S,
                      x0=np.asarray(x0, dtype=float), jerk_mps3=np.asarray(jerks, dtype=float), committed_stages=2,
                      method="hf", solve_ms=0.0, x0_source="reference")


def at_rest(p) -> np.ndarray:
    return np.concatenate([np.asarray(p, dtype=float), np.zeros(6)])


def state_after(trajectory: Trajectory, stages: int) -> np.ndarray:
    """The plan's exact state `stages` stages after its start (an independent rollout)."""
    return dynamics.rollout(trajectory.x0, trajectory.jerk_mps3, trajectory.dt_s)[stages]


# ---------------------------------------------------------------------------------------------------- plan_state_at

def test_plan_state_at_matches_the_closed_form_polynomials():
    x0 = np.array([0.1, -0.2, 1.0, 0.3, 0.0, -0.1, 0.5, 0.2, 0.0])
    jerks = np.random.default_rng(3).uniform(-4.0, 4.0, size=(5, 3))
    trajectory = plan(1, EPOCH_NS, x0, jerks)
    for t_s in (0.0, 0.05, 0.07, 0.1, 0.149, 0.2, 0.25):
        got = plan_state_at(trajectory, EPOCH_NS + round(t_s * 1e9))
        assert np.allclose(got, analytic_state(x0, jerks, t_s), rtol=0.0, atol=1e-12), t_s


def test_plan_state_at_brakes_after_the_horizon_then_holds_where_the_tail_ends():
    x0 = at_rest(START)
    trajectory = plan(1, EPOCH_NS, x0, gentle_jerks())
    end = analytic_state(x0, gentle_jerks(), 0.6)
    assert np.linalg.norm(end[3:6]) > 0.01                   # still moving at the horizon's end ...
    assert np.allclose(plan_state_at(trajectory, EPOCH_NS + 600_000_000), end, atol=1e-12)
    tail = braking_tail(state_after(trajectory, 12))
    braking = tail.trajectory(0.6)
    for t_s in (0.601, 0.6 + tail.stage_s, 0.6 + 1.5 * tail.stage_s):   # ... then brakes, as the streamer does
        p, v, a, _j = braking.sample(t_s)
        got = plan_state_at(trajectory, EPOCH_NS + round(t_s * 1e9))
        assert np.allclose(got, np.concatenate([p, v, a]), atol=1e-9), t_s
    hold = plan_state_at(trajectory, EPOCH_NS + round((0.6 + tail.duration_s) * 1e9) + 10 ** 6)
    assert np.array_equal(hold, at_rest(tail.rest_position_m))          # ... and rests where the tail ends
    with pytest.raises(InputError) as info:
        plan_state_at(trajectory, EPOCH_NS - STAGE_NS)
    assert info.value.field == "t_ns"


def test_plan_state_at_is_the_rolled_out_state_itself_at_stage_boundaries():
    """A plan starting at a boundary continues its predecessor bit for bit (the validator's continuity check)."""
    trajectory = plan(1, EPOCH_NS, [0.1, -0.2, 1.0, 0.3, 0.0, -0.1, 0.5, 0.2, 0.0], gentle_jerks())
    for k in range(trajectory.stages + 1):
        assert np.array_equal(plan_state_at(trajectory, EPOCH_NS + k * STAGE_NS), state_after(trajectory, k)), k


# ------------------------------------------------------------------------------------------------ ExecutingReference

def test_the_reference_follows_each_plan_until_the_next_starts_then_brakes_and_holds():
    def short(plan_id, t0_ns, x0, jerk):
        return plan(plan_id, t0_ns, x0, np.tile(jerk, (4, 1)))
    reference = ExecutingReference(keep_s=2.0)
    a = short(1, EPOCH_NS, at_rest([0.0, 0.0, 1.0]), [1.0, 0.0, 0.0])
    reference.accept(a)
    assert reference.epoch_ns == EPOCH_NS                           # the epoch of the first plan
    b = short(2, EPOCH_NS + 2 * STAGE_NS, state_after(a, 2), [-1.0, 0.0, 0.0])
    reference.accept(b)
    assert reference.latest is b
    tail = braking_tail(state_after(b, 4))
    assert 2 * tail.stage_s < 0.1                                   # b ends slow: the tail is over before 0.4 s
    segments = reference.segments(0.0, 0.4)
    assert np.allclose(segments.jerk[:, 0], [1.0, 1.0, -1.0, -1.0, -1.0, -1.0, *tail.jerks[:, 0], 0.0])
    assert segments.start_s == 0.0 and segments.end_s == pytest.approx(0.4, abs=1e-12)   # a, b, brake, hold
    assert segments.is_continuous(1e-12)
    assert np.array_equal(segments.x0[-1], at_rest(tail.rest_position_m))
    whole_stages = np.concatenate([dynamics.rollout(a.x0, a.jerk_mps3, DT_S)[:2],
                                   dynamics.rollout(b.x0, b.jerk_mps3, DT_S)[:4]])
    assert np.array_equal(segments.x0[:6], whole_stages) and np.array_equal(segments.dt_s[:6], np.full(6, DT_S))
    assert np.array_equal(reference.jerk_before(0.05), [1.0, 0.0, 0.0])
    assert np.array_equal(reference.jerk_before(0.15), [-1.0, 0.0, 0.0])
    assert np.array_equal(reference.jerk_before(0.3 + 0.5 * tail.stage_s), tail.jerks[0])
    assert np.array_equal(reference.jerk_before(0.4), np.zeros(3))
    assert np.array_equal(reference.plan_future(0.2), b.jerk_mps3[2:])
    assert len(reference.plan_future(0.4)) == 0
    assert np.array_equal(reference.state_at(-0.01), at_rest([0.0, 0.0, 1.0]))   # before: the start at rest
    with pytest.raises(InputError):
        reference.accept(short(3, EPOCH_NS + STAGE_NS, state_after(a, 1), [0.0, 0.0, 0.0]))
    for k in range(3, 50):        # the oldest plans are dropped once 2 s of newer ones exist
        newer = short(k, EPOCH_NS + 2 * k * STAGE_NS, at_rest([0.0, 0.0, 1.0]), [0.0, 0.0, 0.0])
        reference.accept(newer)
        reference.prune(reference.seconds(newer.t0_ns))
    assert reference.start_s > 0.0
    with pytest.raises(InputError) as raised:
        reference.state_at(0.0)
    assert "older than the kept reference" in str(raised.value)


def test_a_span_cut_inside_a_stage_starts_in_the_reference_state_there():
    trajectory = plan(1, EPOCH_NS, [0.1, -0.2, 1.0, 0.3, 0.0, -0.1, 0.5, 0.2, 0.0], gentle_jerks())
    reference = ExecutingReference(EPOCH_NS)
    reference.accept(trajectory)
    span = reference.segments(0.07, 0.23)
    assert span.start_s == 0.07 and span.end_s == pytest.approx(0.23, abs=1e-15) and len(span) == 4
    for t_s in (0.07, 0.1, 0.2, 0.23):
        assert np.allclose(np.concatenate(span.sample(t_s)[:3]), analytic_state(trajectory.x0, gentle_jerks(), t_s),
                           rtol=0.0, atol=1e-12), t_s


def test_the_reference_refuses_bad_settings():
    with pytest.raises(InputError) as raised:
        ExecutingReference(keep_s=0.0)
    assert raised.value.field == "keep_s"
    with pytest.raises(InputError) as raised:
        ExecutingReference(EPOCH_NS).state_at(0.0)          # nothing accepted, no hold given
    assert raised.value.field == "reference"
