"""Certified landings (hfmpc.common.landing): the descent column's exact clearance against a dense-sampling
reference, the rest-to-rest leg against its closed form, and the landing search above a low box, in a corner, and
with no way down."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances, column_distances
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.landing import LandingConfig, certify_landing, column_clearance, leg_trajectory
from hfmpc.common.validate import LANDING_COLUMN, ValidatorGeometry, validate

R = 0.15
LOW_BOX_LO, LOW_BOX_HI = np.array([0.3, 0.3, 0.0]), np.array([0.7, 0.7, 0.4])
SHELF_LO, SHELF_HI = np.array([-1.0, 0.5, 1.2]), np.array([-0.4, 1.1, 1.3])     # a box in the air
GEOMETRY = ValidatorGeometry(np.array([-2.0, -2.0, 0.0]), np.array([2.0, 2.0, 2.0]),
                             np.stack([LOW_BOX_LO, SHELF_LO]), np.stack([LOW_BOX_HI, SHELF_HI]), R)


def sampled_column_distances(point: np.ndarray, floor_z: float, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The slow reference: the column sampled every 0.5 mm, distance to each box at the nearest sample."""
    z = np.linspace(floor_z, point[2], max(2, int((point[2] - floor_z) / 5e-4) + 1))
    samples = np.column_stack([np.full_like(z, point[0]), np.full_like(z, point[1]), z])
    return box_distances(samples, lo, hi).min(axis=0)


@pytest.mark.parametrize("point", [(0.5, 0.5, 1.0), (0.9, 0.5, 0.9), (-0.7, 0.8, 1.8), (-0.7, 0.8, 0.9),
                                   (-1.2, 0.4, 1.5), (1.5, -1.5, 0.3), (0.75, 0.75, 0.2)])
def test_column_distance_matches_dense_sampling(point):
    p = np.array(point)
    lo, hi = GEOMETRY.obstacles_lo, GEOMETRY.obstacles_hi
    exact = column_distances(p, 0.0, lo, hi)
    assert exact == pytest.approx(sampled_column_distances(p, 0.0, lo, hi), abs=3e-4)


def test_column_clearance_analytic_cases():
    # above the low box: the column passes through it
    assert column_clearance(np.array([0.5, 0.5, 1.0]), GEOMETRY, 0.0) == pytest.approx(-R)
    # 0.4 m beside the low box, nothing else near: 0.4 − r
    assert column_clearance(np.array([1.1, 0.5, 1.0]), GEOMETRY, 0.0) == pytest.approx(0.4 - R)
    # below the shelf the column ends 0.3 m under it
    assert column_clearance(np.array([-0.7, 0.8, 0.9]), GEOMETRY, 0.0) == pytest.approx(0.3 - R)
    # near a workspace wall the wall decides: x = −1.9 is 0.1 m from it, inside the inflation
    assert column_clearance(np.array([-1.9, 0.0, 1.0]), GEOMETRY, 0.0) == pytest.approx(0.1 - R)
    # vectorised over points
    many = column_clearance(np.array([[0.5, 0.5, 1.0], [1.1, 0.5, 1.0]]), GEOMETRY, 0.0)
    assert many.shape == (2,) and many[1] == pytest.approx(0.25)


