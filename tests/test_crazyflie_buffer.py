"""The validated trajectory buffer: new plans replace the future from their start time; non-continuous, stale,
out-of-order and unpackable plans are refused; after the horizon the braking tail (continuous, within the vehicle
limits) and then the hold at rest (and the hold before the first plan); samples against
`hfmpc.common.trajectory.Segments.sample` and `hfmpc.common.braking.braking_tail`."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hfmpc.common.braking import BrakingConfig, braking_tail
from hfmpc.common.errors import InputError
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.messages import Trajectory
from hfmpc.common.trajectory import Segments
from hfmpc.services.crazyflie.buffer import MODES, REJECT_REASONS, BufferConfig, TrajectoryBuffer

EPOCH_NS = 1_700_000_000_000_000_000
START = np.array([0.5, 0.5, 0.8])
DT = 0.05


def ns(t_s: float) -> int:
    return EPOCH_NS + round(t_s * 1e9)


def plan(x0, t0_s, jerks, plan_id=1, source="reference", epoch_ns=EPOCH_NS) -> Trajectory:
    return Trajectory(stamp_ns=ns(t0_s), seq=plan_id, plan_id=plan_id, epoch_ns=epoch_ns, t0_ns=ns(t0_s), dt_s=DT,
                       x0=np.asarray(x0, float), jerk_mps3=np.asarray(jerks, float), committed_stages=2,
                       method="hf", solve_ms=0.5, x0_source=source)


def rest(p=START) -> np.ndarray:
    return np.concatenate([p, np.zeros(6)])


def move_x(n=12, j=2.0) -> np.ndarray:
    """Jerk sequence speeding up then slowing down along x (rest to rest for an even split)."""
    q = n // 4
    return np.array([[j, 0, 0]] * q + [[-j, 0, 0]] * (2 * q) + [[j, 0, 0]] * q)


def exact(msg: Trajectory) -> Segments:
    return Segments.from_plan(msg.x0, (msg.t0_ns - EPOCH_NS) * 1e-9, msg.dt_s, msg.jerk_mps3)


def test_before_any_plan_the_reference_holds_the_start_at_rest():
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    sample = buffer.sample(3.0)
    assert sample.mode == "hold" and sample.plan_id == -1 and np.array_equal(sample.position_m, START)
    assert not buffer.has_plan and not buffer.exhausted(3.0) and np.array_equal(buffer.state_at(3.0), rest())


def test_first_plan_waits_in_the_hold_then_is_sampled_exactly():
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    first = plan(rest(), 1.1, move_x())
    decision = buffer.offer(first, now_s=1.0)
    assert decision.accepted and decision.reason == ""
    gap = buffer.sample(1.05)
    assert gap.mode == "hold" and gap.plan_id == -1 and np.array_equal(gap.position_m, START)
    reference = exact(first)
    for t in np.linspace(1.1, reference.end_s, 37):      # up to the horizon's last instant, before the tail
        sample = buffer.sample(t)
        p, v, a, j = reference.sample(t)
        assert sample.mode == "track" and sample.plan_id == 1
        assert np.array_equal(sample.position_m, p) and np.array_equal(sample.velocity_mps, v)
        assert np.array_equal(sample.acceleration_mps2, a) and np.array_equal(sample.jerk_mps3, j)


def test_a_new_plan_replaces_the_future_from_its_start_and_keeps_the_past():
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    first = plan(rest(), 0.0, move_x(), plan_id=1)
    buffer.offer(first, now_s=0.0)
    old = exact(first)
    t1 = 2 * DT
    second = plan(buffer.state_at(t1), t1, [[0.0, 1.5, 0.0]] * 12, plan_id=2)
    assert buffer.offer(second, now_s=0.05).accepted
    new = exact(second)
    for t in (0.0, 0.03, 0.07, 0.0999):
        assert np.array_equal(buffer.sample(t).position_m, old.sample(t)[0]) and buffer.sample(t).plan_id == 1
    for t in (0.1, 0.2, 0.55, new.end_s):
        assert np.allclose(buffer.sample(t).position_m, new.sample(t)[0], atol=1e-15)
        assert buffer.sample(t).plan_id == 2
    assert buffer.end_s == pytest.approx(new.end_s)


def test_a_plan_off_the_reference_is_refused_unless_it_is_a_declared_replan():
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    buffer.offer(plan(rest(), 0.0, move_x()), now_s=0.0)
    x0 = buffer.state_at(0.1)
    x0[0] += 1e-3
    decision = buffer.offer(plan(x0, 0.1, move_x(), plan_id=2), now_s=0.05)
    assert not decision.accepted and decision.reason == "discontinuous" and "0.001" in decision.detail
    assert buffer.sample(0.3).plan_id == 1
    replan = buffer.offer(plan(x0, 0.1, move_x(), plan_id=3, source="measured"), now_s=0.05)
    assert replan.accepted and buffer.sample(0.3).plan_id == 3
    assert buffer.sample(0.1).position_m[0] == pytest.approx(x0[0])


def test_stale_plans_are_refused():
    buffer = TrajectoryBuffer(EPOCH_NS, START, BufferConfig(staleness_limit_s=0.1))
    old = buffer.offer(plan(rest(), 1.0, move_x()), now_s=1.11)
    assert not old.accepted and old.reason == "stale"
    assert buffer.offer(plan(rest(), 1.0, move_x()), now_s=1.09).accepted
    over = TrajectoryBuffer(EPOCH_NS, START, BufferConfig(staleness_limit_s=5.0))
    assert over.offer(plan(rest(), 1.0, move_x()), now_s=1.7).reason == "stale"     # horizon already over


def test_out_of_order_plans_are_refused():
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    buffer.offer(plan(rest(), 0.0, move_x(), plan_id=1), now_s=0.0)
    buffer.offer(plan(buffer.state_at(0.2), 0.2, move_x(), plan_id=3), now_s=0.1)
    late = buffer.offer(plan(buffer.state_at(0.1), 0.1, move_x(), plan_id=2), now_s=0.12)
    assert not late.accepted and late.reason == "out_of_order"
    assert buffer.sample(0.25).plan_id == 3


def test_plans_beyond_the_packet_range_are_refused():
    far = np.array([32.7, 0.0, 1.0])
    buffer = TrajectoryBuffer(EPOCH_NS, far)
    decision = buffer.offer(plan(rest(far), 0.0, [[6.0, 0.0, 0.0]] * 12), now_s=0.0)
    assert not decision.accepted and decision.reason == "out_of_range" and "32.767" in decision.detail
    with pytest.raises(InputError) as info:
        TrajectoryBuffer(EPOCH_NS, np.array([40.0, 0.0, 1.0]))
    assert info.value.field == "hold_position_m"


@pytest.mark.parametrize("jerks, fragment", [
    ([[30.0, 0.0, 0.0]] * 4, "|a| = 6.000"),          # 30 m/s³ for 0.2 s: 6 m/s², the thrust axis tilts > 30°
    ([[0.0, 0.0, -30.0]] * 4, "|a| = 6.000"),         # toward free fall
    ([[60.0, 0.0, 0.0], [-60.0, 0.0, 0.0]], "|j| = 60.000"),
])
def test_plans_that_would_leave_the_attitude_or_body_rates_undefined_are_refused(jerks, fragment):
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    decision = buffer.offer(plan(rest(), 0.0, jerks), now_s=0.0)
    assert not decision.accepted and decision.reason == "out_of_range" and fragment in decision.detail


def test_the_validated_limits_fit_easily():
    """Paper limits a_max 2.5 m/s², j_max 6 m/s³ are far inside the buffer's ranges."""
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    assert buffer.offer(plan(rest(), 0.0, [[6.0, 0.0, 0.0]] * 8 + [[-6.0, 0.0, 0.0]] * 8), now_s=0.0).accepted


