"""The planner core: initial state, nominal shift, obstacle half-spaces (against hfmpc.common.geometry and a sampled
reference), input validation, a property test of every solved plan in continuous time, and closed loops of
plan → commit 2 stages with analytic direction fields (free space, walls, goal)."""
import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from hfmpc.common.dynamics import rollout, stage_control_points, step
from hfmpc.common.errors import InputError
from hfmpc.common.geometry import box_distances, supporting_halfspace
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.scene import GoalRegion, Scene, Vehicle
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.core import PlannerCore, select_initial_state, shifted_jerks
from hfmpc.services.planner.halfspaces import box_support, hull_box_separation, stage_halfspaces
from hfmpc.services.planner.polytope import inscribed_ball_polytope

LIMITS = VehicleLimits()
R = 0.15                                            # inflation of the test scenes (0.10 body + 0.05 margin)
# A time limit makes outcomes depend on machine load; tests keep only the (deterministic) iteration cap.
CONFIG = PlannerConfig(osqp_time_limit_s=1.0)


def make_scene(obstacles=(), ws_min=(0.0, -3.0, 0.0), ws_max=(30.0, 3.0, 3.0), goal=(29.0, 0.0, 1.5),
               goal_radius=0.3) -> Scene:
    lo = np.array([o[0] for o in obstacles], dtype=float).reshape(-1, 3)
    hi = np.array([o[1] for o in obstacles], dtype=float).reshape(-1, 3)
    return Scene(name="test", workspace_min=np.array(ws_min, float), workspace_max=np.array(ws_max, float),
                 vehicle=Vehicle(0.10, 0.05), resolution=0.1, goal=GoalRegion(np.array(goal, float), goal_radius),
                 obstacle_names=tuple(f"box{i}" for i in range(len(lo))), obstacles_lo=lo, obstacles_hi=hi,
                 starts=np.zeros((1, 3)))


def constant(direction):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    return lambda points: np.tile(d, (len(points), 1))


def toward(target):
    target = np.asarray(target, float)

    def directions(points):
        gap = target - points
        norm = np.linalg.norm(gap, axis=1, keepdims=True)
        return np.where(norm > 1e-9, gap / np.maximum(norm, 1e-300), 0.0)
    return directions


def fly(core, x0, directions_fn, cycles):
    """plan → commit the first 2 stages, `cycles` times; every cycle must yield a candidate. Returns the
    committed segments (start states, jerks) and the plan results."""
    x, prev, applied = np.asarray(x0, float), None, None
    starts, jerks, results = [], [], []
    for _ in range(cycles):
        result = core.plan(x, prev, applied, directions_fn)
        assert result.ok, result.status
        results.append(result)
        committed = result.jerks[:2]
        states = rollout(x, committed, core.config.dt_s)
        starts.extend(states[:2])
        jerks.extend(committed)
        x, prev, applied = states[-1], result.jerks, committed[-1]
    return np.array(starts), np.array(jerks), results


def dense(starts, jerks, dt=0.05, samples=25):
    """States sampled densely inside every constant-jerk stage, in time order: (stages * samples, 9)."""
    t = np.linspace(0.0, dt, samples)[None, :, None]
    return step(starts[:, None], jerks[:, None], t).reshape(-1, 9)


# ---------------------------------------------------------------------------------------------------- step 1, 2

