"""Replay: a recorded flight's poses and verdicts, fed into the planner library (PlannerNode) with the recorded cycle
times as its explicit clock and an in-process direction provider built from the same field, give the candidates the
planner process published (same t0, x0 source, x0 and jerks to 1e-9; plan ids aside).

What the node saw, and when. The planner process stamps a cycle (`candidate.stamp_ns` = the `now_ns` it passes to
`PlannerNode.cycle`), then takes the latest pose it has received and the answers waiting, without waiting (it
waited for the previous candidate's answer right after publishing it). Which messages had reached it is not
recorded, so it is reconstructed from the publishers' own stamps (`stamp_ns`: wall clock, one host): a pose or a
verdict published by the cycle's stamp. The recorder's log times cannot stand in:
they are its receive times, and a recorder starved of CPU receives in bursts (measured: 115 ms late on a loaded
2-core machine, verdicts logged after the next candidate). A message published less than DELIVERY_BOUND_S before its
cutoff may still have been in flight; when the first diverging cycle has such an input, the replay is re-run with
that input's delivery flipped (exactly, from the start: the node is not copyable). The flips are reported and
bounded; the tolerance stays 1e-9. The candidate itself naming the pose (seq) and the verdicts it was made from
would make this search unnecessary.

Test data `tests/data/arena_short.mcap` is a short real flight of the whole stack, recorded with
    python -m hfmpc.services.launch --timeout 3 --log DIR        (arena; the mission is cut short on purpose)
and `tests/data/arena_short.json` holds the fingerprint of the harmonic field it flew with; the test rebuilds that
field from `scenes/arena.toml` and refuses to replay against a different one.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from hfmpc.common.mcap_log import read_messages
from hfmpc.common.messages import Pose, Status, Trajectory, Verdict
from hfmpc.common.runtime import Counters
from hfmpc.common.scene import Scene, load_scene
from hfmpc.common.topics import render, status_key
from hfmpc.services.field.build import build_field
from hfmpc.services.field.fieldfile import Field
from hfmpc.common.field_client import FieldTimeout
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.planner.node import PlannerNode, PlannerNodeConfig

ROOT = Path(__file__).resolve().parents[1]
ARENA = ROOT / "scenes" / "arena.toml"
DATA = Path(__file__).resolve().parent / "data"
SHORT_MCAP = DATA / "arena_short.mcap"
SHORT_META = DATA / "arena_short.json"
FIELD_ID = "main"                   # hfmpc.services.stack_config.FIELD_ID: the id the planner process was started with
EXACT = 1e-9
# Publish → receive on loopback Zenoh: median 0.1–0.2 ms, p99 ≤ 0.5 ms idle; a few ms on a loaded machine.
DELIVERY_BOUND_NS = 5_000_000
MAX_FLIPS = 8


def field_fingerprint(field: Field) -> str:
    """sha256 of the harmonic field's log values: identical directions need identical u."""
    return hashlib.sha256(np.ascontiguousarray(field.u).tobytes()).hexdigest()


def recorded_scene_hash(path: Path) -> str | None:
    with open(path, "rb") as f:
        for record in make_reader(f).iter_metadata():
            if record.name == "hfmpc.scene":
                return record.metadata.get("content_hash")
    return None


@dataclass(frozen=True)
class FlightLog:
    """What the replay needs from a log: poses and verdicts sorted by publish stamp, candidates in cycle order, the
    validator's accepted plans by plan_id (the planner's executing plans; published just before their verdict)."""
    poses: tuple[Pose, ...]
    verdicts: tuple[Verdict, ...]
    candidates: tuple[Trajectory, ...]
    planner_status: tuple[Status, ...]
    accepted: dict[int, Trajectory]


