"""docs/architecture.md, the vehicle side and the log: one real flight of the whole stack (arena, every service its own
process) with a witness recorder (a second `hfmpc.services.recorder` process) next to the stack's own.
1. Mid-flight the streamer (crazyflie) is killed (-9) and a prepared spare takes over within 0.5 s: streaming
   resumes before the simulated firmware's watchdog levels out, and the mission goes on.
2. Later the stack's recorder is killed (-9) mid-flight: its file reads back up to ≤ 1 s before the kill, and
   holds everything the witness recorded until then.
3. After the mission has completed (the goal is reached) the streamer is killed for good while the vehicle hovers:
   mocap_sim's Status shows the level-out after 0.5 s and the motors cut after 2 s; the vehicle drops.
Everything after the recorder kill is asserted from the witness's log."""
from __future__ import annotations

import numpy as np
import pytest

from hfmpc.common.mcap_log import is_complete
from hfmpc.common.messages import Message, wall_clock_ns
from fault_rig import SETPOINT_GAP_MAX_S, Fault, Recording, WitnessRecorder, fly
from hfmpc.services.flight_summary import flight_summary

pytestmark = pytest.mark.process

WATCHDOG_LEVEL_OUT_S, WATCHDOG_MOTORS_OFF_S = 0.5, 2.0      # the firmware's (and mocap_sim's) supervisor
WATCHDOG_LATE_S = 0.4           # a loaded core may delay the simulator's tick and its Status that much
RECORDER_LOSS_S = 1.0           # docs/architecture.md: a killed recorder loses at most this much


def prepare(stack, watch, log) -> None:
    """Before the mission starts (a standby process takes seconds to get ready on a loaded machine, longer than a
    part of the arena flight): the spare streamer and the witness recorder, recording."""
    witness = WitnessRecorder(stack.config, stack.config.log_dir / "witness.mcap")
    log.notes["witness_process"], log.notes["witness"] = witness, witness.out
    stack.prepare_spare("crazyflie")
    try:
        witness.wait_recording(watch)
    except BaseException:
        witness.stop()
        raise


def vehicle_faults(stack, watch, log) -> None:
    witness = log.notes.pop("witness_process")
    try:
        log.notes["witness_ready_ns"] = wall_clock_ns()

        watch.flying_on_plans(log.notes["witness_ready_ns"], plans=10)
        start_ns = wall_clock_ns()
        stack.kill("crazyflie")
        end_ns = wall_clock_ns()
        stack.swap_in_spare("crazyflie")
        log.faults.append(Fault("crazyflie", "swap", start_ns, end_ns))

        watch.flying_on_plans(end_ns, plans=15)
        log.notes["recorder_kill_ns"] = wall_clock_ns()
        stack.kill("recorder")
        log.faults.append(Fault("recorder", "kill_only", log.notes["recorder_kill_ns"], None))

        watch.wait(lambda: watch.counter("planner", "missions_completed") > 0, "the mission to complete")
        log.notes["mission_complete_ns"] = wall_clock_ns()
        watch.wait(lambda: wall_clock_ns() > log.notes["mission_complete_ns"] + 1_000_000_000, "a hover at the goal")
        log.faults.append(Fault("crazyflie", "kill_only", wall_clock_ns(), None))
        stack.kill("crazyflie")
        watch.wait(lambda: watch.status("mocap_sim") is not None and watch.status("mocap_sim").state == "fault",
                   "mocap_sim to report the vehicle locked on the floor")
        locked_ns = wall_clock_ns()
        watch.wait(lambda: wall_clock_ns() > locked_ns + 500_000_000, "poses of the vehicle on the floor")
    finally:
        log.notes["witness_exit"] = witness.stop()


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    flight = fly(tmp_path_factory.mktemp("vehicle_faults"), vehicle_faults, before_planner=prepare)
    if "witness_process" in flight.notes:       # the script never ran
        flight.notes["witness_exit"] = flight.notes.pop("witness_process").stop()
    return flight


@pytest.fixture(scope="module")
def witness(flight):
    assert flight.notes.get("witness_exit") == 0, flight.describe()
    return Recording(flight.notes["witness"])


def test_the_mission_completes_despite_the_streamer_restart_and_the_lost_recorder(flight, witness):
    assert [(f.service, f.kind) for f in flight.faults] == [
        ("crazyflie", "swap"), ("recorder", "kill_only"), ("crazyflie", "kill_only")], flight.describe()
    assert flight.summary["killed_on_purpose"] == ["crazyflie", "recorder"], flight.describe()
    summary = flight_summary(flight.notes["witness"], flight.config.scene)
    assert summary["success"] is True and summary["collision"] is False, summary
    assert summary["missions_completed"] == 1