CRUISE_X0 = np.concatenate([START, [0.8, 0.3, 0.0], np.zeros(3)])
CRUISE_JERKS = np.array([[1.0, 0.0, 0.0]] * 8 + [[-1.0, 0.0, 0.0]] * 4)


def cruising(plan_id=1) -> Trajectory:
    """A first plan flown at cruise speed (replanned from a measured state): it ends at ~0.96 m/s, accelerating."""
    return plan(CRUISE_X0, 0.0, CRUISE_JERKS, plan_id=plan_id, source="measured")


def test_after_the_horizon_the_reference_brakes_then_holds_where_the_tail_ends():
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    first = cruising(plan_id=7)
    buffer.offer(first, now_s=0.0)
    horizon = exact(first)
    tail = braking_tail(horizon.end_state())
    assert np.linalg.norm(horizon.end_state()[3:6]) > 0.5 and not tail.empty and tail.within_limits
    braking = tail.trajectory(horizon.end_s)
    assert buffer.end_s == horizon.end_s and buffer.rest_s == pytest.approx(braking.end_s)
    assert not buffer.exhausted(horizon.end_s) and buffer.exhausted(horizon.end_s + 0.01)
    for t in np.linspace(horizon.end_s, braking.end_s, 23)[1:-1]:
        sample = buffer.sample(t)
        p, v, a, j = braking.sample(t)
        assert sample.mode == "brake" and sample.plan_id == 7
        assert np.array_equal(sample.position_m, p) and np.array_equal(sample.velocity_mps, v)
        assert np.array_equal(sample.acceleration_mps2, a) and np.array_equal(sample.jerk_mps3, j)
    after = buffer.sample(braking.end_s + 0.3)
    assert after.mode == "hold" and after.plan_id == 7 and buffer.exhausted(braking.end_s + 0.3)
    assert np.array_equal(after.position_m, tail.rest_position_m)
    assert np.array_equal(after.velocity_mps, np.zeros(3)) and np.array_equal(after.acceleration_mps2, np.zeros(3))
    # no step: p, v, a continuous over the horizon's end and the tail's end (jerk may switch, a is linear in it)
    for t_edge in (horizon.end_s, braking.end_s):
        before, later = buffer.state_at(t_edge - 1e-7), buffer.state_at(t_edge + 1e-7)
        assert np.abs(later - before).max() < 1e-5
    np.testing.assert_allclose(buffer.state_at(braking.end_s), rest(tail.rest_position_m), atol=1e-12)


