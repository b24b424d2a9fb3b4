"""docs/architecture.md, bad input: two real flights of the whole stack (arena, every service its own process).
- Mocap blackout: mocap_sim (started last, so that its clock starts with the flight) loses every frame for 1 s
  mid-flight (`--blackout`): the planner publishes no candidate while the latest pose is older than 0.25 s, says
  so, and resumes when poses return; the mission completes.
- Fuzzer: during a flight a test client publishes malformed and hostile payloads on every key the services
  subscribe to (pose, candidate, verdict, accepted, goal) and sends them as field queries: nothing crashes, every
  service counts them in its Status, the field service answers each query with an error, and the flight succeeds.
Asserted from the recorded MCAP (and the field's replies). The blackout flight is in the slow tier (`-m slow`,
about 30 s): the planner's and the streamer's stale-pose rules are unit-tested (test_planner_node*.py,
test_crazyflie_streamer.py); a longer outage flown end to end is there too (test_mocap_loss_flight.py)."""
from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh

from hfmpc.common.envelope import EnvelopeConfig
from hfmpc.common.errors import InputError
from hfmpc.common.messages import DirectionQuery, DirectionReply, Goal, Pose, Trajectory, Verdict, decode, wall_clock_ns
from hfmpc.common.topics import field_query_key, render
from fault_rig import MOCAP_LAST, VEHICLE, Recording, assert_flight_succeeded, fly
from hostile_payloads import fuzz_corpus, fuzz_templates
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.stack_config import FIELD_ID, SERVICE_ORDER

# mocap_sim's clock starts with it: ~0.6 s to the first pose, 2 s take-off, then about 7 s of flight.
BLACKOUT_START_S, BLACKOUT_S = 4.5, 1.0
MOCAP_STALE_S = 0.25            # docs/architecture.md
PERIOD_S = PlannerConfig().period_s
FUZZ_ROUNDS = 3
REPEAT_WINDOW_S = EnvelopeConfig().window_s      # InboundGate: exact repeats within this are replays
TYPES = {"pose": Pose, "candidate": Trajectory, "accepted": Trajectory, "verdict": Verdict, "goal": Goal,
         "field_query": DirectionQuery}
# Who subscribes to what (docs/architecture.md); the recorder records every published key.
# Subscribers that keep only the newest pose (the planner and the validator take one per cycle / candidate): a
# fuzzed pose overwritten by a real one before it is taken is never seen, so for those only an upper bound holds.
LATEST_ONLY = {("planner", "pose"), ("validator", "pose")}
SUBSCRIBED = {"planner": ("pose", "accepted", "verdict", "goal"), "validator": ("candidate", "pose"),
              "crazyflie": ("accepted", "pose"), "field": ("field_query",)}


@pytest.mark.parametrize("key", sorted(TYPES))
def test_every_fuzz_payload_is_refused_by_decode(key):
    corpus = fuzz_corpus(fuzz_templates(wall_clock_ns())[key], np.random.default_rng(1))
    assert len(corpus) >= 20
    for payload in corpus:
        with pytest.raises(InputError):
            decode(payload, TYPES[key])


# ------------------------------------------------------------------------------------------------- blackout

@pytest.fixture(scope="module")
def blackout(tmp_path_factory):
    def fly_through(stack, watch, log) -> None:
        watch.wait(lambda: watch.counter("planner", "missions_completed") > 0, "the mission to complete",
                   timeout_s=90.0)

    flight = fly(tmp_path_factory.mktemp("blackout"), fly_through, order=MOCAP_LAST,
                 mocap_args=("--blackout", f"{BLACKOUT_START_S}:{BLACKOUT_S}"))
    return flight, Recording(flight.mcap)


def _pose_gap(rec: Recording) -> tuple[int, int]:
    capture, _position = rec.pose_array()
    gaps = np.diff(capture)
    big = np.flatnonzero(gaps > MOCAP_STALE_S * 1e9)
    assert len(big) == 1, f"expected one pose gap beyond {MOCAP_STALE_S} s, got {gaps[big] * 1e-9}"
    return int(capture[big[0]]), int(capture[big[0] + 1])


