"""The validator process's logic as a deterministic state machine (docs/methods.md and docs/architecture.md): candidates in, a Verdict and the
accepted Trajectory out, against an explicit clock. No Zenoh: `services/validator/__main__.py` wires it, and a
recorded MCAP (raw candidate payloads + their receive times) drives it again.

The executing reference is the one the validator's own accepted plans make (`hfmpc.common.reference.
ExecutingReference`, the rule the streamer flies). A candidate must continue it at its t0: the last accepted
plan's state there, or, past its horizon, its braking tail and then the tail's end position at rest.
There is nothing to continue for the first candidate the validator sees, nor for one replanned from a measured
state (x0_source = "measured"), so those skip the continuity check. A candidate starting before the last accepted
plan is out of order (the streamer would refuse it too). `now` is the wall clock in seconds since the
candidate's epoch, so `stale` compares its t0 with the present.

A replan from the measured state skips continuity, so it is bounded otherwise: its start must lie within
MEASURED_START_TOL_M of the latest pose (gated by `hfmpc.common.pose_gate`), carried forward to its t0; without a recent
pose it is refused (`measured_start`).

Map changes (docs/architecture.md, "Map changes"). With a MapState, a candidate made on map version v is checked
against the union of v's obstacles and the newest version's: from the first candidate after an update arrives
until the planner flies a field of the new version, neither the old nor the new boxes may be entered. When an
update arrives, the executing reference is rechecked at once (`hfmpc.common.map_brake.recheck`): if it enters the
new obstacles, the earliest certified braking plan becomes the executing plan and is published as accepted (one
the map leaves no certified braking for is flown too, and reported in `fault`, as is a vehicle at rest inside a new
obstacle).
"""
from __future__ import annotations

import itertools
import math
import time

import msgpack
import numpy as np

from hfmpc.common.counters import EventCounter
from hfmpc.common.errors import InputError
from hfmpc.common.map_brake import recheck
from hfmpc.common.map_state import MapState
from hfmpc.common.messages import MAX_PAYLOAD_BYTES, MapUpdate, Pose, Trajectory, Verdict, decode
from hfmpc.common.pose_gate import PoseGate, PoseGateConfig, measured_start_problem
from hfmpc.common.reference import ExecutingReference
from hfmpc.common.validate import ValidatorConfig, ValidatorGeometry, validate

OUT_OF_ORDER = "out_of_order"      # failures of the node itself, next to validate's CHECKS
MEASURED_START = "measured_start"
# A candidate that names the executing plan's plan_id but is another trajectory: taken, the validator's reference
# would no longer be what the planner and the streamer hold under that id (both take an id once), and every later
# candidate would be refused as discontinuous.
PLAN_ID_REUSED = "plan_id_reused"
# A candidate made on a map version the validator does not hold (newer than its newest, or older than it keeps).
MAP_VERSION = "map_version"
MEASURED_START_TOL_M = 0.15         # a replan from the measured state starts this close to the latest pose
MEASURED_POSE_MAX_AGE_S = 0.5       # and that pose is at most this old
_INT64_MAX = 2 ** 63 - 1
# Candidates start at or after the executing plan (else out of order): the reference before it is never asked.
_KEPT_S = 1.0


