"""`summary.json` of a distributed flight, computed from its MCAP log alone (docs/architecture.md).

Everything comes from what the recorder wrote, so the summary can be recomputed from `flight.mcap` by anyone:
- reference: the accepted plans (validator/accepted), each from its t0 until the next one starts, past its horizon
  its braking tail and then rest (hfmpc.common.reference.ExecutingReference: the rule the streamer flies);
- tracking error: |measured position − reference position at the pose's capture time| over the streamed span;
- minimum planned clearance: exact body clearance of that reference (hfmpc.common.metrics.min_clearance_m);
- goals: the scene's, then each the operator sent (`hfmpc goal`) that a plan may end in, with when it was sent and
  when the reference completed its dwell there before the next one was sent;
- success: the reference completes the dwell in the last goal (hfmpc.common.metrics) and the last measured pose
  lies in that goal ball, with no measured pose of the planned span inside an obstacle or outside the workspace
  (body clearance ≥ 0), the boxes added while flying included from the moment they were recorded;
- map_versions: each map version recorded on `hfmpc/map/update` (newer than the one before), when it came and
  its boxes;
- landing: after the planned span, the final pose, whether it is on the floor, the landing counters of the
  streamer, and the closest any pose of the way down came to a box (body radius subtracted; below 0 is a
  collision and no success): a vehicle that comes down onto a box shows here;
- QP solve times from the candidates' solve_ms; rejected updates from the verdicts; missed deadlines from the
  last Status counters of the planner and the streamer.

Every recorded message is read through the inbound gate (`hfmpc.common.inbound`) at its receive time, as the services
read it, and the reference is built from the accepted plans the streamer flew (a setpoint names its plan; a log
without setpoints: every accepted plan), so a hostile message in the log is counted under `refused_in_log`, never
used or a traceback. Poses pass the pose gate too (`hfmpc.common.pose_gate`), as every consumer reads them: a hostile
teleport in the log must not read as a collision. A real crash that throws the vehicle further than the gate
allows shows as `pose_teleport` (and the tracking error of the poses after it) under `refused_in_log`.
"""
from __future__ import annotations

import collections
import logging

import numpy as np

from hfmpc.common.envelope import EnvelopeConfig
from hfmpc.common.geometry import box_distances, clearance
from hfmpc.common.inbound import InboundGate
from hfmpc.common.log_arrays import PoseLog, accepted_plans, poses
from hfmpc.common.mcap_log import messages_on
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Goal, MapUpdate, Setpoint, Status, Trajectory, Verdict
from hfmpc.common.pose_gate import PoseGate, PoseGateConfig
from hfmpc.common.metrics import SuccessRule, goal_dwell_end_s, min_clearance_m, path_length_m
from hfmpc.common.reference import plan_tail, reference_of
from hfmpc.common.scene import Scene, reachable_goal
from hfmpc.common.topics import MAP_UPDATE_KEY, render, status_key


def _stats(values: np.ndarray) -> dict[str, float | None]:
    if len(values) == 0:
        return {"median": None, "p95": None, "max": None}
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95)),
            "max": float(np.max(values))}


class _Tally:
    def __init__(self):
        self.counts: collections.Counter = collections.Counter()

    def increment(self, name: str, n: int = 1) -> int:
        self.counts[name] += n
        return self.counts[name]


def _last_counters(path, vehicle: str, service: str, gate: InboundGate) -> dict[str, int]:
    rows = [m for _t, m in messages_on(path, status_key(vehicle, service), Status, gate) if m.service == service]
    return dict(rows[-1].counters) if rows else {}


def _gated_poses(pose_log: PoseLog, scene: Scene, tally: _Tally) -> PoseLog:
    """The poses the pose gate takes, in file order; the refused ones counted as `pose_<why>`."""
    gate = PoseGate(PoseGateConfig.for_scene(scene))
    keep = np.zeros(len(pose_log), dtype=bool)
    for i, pose in enumerate(pose_log.messages):
        refusal = gate.judge(pose)
        keep[i] = not refusal
        if refusal:
            tally.increment(f"pose_{refusal}")
    return pose_log.subset(keep)