def load_flight_log(path: Path, vehicle: str = "cf1") -> FlightLog:
    keys = {render("pose", vehicle=vehicle): Pose, render("verdict", vehicle=vehicle): Verdict,
            render("candidate", vehicle=vehicle): Trajectory, status_key(vehicle, "planner"): Status}
    found: dict[type, list] = {Pose: [], Verdict: [], Trajectory: [], Status: []}
    accepted_key, accepted = render("accepted", vehicle=vehicle), {}
    for topic, _log_ns, value in read_messages(path):
        kind = keys.get(topic)
        if kind is not None and isinstance(value, kind):
            found[kind].append(value)
        elif topic == accepted_key and isinstance(value, Trajectory):
            accepted[value.plan_id] = value
    by_stamp = lambda m: (m.stamp_ns, m.seq)     # noqa: E731
    return FlightLog(tuple(sorted(found[Pose], key=by_stamp)), tuple(sorted(found[Verdict], key=by_stamp)),
                     tuple(sorted(found[Trajectory], key=by_stamp)), tuple(sorted(found[Status], key=by_stamp)),
                     accepted)


@dataclass(frozen=True)
class CycleInputs:
    """Indices into FlightLog.poses / .verdicts delivered before one cycle, and the ones that may have been."""
    poses_upto: int                     # poses[:poses_upto] were published by the cycle's stamp
    verdicts: tuple[int, ...]           # verdicts delivered by the rule
    ambiguous: tuple[str, ...]          # "pose" (the latest one), "verdict:<i>": published within the bound


def cycle_inputs(log: FlightLog) -> list[CycleInputs]:
    pose_stamps = np.array([p.stamp_ns for p in log.poses], dtype=np.int64)
    out, given = [], set()
    for k, candidate in enumerate(log.candidates):
        now = candidate.stamp_ns
        upto = int(np.searchsorted(pose_stamps, now, side="right"))
        ambiguous = ["pose"] if upto > 0 and now - pose_stamps[upto - 1] < DELIVERY_BOUND_NS else []
        delivered = []
        for i, verdict in enumerate(log.verdicts):
            if i in given:
                continue
            if verdict.stamp_ns <= now:
                delivered.append(i)
            if abs(now - verdict.stamp_ns) < DELIVERY_BOUND_NS:
                ambiguous.append(f"verdict:{i}")
        given.update(delivered)
        out.append(CycleInputs(upto, tuple(delivered), tuple(ambiguous)))
    return out


@dataclass(frozen=True)
class Comparison:
    recorded: Trajectory
    replayed: Trajectory | None

    @property
    def matches(self) -> bool:
        r, p = self.recorded, self.replayed
        return (p is not None and p.t0_ns == r.t0_ns and p.epoch_ns == r.epoch_ns and p.x0_source == r.x0_source
                and p.jerk_mps3.shape == r.jerk_mps3.shape
                and float(np.max(np.abs(p.x0 - r.x0))) <= EXACT
                and float(np.max(np.abs(p.jerk_mps3 - r.jerk_mps3))) <= EXACT)

    def describe(self) -> str:
        r, p = self.recorded, self.replayed
        if p is None:
            return f"plan {r.plan_id}: the replay made no candidate"
        return (f"plan {r.plan_id}: t0 {p.t0_ns - r.t0_ns:+d} ns, source {p.x0_source}/{r.x0_source}, "
                f"|Δx0| {np.max(np.abs(p.x0 - r.x0)):.3g}, |Δjerk| {np.max(np.abs(p.jerk_mps3 - r.jerk_mps3)):.3g}")


_UNPRODUCTIVE_COUNTERS = ("failed_solves", "field_timeouts", "field_errors")


def unproductive_first_cycle_ns(log: FlightLog, period_ns: int) -> int | None:
    """The wall time of a planning cycle before the first candidate that made none, if there was one.

    The first cycle that plans fixes the mission epoch (its t0) whether or not it ends in a candidate: a failed
    solve — the QP's wall-clock cap is an input no replay has — or a field query that failed. The candidates show
    it (their epoch precedes the first t0); the planner's Status counters must confirm it.
    """
    first = log.candidates[0]
    if first.t0_ns == first.epoch_ns:
        return None
    before = [s for s in log.planner_status if s.stamp_ns <= first.stamp_ns]
    failures = max((sum(s.counters.get(name, 0) for name in _UNPRODUCTIVE_COUNTERS) for s in before), default=0)
    assert failures >= 1, (f"the first candidate's epoch {first.epoch_ns} precedes its t0 {first.t0_ns}, yet no "
                           f"planner Status before it counts a failed cycle")
    return first.epoch_ns - period_ns