def test_validate_reports_the_landing_column_of_the_braking_tails_rest():
    x0 = np.array([1.1, 0.5, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    verdict = validate((x0, 0.0, 0.05, np.zeros((12, 3))), GEOMETRY, reference_state_at_t0=None, now_s=0.0)
    assert verdict.accepted and verdict.worst[LANDING_COLUMN] == pytest.approx(0.25)
    above = np.array([0.5, 0.5, 1.0, 0, 0, 0, 0, 0, 0], float)
    verdict = validate((above, 0.0, 0.05, np.zeros((12, 3))), GEOMETRY, reference_state_at_t0=None, now_s=0.0)
    assert verdict.accepted and verdict.worst[LANDING_COLUMN] == pytest.approx(-R)   # no check: still accepted


@pytest.mark.parametrize("distance", [0.05, 0.6, 2.0, 6.0])
def test_leg_is_rest_to_rest_within_the_limit_fraction(distance):
    limits, fraction = VehicleLimits(), 0.5
    start = np.array([0.0, 0.0, 1.0])
    end = start + distance * np.array([0.6, 0.8, 0.0])
    leg = leg_trajectory(start, end, limits, fraction)
    final = leg.end_state()
    assert final[:3] == pytest.approx(end, abs=1e-9) and np.abs(final[3:]).max() < 1e-9
    assert leg.dt_s.max() <= 0.5 + 1e-12 and len(leg) % 4 == 0
    speed, accel, jerk = leg.max_speed_mps().max(), leg.max_acceleration_mps2().max(), leg.jerk_norm_mps3().max()
    assert speed <= fraction * limits.v_max_mps * (1 + 1e-9)
    assert accel <= fraction * limits.a_max_mps2 * (1 + 1e-9)
    assert jerk <= fraction * limits.j_max_mps3 * (1 + 1e-9)
    # one of the three is the binding one (the phase length is the smallest that respects them all)
    assert max(speed / limits.v_max_mps, accel / limits.a_max_mps2, jerk / limits.j_max_mps3) \
        == pytest.approx(fraction, rel=1e-9)
    lo, hi = leg.position_bounds()
    assert lo[:, 2].min() == pytest.approx(1.0) and hi[:, 2].max() == pytest.approx(1.0)     # level flight


def test_a_clear_column_lands_straight_down():
    landing, why = certify_landing(GEOMETRY, np.array([1.1, 0.5, 1.0]), 0.0)
    assert why == "" and landing.kind == "column" and landing.leg is None
    assert landing.touchdown_m == pytest.approx([1.1, 0.5, 0.0])


def test_above_a_low_box_a_certified_leg_leads_to_the_nearest_clear_column():
    start = np.array([0.5, 0.5, 1.0])
    config = LandingConfig()
    landing, why = certify_landing(GEOMETRY, start, 0.0, config=config)
    assert why == "" and landing.kind == "leg"
    assert column_clearance(landing.touchdown_m + [0, 0, 1.0], GEOMETRY, 0.0) >= config.leg_column_margin_m
    assert landing.column_clearance_m >= config.leg_column_margin_m
    # nearest: no candidate ring closer in has a column that clear
    reach = float(np.linalg.norm(landing.touchdown_m[:2] - start[:2]))
    assert reach == pytest.approx(0.2 + R + config.leg_column_margin_m, abs=config.search_step_m + 1e-9)
    leg = landing.leg
    assert leg.end_state()[:3] == pytest.approx([*landing.touchdown_m[:2], 1.0], abs=1e-9)
    verdict = validate((leg.x0[0], 0.0, float(leg.dt_s[0]), leg.jerk), GEOMETRY, reference_state_at_t0=None,
                       now_s=0.0)
    assert verdict.accepted


def test_without_legs_or_reach_there_is_no_landing_and_the_reason_says_why():
    start = np.array([0.5, 0.5, 1.0])
    landing, why = certify_landing(GEOMETRY, start, 0.0, legs=False)
    assert landing is None and "column below [0.5, 0.5, 1.0] is blocked" in why
    landing, why = certify_landing(GEOMETRY, start, 0.0, config=LandingConfig(search_radius_m=0.3))
    assert landing is None and "no certified leg" in why and "0.3 m" in why
    # a box as wide as the workspace below the vehicle (a mezzanine): nowhere to land
    floor = ValidatorGeometry(np.array([-2.0, -2.0, 0.0]), np.array([2.0, 2.0, 2.0]),
                              np.array([[-2.0, -2.0, 0.3]]), np.array([[2.0, 2.0, 0.4]]), R)
    landing, why = certify_landing(floor, np.array([0.0, 0.0, 1.0]), 0.0)
    assert landing is None and "no certified leg" in why


def test_a_leg_that_would_cross_an_obstacle_is_not_taken():
    # a table under everything west of x = 0.9 and, in the air at the flight height, a wall across the straight way
    # east (y < 0.4): the nearest clear column (1.1, 0.5) has a clear column but no certified leg
    table_lo, table_hi = np.array([-2.0, -2.0, 0.0]), np.array([0.9, 2.0, 0.4])
    wall_lo, wall_hi = np.array([0.75, -2.0, 0.9]), np.array([0.8, 0.4, 1.1])
    scene = ValidatorGeometry(np.array([-2.0, -2.0, 0.0]), np.array([2.0, 2.0, 2.0]), np.stack([table_lo, wall_lo]),
                              np.stack([table_hi, wall_hi]), R)
    start = np.array([0.5, 0.5, 1.0])
    assert column_clearance(np.array([1.1, 0.5, 1.0]), scene, 0.0) >= LandingConfig().leg_column_margin_m
    landing, why = certify_landing(scene, start, 0.0)
    assert why == "" and landing.kind == "leg"
    assert not np.allclose(landing.touchdown_m[:2], [1.1, 0.5])
    t = np.linspace(landing.leg.start_s, landing.leg.end_s, 2001)
    path = landing.leg.sample(t)[0]
    assert box_distances(path, wall_lo[None], wall_hi[None]).min() >= R - 1e-6


def test_bad_input_names_the_field():
    with pytest.raises(InputError, match="start_m"):
        certify_landing(GEOMETRY, np.array([0.0, math.nan, 1.0]), 0.0)
    with pytest.raises(InputError, match="floor_z_m"):
        certify_landing(GEOMETRY, np.array([0.0, 0.0, 1.0]), math.inf)
    with pytest.raises(InputError, match="bearings"):
        LandingConfig(bearings=0)
    with pytest.raises(InputError, match="limit_fraction"):
        LandingConfig(limit_fraction=1.5)
    with pytest.raises(InputError, match="end_m"):
        leg_trajectory(np.zeros(3), np.zeros(3), VehicleLimits(), 0.5)