def test_initial_state_is_the_reference_unless_the_measurement_deviates():
    reference = np.r_[1.0, 2.0, 1.0, 0.5, 0.0, 0.0, 0.1, 0.0, 0.0]
    near = reference + np.r_[0.1, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0]
    far = reference + np.r_[0.0, 0.12, 0.12, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    chosen = select_initial_state(reference, near, 0.15)
    assert chosen.source == "reference" and chosen.deviation_m == pytest.approx(0.1)
    np.testing.assert_array_equal(chosen.state, reference)
    chosen = select_initial_state(reference, far, 0.15)
    assert chosen.source == "measured" and chosen.deviation_m == pytest.approx(0.12 * np.sqrt(2))
    np.testing.assert_array_equal(chosen.state, far)
    with pytest.raises(InputError) as err:
        select_initial_state(reference, far[:3], 0.15)
    assert err.value.field == "measured_state"
    with pytest.raises(InputError) as err:
        select_initial_state(reference, far, 0.0)
    assert err.value.field == "threshold_m"


def test_shifted_jerks():
    previous = np.arange(36, dtype=float).reshape(12, 3)
    shifted = shifted_jerks(previous, 2, 12)
    np.testing.assert_array_equal(shifted[:10], previous[2:])
    np.testing.assert_array_equal(shifted[10:], [previous[-1], previous[-1]])
    np.testing.assert_array_equal(shifted_jerks(None, 2, 12), np.zeros((12, 3)))
    with pytest.raises(InputError) as err:
        shifted_jerks(previous[:5], 2, 12)
    assert err.value.field == "prev_jerks"


# ---------------------------------------------------------------------------------------------------- half-spaces

def reference_hull_box_distance(points, lo, hi, steps=40):
    """Slow and obviously an upper bound converging to the distance: a barycentric grid over the hull."""
    grid = [(i, j, k) for i in range(steps + 1) for j in range(steps + 1 - i) for k in range(steps + 1 - i - j)]
    weights = np.array([(i, j, k, steps - i - j - k) for i, j, k in grid], float)[:, :len(points)] / steps
    weights /= weights.sum(axis=1, keepdims=True)
    return box_distances(weights @ points, lo[None], hi[None]).min()


def test_point_hulls_give_common_geometry_supporting_halfspaces():
    rng = np.random.default_rng(5)
    lo = rng.uniform(-1, 0, (200, 3))
    hi = lo + rng.uniform(0.05, 1.0, (200, 3))
    points = rng.uniform(-2, 2, (200, 1, 3))
    outside = box_distances(points[:, 0], lo, hi).diagonal() > 1e-6
    points, lo, hi = points[outside], lo[outside], hi[outside]
    distance, normal, witness = hull_box_separation(points, lo, hi)
    np.testing.assert_allclose(distance, box_distances(points[:, 0], lo, hi).diagonal(), atol=1e-12)
    np.testing.assert_allclose(witness, points[:, 0])
    for m in range(len(points)):
        n_ref, b_ref = supporting_halfspace(points[m, 0], lo[m], hi[m], R)
        np.testing.assert_allclose(normal[m], n_ref, atol=1e-9)
        assert box_support(normal[m], lo[m], hi[m]) + R == pytest.approx(b_ref, abs=1e-9)


def test_stage_hull_separation_is_certified_and_matches_the_sampled_reference():
    rng = np.random.default_rng(9)
    m = 60
    points = rng.normal(size=(m, 4, 3)) * rng.uniform(0.02, 0.3, (m, 1, 1)) + rng.uniform(-1.5, 1.5, (m, 1, 3))
    lo = rng.uniform(-0.6, 0.0, (m, 3))
    hi = lo + rng.uniform(0.1, 0.6, (m, 3))
    distance, normal, witness = hull_box_separation(points, lo, hi)
    separated = distance > 0
    assert separated.sum() > 40
    # Lower bound: the plane separates every control point from the box by `distance` (weak duality) ...
    gap = np.einsum("ma,mpa->mp", normal, points).min(axis=1) - box_support(normal, lo, hi)
    np.testing.assert_allclose(gap[separated], distance[separated], atol=1e-9)
    # ... upper bound: the witness is a point of the hull at exactly that distance.
    witness_distance = np.array([box_distances(witness[i], lo[i:i + 1], hi[i:i + 1])[0] for i in range(m)])
    np.testing.assert_allclose(witness_distance[separated], distance[separated], atol=1e-12)
    for i in np.flatnonzero(separated)[:15]:
        sampled = reference_hull_box_distance(points[i], lo[i], hi[i])
        spread = np.ptp(points[i], axis=0).max()
        assert distance[i] <= sampled + 1e-12
        assert sampled - distance[i] <= spread / 40 * 2


def test_intersecting_hull_gets_the_shallowest_face():
    lo, hi = np.zeros((1, 3)), np.array([[1.0, 2.0, 3.0]])
    points = np.array([[[0.9, 1.0, 1.5], [1.3, 1.0, 1.5], [0.9, 1.1, 1.6]]])   # centroid 0.1 behind +x face
    distance, normal, _ = hull_box_separation(points, lo, hi)
    assert distance[0] == 0.0
    np.testing.assert_array_equal(normal[0], [1.0, 0.0, 0.0])


def test_stage_halfspaces_take_the_nearest_boxes_and_count_the_rest():
    cps = np.tile(np.array([[0.0, 0.0, 1.0], [0.01, 0.0, 1.0], [0.02, 0.0, 1.0], [0.03, 0.0, 1.0]]), (3, 1, 1))
    cps[1] += [5.0, 0.0, 0.0]                                       # stage 1 is far from everything
    lo = np.array([[0.0, 0.5, 0.0], [0.0, -0.9, 0.0], [-1.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    hi = np.array([[0.1, 1.0, 2.0], [0.1, -0.6, 2.0], [-0.4, 0.1, 2.0], [0.1, 3.5, 2.0]])
    hs = stage_halfspaces(cps, lo, hi, R, search_radius_m=1.0, reach_m=0.6, slots=2)
    # stage 0: boxes at 0.4 (x-gap from the -x box), 0.5 (+y), 0.6 (-y), 3.0 (beyond the search radius)
    np.testing.assert_array_equal(hs.obstacle[0], [2, 0])
    np.testing.assert_allclose(hs.distance_m[0], [0.4, 0.5])
    np.testing.assert_allclose(hs.normals[0], [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(hs.offsets[0], [-0.4 + R, -0.5 + R])
    assert not hs.active[1].any() and np.all(hs.obstacle[1] == -1)
    assert hs.unconstrained == 2                                    # box 1 (0.6 m) in stages 0 and 2: no slot left
    assert np.all(np.einsum("ska,spa->skp", hs.normals, cps)[hs.active] >= (hs.offsets[hs.active] - R)[:, None])


# ---------------------------------------------------------------------------------------------------- validation

def test_inputs_are_validated():
    core = PlannerCore(CONFIG, LIMITS, make_scene())
    x0 = np.r_[1.0, 0.0, 1.5, 0, 0, 0, 0, 0, 0]
    cases = [
        (dict(x0=x0[:6]), "x0"),
        (dict(x0=np.r_[np.nan, x0[1:]]), "x0"),
        (dict(prev_jerks=np.zeros((3, 3))), "prev_jerks"),
        (dict(prev_applied_jerk=np.zeros(2)), "prev_applied_jerk"),
        (dict(directions_fn=lambda p: np.ones((len(p) - 1, 3))), "directions"),
        (dict(directions_fn=lambda p: np.full((len(p), 3), np.inf)), "directions"),
        (dict(directions_fn=lambda p: np.tile([0.5, 0.0, 0.0], (len(p), 1))), "directions[0]"),
    ]
    for overrides, field in cases:
        args = dict(x0=x0, prev_jerks=None, prev_applied_jerk=None, directions_fn=constant([1, 0, 0]))
        args.update(overrides)
        with pytest.raises(InputError) as err:
            core.plan(**args)
        assert err.value.field == field
    with pytest.raises(InputError) as err:
        PlannerCore(PlannerConfig(obstacle_search_radius_m=0.5), LIMITS, make_scene())
    assert err.value.field == "obstacle_search_radius_m"
    with pytest.raises(InputError) as err:
        PlannerCore(CONFIG, LIMITS, make_scene(ws_max=(0.2, 3.0, 3.0)))
    assert err.value.field == "scene.workspace"


def test_nominal_is_the_previous_plan_shifted_and_directions_are_queried_on_it():
    core = PlannerCore(CONFIG, LIMITS, make_scene())
    queried = []

    def recording(points):
        queried.append(points.copy())
        return constant([1, 0.2, 0])(points)

    first = core.plan(np.r_[1.0, 0.0, 1.5, 0, 0, 0, 0, 0, 0], None, None, recording)
    np.testing.assert_array_equal(first.nominal_jerks, np.zeros((12, 3)))
    second = core.plan(first.states[2], first.jerks, first.jerks[1], recording)
    np.testing.assert_array_equal(second.nominal_jerks[:10], first.jerks[2:])
    np.testing.assert_array_equal(second.nominal_jerks[10:], [first.jerks[-1]] * 2)
    np.testing.assert_allclose(second.nominal_states, rollout(first.states[2], second.nominal_jerks, 0.05),
                               atol=1e-12)
    np.testing.assert_allclose(second.nominal_states[:11], first.states[2:], atol=1e-12)
    np.testing.assert_array_equal(queried[1], second.nominal_states[1:, 0:3])


# ---------------------------------------------------------------------------------------------------- property

PROPERTY_SCENE = make_scene(obstacles=[((2.0, -0.5, 0.0), (2.3, 0.2, 3.0)),       # pillar
                                       ((3.5, -2.0, 0.0), (4.5, 2.0, 0.8)),       # low beam
                                       ((1.0, 0.8, 1.0), (1.4, 1.2, 1.6))],       # floating box
                            ws_max=(6.0, 2.0, 3.0), goal=(5.5, 0.0, 1.5))
PROPERTY_CORE = PlannerCore(CONFIG, LIMITS, PROPERTY_SCENE)
# Outcomes without a candidate that random (often hopeless) starts may legitimately have; a re-check failure
# ("constraint_violation") or an infeasible start would mean the margins or the sampling are wrong.
NO_CANDIDATE = {"primal_infeasible", "primal_infeasible_inaccurate", "maximum_iterations_reached",
                "run_time_limit_reached", "infeasible_trust_region", "screening_unresolved", "inaccurate_rejected"}


def vector(norm_max):
    return st.tuples(*[st.floats(-1, 1)] * 3).map(np.array).map(
        lambda v: v * norm_max / max(1.0, np.linalg.norm(v) * np.sqrt(3)))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(box=st.integers(0, 2), where=st.tuples(*[st.floats(0, 1)] * 3).map(np.array),
       clearance=st.floats(R + 0.05, R + 0.35), velocity=vector(0.9), acceleration=vector(1.5),
       seed=st.integers(0, 2 ** 32 - 1), guidance=st.sampled_from(["at the box", "random", "none"]),
       random_direction=vector(1.0), rush=st.floats(0.0, 0.9))
def test_every_solved_plan_keeps_the_limits_and_the_half_spaces_in_continuous_time(
        box, where, clearance, velocity, acceleration, seed, guidance, random_direction, rush):
    """Starts at a given clearance from one obstacle, often moving and guided toward it."""
    scene, core = PROPERTY_SCENE, PROPERTY_CORE
    lo, hi = scene.obstacles_lo[box], scene.obstacles_hi[box]
    free_lo, free_hi = scene.workspace_min + R + 0.1, scene.workspace_max - R - 0.1
    position = free_lo + where * (free_hi - free_lo)
    away = position - np.clip(position, lo, hi)
    assume(np.linalg.norm(away) > 1e-6)
    position = np.clip(position, lo, hi) + away / np.linalg.norm(away) * clearance
    assume(np.all(position >= free_lo) and np.all(position <= free_hi))
    assume(box_distances(position, scene.obstacles_lo, scene.obstacles_hi).min() >= R + 0.05)
    toward_box = np.clip(position, lo, hi) - position
    toward_box /= np.linalg.norm(toward_box)
    velocity = velocity * (1 - rush) + rush * toward_box           # |v| <= 0.9 either way
    rng = np.random.default_rng(seed)
    prev = rng.normal(size=(12, 3))
    prev *= rng.uniform(0, 3.5) / np.maximum(np.linalg.norm(prev, axis=1, keepdims=True), 1.0)
    if guidance == "at the box":
        directions_fn = constant(toward_box)
    elif guidance == "random" and np.linalg.norm(random_direction) > 1e-3:
        directions_fn = constant(random_direction)
    else:
        directions_fn = lambda points: np.zeros_like(points)        # noqa: E731 (no guidance)
    x0 = np.concatenate([position, velocity, acceleration])
    result = core.plan(x0, prev, prev[1], directions_fn)
    event(result.status)
    if not result.ok:
        assert result.status in NO_CANDIDATE
        return
    pos, vel, acc = stage_control_points(result.states[:-1], result.jerks, 0.05)
    for points, limit in ((vel, LIMITS.v_max_mps), (acc, LIMITS.a_max_mps2), (result.jerks, LIMITS.j_max_mps3)):
        poly = inscribed_ball_polytope(limit)
        assert np.all(points[..., None, :] @ poly.normals.T <= poly.offsets + 1e-9)
    samples = dense(result.states[:-1], result.jerks)
    assert np.linalg.norm(samples[:, 3:6], axis=1).max() <= LIMITS.v_max_mps
    assert np.linalg.norm(samples[:, 6:9], axis=1).max() <= LIMITS.a_max_mps2
    assert np.linalg.norm(result.jerks, axis=1).max() <= LIMITS.j_max_mps3
    hs = result.halfspaces
    slack = np.einsum("ska,spa->skp", hs.normals, pos) - hs.offsets[..., None]
    active_slack = slack[np.broadcast_to(hs.active[..., None], slack.shape)]
    assert np.all(active_slack >= 0.0)
    event(f"a half-space binds: {active_slack.min() < 0.01}")
    if hs.unconstrained == 0:
        gaps = box_distances(samples[:, 0:3], scene.obstacles_lo, scene.obstacles_hi)
        assert gaps.min() >= R
    assert np.all(samples[:, 0:3] >= scene.workspace_min + R) and np.all(samples[:, 0:3] <= scene.workspace_max - R)


def test_random_feasible_cycles_are_mostly_solved():
    """The property test above only checks what is solved: make sure that is most of it."""
    rng = np.random.default_rng(21)
    scene, core, solved = PROPERTY_SCENE, PROPERTY_CORE, 0
    for _ in range(30):
        while True:
            position = rng.uniform([0.4, -1.6, 0.4], [5.6, 1.6, 2.6])
            if box_distances(position, scene.obstacles_lo, scene.obstacles_hi).min() >= R + 0.12:
                break
        velocity = rng.normal(size=3)
        velocity *= rng.uniform(0, 0.9) / np.linalg.norm(velocity)
        x0 = np.concatenate([position, velocity, np.zeros(3)])
        solved += core.plan(x0, None, None, constant(rng.normal(size=3))).ok
    assert solved >= 24


# ---------------------------------------------------------------------------------------------------- closed loops

def test_free_space_accelerates_to_cruise_along_the_direction_and_transverse_velocity_decays():
    d = np.array([1.0, 0.3, 0.1]) / np.linalg.norm([1.0, 0.3, 0.1])
    core = PlannerCore(CONFIG, LIMITS, make_scene())
    transverse0 = np.cross(d, [0.0, 0.0, 1.0])
    transverse0 /= np.linalg.norm(transverse0)
    x0 = np.r_[1.0, -1.0, 1.2, 0.4 * transverse0, 0.0, 0.0, 0.0]
    starts, jerks, _ = fly(core, x0, constant(d), 60)
    velocity = starts[:, 3:6]
    along = velocity @ d
    transverse = np.linalg.norm(velocity - along[:, None] * d, axis=1)
    assert np.all(np.diff(along[:16]) > 0)                          # the first 0.8 s: speeding up along d
    assert abs(along[-1] - 0.95) < 0.01
    assert transverse[0] == pytest.approx(0.4) and transverse[-20:].max() < 0.01
    assert transverse[40] < 0.5 * transverse[0]
    samples = dense(starts, jerks)
    assert np.linalg.norm(samples[:, 3:6], axis=1).max() <= LIMITS.v_max_mps


@pytest.mark.parametrize("start_y, direction, cycles", [(0.2, (1.0, -0.25, 0.0), 80), (1.5, (0.0, -1.0, 0.0), 60)])
def test_near_a_wall_the_plan_keeps_out_of_the_inflated_obstacle(start_y, direction, cycles):
    """A wall at y = -1: guidance slanted into it (slide along) or straight at it (brake from cruise, stop at it).
    (Head-on while still accelerating within ~1 m the 0.6 s horizon cannot always stop: no candidate then.)"""
    wall = ((2.0, -3.0, 0.0), (12.0, -1.0, 3.0))
    scene = make_scene(obstacles=[wall])
    core = PlannerCore(CONFIG, LIMITS, scene)
    starts, jerks, _ = fly(core, np.r_[2.5, start_y, 1.5, 0, 0, 0, 0, 0, 0], constant(direction), cycles)
    samples = dense(starts, jerks)
    gaps = box_distances(samples[:, 0:3], scene.obstacles_lo, scene.obstacles_hi)[:, 0]
    assert gaps.min() >= R
    assert gaps.min() < R + 0.01                                    # it was pressed against the boundary
    assert np.linalg.norm(samples[:, 3:6], axis=1).max() <= LIMITS.v_max_mps


def test_near_the_goal_it_slows_and_stops_inside_the_goal_region():
    goal = np.array([4.0, 0.5, 1.5])
    scene = make_scene(goal=goal, obstacles=[((2.0, -0.2, 0.0), (2.3, 0.3, 3.0))])
    core = PlannerCore(CONFIG, LIMITS, scene)
    starts, jerks, results = fly(core, np.r_[0.5, 0.0, 1.2, 0, 0, 0, 0, 0, 0], toward(goal), 120)
    samples = dense(starts, jerks)
    distance = np.linalg.norm(samples[:, 0:3] - goal, axis=1)
    speed = np.linalg.norm(samples[:, 3:6], axis=1)
    assert speed.max() > 0.9                                        # it did cruise on the way
    inside = np.flatnonzero(distance <= 0.3)
    assert len(inside) > 0
    after = slice(inside[0], None)
    assert np.all(distance[after] <= 0.3)                           # and stayed in once there
    assert speed[-1] < 0.01 and np.linalg.norm(samples[-1, 6:9]) < 0.05
    # the success rule (docs/reference.md): speed <= 0.3 and |a| <= 0.5 for 0.3 s inside the region
    settled = np.flatnonzero((distance <= 0.3) & (speed <= 0.3) & (np.linalg.norm(samples[:, 6:9], axis=1) <= 0.5))
    assert len(settled) * 0.05 / 25 >= 0.3
    assert box_distances(samples[:, 0:3], scene.obstacles_lo, scene.obstacles_hi).min() >= R
    assert results[-1].terminal_weight == 1.0 and np.all(results[-1].speeds_mps == 0.0)


def test_without_guidance_it_brakes_to_rest():
    core = PlannerCore(CONFIG, LIMITS, make_scene())
    starts, jerks, results = fly(core, np.r_[5.0, 0.0, 1.5, 0.9, 0.2, 0.0, 0.5, 0.0, 0.0],
                                 lambda p: np.zeros_like(p), 30)
    assert np.all(np.isfinite(starts))
    speed = np.linalg.norm(starts[:, 3:6], axis=1)
    assert speed[-1] < 0.01 and speed[0] > 0.9
    assert np.all(results[0].directions == 0.0)


def test_a_start_resting_on_an_inflated_boundary_is_infeasible_until_unstuck():
    """A certified braking tail may rest at distance r from a box, inside the QP's tightened plane: every plan is
    infeasible from there unless the planes the start breaks are loosened (PlannerCore.plan unstick)."""
    wall = ((10.0, -3.0, 0.0), (10.5, 3.0, 3.0))
    scene = make_scene(obstacles=[wall])
    core = PlannerCore(CONFIG, LIMITS, scene)
    beyond_m = 0.0004                                               # beyond r, inside the 1 mm margin
    x0 = np.r_[10.0 - R - beyond_m, 0.0, 1.5, 0, 0, 0, 0, 0, 0]
    away = constant(np.array([-0.6, 0.8, 0.0]))
    assert not core.plan(x0, None, None, away).ok
    result = core.plan(x0, None, None, away, unstick=True)
    assert result.ok, result.status
    states = rollout(x0, result.jerks, CONFIG.dt_s)
    samples = dense(states[:-1], result.jerks)
    gaps = box_distances(samples[:, 0:3], scene.obstacles_lo, scene.obstacles_hi)[:, 0]
    assert gaps.min() >= R + beyond_m - 5 * CONFIG.position_margin_m      # no deeper than the loosening allows
    assert samples[-1, 0] < x0[0]                                         # and away from the wall


def test_a_start_held_against_a_wall_that_appeared_is_unstuck():
    """Measured in a process-level flight (tests/test_map_flight.py): a wall appeared across the arena's north
    corridor, the vehicle came to rest 0.9 mm short of its inflated face, and from there every plan on the new
    map's field failed, unstuck or not, for a minute: the start met the tightened plane all but exactly (OSQP ended
    inaccurate at its cap). Loosening the planes it all but meets too frees it."""
    from hfmpc.common.resources import shipped_scene
    from hfmpc.common.scene import load_scene
    from hfmpc.services.field.build import build_field
    arena = load_scene(shipped_scene("arena"))
    lo, hi = np.array([-1.53563879, 0.94726134, 0.0]), np.array([-0.73563879, 1.04726134, 1.20873216])
    scene = dataclasses.replace(arena, obstacle_names=(*arena.obstacle_names, "wall"),
                                obstacles_lo=np.vstack([arena.obstacles_lo, lo]),
                                obstacles_hi=np.vstack([arena.obstacles_hi, hi]))
    field = build_field(scene, "harmonic")
    core = PlannerCore(CONFIG, LIMITS, scene)
    x0 = np.r_[-1.0699, 0.7961, 0.999, 0, 0, 0, 0, 0, 0]
    assert not core.plan(x0, None, None, field.directions).ok
    result = core.plan(x0, None, None, field.directions, unstick=True)
    assert result.ok, result.status
    samples = dense(rollout(x0, result.jerks, CONFIG.dt_s)[:-1], result.jerks)
    gaps = box_distances(samples[:, 0:3], scene.obstacles_lo, scene.obstacles_hi).min(axis=1)
    assert gaps.min() >= R + 0.0009 - 5 * CONFIG.position_margin_m