def flight_summary(path, scene: Scene, vehicle: str = "cf1") -> dict:
    tally = _Tally()
    gate = InboundGate(EnvelopeConfig.for_scene(scene), tally, logging.getLogger("hfmpc.flight_summary"))
    flown = {m.plan_id for _t, m in messages_on(path, render("setpoint", vehicle=vehicle), Setpoint, gate)}
    plans = accepted_plans(path, vehicle, gate)
    if flown:
        plans = plans.subset(np.array([pid in flown for pid in plans.plan_id], dtype=bool))
    pose_log = _gated_poses(poses(path, vehicle, gate), scene, tally)
    candidates = [m for _t, m in messages_on(path, render("candidate", vehicle=vehicle), Trajectory, gate)]
    verdicts = [m for _t, m in messages_on(path, render("verdict", vehicle=vehicle), Verdict, gate)]
    planner_counters = _last_counters(path, vehicle, "planner", gate)
    streamer_counters = _last_counters(path, vehicle, "crazyflie", gate)
    summary: dict = {
        "scene": scene.name,
        "vehicle": vehicle,
        "accepted_plans": len(plans),
        "candidates": len(candidates),
        "rejected_updates": int(sum(not v.accepted for v in verdicts)),
        "qp_ms": _stats(np.array([c.solve_ms for c in candidates])),
        "missed_deadlines": {"planner": int(planner_counters.get("missed_deadlines", 0)),
                             "crazyflie": int(streamer_counters.get("missed_deadlines", 0))},
        "missions_completed": int(planner_counters.get("missions_completed", 0)),
        "poses": len(pose_log),
        "refused_in_log": {name: n for name, n in sorted(tally.counts.items())
                           if n and not name.startswith("received_")},
    }
    if len(plans) == 0 or len(pose_log) == 0:
        summary.update(success=False, reason="no accepted plan or no pose was recorded")
        return summary

    reference = reference_of(plans.messages, int(plans.messages[0].epoch_ns))
    t_first = int(min(p.t0_ns for p in plans.messages))
    # The span ends where the last plan's braking tail comes to rest, and the dwell of the success rule later: a
    # mission may end by braking into the goal, and the streamer then holds there (the launcher hovers for
    # SETTLE_S before it lands), which is the dwell.
    t_last = int(max(p.t0_ns + round((p.stages * p.dt_s + plan_tail(p).duration_s) * 1e9) for p in plans.messages)
                 + round((SuccessRule().dwell_s + DWELL_MARGIN_S) * 1e9))
    ref_traj = reference.segments(reference.seconds(t_first), reference.seconds(t_last))

    streamed = (pose_log.capture_ns >= t_first) & (pose_log.capture_ns <= t_last)
    measured = pose_log.position_m[streamed]
    expected = np.array([reference.state_at(reference.seconds(int(t)))[0:3]
                         for t in pose_log.capture_ns[streamed]]).reshape(-1, 3)
    error = np.linalg.norm(measured - expected, axis=1)
    body = scene.vehicle.body_radius
    # Take-off and landing (high-level commander, near the floor) are outside the planned span and not judged here.
    measured_clearance = clearance(measured, scene.obstacles_lo, scene.obstacles_hi,
                                   scene.workspace_min, scene.workspace_max) - body
    maps = _map_versions(path, gate)
    measured_clearance = np.minimum(measured_clearance, _added_box_clearance(
        maps, pose_log.capture_ns[streamed], measured) - body)
    goals = _goal_rows(path, vehicle, gate, scene, reference, t_first, t_last)
    dwell_end = goals[-1]["dwell_end_s"]
    final_goal = goals[-1]["region"]
    last_in_goal = bool(np.linalg.norm(pose_log.position_m[streamed][-1] - final_goal.center) <= final_goal.radius) \
        if streamed.any() else False
    min_measured = float(measured_clearance.min()) if len(measured) else float("nan")
    collision = bool(len(measured) and min_measured < 0.0)
    flown = ref_traj if dwell_end is None else ref_traj.truncate(dwell_end)
    landing = _landing(pose_log, t_last, scene, streamer_counters)
    summary.update({
        "success": bool(dwell_end is not None and last_in_goal and not collision and not landing["collision"]),
        "collision": collision,
        "duration_s": float(flown.duration_s),
        "planned_path_length_m": float(path_length_m(flown)),
        "min_planned_clearance_m": float(min_clearance_m(
            ref_traj, obstacles_lo=scene.obstacles_lo, obstacles_hi=scene.obstacles_hi,
            workspace_min=scene.workspace_min, workspace_max=scene.workspace_max, body_radius_m=body)),
        "min_measured_clearance_m": min_measured,
        "tracking_error_m": {"rms": float(np.sqrt(np.mean(error ** 2))) if len(error) else None,
                             "max": float(error.max()) if len(error) else None, "poses": int(len(error))},
        "landing": landing,
        "goals": [{"center_m": [float(v) for v in g["region"].center], "radius_m": float(g["region"].radius),
                   "sent_s": g["sent_s"], "reached_s": g["reached_s"]} for g in goals],
        "map_versions": [{"map_version": m.map_version, "sent_s": (log_ns - t_first) * 1e-9,
                          "boxes": {name: [m.min_m[i].tolist(), m.max_m[i].tolist()] for i, name in enumerate(m.names)},
                          "added": list(m.added), "removed": list(m.removed)} for log_ns, m in maps],
    })
    return summary


