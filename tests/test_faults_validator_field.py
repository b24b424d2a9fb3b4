"""docs/architecture.md, the validator or the field service dies or stalls: one real flight of the whole stack (arena, every
service its own process) with four outages in a row — validator kill -9 then restart 1.5 s later, validator SIGSTOP
then SIGCONT 2 s later, the same for the field service. During each no plan is accepted, the planner
counts what it misses, the streamer finishes the last validated horizon, brakes along its braking tail and hovers;
after each the mission resumes, and it reaches the goal. Everything is asserted from the recorded MCAP."""
from __future__ import annotations

import numpy as np
import pytest

from fault_rig import (HOVER_TOLERANCE_M, Recording, assert_flight_succeeded, assert_hover, assert_resumed,
                       assert_token_lost_and_back, fly, kill_and_restart, stall_and_continue)

pytestmark = pytest.mark.process

FAULTS = (("validator", kill_and_restart), ("validator", stall_and_continue), ("field", kill_and_restart),
          ("field", stall_and_continue))
OUTAGES = [(service, inject.__name__.split("_")[0]) for service, inject in FAULTS]   # (service, kill | stall)


def upstream_faults(stack, watch, log) -> None:
    # Each outage carries the vehicle ~1 m on (the last horizon, then its ~0.4 m braking tail): 5 plans after each
    # resume keep the fourth one short of the goal, so that it too is followed by a resume.
    resumed_ns, plans = 0, 12
    for service, inject in FAULTS:
        watch.flying_on_plans(resumed_ns, plans)
        log.faults.append(inject(stack, service))
        resumed_ns, plans = log.faults[-1].end_ns, 5


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return fly(tmp_path_factory.mktemp("validator_field_faults"), upstream_faults)


@pytest.fixture(scope="module")
def rec(flight):
    return Recording(flight.mcap)


def test_the_flight_succeeds_despite_four_outages(flight):
    assert [(f.service, f.kind) for f in flight.faults] == OUTAGES, flight.describe()
    assert_flight_succeeded(flight)


# one planner period and a little: the last cycle that can use a plan prepared before the field went away
PREPARED_CYCLE_NS = 110_000_000


@pytest.mark.parametrize("service, kind", OUTAGES)
def test_outage_hover_then_resume(flight, rec, service, kind):
    fault = flight.fault(service, kind)
    # The cycle after a field outage begins may still publish the plan prepared before it (PlannerNode.prepare),
    # with the field's answer for exactly its points.
    grace_ns = PREPARED_CYCLE_NS if service == "field" else 10_000_000
    assert rec.accepted_between(fault.start_ns + grace_ns, fault.end_ns) == [], "a plan was accepted"
    hover = assert_hover(rec, fault)
    resumed = assert_resumed(rec, fault, hover)
    # The planner survived the outage: same mission, continuing from the reference it holds (the hover).
    assert resumed[0].epoch_ns == hover.plan.epoch_ns
    np.testing.assert_allclose(resumed[0].x0[:3], hover.position_m, atol=HOVER_TOLERANCE_M)
    lost_s, back_s = assert_token_lost_and_back(rec, fault)
    if kind == "kill":
        assert lost_s < 0.5, f"the killed {service}'s token vanished only after {lost_s:.2f} s"
    print(f"{service} {kind}: hold {hover.duration_s:.2f} s, overshoot {hover.overshoot_m * 100:.1f} cm, settled "
          f"within {hover.pose_deviation_m * 100:.1f} cm, token lost after {lost_s:.2f} s, back {back_s:.2f} s after "
          f"the restart/SIGCONT, next streamed t0 "
          f"{(resumed[0].t0_ns - fault.end_ns) * 1e-9:.2f} s")


@pytest.mark.parametrize("kind", ["kill", "stall"])
def test_validator_outage_candidates_go_unanswered_and_the_planner_says_so(flight, rec, kind):
    fault = flight.fault("validator", kind)
    # The planner keeps cycling (10 Hz) and publishing; nobody answers.
    assert len(rec.candidates_between(fault.start_ns, fault.end_ns)) >= 10
    assert rec.counter_rise("planner", "unanswered", fault.start_ns, fault.end_ns + 1_000_000_000) >= 10
    faults = [s.fault for s in rec.statuses("planner", fault.start_ns, fault.end_ns + 1_000_000_000)]
    assert any("validator silent" in f for f in faults), faults


@pytest.mark.parametrize("kind", ["kill", "stall"])
def test_field_outage_no_candidates_and_the_planner_counts_failed_queries(flight, rec, kind):
    fault = flight.fault("field", kind)
    # A planner cycle without directions yields no candidate (one with a plan prepared before the outage may still).
    assert len(rec.candidates_between(fault.start_ns + PREPARED_CYCLE_NS, fault.end_ns)) == 0
    missed = sum(rec.counter_rise("planner", name, fault.start_ns, fault.end_ns + 1_000_000_000)
                 for name in ("field_timeouts", "field_errors"))
    assert missed >= 10, missed
    faults = [s.fault for s in rec.statuses("planner", fault.start_ns, fault.end_ns + 1_000_000_000)]
    assert any("field 'main'" in f for f in faults), faults
