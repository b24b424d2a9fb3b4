"""One MCAP log of a flight as the process-level tests look at it (`Recording`): accepted plans, candidates,
setpoints, poses, Status per service and liveliness changes, in file order, read once."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hfmpc.common.mcap_log import LIVELINESS_TOPIC, read_messages
from hfmpc.common.messages import Pose, Setpoint, Status, Trajectory
from hfmpc.common.topics import render, status_key

VEHICLE = "cf1"


@dataclass(frozen=True)
class LivelinessChange:
    log_ns: int
    service: str
    alive: bool


class Recording:
    """Everything of one MCAP log that the fault tests look at, in file order, read once."""

    def __init__(self, path: Path, vehicle: str = VEHICLE):
        self.path = path
        keys = {render("accepted", vehicle=vehicle): ("accepted", Trajectory),
                render("candidate", vehicle=vehicle): ("candidates", Trajectory),
                render("setpoint", vehicle=vehicle): ("setpoints", Setpoint),
                render("pose", vehicle=vehicle): ("poses", Pose)}
        self.accepted: list[tuple[int, Trajectory]] = []
        self.candidates: list[tuple[int, Trajectory]] = []
        self.setpoints: list[tuple[int, Setpoint]] = []
        self.poses: list[tuple[int, Pose]] = []
        self.status: dict[str, list[tuple[int, Status]]] = {}
        self.liveliness: list[LivelinessChange] = []
        self.raw_counts: dict[str, int] = {}       # messages per topic, malformed ones included
        self.last_log_ns = 0
        self.messages: list[tuple[str, int, object]] = []
        for topic, log_ns, value in read_messages(path):
            self.messages.append((topic, log_ns, value))
            self.last_log_ns = max(self.last_log_ns, log_ns)
            self.raw_counts[topic] = self.raw_counts.get(topic, 0) + 1
            if topic in keys:
                name, kind = keys[topic]
                if isinstance(value, kind):
                    getattr(self, name).append((log_ns, value))
            elif isinstance(value, Status) and topic == status_key(vehicle, value.service):
                self.status.setdefault(value.service, []).append((log_ns, value))
            elif topic == LIVELINESS_TOPIC and value["key"].startswith(f"hfmpc/{vehicle}/"):
                self.liveliness.append(LivelinessChange(log_ns, value["key"].split("/")[2], value["alive"]))

    def plan(self, plan_id: int) -> Trajectory:
        matches = [p for _t, p in self.accepted if p.plan_id == plan_id]
        assert matches, f"plan {plan_id} was never accepted"
        return matches[-1]

    # "Published between" by the publisher's stamp, not the log time: a loaded recorder logs a message late.
    def accepted_between(self, a_ns: int, b_ns: int) -> list[Trajectory]:
        return [p for _t, p in self.accepted if a_ns < p.stamp_ns < b_ns]

    def candidates_between(self, a_ns: int, b_ns: int) -> list[Trajectory]:
        return [c for _t, c in self.candidates if a_ns < c.stamp_ns < b_ns]

    def statuses(self, service: str, a_ns: int = 0, b_ns: int = 2 ** 63) -> list[Status]:
        return [s for t, s in self.status.get(service, []) if a_ns <= t <= b_ns]

    def counter_rise(self, service: str, name: str, a_ns: int, b_ns: int) -> int:
        """How much `name` in `service`'s Status grew from its last report at or before a_ns to its last at or
        before b_ns (one process incarnation: the counters restart with a restarted service)."""
        before = self.statuses(service, 0, a_ns)
        after = self.statuses(service, 0, b_ns)
        assert after, f"no Status of {service} before {b_ns}"
        return int(after[-1].counters.get(name, 0)) - (int(before[-1].counters.get(name, 0)) if before else 0)

    def pose_array(self, a_ns: int = 0, b_ns: int = 2 ** 63) -> tuple[np.ndarray, np.ndarray]:
        """(capture_ns (M,), position_m (M, 3)) of the poses captured in [a_ns, b_ns]."""
        rows = [(p.capture_ns, p.position_m) for _t, p in self.poses if a_ns <= p.capture_ns <= b_ns]
        return (np.array([r[0] for r in rows], dtype=np.int64),
                np.array([r[1] for r in rows], dtype=np.float64).reshape(-1, 3))
