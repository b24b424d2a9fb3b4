"""The planner process's logic as a deterministic state machine (docs/methods.md and docs/architecture.md): poses, verdicts and goals in, at
most one candidate per cycle out, against an explicit clock (`now_ns`, wall clock) and direction provider. No
Zenoh: `services/planner/__main__.py` wires it, and a recorded MCAP drives it again.

Time base. `epoch_ns` is the mission start: the first plan's t0, chosen at the first cycle that plans. Every plan
starts on the stage grid epoch_ns + k·dt, so committed stages of successive plans align. The cycle at wall time T
plans the horizon from t0 = T + one period rounded to that grid: where the stages committed so far end, so the plan
has a full period to be made, validated and delivered, and the streamer always holds a validated future.

Reference. The streamer flies each accepted plan from its t0 until the next accepted plan starts; once a plan's
horizon is over it brakes along the braking tail of the plan's end state, then holds where the tail ends.
`hfmpc.common.reference.ExecutingReference` is that reference, rebuilt from the accepted plans (in seconds since
the mission epoch). x0 is the reference at t0 (docs/methods.md step 1) unless the latest pose deviates from the
reference at its capture time by more than the replan threshold: then the measured state, carried forward to t0 at
the measured velocity (x0_source = "measured"). The first plan starts at the pose, at rest. The nominal is the
executing plan's future.

Executing plan. The authoritative record is `validator/accepted`: the plan the validator handed to the streamer
(`on_accepted`). The validator publishes it before the verdict, so a validator killed between the two still leaves
the planner continuing exactly what the streamer flies. Verdicts are bookkeeping only (`on_verdict`: rejected
counts, the answer the next cycle waits for); an accepted verdict whose plan never arrived changes nothing (the
streamer does not have that plan either). Without an answer by the next cycle a candidate is not executing: that
cycle continues the previous plan. An accepted record that arrives later still counts (`late_verdicts`): the
streamer has it, so the reference follows it from its t0 on. An accepted verdict whose plan has not come by the
time the candidate is forgotten (`candidates_kept` cycles) is counted (`accepted_verdicts_without_plan`).

Preparation (the real-time iteration idea: do before the new measurement arrives all the work that does not need
it). Once the answer to a candidate is in, everything the next cycle will compute is known but for one input:
whether the pose it finds deviates beyond the replan threshold. `prepare` runs that cycle's plan now, from the
reference; the cycle then only checks that its own inputs (t0, x0, the nominal, the applied jerk, goal and field)
are bit for bit those of the prepared plan, and takes its result (`prepared_hits`) or plans itself
(`prepared_misses`). A plan depends on its inputs only (services/planner/qp.py), so the candidate is the one the
cycle would have computed: what moves is when the work is done, off the path from the measurement to the
validated plan.

Map changes (docs/architecture.md, "Map changes"). The node holds a MapState. A newer map version (`on_map`)
makes the collision half-spaces avoid the union of the boxes of the field's map version and of the newest, and
asks for the field of the goal on the newest map (`wanted_field`). `on_field_version` switches to it in one step
(field id, map version, half-spaces on its map alone); a field of an older map version than the one in use is
refused, for a new goal too. Candidates carry the map version of the field that guided them. A braking plan the
validator made when a map change left the executing plan unsafe is taken as executing once the node has made it
again from its own reference (`hfmpc.common.map_brake.is_braking_plan`).
"""
from __future__ import annotations

import dataclasses
import itertools
import json
from typing import Callable

import numpy as np

from hfmpc.common.counters import EventCounter
from hfmpc.common.errors import InputError
from hfmpc.common.field_client import FieldQueryError, FieldTimeout
from hfmpc.common.map_brake import is_braking_plan
from hfmpc.common.map_state import MapState
from hfmpc.common.messages import (GOAL_REFUSED_FAULT, FieldBuild, FieldInfo, Goal, MapUpdate, Pose, Trajectory, Verdict,
                                   wall_clock_ns)
from hfmpc.common.metrics import goal_dwell_end_s
from hfmpc.common.pose_gate import PoseGate, PoseGateConfig
from hfmpc.common.reference import ExecutingReference, at_rest
from hfmpc.common.scene import GoalRegion, Scene
from hfmpc.common.topics import validate_id
from hfmpc.common.trajectory import Segments
from hfmpc.services.planner.candidates import CandidateLedger
from hfmpc.services.planner.core import PlannerCore, aligned_previous, select_initial_state
from hfmpc.services.planner.goals import (FIELD_METHOD, check_field_info, checked_goal, dwell_complete,
                                          field_map_version)
