"""docs/architecture.md, the planner dies or stalls: one real flight of the whole stack (arena, every service its own process)
in which the planner is killed (-9) mid-flight and restarted 1.5 s later, and later stalled (SIGSTOP) for 2 s
and continued. After each outage the streamer finishes the last validated horizon and hovers; then the mission
resumes and reaches the goal. Everything is asserted from the recorded MCAP."""
from __future__ import annotations

import numpy as np
import pytest

from fault_rig import (HORIZON_S, HOVER_TOLERANCE_M, STALL_S, Recording, assert_flight_succeeded, assert_hover,
                       assert_resumed, assert_token_lost_and_back, fly, kill_and_restart, stall_and_continue)

pytestmark = pytest.mark.process


def planner_faults(stack, watch, log) -> None:
    watch.flying_on_plans(0, plans=12)
    log.faults.append(kill_and_restart(stack, "planner"))
    watch.flying_on_plans(log.faults[-1].end_ns, plans=10)
    log.faults.append(stall_and_continue(stack, "planner"))


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return fly(tmp_path_factory.mktemp("planner_faults"), planner_faults)


@pytest.fixture(scope="module")
def rec(flight):
    return Recording(flight.mcap)


def test_the_flight_succeeds_despite_both_outages(flight):
    assert [f.kind for f in flight.faults] == ["kill", "stall"], flight.describe()
    assert_flight_succeeded(flight)
    assert "killed_on_purpose" not in flight.summary, flight.describe()     # the killed planner was restarted


def test_no_candidate_while_the_planner_is_away(flight, rec):
    for fault in flight.faults:
        assert rec.candidates_between(fault.start_ns + 10_000_000, fault.end_ns) == [], fault


def test_kill_hover_then_restart_from_the_measured_pose_at_rest(flight, rec):
    fault = flight.fault("planner", "kill")
    hover = assert_hover(rec, fault)
    lost_s, back_s = assert_token_lost_and_back(rec, fault)
    assert lost_s < 0.5, f"the killed planner's token vanished only after {lost_s:.2f} s"
    resumed = assert_resumed(rec, fault, hover)
    first = resumed[0]
    assert first.epoch_ns > fault.end_ns, "the first plan after the restart is not from the new planner"
    assert first.x0_source == "measured"
    assert not first.x0[3:].any(), f"not at rest: {first.x0[3:]}"
    assert np.linalg.norm(first.x0[:3] - hover.position_m) <= HOVER_TOLERANCE_M
    print(f"planner kill: hold {hover.duration_s:.2f} s, overshoot {hover.overshoot_m * 100:.1f} cm, settled "
          f"within {hover.pose_deviation_m * 100:.1f} cm, "
          f"restart -> alive {back_s:.2f} s, first plan t0 "
          f"{(first.t0_ns - fault.end_ns) * 1e-9:.2f} s")


def test_stall_hover_then_continue_the_same_mission(flight, rec):
    fault = flight.fault("planner", "stall")
    hover = assert_hover(rec, fault)
    lost_s, back_s = assert_token_lost_and_back(rec, fault)     # the 1 s lease: peers saw the stall
    resumed = assert_resumed(rec, fault, hover)
    # The continued process keeps its mission: same epoch, and it continues from the reference it holds.
    before = rec.accepted_between(0, fault.start_ns)[-1]
    assert resumed[0].epoch_ns == before.epoch_ns
    np.testing.assert_allclose(resumed[0].x0[:3], hover.position_m, atol=HOVER_TOLERANCE_M)
    assert hover.duration_s >= STALL_S - HORIZON_S - 0.2
    print(f"planner stall: hold {hover.duration_s:.2f} s, overshoot {hover.overshoot_m * 100:.1f} cm, settled "
          f"within {hover.pose_deviation_m * 100:.1f} cm, "
          f"token lost after {lost_s:.2f} s, back {back_s:.2f} s after SIGCONT, next t0 "
          f"{(resumed[0].t0_ns - fault.end_ns) * 1e-9:.2f} s after it")