def test_the_streamed_fallback_stays_within_the_vehicle_limits():
    """Dense samples over plan, brake and hold: ‖v‖, ‖a‖ and ‖j‖ within the paper's limits (the plan's too)."""
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    first = cruising()
    buffer.offer(first, now_s=0.0)
    limits = VehicleLimits()
    samples = [buffer.sample(t) for t in np.linspace(0.0, buffer.rest_s + 0.5, 600)]
    assert {s.mode for s in samples} == set(MODES) - {"land"}      # no landing leg was flown
    for s in samples:
        assert np.linalg.norm(s.velocity_mps) <= limits.v_max_mps * (1 + 1e-9)
        assert np.linalg.norm(s.acceleration_mps2) <= limits.a_max_mps2 * (1 + 1e-9)
        assert np.linalg.norm(s.jerk_mps3) <= limits.j_max_mps3 * (1 + 1e-9)
    # from the end velocity the speed falls through the tail to rest, without a step
    speeds = np.array([np.linalg.norm(s.velocity_mps) for s in samples if s.mode == "brake"])
    assert speeds[0] > 0.9 and speeds[-1] < 0.01


def test_a_plan_resumed_during_the_brake_or_the_hold_continues_from_there():
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    buffer.offer(cruising(plan_id=7), now_s=0.0)
    horizon_end, rest_s = buffer.end_s, buffer.rest_s
    # the planner restarts mid-brake from the braking reference
    t_mid = horizon_end + 0.25
    braking_state = buffer.state_at(t_mid)
    assert np.linalg.norm(braking_state[3:6]) > 0.1
    stale_hover = rest(exact(cruising()).end_state()[:3])       # at rest where the horizon ends: not the reference
    refused = buffer.offer(plan(stale_hover, t_mid, move_x(), plan_id=8), now_s=t_mid - 0.05)
    assert not refused.accepted and refused.reason == "discontinuous"
    assert buffer.offer(plan(braking_state, t_mid, move_x(), plan_id=9), now_s=t_mid - 0.05).accepted
    assert buffer.sample(t_mid - 0.01).mode == "brake" and buffer.sample(t_mid - 0.01).plan_id == 7
    assert buffer.sample(t_mid + 0.01).mode == "track" and buffer.sample(t_mid + 0.01).plan_id == 9
    # a fresh buffer, restarted long after the tail: the gap is brake, then hold at the tail's end
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    buffer.offer(cruising(plan_id=7), now_s=0.0)
    held = buffer.sample(rest_s + 1.0).position_m
    resume_at = rest_s + 2.0
    assert buffer.offer(plan(rest(held), resume_at, move_x(), plan_id=8), now_s=resume_at - 0.05).accepted
    assert not buffer.exhausted(resume_at)
    assert buffer.sample(horizon_end + 0.1).mode == "brake" and buffer.sample(resume_at - 0.02).mode == "hold"
    gap = buffer.sample(resume_at - 0.02)
    assert gap.plan_id == 7 and np.array_equal(gap.position_m, held)
    assert buffer.sample(resume_at + 0.1).plan_id == 8 and buffer.sample(resume_at + 0.1).mode == "track"
    np.testing.assert_allclose(buffer.sample(resume_at + 0.1).position_m,
                               exact(plan(rest(held), resume_at, move_x())).sample(resume_at + 0.1)[0], atol=1e-12)


