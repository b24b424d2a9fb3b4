"""The validator's braking_tail check: the fallback the streamer flies after a candidate's horizon is certified with
the same workspace and obstacle certificates, analytic margins, the flag, and agreement with the buffer's tail."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hfmpc.common.braking import braking_tail
from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.messages import Trajectory
from hfmpc.common.trajectory import Segments
from hfmpc.services.crazyflie.buffer import TrajectoryBuffer
from hfmpc.common.validate import CHECKS, ValidatorConfig, ValidatorGeometry, validate

R = 0.15
WS_MIN, WS_MAX = np.array([0.0, -3.0, 0.0]), np.array([12.0, 3.0, 3.0])
PILLAR_LO, PILLAR_HI = np.array([5.0, 0.5, 0.0]), np.array([6.0, 1.5, 3.0])
GEOMETRY = ValidatorGeometry(WS_MIN, WS_MAX, PILLAR_LO[None], PILLAR_HI[None], R)
T0, DT = 10.0, 0.05
CRUISE = 0.95
TAIL_DISTANCE = CRUISE * 0.4            # from cruise: T = 0.4 s, the tail travels v0·T (tests/test_braking.py)


def state(p, v=(0, 0, 0), a=(0, 0, 0)) -> np.ndarray:
    return np.concatenate([p, v, a]).astype(float)


def check(x0, jerks, geometry=GEOMETRY, config=ValidatorConfig()):
    return validate((x0, T0, DT, np.asarray(jerks, dtype=float)), geometry, reference_state_at_t0=x0, now_s=T0,
                    config=config)


def end_of(x0, jerks) -> np.ndarray:
    return Segments.from_plan(x0, T0, DT, np.asarray(jerks, dtype=float)).end_state()


def test_a_climb_whose_tail_crosses_the_ceiling_fails_only_the_tail_by_the_exact_overshoot():
    ceiling = WS_MAX[2] - R
    x0 = state([2.0, -2.0, ceiling - 0.6 - 0.2], [0.0, 0.0, CRUISE])     # the horizon climbs 0.57 m, ends 0.23 below
    verdict = check(x0, np.zeros((12, 3)))
    assert verdict.failed == ("braking_tail",)
    end_z = x0[2] + 12 * DT * CRUISE
    assert verdict.worst["workspace"] == pytest.approx(ceiling - end_z, abs=1e-12)
    assert verdict.worst["braking_tail"] == pytest.approx(ceiling - (end_z + TAIL_DISTANCE), abs=1e-12)
    lower = state(x0[:3] - [0.0, 0.0, 0.2], x0[3:6])                   # 0.2 m lower: the tail stops 0.05 m short
    verdict = check(lower, np.zeros((12, 3)))
    assert verdict.accepted and verdict.worst["braking_tail"] == pytest.approx(0.05, abs=1e-12)


def test_a_tail_into_the_pillar_is_witnessed_and_a_clear_one_certified_against_dense_sampling():
    face = PILLAR_LO[0] - R
    for gap, ok in ((0.30, False), (0.45, True)):          # end this far before the inflated face; the tail: 0.38 m
        x0 = state([face - gap - 12 * DT * CRUISE, 1.0, 1.5], [CRUISE, 0.0, 0.0])
        verdict = check(x0, np.zeros((12, 3)))
        tail = braking_tail(end_of(x0, np.zeros((12, 3)))).trajectory(T0 + 12 * DT)
        p = tail.sample(np.linspace(tail.start_s, tail.end_s, 4001))[0]
        dense = float((box_distances(p, PILLAR_LO[None], PILLAR_HI[None]) - R).min())
        assert dense == pytest.approx(gap - TAIL_DISTANCE, abs=1e-6)
        assert verdict.accepted == ok and ("braking_tail" in verdict.failed) != ok
        if ok:
            assert 0.0 <= verdict.worst["braking_tail"] <= dense + 1e-12            # a certified lower bound
        else:
            assert dense - 1e-12 <= verdict.worst["braking_tail"] < 0.0              # a witnessed violation


def test_an_end_at_rest_has_the_empty_tail_and_its_position_margin():
    at_rest = state([2.0, 0.0, 0.5])
    assert braking_tail(at_rest).empty
    verdict = check(at_rest, np.zeros((2, 3)))
    assert verdict.accepted and verdict.worst["braking_tail"] == pytest.approx(0.5 - R, abs=1e-12)   # the floor
    near = state([PILLAR_LO[0] - R - 0.1, 1.0, 1.5])                 # 0.1 m off the inflated pillar, at rest
    assert check(near, np.zeros((2, 3))).worst["braking_tail"] == pytest.approx(0.1, abs=1e-12)


def test_an_end_state_that_cannot_brake_within_the_limits_fails():
    """1.37 m/s and still accelerating at 0.8 m/s²: killing a adds 0.053 m/s, beyond v_max = 1.4 for any tail."""
    x0 = state([1.0, -2.0, 1.5], [1.25, 0.0, 0.0], [0.8, 0.0, 0.0])
    verdict = check(x0, np.zeros((3, 3)))
    assert verdict.failed == ("braking_tail",) and verdict.worst["braking_tail"] > 0.5      # geometry is fine
    assert not braking_tail(end_of(x0, np.zeros((3, 3)))).within_limits


def test_the_flag_turns_the_check_off():
    x0 = state([2.0, -2.0, WS_MAX[2] - R - 0.8], [0.0, 0.0, CRUISE])
    off = check(x0, np.zeros((12, 3)), config=ValidatorConfig(braking_tail=False))
    assert off.accepted and "braking_tail" not in off.worst and set(off.worst) == set(CHECKS) - {"braking_tail"}
    assert not check(x0, np.zeros((12, 3))).accepted
    assert ValidatorConfig().braking_tail is True


def test_the_tail_uses_the_candidate_limits():
    slow = VehicleLimits(v_max_mps=1.4, a_max_mps2=1.0, j_max_mps3=6.0)        # T = 0.95 s: the tail runs 0.9 m
    x0 = state([2.0, -2.0, 1.0], [0.0, 0.0, CRUISE])
    verdict = check(x0, np.zeros((12, 3)), config=ValidatorConfig(limits=slow))
    end_z = x0[2] + 12 * DT * CRUISE
    assert verdict.worst["braking_tail"] == pytest.approx(WS_MAX[2] - R - (end_z + CRUISE * 0.95), abs=1e-12)


def test_the_validated_tail_is_the_one_the_buffer_streams():
    epoch = 1_700_000_000_000_000_000
    x0 = state([2.0, -2.0, 1.0], [0.4, 0.3, CRUISE * 0.6], [0.3, 0.0, 0.2])
    jerks = np.tile([0.4, -0.2, 0.1], (12, 1))
    open_space = ValidatorGeometry(WS_MIN, WS_MAX, np.zeros((0, 3)), np.zeros((0, 3)), R)
    verdict = check(x0, jerks, geometry=open_space)
    buffer = TrajectoryBuffer(epoch, x0[:3])
    msg = Trajectory(stamp_ns=epoch, seq=1, plan_id=1, epoch_ns=epoch, t0_ns=epoch + round(T0 * 1e9), dt_s=DT,
                      x0=x0, jerk_mps3=jerks, committed_stages=2, method="hf", solve_ms=0.5, x0_source="measured")
    assert buffer.offer(msg, now_s=T0).accepted
    held = buffer.sample(buffer.rest_s + 0.1).position_m
    assert np.allclose(held, braking_tail(end_of(x0, jerks)).rest_position_m, atol=1e-9)
    # the streamed tail's smallest workspace margin is what the validator certified (exactly: no boxes here)
    brake = np.array([buffer.sample(t).position_m for t in np.linspace(buffer.end_s, buffer.rest_s, 2001)])
    dense = min((brake - (WS_MIN + R)).min(), ((WS_MAX - R) - brake).min())
    assert buffer.sample(buffer.end_s + 0.1).mode == "brake"
    assert dense - 1e-6 <= verdict.worst["braking_tail"] <= dense + 1e-12


@pytest.mark.parametrize("kwargs, field", [
    ({"braking_tail": "yes"}, "braking_tail"), ({"braking_tail": 1}, "braking_tail"),
    ({"braking_grid_step_s": 0.0}, "braking_grid_step_s"), ({"braking_max_stage_s": math.nan}, "braking_max_stage_s"),
])
def test_bad_braking_settings_are_refused(kwargs, field):
    with pytest.raises(InputError) as info:
        ValidatorConfig(**kwargs)
    assert info.value.field == field