@pytest.mark.slow
@pytest.mark.process
def test_blackout_mid_flight_then_the_mission_completes(blackout):
    flight, rec = blackout
    assert_flight_succeeded(flight)
    last_pose_ns, back_ns = _pose_gap(rec)
    assert abs((back_ns - last_pose_ns) * 1e-9 - BLACKOUT_S) < 0.1
    plans = [t for t, _p in rec.accepted]
    assert plans[0] < last_pose_ns - 1e9 and plans[-1] > back_ns + 1e9, "the blackout was not mid-flight"


@pytest.mark.slow
@pytest.mark.process
def test_no_candidate_while_mocap_is_stale(blackout):
    flight, rec = blackout
    last_pose_ns, back_ns = _pose_gap(rec)
    stale_from = last_pose_ns + round((MOCAP_STALE_S + PERIOD_S) * 1e9)     # the planner sees it within a cycle
    assert [c for _t, c in rec.candidates if stale_from < c.stamp_ns < back_ns] == []
    assert [c for _t, c in rec.candidates if last_pose_ns - 0.5e9 < c.stamp_ns < last_pose_ns], \
        "the planner was not publishing before the blackout"
    resumed = [c.stamp_ns for _t, c in rec.candidates if c.stamp_ns > back_ns]
    assert resumed and resumed[0] - back_ns < 1e9, "the planner did not resume within 1 s of the poses' return"
    stale_cycles = rec.counter_rise("planner", "mocap_stale_cycles", last_pose_ns, back_ns + 1_500_000_000)
    expected = (BLACKOUT_S - MOCAP_STALE_S) / PERIOD_S
    assert expected - 2 <= stale_cycles <= expected + 2, stale_cycles
    faults = [s.fault for s in rec.statuses("planner", last_pose_ns, back_ns + 500_000_000)]
    assert any(f.startswith("mocap stale") for f in faults), faults
    faults = [s.fault for s in rec.statuses("crazyflie", last_pose_ns, back_ns + 500_000_000)]
    assert any(f.startswith("mocap stale") for f in faults), faults
    print(f"blackout {(back_ns - last_pose_ns) * 1e-9:.2f} s: last candidate "
          f"{(max(c.stamp_ns for _t, c in rec.candidates if c.stamp_ns < back_ns) - last_pose_ns) * 1e-9:.2f} s "
          f"after the last pose, first {(resumed[0] - back_ns) * 1e-9:.2f} s after the first pose back")


# --------------------------------------------------------------------------------------------------- fuzzer

def _fuzz(session: zenoh.Session, log_notes: dict) -> None:
    """FUZZ_ROUNDS passes over every key's corpus (the oversized payload only in the first), paced so that no
    service's inbox overflows; puts block rather than drop, so that every payload is delivered. Rounds are further
    apart than the gates' repeat window, so a payload that is the same in every round is judged anew each time
    (within the window it would be counted as a replay)."""
    rng = np.random.default_rng(7)
    sent = {key: 0 for key in TYPES}
    error_replies = 0
    publishers = {key: session.declare_publisher(render(key, vehicle=VEHICLE),
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
                  for key in TYPES if key != "field_query"}
    try:
        for round_index in range(FUZZ_ROUNDS):
            if round_index:     # the time between rounds is the subject: past the repeat window (see above)
                time.sleep(REPEAT_WINDOW_S + 0.2)
            for key, template in fuzz_templates(wall_clock_ns()).items():
                corpus = fuzz_corpus(template, rng)
                for payload in corpus[:-1] if round_index else corpus:
                    if key == "field_query":
                        for reply in session.get(field_query_key(FIELD_ID), payload=payload, timeout=5.0):
                            answer = decode(reply.ok.payload.to_bytes(), DirectionReply)
                            error_replies += answer.error.startswith("malformed query")
                    else:
                        publishers[key].put(payload)
                    sent[key] += 1
                    time.sleep(0.005)       # pacing, so that no service's inbox overflows
    finally:
        for publisher in publishers.values():
            publisher.undeclare()
    log_notes.update(sent=sent, error_replies=error_replies)


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory):
    def fuzz_mid_flight(stack, watch, log) -> None:
        watch.flying_on_plans(0, plans=5)
        log.notes["fuzz_start_ns"] = wall_clock_ns()
        _fuzz(watch.session, log.notes)
        log.notes["fuzz_end_ns"] = wall_clock_ns()

    flight = fly(tmp_path_factory.mktemp("fuzzer"), fuzz_mid_flight)
    return flight, Recording(flight.mcap)