from hfmpc.services.planner.node_config import PlannerNodeConfig
from hfmpc.services.planner.prepared import PreparedPlan

DirectionsFn = Callable[[np.ndarray], np.ndarray]
# Plan ids are the epoch truncated to the millisecond (in ns) plus a counter: unique across planner restarts.
_PLAN_IDS_PER_EPOCH = 10 ** 6
# One unanswered candidate can be a slow verdict; two in a row mean the validator is gone or stalled.
SILENT_VALIDATOR_CYCLES = 2


def _wall_ns(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise InputError(name, value, "must be an integer >= 0 (wall clock ns)")
    return int(value)


# After this many of our candidates in a row refused as discontinuous, the next starts from the measured state: the
# validator's executing plan is not ours (a restarted validator, or a plan we refused as not ours), and a measured
# start needs no continuity with it.
RESYNC_AFTER_DISCONTINUOUS = 2
# After this many failed solves in a row, the planes the start itself breaks are loosened (PlannerCore.plan unstick):
# a vehicle resting on an inflated box's boundary must not stay there.
UNSTICK_AFTER_FAILED_SOLVES = 2


class PlannerNode:
    """HF-MPC (or Dijkstra-MPC) for one vehicle, cycle by cycle. Counters: `cycles`, `candidates`, `accepted`
    (accepted records taken as executing), `rejected`, `unanswered` (no answer by the next cycle), `late_verdicts`
    (answers after that), `unknown_verdicts`, `foreign_accepted` (not one of our candidates as we sent it: another
    planner's, or altered),
    `accepted_verdicts_without_plan` (its plan never came), `out_of_order_verdicts`, `failed_solves`,
    `field_timeouts`, `field_errors`, `mocap_stale_cycles`, `poses_refused_<why>` (hfmpc.common.pose_gate), `goals`,
    `goals_rejected`, `goals_abandoned` (a goal replaced before it was reached), `missions_completed`,
    `prepared_hits` / `prepared_misses` (a cycle that found a prepared plan took it / had other inputs), `measured_resyncs` (a measured start after candidates refused as
    discontinuous, RESYNC_AFTER_DISCONTINUOUS), `map_updates`, `field_switches` (to a field of a newer map version),
    `fields_stale` (refused: an older map version than the one in use), `map_brakes` (the validator's braking plans
    taken), `unstick_solves` (UNSTICK_AFTER_FAILED_SOLVES)."""

    def __init__(self, scene: Scene, counters: EventCounter, *, field_id: str, method: str = "hf",
                 config: PlannerNodeConfig = PlannerNodeConfig()):
        if not isinstance(scene, Scene):
            raise InputError("scene", type(scene).__name__, "must be a hfmpc.common.scene.Scene")
        if method not in FIELD_METHOD:
            raise InputError("method", method, f"must be one of {sorted(FIELD_METHOD)}")
        if not isinstance(config, PlannerNodeConfig):
            raise InputError("config", type(config).__name__, "must be a PlannerNodeConfig")
        self.config = config
        self.method = method
        self.field_id = validate_id("field_id", field_id)
        self._scene = scene
        self.map = MapState(scene)
        self.map_version = 0            # the map version of the field in use
        self.base_field = self.field_id     # the loaded field the one in use was built from (its build key)
        self._core = PlannerCore(config.planner, config.limits, scene)
        self._counters = counters
        self.reference = ExecutingReference(keep_s=config.history_s)   # the mission epoch: its first plan's
        self._pose_gate = PoseGate(PoseGateConfig.for_scene(scene))
        # what each recent candidate was (an accepted record must be one of them, byte for byte, whoever holds the
        # validator's key) and how far its answers have come
        self._ledger = CandidateLedger(config.candidates_kept)
        self.awaiting_verdict: int | None = None     # the last cycle's candidate, until its accepted record or verdict
        self._last_candidate: int | None = None
        self._silent_cycles = 0                      # consecutive cycles whose previous candidate got no verdict
        self._discontinuous_in_a_row = 0             # our candidates refused for continuity since the last accepted
        self._failed_solves_in_a_row = 0
        self.epoch_ns: int | None = None
        self._plans_made = 0
        self._seq = itertools.count()
        self.mission_complete = False
        self.health: tuple[str, str] = ("starting", "")      # (Status.state, Status.fault)
        self.goal_refusal = ""      # why the last goal sent was refused, until a goal is taken
        self._prepared: PreparedPlan | None = None
        # (t0_ns, executing plan, goal) → the success rule's answer: the exact check costs milliseconds
        self._goal_checked: tuple[int, Trajectory, GoalRegion, bool] | None = None

    # --- the goal -----------------------------------------------------------------------------------------------
    @property
    def goal(self) -> GoalRegion:
        return self._scene.goal

    def on_goal(self, goal: Goal, field_info: FieldInfo | None) -> None:
        """Switch to `goal`, guided by the field it names; `field_info` is that field's FieldInfo (None: no field
        service answered for it). A goal outside the inflated workspace, in an inflated obstacle, or with a field
        that is not served, is of the other method, leads elsewhere or is of an older map version than the field
        in use raises InputError (and is counted)."""
        try:
            region = self._checked_goal(goal, field_info)
            version = self._checked_version("goal.field_id", goal.field_id, field_info)
        except InputError as exc:
            self._counters.increment("goals_rejected")
            self.goal_refusal = str(exc)
            raise
        self.goal_refusal = ""
        self._scene = dataclasses.replace(self._scene, goal=region)
        self._use_field(goal.field_id, field_info, version)
        if not self.mission_complete:
            self._counters.increment("goals_abandoned")     # the goal flown so far, never reached
        self.mission_complete = False
        self._counters.increment("goals")

    @property
    def status(self) -> tuple[str, str]:
        """(Status.state, Status.fault): the health, or while it is fine, why the last goal was refused (what the
        operator's `hfmpc goal` prints)."""
        state, fault = self.health
        if not fault and self.goal_refusal:
            return state, f"{GOAL_REFUSED_FAULT}{self.goal_refusal}"
        return state, fault

    def _checked_goal(self, goal: Goal, field_info: FieldInfo | None) -> GoalRegion:
        region = checked_goal(self.planning_scene, goal)
        check_field_info("goal.field_id", goal.field_id, field_info, self.method, region)
        return region

    def _checked_version(self, name: str, field_id: str, field_info: FieldInfo) -> int:
        version = field_map_version(field_info)
        if version < self.map_version:
            self._counters.increment("fields_stale")
            raise InputError(name, field_id, f"is a field of map version {version}; version {self.map_version} "
                                             f"is in use")
        if not self.map.knows(version):
            raise InputError(name, field_id, f"is a field of map version {version}, which this planner has not "
                                             f"received (held: {self.map.version})")
        return version

    def _use_field(self, field_id: str, field_info: FieldInfo, version: int) -> None:
        self.field_id, self.map_version = field_id, version
        self.base_field = json.loads(field_info.meta_json).get("base_field", field_id)
        self._rebuild_core()

    @property
    def planning_scene(self) -> Scene:
        """The scene the plans avoid: the boxes of the field's map version and of the newest, and the goal."""
        return dataclasses.replace(self.map.scene_at(self.map_version, self.map.version), goal=self._scene.goal)

    def _rebuild_core(self) -> None:
        self._core = PlannerCore(self.config.planner, self.config.limits, self.planning_scene)
        self._prepared = None

    def on_map(self, update: MapUpdate) -> bool:
        """Adopt a newer map version: the half-spaces avoid its boxes too from the next cycle on (True), or nothing
        changes (an older or repeated version: False)."""
        if not self.map.apply(update):
            return False
        self._counters.increment("map_updates")
        if not self.map.knows(self.map_version):    # too old to be kept: the field's boxes are the newest's
            self.map_version = self.map.version
        self._rebuild_core()
        return True

    def wanted_field(self) -> tuple[str, FieldBuild] | None:
        """(the build key's field, the request) of the field the goal needs on the newest map, while the field in
        use is of an older one; None when it is of the newest."""
        if self.map_version >= self.map.version:
            return None
        goal = self._scene.goal
        return self.base_field, FieldBuild(stamp_ns=wall_clock_ns(), seq=self.map.version, center_m=goal.center,
                                           radius_m=goal.radius, map_version=self.map.version)

    def on_field_version(self, field_id: str, field_info: FieldInfo | None) -> None:
        """Switch to the served field `field_id` of the same goal on a newer map version (field id, map version and
        half-spaces at once); InputError (counted) for one of another kind or goal, or of an older version."""
        check_field_info("field_id", field_id, field_info, self.method, self._scene.goal)
        version = self._checked_version("field_id", field_id, field_info)
        if version == self.map_version:
            return
        self._use_field(field_id, field_info, version)
        self._counters.increment("field_switches")

    def check_field(self, field_info: FieldInfo) -> None:
        """Raise InputError (naming `field_id`) unless `field_info` is the FieldInfo of this planner's own field,
        of its method's kind and leading to its goal: what the process confirms before it plans."""
        if not isinstance(field_info, FieldInfo):
            raise InputError("field_info", type(field_info).__name__, "must be a hfmpc.common.messages.FieldInfo")
        check_field_info("field_id", self.field_id, field_info, self.method, self._scene.goal)
        self.base_field = json.loads(field_info.meta_json).get("base_field", self.field_id)

    # --- inputs -------------------------------------------------------------------------------------------------
    @property
    def _pose(self) -> Pose | None:
        return self._pose_gate.last

    def on_pose(self, pose: Pose) -> None:
        """Keep the latest measurement the pose gate takes (hfmpc.common.pose_gate: capture times after the last one,
        inside the workspace, no teleport); a refused one is counted as `poses_refused_<why>`."""
        refusal = self._pose_gate.judge(pose)
        if refusal:
            self._counters.increment(f"poses_refused_{refusal}")

    def on_accepted(self, plan: Trajectory) -> None:
        """The validator's accepted record of one of our plans (what the streamer received): it becomes the
        executing plan from its t0 on, whatever its verdict says or whether it comes at all."""
        if not isinstance(plan, Trajectory):
            raise InputError("plan", type(plan).__name__, "must be a hfmpc.common.messages.Trajectory")
        if self.epoch_ns is None or plan.epoch_ns != self.epoch_ns:
            self._counters.increment("foreign_accepted")    # another planner's (e.g. before a restart)
            return
        latest = self.reference.latest
        if latest is not None and latest.plan_id == plan.plan_id:
            self._counters.increment("repeated_accepted")   # the validator said again which plan it holds
            return
        if not self._ledger.is_ours(plan) and is_braking_plan(plan, self.reference):
            self.reference.accept(plan)     # the validator's braking after a map change: what the streamer flies
            self._counters.increment("map_brakes")
            self._counters.increment("accepted")
            return
        if not self._ledger.is_ours(plan):
            # not what we sent under that id (or an id we never sent): taken, our reference would no longer be the
            # validator's, and every later candidate would be refused as discontinuous
            self._counters.increment("foreign_accepted")
            return
        state = self._ledger.state(plan.plan_id)
        if state == "sent":
            self._ledger.mark(plan.plan_id, "plan")
            self._answered(plan.plan_id)
        elif state == "verdict":                            # its verdict came first: both are in
            self._ledger.forget(plan.plan_id)
        try:
            self.reference.accept(plan)
            self.reference.prune(self.reference.seconds(plan.t0_ns))
        except InputError:  # older than the executing plan: the validator broke the order
            self._counters.increment("out_of_order_verdicts")
            return
        self._discontinuous_in_a_row = 0
        self._counters.increment("accepted")

    def on_verdict(self, verdict: Verdict) -> None:
        """Bookkeeping of the validator's answer to one of our candidates (the reference is not touched). The
        accepted plan and its verdict come on two keys, so either may be handed over first."""
        if not isinstance(verdict, Verdict):
            raise InputError("verdict", type(verdict).__name__, "must be a hfmpc.common.messages.Verdict")
        state = self._ledger.state(verdict.plan_id)
        if state is None or state == "verdict":
            self._counters.increment("unknown_verdicts")
            return
        if state == "sent":
            self._answered(verdict.plan_id)
        if verdict.accepted and state == "sent":
            self._ledger.mark(verdict.plan_id, "verdict")   # its plan still to come (or lost: CandidateLedger.add)
        else:
            self._ledger.forget(verdict.plan_id)
        if not verdict.accepted:
            self._counters.increment("rejected")
            if "continuity" in verdict.failed:
                self._discontinuous_in_a_row += 1

    @property
    def answer_pending(self) -> bool:
        """The answer to the last candidate is not complete: nothing came yet, or an accepted verdict whose plan
        has not (the verdict and the plan travel on two keys, so the verdict may come first). Once it is, the
        reference is what the streamer flies, and the next cycle can be prepared."""
        return self._last_candidate is not None and self._ledger.state(self._last_candidate) in ("sent", "verdict")

    def _answered(self, plan_id: int) -> None:
        self._silent_cycles = 0
        if plan_id == self.awaiting_verdict:
            self.awaiting_verdict = None
        else:
            self._counters.increment("late_verdicts")

    # --- one cycle ----------------------------------------------------------------------------------------------
    def cycle(self, now_ns: int, directions_fn: DirectionsFn) -> Trajectory | None:
        """The candidate of the cycle starting at wall time `now_ns`, or None (and `health` says why)."""
        now_ns = _wall_ns("now_ns", now_ns)
        self._counters.increment("cycles")
        prepared, self._prepared = self._prepared, None     # for this cycle only
        if self.awaiting_verdict is not None:
            self._counters.increment("unanswered")
            self._silent_cycles += 1
            self.awaiting_verdict = None
        if self.mission_complete:
            self.health = ("ok", "")
            return None
        stale = self._mocap_problem(now_ns)
        if stale:
            self._counters.increment("mocap_stale_cycles")
            self.health = ("degraded", stale)
            return None
        t0_ns = self._start_ns(now_ns)
        if self._reached_goal(t0_ns):
            self.mission_complete = True
            self._counters.increment("missions_completed")
            self.health = ("ok", "")
            return None
        x0, source, prev_jerks, applied_jerk = self._initial_state(t0_ns)
        unstick = self._failed_solves_in_a_row >= UNSTICK_AFTER_FAILED_SOLVES
        try:
            if prepared is not None and not unstick \
                    and prepared.serves(self._core, t0_ns, x0, prev_jerks, applied_jerk):
                self._counters.increment("prepared_hits")
                result = prepared.result
            else:
                if prepared is not None:
                    self._counters.increment("prepared_misses")
                result = self._core.plan(x0, prev_jerks, applied_jerk, directions_fn, unstick=unstick)
                if unstick:
                    self._counters.increment("unstick_solves")
        except FieldTimeout as exc:
            self._counters.increment("field_timeouts")
            self.health = ("degraded", f"field {self.field_id!r}: {exc}")
            return None
        except FieldQueryError as exc:
            self._counters.increment("field_errors")
            self.health = ("degraded", f"field {self.field_id!r}: {exc}")
            return None
        if not result.ok:
            self._counters.increment("failed_solves")
            self._failed_solves_in_a_row += 1
            self.health = ("ok", "")
            return None
        self._failed_solves_in_a_row = 0
        candidate = Trajectory(
            stamp_ns=now_ns, seq=next(self._seq), plan_id=self._next_plan_id(), epoch_ns=self.epoch_ns,
            t0_ns=t0_ns, dt_s=self.config.planner.dt_s, x0=x0, jerk_mps3=result.jerks,
            committed_stages=self.config.planner.committed_stages, method=self.method,
            solve_ms=result.update_solve_ms, x0_source=source, map_version=self.map_version)
        if source == "measured" and self._discontinuous_in_a_row >= RESYNC_AFTER_DISCONTINUOUS:
            self._counters.increment("measured_resyncs")
        if source == "measured":
            self._discontinuous_in_a_row = 0
        for _ in range(self._ledger.add(candidate, self._plans_made)):
            self._counters.increment("accepted_verdicts_without_plan")
        self.awaiting_verdict = self._last_candidate = candidate.plan_id
        self._counters.increment("candidates")
        if self._silent_cycles >= SILENT_VALIDATOR_CYCLES:
            self.health = ("degraded", f"validator silent: no verdict for {SILENT_VALIDATOR_CYCLES} or more "
                                       f"candidates in a row")
        else:
            self.health = ("ok", "")
        return candidate

    def prepare(self, cycle_ns: int, directions_fn: DirectionsFn) -> bool:
        """Plan now for the cycle starting at wall time `cycle_ns`, as it will if no input changes before it (no
        new plan or goal, no pose that moves its start to the measured state); that cycle takes the result if its
        inputs are exactly these. False (nothing prepared) before the first accepted plan, once the mission is
        complete, when the next start depends on the measurement, or when the mission ends there. A field that
        fails raises FieldQueryError: the cycle will ask it again itself (and count what goes wrong then)."""
        cycle_ns = _wall_ns("cycle_ns", cycle_ns)
        self._prepared = None
        if self.epoch_ns is None or self.reference.latest is None or self.mission_complete or self._pose is None:
            return False
        t0_ns = self._start_ns(cycle_ns)
        if self._reached_goal(t0_ns):
            return False
        x0, source, prev_jerks, applied_jerk = self._initial_state(t0_ns)
        if source != "reference":
            return False
        core = self._core
        result = core.plan(x0, prev_jerks, applied_jerk, directions_fn)
        self._prepared = PreparedPlan(core, t0_ns, x0, prev_jerks, applied_jerk, result)
        return True

    def _mocap_problem(self, now_ns: int) -> str:
        if self._pose is None:
            return "mocap stale: no pose received yet"
        # The text names the condition, not the age: Status goes out on every change of it.
        if (now_ns - self._pose.capture_ns) * 1e-9 > self.config.mocap_stale_s:
            return f"mocap stale: the latest pose is older than {self.config.mocap_stale_s} s"
        return ""

    def _start_ns(self, now_ns: int) -> int:
        """t0 of this cycle's plan: one period ahead, on the stage grid of the mission."""
        lead_ns = now_ns + self.config.period_ns
        if self.epoch_ns is None:
            self.epoch_ns = lead_ns
            return lead_ns
        dt_ns = self.config.dt_ns
        return self.epoch_ns + (lead_ns - self.epoch_ns + dt_ns // 2) // dt_ns * dt_ns

    def _next_plan_id(self) -> int:
        self._plans_made += 1
        return self.epoch_ns - self.epoch_ns % _PLAN_IDS_PER_EPOCH + self._plans_made % _PLAN_IDS_PER_EPOCH

    def _reached_goal(self, t0_ns: int) -> bool:
        """The success rule, on the reference committed up to t0. The exact check costs milliseconds, so it runs
        only while the reference at t0 is inside the goal and slow (a dwell completing now ends in that state;
        one that ended a little earlier is caught by the next dwell: the planner holds still in the goal)."""
        executing = self.reference.latest
        if executing is None:
            return False
        goal = self._scene.goal
        checked = self._goal_checked
        if checked is not None and checked[0] == t0_ns and checked[1] is executing and checked[2] is goal:
            return checked[3]
        reached = dwell_complete(self.reference, self.reference.seconds(t0_ns), goal, self.config.success)
        self._goal_checked = (t0_ns, executing, goal, reached)
        return reached

    def _initial_state(self, t0_ns: int) -> tuple[np.ndarray, str, np.ndarray | None, np.ndarray | None]:
        """(x0, x0_source, previous jerks for the core's nominal, jerk applied just before t0)."""
        pose = self._pose
        if self.reference.latest is None:
            return at_rest(pose.position_m), "measured", None, None
        measured = np.concatenate([pose.position_m, pose.velocity_mps, np.zeros(3)])
        choice = select_initial_state(self.reference_state_at(pose.capture_ns), measured,
                                      self.config.planner.replan_threshold_m)
        resync = self._discontinuous_in_a_row >= RESYNC_AFTER_DISCONTINUOUS
        if choice.source == "measured" or resync:
            lead_s = (t0_ns - pose.capture_ns) * 1e-9
            x0 = np.concatenate([pose.position_m + lead_s * pose.velocity_mps, pose.velocity_mps, np.zeros(3)])
        else:
            x0 = self.reference_state_at(t0_ns)
        pc = self.config.planner
        t0_s = self.reference.seconds(t0_ns)
        future = self.reference.plan_future(t0_s)
        prev_jerks = None       # past the executing horizon the reference rests: so does the nominal
        if len(future):
            prev_jerks = aligned_previous(future, pc.horizon_stages, pc.committed_stages)
        return x0, "measured" if resync else choice.source, prev_jerks, self.reference.jerk_before(t0_s)

    def reference_state_at(self, t_ns: int) -> np.ndarray:
        """The executing reference's state [p, v, a] (9,) at wall time `t_ns` (after the first accepted plan)."""
        return self.reference.state_at(self.reference.seconds(t_ns))

    def warm_up(self) -> None:
        """Load the kernels the success check uses (compiled or from the cache) on a throwaway trajectory, without
        touching the node's state: the first cycle near the goal must not wait for them."""
        rest = Segments.from_plan(at_rest(self._scene.goal.center), 0.0, self.config.planner.dt_s,
                                  np.zeros((self.config.planner.horizon_stages, 3)))
        goal_dwell_end_s(rest, goal_center=self._scene.goal.center, goal_radius_m=self._scene.goal.radius,
                         rule=self.config.success)

