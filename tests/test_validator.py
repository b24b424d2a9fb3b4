"""Continuous-time validator: one crafted rejection per check, near-limit passes, agreement with dense sampling."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.scene import GoalRegion, Scene, Vehicle
from hfmpc.common.trajectory import Segments
from hfmpc.common.validate import CHECKS, LANDING_COLUMN, ValidatorConfig, ValidatorGeometry, ValidationResult, validate

R = 0.15
PILLAR_LO, PILLAR_HI = np.array([5.0, 0.5, 0.0]), np.array([6.0, 1.5, 3.0])
GEOMETRY = ValidatorGeometry(np.array([0.0, -3.0, 0.0]), np.array([12.0, 3.0, 3.0]), PILLAR_LO[None], PILLAR_HI[None],
                             R)
T0 = 10.0


def state(p, v=(0, 0, 0), a=(0, 0, 0)) -> np.ndarray:
    return np.concatenate([p, v, a]).astype(float)


def check(x0, jerks, dt=0.05, *, reference="same", now_s=T0 - 0.1, geometry=GEOMETRY,
          config=ValidatorConfig()) -> ValidationResult:
    ref = x0 if isinstance(reference, str) else reference
    return validate((x0, T0, dt, np.asarray(jerks, dtype=float)), geometry, reference_state_at_t0=ref, now_s=now_s,
                    config=config)


BASE_X0 = state([2.0, 0.0, 1.5], [0.8, 0.0, 0.0])
BASE_JERKS = np.tile([0.5, -0.3, 0.2], (12, 1))


def test_a_plain_candidate_passes_every_check():
    verdict = check(BASE_X0, BASE_JERKS)
    assert verdict.accepted and verdict.failed == ()
    assert set(verdict.worst) == set(CHECKS) | {LANDING_COLUMN}
    assert verdict.worst["jerk"] == pytest.approx(math.sqrt(0.38))
    assert verdict.worst["stale"] == pytest.approx(-0.1)
    assert verdict.worst["obstacles"] > 2.0 and verdict.worst["workspace"] > 1.0
    assert math.isfinite(verdict.seconds) and verdict.seconds > 0.0


@pytest.mark.parametrize("candidate", [
    (state([2, 0, 1.5])[:6], 10.0, 0.05, BASE_JERKS),                     # x0 too short
    (BASE_X0, 10.0, 0.05, BASE_JERKS[:, :2]),                             # jerks (N, 2)
    (BASE_X0, 10.0, 0.05, np.zeros((0, 3))),                              # no stage
    (BASE_X0, 10.0, 0.0, BASE_JERKS),                                     # dt = 0
    (BASE_X0, 10.0, np.array([0.05, 0.05]), BASE_JERKS),                  # dt not a scalar
    (np.where(np.arange(9) == 4, np.nan, BASE_X0), 10.0, 0.05, BASE_JERKS),
    (BASE_X0, math.inf, 0.05, BASE_JERKS),
    (BASE_X0, 10.0, 0.05, np.where(np.arange(3) == 1, np.inf, BASE_JERKS)),
    (BASE_X0, 10.0, 0.05),                                                # not four parts
    (BASE_X0, "soon", 0.05, BASE_JERKS),
])
def test_malformed_candidates_are_rejected_as_not_well_formed(candidate):
    verdict = validate(candidate, GEOMETRY, reference_state_at_t0=None, now_s=T0)
    assert not verdict.accepted and verdict.failed == ("well_formed",)
    assert verdict.worst["well_formed"] >= 1.0


def test_continuity_with_the_executing_reference():
    ref = BASE_X0.copy()
    ref[7] += 2e-6
    verdict = check(BASE_X0, BASE_JERKS, reference=ref)
    assert verdict.failed == ("continuity",) and verdict.worst["continuity"] == pytest.approx(2e-6)
    ref[7] = BASE_X0[7] + 5e-7
    assert check(BASE_X0, BASE_JERKS, reference=ref).accepted
    unchecked = check(BASE_X0, BASE_JERKS, reference=None)        # first plan: nothing to continue
    assert unchecked.accepted and "continuity" not in unchecked.worst


def test_stale_start_time():
    verdict = check(BASE_X0, BASE_JERKS, now_s=T0 + 0.051)
    assert verdict.failed == ("stale",) and verdict.worst["stale"] == pytest.approx(0.051)
    assert check(BASE_X0, BASE_JERKS, now_s=T0 + 0.049).accepted


def test_euclidean_jerk_limit():
    jerks = BASE_JERKS.copy()
    jerks[5] = [3.5, 3.5, 3.5]              # every component below 6, the norm 6.06 above
    verdict = check(BASE_X0, jerks)
    assert verdict.failed == ("jerk",) and verdict.worst["jerk"] == pytest.approx(3.5 * math.sqrt(3))


def test_euclidean_acceleration_limit():
    x0 = state([2, 0, 1.5], [0.8, 0, 0], [1.5, 1.5, 1.5])   # |a| = 2.60 > 2.5, each component 1.5
    verdict = check(x0, np.zeros((3, 3)))
    # it ends with that acceleration too, so no braking tail from there is within the limits either
    assert verdict.failed == ("acceleration", "braking_tail")
    assert verdict.worst["acceleration"] == pytest.approx(1.5 * math.sqrt(3))


def test_speed_peak_between_stage_boundaries():
    # v(t) = 1.395 + 0.1 t - 0.2 t² on one 0.5 s stage: 1.395 at both ends, 1.4075 at t = 0.25
    x0 = state([2, 0, 1.5], [1.395, 0, 0], [0.1, 0, 0])
    verdict = check(x0, [[-0.4, 0, 0]], dt=0.5)
    assert verdict.failed == ("speed",) and verdict.worst["speed"] == pytest.approx(1.4075, abs=1e-12)


def test_workspace_ceiling_crossed_between_stage_boundaries():
    # z(t) = 2.84 + 0.1 t - 0.2 t² on one 0.5 s stage: 2.84 at both ends, 2.8525 at t = 0.25; ceiling 3 - r = 2.85
    x0 = state([2, 0, 2.84], [0.5, 0, 0.1], [0, 0, -0.4])
    verdict = check(x0, [[0, 0, 0]], dt=0.5)
    assert verdict.failed == ("workspace",) and verdict.worst["workspace"] == pytest.approx(-0.0025, abs=1e-12)


def test_obstacle_face_pass_one_millimetre_too_close():
    x0 = state([4.5, PILLAR_LO[1] - R + 0.001, 1.5], [1.0, 0, 0])
    verdict = check(x0, np.zeros((12, 3)))
    assert verdict.failed == ("obstacles", "braking_tail")         # the tail brakes along the same face
    assert -0.001 - 1e-9 <= verdict.worst["obstacles"] < 0.0


def test_obstacle_dip_found_between_samples():
    # one 1 s stage along x past a small box at x in [2.2, 2.3]: the stage's ends and middle are clear of its
    # rounded box, the curve is not (closest 0.1 m < r)
    small = ValidatorGeometry(GEOMETRY.workspace_min, GEOMETRY.workspace_max, np.array([[2.2, 0.1, 1.4]]),
                              np.array([[2.3, 0.2, 1.6]]), R)
    x0 = state([2.0, 0.0, 1.5], [1.0, 0, 0])
    for tau in (0.0, 0.5, 1.0):
        assert box_distances(x0[:3] + [tau, 0, 0], small.obstacles_lo, small.obstacles_hi)[0] > R
    verdict = check(x0, [[0, 0, 0]], dt=1.0, geometry=small)
    assert verdict.failed == ("obstacles",)
    assert -0.05 - 1e-12 <= verdict.worst["obstacles"] < 0.0


def test_obstacle_reached_by_a_return_manoeuvre_between_samples():
    # from rest, a = 1 toward the pillar's face and j = -3 bring p back after 1 s: x(t) = t²/2 - t³/2 peaks at
    # 2/27 = 0.0741 m (t = 2/3) while the middle sample is at 0.0625 m; the face is r + 0.07 m away
    x0 = state([PILLAR_LO[0] - R - 0.07, 1.0, 1.5], [0, 0, 0], [1.0, 0, 0])
    verdict = check(x0, [[-3.0, 0, 0]], dt=1.0)
    assert verdict.failed == ("obstacles",)
    assert 2.0 / 27.0 - 0.07 - 1e-12 >= -verdict.worst["obstacles"] > 0.0


def test_an_uncertified_obstacle_pass_is_a_rejection():
    # a diagonal pass 1 cm clear of a small box's corner (2.3, 0.16): the first half-space, from the stage's nearest
    # sample, is tilted, so certifying needs subdivision, and without it the check must fail rather than guess
    small = ValidatorGeometry(GEOMETRY.workspace_min, GEOMETRY.workspace_max, np.array([[2.2, 0.16, 1.4]]),
                              np.array([[2.3, 0.3, 1.6]]), R)
    along, across = np.array([1.0, 1.0, 0.0]) / math.sqrt(2), np.array([1.0, -1.0, 0.0]) / math.sqrt(2)
    x0 = state(np.array([2.3, 0.16, 1.5]) + (R + 0.01) * across - 0.6 * along, along)
    verdict = check(x0, [[0, 0, 0]], dt=1.0, geometry=small)
    assert verdict.accepted and 0.0 <= verdict.worst["obstacles"] <= 0.01 + 1e-12
    for budget in (dict(max_subdivision_depth=0), dict(max_obstacle_pieces=0)):
        verdict = check(x0, [[0, 0, 0]], dt=1.0, geometry=small, config=ValidatorConfig(**budget))
        assert verdict.failed == ("obstacles",) and verdict.worst["obstacles"] < 0.0


def test_near_limit_candidates_pass():
    # speed 0.999 v_max, 1 mm from the pillar's inflated face and 1 mm above the inflated floor
    x0 = state([4.5, PILLAR_LO[1] - R - 0.001, R + 0.001], [0.999 * 1.4, 0, 0])
    verdict = check(x0, np.zeros((12, 3)))
    assert verdict.accepted, verdict
    assert verdict.worst["speed"] == pytest.approx(0.999 * 1.4, rel=1e-14)
    assert verdict.worst["workspace"] == pytest.approx(0.001, abs=1e-12)
    assert 0.0 <= verdict.worst["obstacles"] <= 0.001 + 1e-12
    # jerk 0.999 j_max throughout, |a| from 0.999 a_max down through zero and back up
    x0 = state([2.0, 0.0, 1.5], [0.9, 0, 0], [-0.999 * 2.5, 0, 0])
    verdict = check(x0, np.tile([0.999 * 6.0, 0, 0], (16, 1)))
    assert verdict.accepted, verdict
    assert verdict.worst["acceleration"] == pytest.approx(0.999 * 2.5, rel=1e-14)
    assert verdict.worst["jerk"] == pytest.approx(0.999 * 6.0, rel=1e-14)


def test_rounded_not_grown_inflation_near_an_edge():
    # vertical climb 0.11 m off both faces at the pillar's edge: 0.1556 m from the raw box, outside the rounded box
    # of r = 0.15 although inside the box grown by r per axis
    x0 = state([PILLAR_LO[0] - 0.11, PILLAR_LO[1] - 0.11, 1.0], [0, 0, 0.5])
    verdict = check(x0, np.zeros((12, 3)))
    assert verdict.accepted, verdict
    assert verdict.worst["obstacles"] == pytest.approx(0.11 * math.sqrt(2) - R, abs=1e-9)


def test_far_boxes_only_bound_the_margin_and_no_boxes_means_no_obstacle_value():
    x0 = state([2.0, 0.0, 1.5], [0.5, 0, 0])          # ends at (2.3, 0), 2.7 m before and 0.5 m beside the pillar
    verdict = check(x0, np.zeros((12, 3)))
    assert verdict.worst["obstacles"] == pytest.approx(math.hypot(5.0 - 2.3, 0.5) - R, abs=1e-12)
    empty = ValidatorGeometry(GEOMETRY.workspace_min, GEOMETRY.workspace_max, np.zeros((0, 3)), np.zeros((0, 3)), R)
    verdict = check(x0, np.zeros((12, 3)), geometry=empty)
    assert verdict.accepted and "obstacles" not in verdict.worst


def test_geometry_from_a_scene_and_bad_inputs_raise():
    scene = Scene(name="v", workspace_min=GEOMETRY.workspace_min, workspace_max=GEOMETRY.workspace_max,
                  vehicle=Vehicle(0.1, 0.05), resolution=0.08, goal=GoalRegion(np.array([11.0, 0, 1.2]), 0.3),
                  obstacle_names=("pillar",), obstacles_lo=PILLAR_LO[None], obstacles_hi=PILLAR_HI[None],
                  starts=np.zeros((1, 3)))
    geometry = ValidatorGeometry.from_scene(scene)
    assert geometry.inflation_m == pytest.approx(0.15)
    assert check(BASE_X0, BASE_JERKS, geometry=geometry).accepted
    with pytest.raises(InputError, match="inflation_m"):
        ValidatorGeometry(np.zeros(3), np.ones(3), np.zeros((0, 3)), np.zeros((0, 3)), 0.5)
    with pytest.raises(InputError, match=r"obstacles\[0\]"):
        ValidatorGeometry(np.zeros(3), np.ones(3) * 5, np.ones((1, 3)), np.zeros((1, 3)), 0.1)
    with pytest.raises(InputError, match="obstacles_lo"):
        ValidatorGeometry(np.zeros(3), np.ones(3) * 5, np.ones((1, 2)), np.ones((1, 2)), 0.1)
    with pytest.raises(InputError, match="workspace_max"):
        ValidatorGeometry(np.zeros(3), np.array([5.0, 0.0, 5.0]), np.zeros((0, 3)), np.zeros((0, 3)), 0.1)
    with pytest.raises(InputError, match="workspace"):
        ValidatorGeometry(np.zeros(2), np.ones(2), np.zeros((0, 3)), np.zeros((0, 3)), 0.1)
    with pytest.raises(InputError, match="now_s"):
        check(BASE_X0, BASE_JERKS, now_s=math.nan)
    with pytest.raises(InputError, match="reference_state_at_t0"):
        check(BASE_X0, BASE_JERKS, reference=np.zeros(6))
    with pytest.raises(InputError, match="geometry"):
        validate((BASE_X0, T0, 0.05, BASE_JERKS), "scene", reference_state_at_t0=None, now_s=T0)
    with pytest.raises(InputError, match="limit_rel_tol"):
        ValidatorConfig(limit_rel_tol=-1.0)
    with pytest.raises(InputError, match="v_max_mps"):
        VehicleLimits(v_max_mps=0.0)


# --- agreement with a brute-force dense-sampling reference ---------------------------------------------------------
SAMPLES_PER_STAGE = 400


def dense_reference(traj: Segments, geometry: ValidatorGeometry) -> dict[str, tuple[float, float]]:
    """Per check, an interval [low, high] holding the true worst value, from dense sampling and Lipschitz bounds."""
    tau = np.linspace(0.0, 1.0, SAMPLES_PER_STAGE + 1)
    times = (traj.t0_s[:, None] + traj.dt_s[:, None] * tau).ravel()
    p, v, a, j = traj.sample(times)
    h = float(traj.dt_s.max()) / SAMPLES_PER_STAGE
    speed, acc = np.linalg.norm(v, axis=1), np.linalg.norm(a, axis=1)
    jerk = float(np.linalg.norm(traj.jerk, axis=1).max())
    v_bound = float(speed.max()) + float(acc.max()) * h + jerk * h * h     # bounds |v| between samples
    a_bound = float(acc.max()) + jerk * h
    r = geometry.inflation_m
    ws = min((p - (geometry.workspace_min + r)).min(), ((geometry.workspace_max - r) - p).min())
    obstacle = float((box_distances(p, geometry.obstacles_lo, geometry.obstacles_hi) - r).min())
    # a max sampled at spacing h is within (Lipschitz constant) * h / 2 of the true one
    return {
        "speed": (float(speed.max()), float(speed.max()) + a_bound * h / 2),
        "acceleration": (float(acc.max()), float(acc.max()) + jerk * h / 2),
        "jerk": (jerk, jerk),
        "workspace": (float(ws) - v_bound * h / 2, float(ws)),
        "obstacles": (obstacle - v_bound * h / 2, obstacle),
    }


def random_case(seed: int, limit_factors: tuple[float, float, float], ws_slack: float, box_gap: float):
    rng = np.random.default_rng(seed)
    x0 = np.concatenate([rng.uniform([3, -1, 1], [9, 1, 2]), rng.normal(0, 0.6, 3), rng.normal(0, 1.2, 3)])
    jerks = rng.normal(0, 3.0, (12, 3))
    traj = Segments.from_plan(x0, T0, 0.05, jerks)
    p = traj.sample(np.linspace(traj.start_s, traj.end_s, 2001))[0]
    # workspace: the swept extent grown by r and 0.3 m, except one random face at r + ws_slack (maybe negative)
    slack = np.full((2, 3), 0.3)
    slack[rng.integers(2), rng.integers(3)] = ws_slack
    ws_min, ws_max = p.min(axis=0) - R - slack[0], p.max(axis=0) + R + slack[1]
    # boxes: cubes of half-size 0.05 whose nearest face lies r + box_gap from a point of the curve
    centres = p[rng.integers(len(p), size=3)]
    normals = rng.normal(size=(3, 3))
    normals = np.where(np.abs(normals) == np.abs(normals).max(axis=1, keepdims=True), np.sign(normals), 0.0)
    lo = centres + normals * (R + box_gap + 0.05) - 0.05
    geometry = ValidatorGeometry(ws_min, ws_max, lo, lo + 0.1, R)
    dense = dense_reference(traj, geometry)
    limits = VehicleLimits(dense["speed"][0] * limit_factors[0], dense["acceleration"][0] * limit_factors[1],
                           dense["jerk"][0] * limit_factors[2])
    return (x0, T0, 0.05, jerks), geometry, limits, dense


def agreement(seed, factors, ws_slack, box_gap) -> dict[str, bool | None]:
    """Validate one random case; assert it agrees with the reference; per check, the reference's decision or None
    when the reference is not decisive."""
    candidate, geometry, limits, dense = random_case(seed, factors, ws_slack, box_gap)
    config = ValidatorConfig(limits=limits)
    verdict = validate(candidate, geometry, reference_state_at_t0=candidate[0], now_s=T0, config=config)
    rel, tol = 1.0 + config.limit_rel_tol, config.geometry_tol_m
    limit = {"speed": limits.v_max_mps, "acceleration": limits.a_max_mps2, "jerk": limits.j_max_mps3}
    decided: dict[str, bool | None] = {}
    for name, (low, high) in dense.items():
        worst = verdict.worst[name]
        passed = name not in verdict.failed
        if name in limit:
            assert low - 1e-12 <= worst <= high + 1e-12, (name, low, worst, high)   # the exact maximum
            must_pass, must_fail = high <= limit[name] * rel, low > limit[name] * rel
        else:
            must_pass, must_fail = low >= 0.0, high < -tol
            if name == "workspace":
                assert low - 1e-12 <= worst <= high + 1e-12, (name, low, worst, high)   # the exact minimum
            elif passed:
                assert -tol <= worst <= high + 1e-12, (name, worst, high)    # a certified lower bound
            else:
                assert low - 1e-12 <= worst < -tol, (name, low, worst)       # a witnessed violation
        if must_pass:
            assert passed, (name, verdict)
        if must_fail:
            assert not passed, (name, verdict)
        decided[name] = True if must_pass else False if must_fail else None
    assert verdict.accepted == (not verdict.failed)
    return decided


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1),
       factors=st.tuples(st.floats(0.97, 1.03), st.floats(0.97, 1.03), st.floats(0.97, 1.03)),
       ws_slack=st.floats(-0.02, 0.02), box_gap=st.floats(-0.03, 0.03))
def test_certificates_agree_with_dense_sampling(seed, factors, ws_slack, box_gap):
    agreement(seed, factors, ws_slack, box_gap)


def test_the_dense_comparison_sees_both_outcomes_of_every_check():
    rng = np.random.default_rng(99)
    outcomes = {name: set() for name in ("speed", "acceleration", "jerk", "workspace", "obstacles")}
    for seed in range(40):
        decided = agreement(seed, tuple(rng.uniform(0.97, 1.03, 3)), rng.uniform(-0.02, 0.02),
                            rng.uniform(-0.03, 0.03))
        for name, value in decided.items():
            if value is not None:
                outcomes[name].add(value)
    assert all(seen == {True, False} for seen in outcomes.values()), outcomes