def test_a_plan_ending_at_rest_holds_its_end_without_a_tail():
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    buffer.offer(plan(rest(), 0.0, np.zeros((12, 3)), plan_id=3), now_s=0.0)
    assert buffer.rest_s == buffer.end_s == pytest.approx(0.6)
    after = buffer.sample(0.61)
    assert after.mode == "hold" and after.plan_id == 3 and np.array_equal(after.position_m, START)


def test_a_plan_whose_braking_tail_leaves_the_packet_range_is_refused():
    """At 10 m/s no tail keeps the 1.4 m/s limit; the least-violation tail needs ~18 m/s², beyond 4.9 m/s²."""
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    fast = np.concatenate([[-25.0, 0.0, 1.0], [10.0, 0.0, 0.0], np.zeros(3)])
    decision = buffer.offer(plan(fast, 0.0, np.zeros((12, 3)), source="measured"), now_s=0.0)
    assert not decision.accepted and decision.reason == "out_of_range" and "braking tail" in decision.detail
    assert "|a| = 17.8" in decision.detail
    gentle = TrajectoryBuffer(EPOCH_NS, START, BufferConfig(braking=BrakingConfig(
        limits=VehicleLimits(v_max_mps=20.0, a_max_mps2=2.0, j_max_mps3=5.0), max_stage_s=6.0)))
    assert gentle.offer(plan(fast, 0.0, np.zeros((12, 3)), source="measured"), now_s=0.0).accepted
    assert gentle.rest_s - gentle.end_s == pytest.approx(10.0, abs=0.02)             # 2T with T = v/a = 5 s


def test_a_plan_on_another_epoch_is_placed_by_its_wall_clock_start():
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    msg = plan(rest(), 2.0, move_x(), epoch_ns=EPOCH_NS - 10**12)     # mission epoch ~17 min before the buffer's
    assert buffer.offer(msg, now_s=1.95).accepted
    assert buffer.sample(1.99).mode == "hold" and buffer.sample(2.0).mode == "track"
    assert np.allclose(buffer.sample(2.3).position_m, exact(msg).sample(2.3)[0], atol=1e-12)


def test_pruning_keeps_the_recent_past_and_changes_no_sample():
    buffer = TrajectoryBuffer(EPOCH_NS, START, BufferConfig(history_s=0.5))
    t0 = 0.0
    buffer.offer(plan(rest(), t0, [[0.0, 0.0, 0.0]] * 12, plan_id=0), now_s=t0)
    for k in range(1, 40):                              # a plan every 0.1 s, like the planner
        t0 = k * 0.1
        msg = plan(buffer.state_at(t0), t0, [[0.3 * np.sin(k), 0.2, -0.1]] * 12, plan_id=k)
        assert buffer.offer(msg, now_s=t0 - 0.05).accepted
    before = [buffer.sample(t).position_m for t in np.linspace(3.5, 4.5, 16)]
    buffer.prune(4.0)
    after = [buffer.sample(t).position_m for t in np.linspace(3.5, 4.5, 16)]
    assert all(np.array_equal(a, b) for a, b in zip(before, after))
    with pytest.raises(InputError):
        buffer.sample(2.0)                              # pruned away
    assert buffer.sample(3.6).plan_id == 36


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-4.0, 4.0), st.floats(-4.0, 4.0), st.floats(-4.0, 4.0),
                          st.integers(1, 4)), min_size=1, max_size=8))