@pytest.mark.process
def test_fuzzed_flight_succeeds_and_nothing_crashed(fuzzed):
    flight, rec = fuzzed
    assert_flight_succeeded(flight)
    assert flight.ok, flight.describe()
    assert set(flight.summary["exit_codes"].values()) == {0}, flight.describe()
    plans = [t for t, _p in rec.accepted]
    assert plans[0] < flight.notes["fuzz_start_ns"] < plans[-1], "the fuzzing did not begin during the flight"
    for service in SERVICE_ORDER:
        starts = [c for c in rec.liveliness if c.service == service and c.alive]
        assert len(starts) == 1, f"{service} came up {len(starts)} times"
        assert rec.statuses(service)[-1].counters.get("internal_errors", 0) == 0, service


@pytest.mark.process
@pytest.mark.parametrize("service", sorted(SUBSCRIBED))
def test_every_service_counts_the_malformed_messages(fuzzed, service):
    """Each bad payload a service received is counted by its inbound gate: as `malformed` when it does not decode,
    `refused_oversize` when it is too big to be read, `refused_flood` beyond its key's rate budget, or as dropped (`queries_dropped`) when the field service's
    bounded queue was full."""
    flight, rec = fuzzed
    sent = flight.notes["sent"]
    counters = rec.statuses(service)[-1].counters
    dropped = counters.get("queries_dropped", 0)
    counted = sum(counters.get(name, 0) for name in ("malformed", "refused_oversize", "refused_flood")) + dropped
    exact = sum(sent[key] for key in SUBSCRIBED[service] if (service, key) not in LATEST_ONLY)
    bound = sum(sent[key] for key in SUBSCRIBED[service])
    assert exact <= counted <= bound, (service, counters, sent)
    print(f"{service}: counted {counters.get('malformed', 0)} malformed, {counters.get('refused_oversize', 0)} "
          f"oversize, {dropped} dropped (sent {exact})")


@pytest.mark.process
def test_the_recorder_records_and_counts_every_fuzz_payload(fuzzed):
    flight, rec = fuzzed
    sent = flight.notes["sent"]
    published = sum(n for key, n in sent.items() if key != "field_query")
    after = [s for t, s in rec.status["recorder"] if t > flight.notes["fuzz_end_ns"] + 1_500_000_000]
    assert after, "no recorder Status after the fuzzing"
    counts = after[-1].counters     # a flood is recorded as counts, not bytes: exact repeats, beyond the budget
    # (real messages repeated byte for byte, the validator's repeated accepted record, count as repeats too)
    recorded = counts.get("malformed", 0) + sum(counts.get(f"{why}_not_recorded", 0)
                                                for why in ("repeats", "flood", "oversize"))
    assert counts.get("malformed", 0) <= published <= recorded, (counts, sent)
    assert after[-1].counters.get("queue_dropped", 0) == 0


@pytest.mark.process
def test_the_field_service_answers_every_malformed_query_with_an_error(fuzzed):
    flight, _rec = fuzzed
    assert flight.notes["error_replies"] == flight.notes["sent"]["field_query"]
