"""The planner's recent candidates (`hfmpc.services.planner.node`, "Executing plan"): what each one was, so that an
accepted record is taken only when it is one of them byte for byte, and how far the answer to each has come."""
from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np

from hfmpc.common.messages import Trajectory

SENT_KEPT = 256         # candidates remembered for checking accepted records (25 s at 10 Hz)
ANSWER_STATES = ("sent", "plan", "verdict")     # nothing yet / the accepted record came / an accepted verdict came


def plan_digest(plan: Trajectory) -> bytes:
    """What makes a plan the plan it is (not its stamp, seq or solve time)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{plan.plan_id}|{plan.epoch_ns}|{plan.t0_ns}|{plan.dt_s!r}|{plan.committed_stages}|{plan.method}|"
             f"{plan.x0_source}|".encode())
    h.update(np.ascontiguousarray(plan.x0, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(plan.jerk_mps3, dtype="<f8").tobytes())
    return h.digest()


class CandidateLedger:
    """Per recent candidate (by plan_id): its digest (the last SENT_KEPT), and until both answers are in, or it was
    made `kept` candidates ago, its answer state (one of ANSWER_STATES)."""

    def __init__(self, kept: int):
        self._kept = kept
        self._states: OrderedDict[int, str] = OrderedDict()
        self._made_at: dict[int, int] = {}               # plan_id → its index among the plans made
        self._digests: OrderedDict[int, bytes] = OrderedDict()

    def add(self, candidate: Trajectory, index: int) -> int:
        """Record the candidate made `index`-th, waiting for its answers; forget those made `kept` before it. The
        number forgotten with an accepted verdict whose plan never came."""
        self._states[candidate.plan_id] = "sent"
        self._made_at[candidate.plan_id] = index
        self._digests[candidate.plan_id] = plan_digest(candidate)
        while len(self._digests) > SENT_KEPT:
            self._digests.popitem(last=False)
        lost = 0
        while self._states:
            plan_id, state = next(iter(self._states.items()))
            if self._made_at[plan_id] > index - self._kept:
                break
            self.forget(plan_id)
            lost += state == "verdict"      # accepted, but the plan never reached us: nor, then, the streamer
        return lost

    def is_ours(self, plan: Trajectory) -> bool:
        """`plan` is what we sent under its plan_id."""
        return self._digests.get(plan.plan_id) == plan_digest(plan)

    def state(self, plan_id: int) -> str | None:
        """Its answer state, None once both answers are in (or it was never ours, or is forgotten)."""
        return self._states.get(plan_id)

    def mark(self, plan_id: int, state: str) -> None:
        self._states[plan_id] = state

    def forget(self, plan_id: int) -> None:
        del self._states[plan_id]
        del self._made_at[plan_id]