def test_a_spare_streamer_takes_over_before_the_watchdog_levels_out(flight, witness):
    swap = flight.fault("crazyflie", "swap")
    before = [s for _t, s in witness.setpoints if s.stamp_ns < swap.start_ns]
    after = [s for _t, s in witness.setpoints if s.stamp_ns > swap.start_ns]
    assert before and after
    gap_s = (after[0].stamp_ns - before[-1].stamp_ns) * 1e-9
    assert gap_s < WATCHDOG_LEVEL_OUT_S, f"no setpoint for {gap_s:.3f} s"
    # The new streamer holds where it finds the vehicle, then flies plans replanned from there.
    assert after[0].mode == "hold" and after[0].plan_id == -1
    tracked = [s for s in after if s.mode == "track"]
    assert tracked, "the restarted streamer never flew a plan"
    resumed_plan = witness.plan(tracked[0].plan_id)
    assert resumed_plan.x0_source == "measured"
    # mocap_sim never saw the watchdog fire before the deliberate kill at the end.
    end = flight.fault("crazyflie", "kill_only").start_ns
    statuses = witness.statuses("mocap_sim", 0, end)
    assert statuses and all(s.state == "ok" for s in statuses), {s.state + s.fault for s in statuses}
    assert statuses[-1].counters.get("entered_level_out", 0) == 0
    restarted = witness.statuses("crazyflie", swap.end_ns, end)
    assert restarted and restarted[-1].counters.get("resumed_in_flight") == 1
    gaps_s = np.diff([s.stamp_ns for s in after if s.stamp_ns < end]) * 1e-9
    assert gaps_s.max() < SETPOINT_GAP_MAX_S
    print(f"crazyflie kill -> spare: setpoint gap {gap_s * 1e3:.0f} ms; first tracked plan "
          f"{(tracked[0].stamp_ns - swap.start_ns) * 1e-9:.2f} s after the kill")


def test_a_killed_recorder_leaves_a_file_readable_up_to_a_second_before_the_kill(flight, witness):
    kill_ns = flight.notes["recorder_kill_ns"]
    assert not is_complete(flight.mcap), "the killed recorder cannot have finished its file"
    cut = Recording(flight.mcap)
    lost_s = (kill_ns - cut.last_log_ns) * 1e-9
    assert lost_s <= RECORDER_LOSS_S, f"the file ends {lost_s:.2f} s before the kill"

    def ids(rec: Recording, a_ns: int, b_ns: int) -> set[tuple]:
        return {(topic, type(v).__name__, v.stamp_ns, v.seq) for topic, t, v in rec.messages
                if isinstance(v, Message) and a_ns <= t <= b_ns}

    # Everything the witness received from its start until a second before the kill is in the cut file.
    window = (flight.notes["witness_ready_ns"], kill_ns - round(RECORDER_LOSS_S * 1e9))
    expected = ids(witness, *window)
    topics = {topic.split("/", 2)[-1] for topic, *_ in expected}
    assert {"mocap/pose", "crazyflie/setpoint", "planner/candidate", "validator/verdict",
            "validator/accepted"} <= topics, topics
    missing = expected - ids(cut, 0, kill_ns)
    assert not missing, f"{len(missing)} of {len(expected)} messages missing, e.g. {sorted(missing)[:3]}"
    print(f"recorder kill -9: file readable up to {lost_s:.2f} s before the kill; {len(expected)} messages of the "
          f"witness's {(window[1] - window[0]) * 1e-9:.1f} s all there")


def test_a_streamer_killed_for_good_levels_out_then_cuts_the_motors(flight, witness):
    kill = flight.fault("crazyflie", "kill_only")
    last_setpoint_ns = max(s.stamp_ns for _t, s in witness.setpoints if s.stamp_ns < kill.start_ns)

    def first(text: str) -> int:
        times = [t for t, s in witness.status["mocap_sim"] if t > kill.start_ns and text in s.fault]
        assert times, f"mocap_sim never reported {text!r}"
        return times[0]

    level_out_s = (first("level-out") - last_setpoint_ns) * 1e-9
    motors_off_s = (first("motors off") - last_setpoint_ns) * 1e-9
    locked_s = (first("locked") - last_setpoint_ns) * 1e-9
    assert WATCHDOG_LEVEL_OUT_S <= level_out_s <= WATCHDOG_LEVEL_OUT_S + WATCHDOG_LATE_S, level_out_s
    assert WATCHDOG_MOTORS_OFF_S <= motors_off_s <= WATCHDOG_MOTORS_OFF_S + WATCHDOG_LATE_S, motors_off_s
    assert motors_off_s < locked_s
    last = witness.statuses("mocap_sim")[-1].counters
    assert last.get("entered_level_out") == 1 and last.get("entered_motors_off") == 1, last
    # Level-out holds the height; the cut drops the vehicle to the floor.
    capture, position = witness.pose_array(last_setpoint_ns, first("motors off"))
    assert np.ptp(position[:, 2]) < 0.1, "the level-out did not hold the height"
    _capture, fallen = witness.pose_array(first("locked"))
    assert len(fallen) and fallen[-1, 2] < 0.05, f"the vehicle did not drop: {fallen[-1:]}"
    print(f"crazyflie killed for good: level-out after {level_out_s:.2f} s, motors off after {motors_off_s:.2f} s, "
          f"locked on the floor after {locked_s:.2f} s")
