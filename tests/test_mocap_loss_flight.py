"""docs/architecture.md, mocap loss: a real flight of the whole stack (arena, every service its own process, the main job's
supervisor) in which mocap_sim loses every frame for 2 s mid-flight (`--blackout`). After the poses have been
stale for 1 s the streamer stops taking plans, flies the last certified plan and its braking tail to rest and
certifies the landing there: straight down a clear column (then it exits with EXIT_LANDED and the supervisor ends
the mission without restarting it), or, above an obstacle, it holds, says why, and resumes when the poses return.
Never a blind descent onto an obstacle. Asserted from the recorded MCAP. In the slow tier (`-m slow`, about 25 s):
the streamer's loss, settling and landing certification are unit-tested (test_crazyflie_streamer.py,
test_crazyflie_landing.py, test_landing.py), and the default tier's flights keep the suite inside its budget."""
from __future__ import annotations

import numpy as np
import pytest

from hfmpc.common.scene import load_scene
from fault_rig import MOCAP_LAST, REPO, SETPOINT_GAP_MAX_S, FlightOver, Recording, fly
from hfmpc.services import launch
from hfmpc.common.landing import column_clearance
from hfmpc.common.validate import ValidatorGeometry

BLACKOUT_START_S, BLACKOUT_S = 4.5, 2.0
LOSS_S = 0.25 + 1.0             # FlightConfig: stale after pose_timeout_s, lost mocap_loss_land_s later
ARENA = ValidatorGeometry.from_scene(load_scene(REPO / "scenes" / "arena.toml"))


@pytest.fixture(scope="module")
def outage(tmp_path_factory):
    def through_the_outage(_stack, watch, _log) -> None:
        try:
            watch.wait(lambda: watch.counter("planner", "missions_completed") > 0, "the mission to complete",
                       timeout_s=90.0)
        except FlightOver:      # the streamer landed: the supervisor ended the flight
            pass

    flight = fly(tmp_path_factory.mktemp("mocap-loss"), through_the_outage, order=MOCAP_LAST,
                 mocap_args=("--blackout", f"{BLACKOUT_START_S}:{BLACKOUT_S}"),
                 supervise=launch.RestartPolicy(spares=()))
    return flight, Recording(flight.mcap)


def _gap(rec: Recording) -> tuple[int, int]:
    capture, _position = rec.pose_array()
    k = int(np.argmax(np.diff(capture)))
    return int(capture[k]), int(capture[k + 1])


@pytest.mark.slow
@pytest.mark.process
def test_a_two_second_mocap_outage_ends_in_a_certified_landing_or_a_hold(outage):
    flight, rec = outage
    last_ns, back_ns = _gap(rec)
    assert abs((back_ns - last_ns) * 1e-9 - BLACKOUT_S) < 0.15, "the outage was not 2 s"
    summary = flight.summary
    assert summary["collision"] is False and summary["landing"]["collision"] is False, flight.describe()
    faults = [s.fault for s in rec.statuses("crazyflie", last_ns, back_ns + 10 ** 9)]
    streamer = rec.statuses("crazyflie")[-1].counters
    if streamer.get("landing_holds", 0):
        # above an obstacle: held, said why, and resumed the mission when the poses came back
        assert any("no certified landing" in f for f in faults), faults
        assert summary.get("success") is True and streamer.get("mocap_recovered", 0) == 1, flight.describe()
        return
    assert any(f.startswith("mocap lost") for f in faults), faults
    assert streamer.get("landings_column") == 1 and streamer.get("mocap_losses") == 1, streamer
    assert "landed the vehicle after losing motion capture" in summary.get("failure", ""), flight.describe()
    assert not summary.get("restarts") and summary["exit_codes"]["crazyflie"] == 3, flight.describe()
    # no plan is taken once the mocap is lost: the last setpoint of a plan is flown before the loss plus one plan
    lost_ns = last_ns + round(LOSS_S * 1e9)
    accepted_late = {s.plan_id for _t, s in rec.setpoints if s.mode == "track" and s.t_ns > lost_ns + 2 * 10 ** 9}
    assert not accepted_late, accepted_late
    # down on the floor, beside every box: the vehicle came down a certified column
    _capture, positions = rec.pose_array(back_ns, 2 ** 63)
    final = positions[-1]
    assert abs(final[2]) < 0.01 and summary["landing"]["on_floor"], final
    assert column_clearance(final + [0.0, 0.0, 1.0], ARENA, 0.0) >= 0.0, final
    # the setpoint stream did not stop while the vehicle settled, until the hand-back (the 20 ms target of a quiet
    # host is the benchmarks' to measure; here: no stall beyond a loaded host's)
    t = np.array([s.t_ns for _t, s in rec.setpoints if last_ns < s.t_ns])
    print(f"\nmocap lost at +{LOSS_S:.2f} s; landed at {np.round(final, 3).tolist()}; setpoint gap max "
          f"{np.diff(t).max() * 1e-6:.1f} ms over {len(t)} setpoints after the last pose")
    assert len(t) > 100 and np.diff(t).max() <= SETPOINT_GAP_MAX_S * 1e9
