"""The planner process takes its executing plan from `validator/accepted`, not from verdicts.

Real field and planner processes on loopback Zenoh with the fake vehicle of test_planner_validator_process (it
flies the accepted plans exactly). The validator is played by the test with the real ValidatorNode: it validates
every candidate and publishes, as the validator process does, the accepted plan first, then the verdict — until it
"dies" between the two: the last accepted plan goes out, its verdict never does. The vehicle flies that plan; the
planner must continue it (every later candidate starts in that plan's state at its t0), not the plan before it.
"""
from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np
import pytest

from hfmpc.common.messages import Pose, Trajectory, decode, encode
from hfmpc.common.reference import plan_state_at
from hfmpc.common.runtime import Counters
from hfmpc.services.validator.node import ValidatorNode
from hfmpc.common.validate import ValidatorGeometry
from service_process import wait_for
from test_planner_validator_process import ARENA, FIELD_ID, VEHICLE, Rig, field_file  # noqa: F401

pytestmark = pytest.mark.process

ANSWERED_BEFORE_DEATH = 15          # candidates answered in full before the validator dies between two publishes


class DyingValidator:
    """Validates candidates on its own thread (never inside a Zenoh callback) and publishes accepted plan then
    verdict; after `answered` full answers it publishes one more accepted plan and then nothing at all."""

    def __init__(self, rig: Rig, answered: int):
        self._rig = rig
        self._node = ValidatorNode(ValidatorGeometry.from_scene(rig.scene),
                                   Counters(logging.getLogger("hfmpc.test-dying-validator")))
        self._left = answered
        self._inbox: queue.Queue = queue.Queue()
        self.published: list[Trajectory] = []
        self.last_words: Trajectory | None = None       # the accepted plan whose verdict never went out
        self._stop = threading.Event()
        self._sub = rig.session.declare_subscriber(f"hfmpc/{VEHICLE}/planner/candidate",
                                                   lambda s: self._inbox.put(s.payload.to_bytes()))
        # the poses, as the validator process takes them: a replan from the measured state is checked against them
        self._poses = rig.session.declare_subscriber(f"hfmpc/{VEHICLE}/mocap/pose",
                                                     lambda s: self._node.on_pose(decode(s.payload.to_bytes(), Pose)))
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                payload = self._inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            if self.last_words is not None:
                continue                                # dead: candidates go unanswered
            verdict, accepted = self._node.on_candidate(decode(payload, Trajectory), time.time_ns())
            if accepted is None:
                continue
            self._rig.session.put(f"hfmpc/{VEHICLE}/validator/accepted", encode(accepted))
            self.published.append(accepted)
            if self._left == 0:
                self.last_words = accepted              # killed right here, before the verdict
                continue
            self._rig.session.put(f"hfmpc/{VEHICLE}/validator/verdict", encode(verdict))
            self._left -= 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._sub.undeclare()
        self._poses.undeclare()


def test_a_validator_killed_between_accepted_and_verdict_leaves_planner_and_vehicle_agreeing(field_file, tmp_path):
    rig = Rig(field_file, tmp_path)
    validator = None
    try:
        rig.vehicle.start()
        rig.launch("field", "--field", f"{FIELD_ID}={rig.field_file}")
        rig.wait_alive("field")
        validator = DyingValidator(rig, ANSWERED_BEFORE_DEATH)
        rig.launch("planner", "--scene", str(ARENA), "--field-id", FIELD_ID, "--method", "hf")
        rig.wait_alive("planner")
        planner = rig.procs["planner"]
        wait_for(lambda: validator.last_words is not None, "the validator's death", [planner], 20.0)
        last = validator.last_words
        wait_for(lambda: sum(c.t0_ns > last.t0_ns for c in rig.candidates) >= 5,
                 "five candidates after the last accepted plan", [planner], 5.0)
        after = [c for c in rig.candidates if c.t0_ns > last.t0_ns]
        # The vehicle flies `last`; every candidate the planner makes afterwards continues it exactly.
        assert all(c.x0_source == "reference" for c in after), [c.x0_source for c in after]
        gaps = [float(np.max(np.abs(c.x0 - plan_state_at(last, c.t0_ns)))) for c in after]
        assert max(gaps) <= 1e-9, gaps
        previous = validator.published[-2]
        assert max(float(np.max(np.abs(c.x0 - plan_state_at(previous, c.t0_ns)))) for c in after[:1]) > 1e-6
        wait_for(lambda: rig.statuses and rig.planner_status().counters.get("accepted") == len(validator.published),
                 "the planner to count every plan the vehicle got", [planner], 3.0)
        assert rig.vehicle.accepted_at_ns and len(rig.vehicle.accepted_at_ns) == len(validator.published)
    finally:
        if validator is not None:
            validator.close()
        rig.close()