def test_the_reference_is_each_plan_from_its_start_until_the_next_one(steps):
    """A planner that starts each plan where the reference is, 1..4 stages after the previous start."""
    buffer = TrajectoryBuffer(EPOCH_NS, START, BufferConfig(history_s=100.0))
    accepted = []
    t0 = 0.0
    for k, (jx, jy, jz, advance) in enumerate(steps):
        msg = plan(buffer.state_at(t0), t0, [[jx, jy, jz]] * 6, plan_id=k)
        decision = buffer.offer(msg, now_s=t0)
        if decision.reason == "out_of_range":
            break           # random jerks pile up: a braking tail beyond what a setpoint packet can carry
        assert decision.accepted, decision
        accepted.append(msg)
        t0 += advance * DT
    for k, msg in enumerate(accepted):
        piece = exact(msg)
        until = piece.end_s if k + 1 == len(accepted) else (accepted[k + 1].t0_ns - EPOCH_NS) * 1e-9
        for t in np.linspace(piece.start_s, until, 5)[:-1]:
            assert np.allclose(buffer.sample(t).position_m, piece.sample(t)[0], atol=1e-12)
            assert buffer.sample(t).plan_id == k


def test_every_rejection_names_one_of_the_reasons():
    buffer = TrajectoryBuffer(EPOCH_NS, START)
    buffer.offer(plan(rest(), 1.0, move_x()), now_s=1.0)
    off = buffer.state_at(1.2) + 0.1
    reasons = {buffer.offer(plan(rest(), 0.5, move_x()), now_s=1.0).reason,                         # stale
               buffer.offer(plan(buffer.state_at(1.05), 1.05, move_x()), now_s=1.0).reason,          # ok
               buffer.offer(plan(buffer.state_at(1.02), 1.02, move_x()), now_s=1.03).reason,         # out of order
               buffer.offer(plan(off, 1.2, move_x()), now_s=1.1).reason,                             # discontinuous
               buffer.offer(plan(buffer.state_at(1.2), 1.2, [[0, 0, 99.0]] * 2), now_s=1.1).reason,  # out of range
               buffer.offer(plan(buffer.state_at(1.6), 1.6, move_x()), now_s=1.1).reason}            # future
    assert reasons == {""} | set(REJECT_REASONS)


def test_bad_arguments_are_refused():
    with pytest.raises(InputError):
        BufferConfig(staleness_limit_s=0.0)
    with pytest.raises(InputError):
        BufferConfig(max_acceleration_mps2=6.0)
    with pytest.raises(InputError):
        BufferConfig(max_jerk_mps3="fast")
    with pytest.raises(InputError) as info:
        BufferConfig(braking=VehicleLimits())
    assert info.value.field == "braking"
    with pytest.raises(InputError):
        TrajectoryBuffer(-1, START)
    with pytest.raises(InputError):
        TrajectoryBuffer(EPOCH_NS, START).offer("plan", 0.0)
    with pytest.raises(InputError):
        TrajectoryBuffer(EPOCH_NS, START).sample(float("nan"))


# Kernels a plan needs that are entered from Python (the others are inlined into them).
ENTRY_KERNELS = (("hfmpc.common.validate", "_stage_box_margins"), ("hfmpc.common.dynamics", "_rollout"),
                 ("hfmpc.common._braking_kernels", "_search_stage"), ("hfmpc.common.trajectory", "_batch_max"))


@pytest.mark.parametrize("warm_up", ["hfmpc.services.crazyflie.buffer:warm_up()",
                                     "hfmpc.common.envelope:warm_up_value_checks(EnvelopeConfig())"])
def test_warm_up_loads_every_kernel_a_plan_needs(warm_up):
    """In a fresh interpreter (this one has run them all): a kernel loaded lazily at the first real plan stalls the
    100 Hz tick, or the recorder's writer, for tens of ms."""
    module, call = warm_up.split(":")
    wanted = ENTRY_KERNELS[1:3] if "envelope" in module else ENTRY_KERNELS
    code = "\n".join([
        "import importlib, json",
        "from hfmpc.common.envelope import EnvelopeConfig",
        f"from {module} import {call.split('(')[0]}",
        call,
        f"print(json.dumps([len(getattr(importlib.import_module(m), k).signatures) for m, k in {list(wanted)!r}]))"])
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    counts = json.loads(done.stdout)
    assert all(counts), dict(zip((f"{m}.{k}" for m, k in wanted), counts))
