"""The main job's supervisor (hfmpc.services.supervisor through launch.run_flight): one arena flight in which every
restartable service is killed with SIGKILL in turn, from outside the stack (as a crash would: the Stack does not
know it was on purpose). Each is restarted from its warm spare, the mission completes, and the summary counts the
restarts. Asserted from the merged log of the recorder's segments and the summary."""
from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from hfmpc.common.mcap_log import is_complete, read_messages
from hfmpc.common.messages import wall_clock_ns
from fault_rig import SETPOINT_GAP_MAX_S, Fault, Recording, assert_flight_succeeded, fly
from hfmpc.services.supervisor import RestartPolicy

# The recorder first (the rest of the flight lands in its second segment), the streamer last but one: its restart
# is the one the vehicle feels (the firmware's watchdog gives 0.5 s).
KILLS = ("recorder", "field", "validator", "crazyflie", "planner")
PLANS_BETWEEN = 4
STREAMER_GAP_MAX_S = 0.5            # the firmware levels out after 0.5 s without setpoints
RESUME_WITHIN_S = 5.0               # first accepted plan after a kill (the ≤ 1.5 s target: bench/faults.py)


def kill_each_in_turn(stack, watch, log) -> None:
    after_ns = 0
    for service in KILLS:
        watch.flying_on_plans(after_ns, PLANS_BETWEEN)
        pid = stack.procs[service].pid
        start_ns = wall_clock_ns()
        os.kill(pid, signal.SIGKILL)
        watch.wait(lambda: stack.procs[service].pid != pid and stack.alive(service), f"{service} restarted")
        log.faults.append(Fault(service, "crash", start_ns, wall_clock_ns()))
        after_ns = start_ns


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return fly(tmp_path_factory.mktemp("supervised"), kill_each_in_turn, supervise=RestartPolicy())


@pytest.fixture(scope="module")
def rec(flight):
    return Recording(flight.mcap)


@pytest.mark.process
def test_the_mission_completes_despite_a_crash_of_every_restartable_service(flight):
    assert [f.service for f in flight.faults] == list(KILLS), flight.describe()
    assert_flight_succeeded(flight)
    assert flight.ok, flight.describe()
    assert flight.summary["restarts"] == {name: 1 for name in KILLS}, flight.describe()
    assert all(r["spare"] and r["exit_code"] == -signal.SIGKILL for r in flight.summary["restart_log"])
    assert set(flight.summary["exit_codes"].values()) == {0}, flight.describe()


@pytest.mark.process
def test_the_log_is_one_file_merged_from_the_recorders_segments(flight, rec):
    assert flight.summary["log_segments"] == ["flight.0.mcap", "flight.1.mcap"]
    assert is_complete(flight.mcap)
    recorder = next(f for f in flight.faults if f.service == "recorder")
    logged = np.array([t for t, _p in rec.accepted])
    assert np.all(np.diff(logged) >= 0), "the merged log is not in log-time order"
    assert (logged < recorder.start_ns).any() and (logged > recorder.end_ns).any()


@pytest.mark.process
def test_nothing_is_lost_from_the_log_across_the_recorders_death(flight, rec):
    """The standby recorder was subscribed all along and begins its segment with the seconds before the death:
    every plan the streamer flew is in the merged log, the planner's candidates and the poses keep their seq
    without a hole around the kill, and nothing is in it twice."""
    recorder = next(f for f in flight.faults if f.service == "recorder")
    second = [r.log_time_ns for r in read_messages(flight.config.log_dir / "flight.1.mcap")]
    assert min(second) < recorder.start_ns - 10 ** 9, "the standby's segment does not begin before the death"
    window = (recorder.start_ns - 2 * 10 ** 9, recorder.end_ns + 2 * 10 ** 9)
    flown = {s.plan_id for _t, s in rec.setpoints if window[0] < s.stamp_ns < window[1] and s.plan_id >= 0}
    assert flown and flown <= {p.plan_id for _t, p in rec.accepted}, flown - {p.plan_id for _t, p in rec.accepted}
    for name, items in (("candidates", rec.candidates), ("poses", rec.poses)):
        seqs = sorted(m.seq for _t, m in items if window[0] < m.stamp_ns < window[1])
        assert seqs and len(seqs) == len(set(seqs)), f"{name} twice in the merged log"
        holes = np.flatnonzero(np.diff(seqs) != 1)
        if name == "poses":     # mocap_sim drops frames on purpose (its dropout model): only a run of them is a hole
            holes = np.flatnonzero(np.diff(seqs) > 5)
        assert not len(holes), f"{name} missing around the recorder's death: after seq {[seqs[k] for k in holes]}"


@pytest.mark.process
@pytest.mark.parametrize("service", KILLS)
def test_plans_are_accepted_again_soon_after_each_crash(flight, rec, service):
    fault = next(f for f in flight.faults if f.service == service)
    after = [p.stamp_ns for _t, p in rec.accepted if p.stamp_ns > fault.start_ns]
    assert after, f"no plan accepted after the {service} crash"
    resumed_s = (min(after) - fault.start_ns) * 1e-9
    assert resumed_s <= RESUME_WITHIN_S, f"first plan {resumed_s:.2f} s after the {service} crash"
    print(f"{service}: restarted after {(fault.end_ns - fault.start_ns) * 1e-9:.2f} s, first accepted plan "
          f"{resumed_s:.2f} s after the crash")


@pytest.mark.process
def test_the_setpoint_stream_goes_on_through_every_crash(flight, rec):
    """Setpoint stamps (the streamer's ticks) in the log, the recorder's own restart included (its standby kept
    the seconds before): no gap beyond a loaded host's stall; across the streamer's restart, less than the
    firmware's watchdog."""
    streamer = next(f for f in flight.faults if f.service == "crazyflie")
    stamps = np.array(sorted(s.stamp_ns for _t, s in rec.setpoints))
    gaps = np.diff(stamps) * 1e-9
    begins = stamps[:-1]
    across_streamer = (begins >= streamer.start_ns - 20_000_000) & (begins <= streamer.end_ns + 500_000_000)
    assert gaps[across_streamer].max() < STREAMER_GAP_MAX_S, gaps[across_streamer].max()
    others = ~across_streamer
    assert gaps[others].max() < SETPOINT_GAP_MAX_S, gaps[others].max()
    print(f"setpoint gaps: {gaps[others].max() * 1e3:.1f} ms max outside the restarts, "
          f"{gaps[across_streamer].max() * 1e3:.1f} ms across the streamer's")
