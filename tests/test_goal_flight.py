"""A new goal mid-flight (the operator's `hfmpc goal`, a real process on the stack's Zenoh mesh): the field service
builds its field, the planner switches to it before the scene's goal is reached, and the vehicle flies there
without landing; the launcher ends the mission there. A goal outside the workspace is refused with the reason,
and changes nothing. Asserted from the CLI's output, the log's summary and the planner's counters."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from hfmpc.common.geometry import box_distances
from hfmpc.common.map_state import edited
from hfmpc.common.mcap_log import messages_on
from hfmpc.common.messages import MapUpdate
from hfmpc.common.topics import MAP_UPDATE_KEY
from hfmpc.common.trajectory import Segments
from hfmpc.common.messages import wall_clock_ns
from hfmpc.services.map_cli import current_map, publish_map
from hfmpc.services.stack_config import operator_flags
from fault_rig import Recording, fly

pytestmark = pytest.mark.process

NEW_GOAL = (1.4, -1.2, 1.2)
CRATE = (np.array([0.0, -1.6, 0.0]), np.array([0.3, -1.0, 0.8]))      # on the way there, low enough to fly over
OUTSIDE = (5.0, 5.0, 5.0)


def _goal(stack, center) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "hfmpc.services.cli", "goal", ",".join(map(str, center)),
               *operator_flags(stack.config), "--timeout", "20"]
    return subprocess.run(command, capture_output=True, text=True, timeout=60)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("goal")

    def new_goals(stack, watch, log) -> None:
        # At once: the field service builds the goal's field while the vehicle takes off toward the scene's goal
        # (a build takes 1-4 s on a loaded machine; the flight to the scene's goal about 7 s).
        log.notes["sent_ns"] = wall_clock_ns()
        taken = _goal(stack, NEW_GOAL)
        log.notes["taken"] = (taken.returncode, taken.stderr)
        # A box appears as the planner takes the new goal, whose field was built without it: the goal and the map
        # change arrive together, and the planner asks for the new goal's field on the new map.
        log.notes["box"] = publish_map(watch.session, edited(current_map(watch.session, 10.0),
                                                             add=("crate", *CRATE)), 20.0)
        refused = _goal(stack, OUTSIDE)
        log.notes["refused"] = (refused.returncode, refused.stderr)

    return fly(log_dir, new_goals)


def test_the_new_goal_is_reached_without_landing_and_ends_the_mission(flight):
    code, err = flight.notes["taken"]
    assert code == 0, err
    assert "field 'main-g1' serves the goal" in err and "the planner flies to [1.4, -1.2, 1.2]" in err
    summary = flight.summary        # one mission, or two when the scene's goal was reached before the new one
    assert summary["success"] is True and summary["collision"] is False, flight.describe()
    assert summary["min_measured_clearance_m"] > 0.0 and summary["missions_completed"] in (1, 2), flight.describe()
    goals = flight.summary["goals"]
    assert [g["center_m"] for g in goals] == [[1.4, 1.4, 1.0], list(NEW_GOAL)]
    # the field may take longer to build (a fresh machine compiles its kernels) than the scene's goal to reach
    assert goals[0]["reached_s"] is None or goals[0]["reached_s"] < goals[1]["sent_s"]
    assert goals[1]["reached_s"] > goals[1]["sent_s"] > 0
    final = np.array(flight.summary["landing"]["final_position_m"])
    assert np.linalg.norm(final[:2] - np.array(NEW_GOAL[:2])) < 0.3


def test_a_box_sent_with_the_goal_is_flown_around_on_the_new_goals_field(flight):
    assert flight.notes["box"] is True
    assert flight.summary["map_versions"][0]["boxes"] == {"crate": [list(CRATE[0]), list(CRATE[1])]}
    rec = Recording(flight.mcap)
    counters = rec.statuses("planner")[-1].counters
    assert counters["map_updates"] == 1
    box_ns = [t for t, _u in messages_on(flight.mcap, MAP_UPDATE_KEY, MapUpdate)][0]
    for log_ns, plan in rec.accepted:        # every plan after the crate, on either map, keeps out of it
        if log_ns > box_ns:
            seg = Segments.from_plan(plan.x0, 0.0, plan.dt_s, plan.jerk_mps3)
            points = seg.sample(np.linspace(0.0, seg.end_s, 8 * plan.stages))[0]
            assert box_distances(points, CRATE[0][None], CRATE[1][None]).min() >= 0.15 - 1e-6, plan.plan_id


def test_the_planner_abandoned_the_first_goal_for_the_new_one(flight):
    rec = Recording(flight.mcap)
    counters = rec.statuses("planner")[-1].counters
    assert counters["goals"] == 1                        # the first goal abandoned, or reached before the new one
    assert counters["goals_abandoned"] + counters["missions_completed"] == 2
    assert counters["goals_rejected"] == 0
    sent_ns = flight.notes["sent_ns"]
    after = [s for _t, s in rec.setpoints if s.t_ns > sent_ns + 3e9]
    assert after and {s.mode for s in after} <= {"track", "brake", "hold"}, "the vehicle landed in between"


def test_a_goal_outside_the_workspace_is_refused_with_the_reason(flight):
    code, err = flight.notes["refused"]
    assert code == 1
    assert "goal: refused: FieldBuild.center_m=[5.0, 5.0, 5.0]: outside the workspace" in err
    assert len(flight.summary["goals"]) == 2