def _map_versions(path, gate: InboundGate) -> list[tuple[int, MapUpdate]]:
    """The map versions recorded on `hfmpc/map/update`, each newer than the one before (as the services adopt
    them), with their log times."""
    versions: list[tuple[int, MapUpdate]] = []
    for log_ns, update in messages_on(path, MAP_UPDATE_KEY, MapUpdate, gate):
        if not versions or update.map_version > versions[-1][1].map_version:
            versions.append((log_ns, update))
    return versions


def _added_box_clearance(maps: list[tuple[int, MapUpdate]], capture_ns: np.ndarray, points: np.ndarray
                         ) -> np.ndarray:
    """Distance (m) of each measured point to the boxes added while flying that stood when it was captured (inf:
    none)."""
    out = np.full(len(points), np.inf)
    for k, (since_ns, update) in enumerate(maps):
        until_ns = maps[k + 1][0] if k + 1 < len(maps) else np.iinfo(np.int64).max
        inside = (capture_ns >= since_ns) & (capture_ns < until_ns)
        if inside.any() and len(update.names):
            out[inside] = box_distances(points[inside], update.min_m, update.max_m).min(axis=-1)
    return out


def _goal_rows(path, vehicle: str, gate: InboundGate, scene: Scene, reference, t_first_ns: int,
               t_last_ns: int) -> list[dict]:
    """The scene's goal, then each goal the planner took, in order: when it was sent and when the reference
    completed its dwell there before the next one (seconds from the first plan; None: not reached), and that
    instant. A goal counts as taken when the planner's next Status shows its `goals` counter risen: the last goal
    recorded before that Status is the one it took (goals it refused, or any other message on the key, hostile
    ones included, do not count)."""
    recorded = []
    for log_ns, goal in messages_on(path, render("goal", vehicle=vehicle), Goal, gate):
        try:
            recorded.append((log_ns, reachable_goal(scene, goal.center_m, goal.radius_m), int(goal.stamp_ns)))
        except InputError:
            continue
    sent = [(scene.goal, t_first_ns)]
    taken_before, used = 0, -1
    for status_ns, status in messages_on(path, status_key(vehicle, "planner"), Status, gate):
        taken = int(status.counters.get("goals", 0)) if status.service == "planner" else taken_before
        if taken > taken_before:
            candidates = [i for i, (log_ns, _r, _s) in enumerate(recorded) if used < i and log_ns <= status_ns]
            if candidates:
                used = candidates[-1]
                sent.append((recorded[used][1], max(recorded[used][2], t_first_ns)))
        taken_before = max(taken_before, taken)
    rows = []
    for i, (region, since_ns) in enumerate(sent):
        until_ns = sent[i + 1][1] if i + 1 < len(sent) else t_last_ns
        dwell_end = None
        if until_ns > since_ns:
            window = reference.segments(reference.seconds(since_ns), reference.seconds(until_ns))
            dwell_end = goal_dwell_end_s(window, goal_center=region.center, goal_radius_m=region.radius)
        start_s = reference.seconds(t_first_ns)
        rows.append({"region": region, "sent_s": (since_ns - t_first_ns) * 1e-9, "dwell_end_s": dwell_end,
                     "reached_s": None if dwell_end is None else float(dwell_end - start_s)})
    return rows


LANDING_COUNTERS = ("landings_column", "landings_leg", "landing_holds", "mocap_losses")
DWELL_MARGIN_S = 0.05       # beyond the success rule's dwell, so that a dwell ending at the span's end is seen
_ON_FLOOR_M = 0.02


def _landing(pose_log: PoseLog, t_last_ns: int, scene: Scene, streamer: dict[str, int]) -> dict:
    """After the planned span: where the vehicle ended, whether it is on the floor, and whether any pose of the
    way down came closer to a box than the body radius (the floor and walls do not count: the vehicle lands)."""
    after = pose_log.capture_ns > t_last_ns
    out: dict = {name: int(streamer.get(name, 0)) for name in LANDING_COUNTERS}
    final = pose_log.position_m[-1]
    floor_z = float(scene.workspace_min[2])
    out.update(final_position_m=[round(float(v), 4) for v in final],
               on_floor=bool(final[2] - floor_z < _ON_FLOOR_M), collision=False, min_box_clearance_m=None)
    way_down = pose_log.position_m[after]
    if len(way_down) and len(scene.obstacles_lo):
        distance = box_distances(way_down, scene.obstacles_lo, scene.obstacles_hi).min(axis=-1)
        low = float((distance - scene.vehicle.body_radius).min())
        out.update(min_box_clearance_m=low, collision=bool(low < 0.0))
    return out