def _declined(_points: np.ndarray) -> np.ndarray:
    """The provider of a cycle the log shows made no candidate: it fails the cycle as a field timeout does."""
    raise FieldTimeout("replaying a cycle that made no candidate")


def replay_once(log: FlightLog, inputs: list[CycleInputs], flips: frozenset[tuple[int, str]], scene: Scene,
                field: Field) -> list[Comparison]:
    """One replay from the start; `flips` toggles the delivery of ambiguous inputs (cycle index, input)."""
    # The live planner's OSQP wall-clock limit (a real-time guard) would make a replay on a loaded machine
    # load-dependent; the iteration cap, identical here, is what bounds the recorded solves.
    node = PlannerNode(scene, Counters(logging.getLogger("hfmpc.test-replay")), field_id=FIELD_ID,
                       config=PlannerNodeConfig(planner=PlannerConfig(osqp_time_limit_s=1.0)))
    fed_poses, held_back, out = 0, set(), []
    hidden_ns = unproductive_first_cycle_ns(log, node.config.period_ns)
    if hidden_ns is not None:
        while fed_poses < len(log.poses) and log.poses[fed_poses].stamp_ns <= hidden_ns:
            node.on_pose(log.poses[fed_poses])
            fed_poses += 1
        assert node.cycle(hidden_ns, _declined) is None and node.epoch_ns == log.candidates[0].epoch_ns
    for k, (candidate, given) in enumerate(zip(log.candidates, inputs)):
        upto = given.poses_upto - (1 if (k, "pose") in flips else 0)
        for i in range(fed_poses, upto):
            node.on_pose(log.poses[i])
        fed_poses = max(fed_poses, upto)
        delivered = set(given.verdicts) | held_back
        held_back = set()
        for i in (int(a.split(":")[1]) for a in given.ambiguous if a.startswith("verdict:") and (k, a) in flips):
            if i in delivered:
                delivered.discard(i)
                held_back.add(i)        # not yet at this cycle: then at the next one
            else:
                delivered.add(i)
        for i in sorted(delivered, key=lambda i: log.verdicts[i].stamp_ns):
            plan = log.accepted.get(log.verdicts[i].plan_id)
            if plan is not None:        # the validator publishes the accepted plan just before its verdict
                node.on_accepted(plan)
            node.on_verdict(log.verdicts[i])
        out.append(Comparison(candidate, node.cycle(candidate.stamp_ns, field.directions)))
    return out


@dataclass(frozen=True)
class ReplayResult:
    comparisons: list[Comparison]
    flips: frozenset[tuple[int, str]]

    @property
    def first_mismatch(self) -> int | None:
        return next((k for k, c in enumerate(self.comparisons) if not c.matches), None)


def replay(log: FlightLog, scene: Scene, field: Field) -> ReplayResult:
    """Replay with the delivery rule; at the first diverging cycle try its ambiguous inputs flipped, one at a time
    (a pose or verdict only acts on the cycle it reaches, so the first divergence is where the rule guessed
    wrong). Returns the best replay found: all candidates matching, or the first mismatch that no flip removes."""
    inputs = cycle_inputs(log)
    flips: frozenset[tuple[int, str]] = frozenset()
    result = ReplayResult(replay_once(log, inputs, flips, scene, field), flips)
    while result.first_mismatch is not None and len(result.flips) < MAX_FLIPS:
        k = result.first_mismatch
        better = None
        for item in inputs[k].ambiguous:
            trial = result.flips | {(k, item)}
            candidate = ReplayResult(replay_once(log, inputs, trial, scene, field), trial)
            if candidate.first_mismatch is None or candidate.first_mismatch > k:
                better = candidate
                break
        if better is None:
            break
        result = better
    return result


def assert_replays(log: FlightLog, scene: Scene, field: Field) -> ReplayResult:
    assert len(log.candidates) >= 10, "too short a flight to say anything"
    result = replay(log, scene, field)
    k = result.first_mismatch
    assert k is None, (f"candidate {k} of {len(log.candidates)} differs: {result.comparisons[k].describe()} "
                       f"(ambiguous inputs there: {cycle_inputs(log)[k].ambiguous}; flips tried {sorted(result.flips)})")
    return result


# ----------------------------------------------------------------------------------------------------------- tests