class ValidatorNode:
    """Checks candidates against the scene and the validator's own executing reference.

    Counters: `candidates` (well-formed ones), `accepted`, `rejected`, `failed_<check>` per failed check,
    `malformed` (undecodable payloads; those with a readable plan_id still get a well_formed rejection).
    """

    def __init__(self, geometry: ValidatorGeometry, counters: EventCounter, *,
                 config: ValidatorConfig = ValidatorConfig(), candidate_key: str = "candidate",
                 pose_gate: PoseGateConfig | None = None, map_state: MapState | None = None):
        if not isinstance(geometry, ValidatorGeometry):
            raise InputError("geometry", type(geometry).__name__, "must be a ValidatorGeometry")
        if not isinstance(config, ValidatorConfig):
            raise InputError("config", type(config).__name__, "must be a ValidatorConfig")
        self.geometry = geometry
        self.config = config
        self._counters = counters
        self._candidate_key = candidate_key
        self._seq = itertools.count()
        self._reference = ExecutingReference(keep_s=_KEPT_S)   # in seconds since its first plan's epoch
        self._poses = PoseGate(pose_gate or PoseGateConfig(tuple(geometry.workspace_min),
                                                           tuple(geometry.workspace_max)))
        if map_state is not None and not isinstance(map_state, MapState):
            raise InputError("map_state", type(map_state).__name__, "must be a hfmpc.common.map_state.MapState")
        self.map = map_state
        self._geometries: dict[tuple[int, int], ValidatorGeometry] = {}
        self.fault = ""         # what the last map change left unsafe ("" when nothing)

    def geometry_for(self, map_version: int) -> ValidatorGeometry | None:
        """What a candidate made on `map_version` is checked against (None: a version this node does not hold)."""
        if self.map is None:
            return self.geometry if map_version == 0 else None
        if not self.map.knows(map_version) or map_version > self.map.version:
            return None
        key = (map_version, self.map.version)
        if key not in self._geometries:
            self._geometries = {key: self.map.union_geometry(*key)}      # one pair is in use at a time
        return self._geometries[key]

    def on_map(self, update: MapUpdate, now_ns: int) -> Trajectory | None:
        """Adopt a newer map version and recheck the executing reference against it: the braking plan to publish
        as accepted when the reference is no longer safe, else None. Counters `map_updates`, `map_updates_old`
        (not newer), `map_brakes`, `map_brakes_uncertified`."""
        if self.map is None:
            raise InputError("map_state", None, "this validator was made without a MapState")
        if not self.map.apply(update):
            self._counters.increment("map_updates_old")
            return None
        self._counters.increment("map_updates")
        self.fault = ""
        last = self.executing
        if last is None:
            return None
        # The reference was certified against its own map: what can make it unsafe is the newest map's boxes.
        geometry = self.map.union_geometry(self.map.version)
        result = recheck(self._reference, int(now_ns), geometry, map_version=self.map.version, config=self.config)
        if result.safe:
            return None
        if result.brake is None:
            self.fault = (f"map version {self.map.version}: the vehicle holds inside the new obstacles "
                          f"(clearance {result.margin_m:.3f} m)")
            self._counters.increment("map_holds_inside")
            return None
        self._reference.accept(result.brake)
        self._counters.increment("map_brakes")
        if not result.certified:
            self._counters.increment("map_brakes_uncertified")
            self.fault = (f"map version {self.map.version}: no certified braking clears the new obstacles "
                          f"(flying the earliest, clearance {result.margin_m:.3f} m)")
        return result.brake

    @property
    def executing(self) -> Trajectory | None:
        """The last accepted plan."""
        return self._reference.latest

    def on_pose(self, pose: Pose) -> None:
        """The latest motion-capture pose, through the pose gate (refusals counted as `poses_refused_<why>`)."""
        refusal = self._poses.judge(pose)
        if refusal:
            self._counters.increment(f"poses_refused_{refusal}")

    def on_payload(self, payload: bytes, now_ns: int) -> tuple[Verdict | None, Trajectory | None]:
        """A received candidate payload: (verdict, accepted plan or None). A malformed payload is counted and
        gets a well_formed rejection when its plan_id is readable, else no verdict at all."""
        try:
            candidate = decode(payload, Trajectory)
        except InputError as exc:
            self._counters.malformed(self._candidate_key, exc)
            plan_id = readable_plan_id(payload)
            return (None, None) if plan_id is None else (self.on_unreadable(plan_id, now_ns), None)
        return self.on_candidate(candidate, now_ns)

    def on_unreadable(self, plan_id: int, now_ns: int) -> Verdict:
        """The well_formed rejection of a candidate that does not decode but names its plan: its planner learns
        that no answer but this one will come."""
        self._counters.increment("rejected")
        self._counters.increment("failed_well_formed")
        return self._verdict(now_ns, plan_id, ("well_formed",), {"well_formed": 1.0}, 0.0)

    def on_candidate(self, candidate: Trajectory, now_ns: int) -> tuple[Verdict, Trajectory | None]:
        """Validate a decoded candidate received at wall time `now_ns`: (verdict, the candidate if accepted)."""
        if not isinstance(candidate, Trajectory):
            raise InputError("candidate", type(candidate).__name__, "must be a hfmpc.common.messages.Trajectory")
        if isinstance(now_ns, bool) or not isinstance(now_ns, (int, np.integer)):
            raise InputError("now_ns", now_ns, "must be an integer (wall clock ns)")
        self._counters.increment("candidates")
        start = time.perf_counter()
        last = self.executing
        if last is not None and candidate.plan_id == last.plan_id:
            return self._reject(now_ns, candidate.plan_id, (PLAN_ID_REUSED,), {}, time.perf_counter() - start), None
        if last is not None and candidate.t0_ns < last.t0_ns:
            early_s = (last.t0_ns - candidate.t0_ns) * 1e-9
            return self._reject(now_ns, candidate.plan_id, (OUT_OF_ORDER,), {OUT_OF_ORDER: early_s},
                                time.perf_counter() - start), None
        geometry = self.geometry_for(candidate.map_version)
        if geometry is None:
            held = 0 if self.map is None else self.map.version
            return self._reject(now_ns, candidate.plan_id, (MAP_VERSION,), {MAP_VERSION: float(held)},
                                time.perf_counter() - start), None
        if candidate.x0_source == "measured":
            problem, distance = measured_start_problem(candidate, self._poses.last, int(now_ns),
                                                       tolerance_m=MEASURED_START_TOL_M,
                                                       max_pose_age_s=MEASURED_POSE_MAX_AGE_S)
            if problem:
                worst = {MEASURED_START: distance} if math.isfinite(distance) else {}
                return self._reject(now_ns, candidate.plan_id, (MEASURED_START,), worst,
                                    time.perf_counter() - start), None
        reference = None
        if last is not None and candidate.x0_source == "reference":
            reference = self._reference.state_at(self._reference.seconds(candidate.t0_ns))
        now_s = (int(now_ns) - candidate.epoch_ns) * 1e-9
        result = validate((candidate.x0, candidate.t0_s, candidate.dt_s, candidate.jerk_mps3), geometry,
                          reference_state_at_t0=reference, now_s=now_s, config=self.config)
        worst = {name: value for name, value in result.worst.items() if math.isfinite(value)}
        if not result.accepted:
            return self._reject(now_ns, candidate.plan_id, result.failed, worst, result.seconds), None
        self._reference.accept(candidate)
        self._reference.prune(self._reference.seconds(candidate.t0_ns))
        self._counters.increment("accepted")
        self.fault = ""         # a certified plan flies again
        return self._verdict(now_ns, candidate.plan_id, (), worst, result.seconds), candidate

    def _reject(self, now_ns: int, plan_id: int, failed: tuple[str, ...], worst: dict[str, float],
                seconds: float) -> Verdict:
        self._counters.increment("rejected")
        for name in failed:
            self._counters.increment(f"failed_{name}")
        return self._verdict(now_ns, plan_id, failed, worst, seconds)

    def _verdict(self, now_ns: int, plan_id: int, failed: tuple[str, ...], worst: dict[str, float],
                 seconds: float) -> Verdict:
        return Verdict(stamp_ns=int(now_ns), seq=next(self._seq), plan_id=plan_id, accepted=not failed,
                       failed=failed, worst=worst, check_ms=1e3 * seconds)

    def warm_up(self) -> None:
        """Run every kernel validation uses once (compiled or loaded from the cache) on a throwaway plan that
        grazes an obstacle, without touching the node's state: the first real candidate must not wait for them."""
        g = self.geometry
        start = g.obstacles_lo[0] - [0.5 * g.inflation_m, 0.0, 0.0] if len(g.obstacles_lo) \
            else 0.5 * (g.workspace_min + g.workspace_max)
        validate((np.concatenate([start, np.zeros(6)]), 0.0, 0.05, np.full((12, 3), 0.1)), g,
                 reference_state_at_t0=None, now_s=0.0, config=self.config)


def readable_plan_id(payload: bytes) -> int | None:
    """The plan_id of a candidate payload that does not decode as a whole, when it holds a readable one."""
    if not isinstance(payload, (bytes, bytearray, memoryview)) or len(payload) > MAX_PAYLOAD_BYTES:
        return None
    try:
        wire = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except (ValueError, TypeError, msgpack.UnpackException):
        return None
    plan_id = wire.get("plan_id") if isinstance(wire, dict) else None
    if isinstance(plan_id, bool) or not isinstance(plan_id, int) or not 0 <= plan_id <= _INT64_MAX:
        return None
    return plan_id