@pytest.fixture(scope="module")
def scene() -> Scene:
    return load_scene(ARENA)


@pytest.fixture(scope="module")
def field(scene) -> Field:
    return build_field(scene, "harmonic")


@pytest.fixture(scope="module")
def short_log() -> FlightLog:
    return load_flight_log(SHORT_MCAP)


def test_test_data_is_small_and_matches_the_scene_and_field(scene, field):
    assert SHORT_MCAP.stat().st_size < 1_000_000
    meta = json.loads(SHORT_META.read_text())
    assert recorded_scene_hash(SHORT_MCAP) == scene.content_hash, "scenes/arena.toml changed since the recording"
    assert field_fingerprint(field) == meta["field_u_sha256"], \
        "the harmonic field of arena.toml changed since the recording: re-record tests/data/arena_short.*"


def test_recorded_flight_replays_exactly(short_log, scene, field):
    result = assert_replays(short_log, scene, field)
    assert len(result.flips) <= 2, f"too many ambiguous inputs needed flipping: {sorted(result.flips)}"
    worst = max(max(float(np.max(np.abs(c.replayed.jerk_mps3 - c.recorded.jerk_mps3))),
                    float(np.max(np.abs(c.replayed.x0 - c.recorded.x0)))) for c in result.comparisons)
    assert worst <= EXACT


def test_replay_detects_a_changed_input(short_log, scene, field):
    """The comparison is not vacuous: a pose moved by 1 mm before the first cycle changes the first candidate."""
    first = short_log.candidates[0]
    upto = cycle_inputs(short_log)[0].poses_upto
    moved = list(short_log.poses)
    p = moved[upto - 1]
    moved[upto - 1] = Pose(stamp_ns=p.stamp_ns, seq=p.seq, capture_ns=p.capture_ns,
                           position_m=p.position_m + np.array([1e-3, 0.0, 0.0]),
                           orientation_xyzw=p.orientation_xyzw, velocity_mps=p.velocity_mps)
    changed = dataclasses.replace(short_log, poses=tuple(moved))
    comparisons = replay_once(changed, cycle_inputs(changed), frozenset(), scene, field)
    assert not comparisons[0].matches
    assert comparisons[0].replayed is not None
    assert np.max(np.abs(comparisons[0].replayed.x0 - first.x0)) == pytest.approx(1e-3, rel=1e-6)


def test_delivery_rule_uses_publish_stamps_not_log_times(short_log):
    inputs = cycle_inputs(short_log)
    for candidate, given in zip(short_log.candidates, inputs):
        assert all(p.stamp_ns <= candidate.stamp_ns for p in short_log.poses[:given.poses_upto])
        assert given.poses_upto == len(short_log.poses) or short_log.poses[given.poses_upto].stamp_ns > \
            candidate.stamp_ns
    # every verdict of a candidate but the last is handed to the node exactly once
    handed = [i for given in inputs for i in given.verdicts]
    assert len(handed) == len(set(handed))
    assert len(handed) >= len(short_log.candidates) - 1


def test_a_pose_still_in_flight_at_a_cycle_is_resolved_by_one_flip(short_log, scene, field):
    """A pose published 1 ms before the first cycle (far off: the planner cannot have used it) makes the delivery
    rule guess wrong; the search finds the one flip that explains the log, and nothing else changes."""
    first = short_log.candidates[0]
    upto = cycle_inputs(short_log)[0].poses_upto
    last = short_log.poses[upto - 1]
    in_flight = Pose(stamp_ns=first.stamp_ns - 1_000_000, seq=last.seq, capture_ns=last.capture_ns + 1,
                     position_m=last.position_m + np.array([0.05, 0.0, 0.0]),
                     orientation_xyzw=last.orientation_xyzw, velocity_mps=last.velocity_mps)
    poses = short_log.poses[:upto] + (in_flight,) + short_log.poses[upto:]
    changed = dataclasses.replace(short_log, poses=poses)
    assert cycle_inputs(changed)[0].ambiguous == ("pose",)
    assert not replay_once(changed, cycle_inputs(changed), frozenset(), scene, field)[0].matches
    result = assert_replays(changed, scene, field)
    assert result.flips == frozenset({(0, "pose")})
