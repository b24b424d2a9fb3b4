"""Shared service runtime: flags, Zenoh config, the rate loop's deadline arithmetic (injected clock), counters,
and the service session / sample and query hand-off against real in-process Zenoh sessions on loopback."""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from hfmpc.common import runtime as rt
from hfmpc.common.errors import InputError
from hfmpc.common.inbound import EnvelopeConfig, InboundGate
from hfmpc.common.messages import Goal, Status, decode, encode, wall_clock_ns
from loopback import free_endpoint

REPO = Path(__file__).resolve().parents[1]


def parse(*argv: str) -> argparse.Namespace:
    return argparse.ArgumentParser(parents=[rt.service_flags()]).parse_args(list(argv))


def peer(listen: str | None = None, connect: str | None = None) -> zenoh.Session:
    return zenoh.open(rt.zenoh_config(parse(*(["--listen", listen] if listen else []),
                                            *(["--connect", connect] if connect else []))))


def wait_for(predicate, timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


# ---------------------------------------------------------------------------------------------------- flags, config

def test_flag_defaults_and_values():
    args = parse()
    assert (args.vehicle, args.connect, args.listen, args.config, args.log_level) == ("cf1", [], [], None, "info")
    args = parse("--vehicle", "cf2", "--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2",
                 "--listen", "tcp/127.0.0.1:3", "--log-level", "debug")
    assert args.vehicle == "cf2" and args.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert args.listen == ["tcp/127.0.0.1:3"] and args.log_level == "debug"


@pytest.mark.parametrize("argv", [["--vehicle", "a/b"], ["--vehicle", "field"], ["--log-level", "loud"]])
def test_bad_flags_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as info:
        parse(*argv)
    assert info.value.code == 2
    assert argv[1] in capsys.readouterr().err


def test_config_defaults_without_endpoints():
    config = rt.zenoh_config(parse())
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("transport/link/tx/lease")) == rt.LEASE_MS
    # no explicit topology: scouting keeps Zenoh's default
    assert config.get_json("scouting/multicast/enabled") == zenoh.Config().get_json("scouting/multicast/enabled")


def test_config_explicit_endpoints_switch_scouting_off():
    config = rt.zenoh_config(parse("--connect", "tcp/127.0.0.1:7000", "--listen", "tcp/127.0.0.1:7001"))
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7000"]
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("scouting/gossip/enabled")) is False      # no autoconnect beyond the flags
    only_listen = rt.zenoh_config(parse("--listen", "tcp/127.0.0.1:7001"))
    assert json.loads(only_listen.get_json("scouting/multicast/enabled")) is False
    assert json.loads(only_listen.get_json("scouting/gossip/enabled")) is False
    assert rt.zenoh_config(parse()).get_json("scouting/gossip/enabled") \
        == zenoh.Config().get_json("scouting/gossip/enabled")                    # no flags: Zenoh's default


def test_config_file_first_then_flags(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "client", // comment: json5\n'
                    '  connect: { endpoints: ["tcp/127.0.0.1:9000"] },\n'
                    '  transport: { link: { tx: { lease: 3000 } } } }')
    from_file = rt.zenoh_config(parse("--config", str(path)))
    assert json.loads(from_file.get_json("mode")) == "client"                    # the file's choice stays
    assert json.loads(from_file.get_json("transport/link/tx/lease")) == 3000
    assert json.loads(from_file.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9000"]
    overridden = rt.zenoh_config(parse("--config", str(path), "--connect", "tcp/127.0.0.1:9001"))
    assert json.loads(overridden.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9001"]
    assert json.loads(overridden.get_json("scouting/multicast/enabled")) is False
    plain = tmp_path / "plain.json5"
    plain.write_text("{ }")
    defaults = rt.zenoh_config(parse("--config", str(plain)))                   # file silent: runtime defaults
    assert json.loads(defaults.get_json("mode")) == "peer"
    assert json.loads(defaults.get_json("transport/link/tx/lease")) == rt.LEASE_MS


def test_shipped_peer_profile_loads():
    config = rt.zenoh_config(parse("--config", str(REPO / "deploy" / "zenoh-peer.json5")))
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("transport/link/tx/lease")) == rt.LEASE_MS


@pytest.mark.parametrize("content, reason", [("{ mode: ", "--config"), ("{ bogus: 1 }", "--config")])
def test_bad_config_file_is_input_error(tmp_path, content, reason):
    path = tmp_path / "bad.json5"
    path.write_text(content)
    with pytest.raises(InputError) as info:
        rt.zenoh_config(parse("--config", str(path)))
    assert info.value.field == reason and info.value.value == str(path)
    with pytest.raises(InputError) as info:
        rt.zenoh_config(parse("--config", str(tmp_path / "missing.json5")))
    assert info.value.field == "--config"


def test_bad_endpoint_is_input_error():
    with pytest.raises(InputError) as info:
        rt.zenoh_config(parse("--connect", "not-an-endpoint"))
    assert info.value.field == "--connect" and info.value.value == ["not-an-endpoint"]


# ---------------------------------------------------------------------------------------------------- rate loop

class FakeClock:
    """A clock the test moves; `sleep` advances it exactly, like an ideal scheduler."""

    def __init__(self, start: float = 100.0):
        self.now = start
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


def test_rate_loop_deadlines_never_drift():
    clock = FakeClock()
    loop = rt.RateLoop(0.01, clock=clock, sleep=clock.sleep)
    wakes = []
    for k in range(1, 1001):
        assert loop.wait()
        wakes.append(clock.now)
        clock.now += 0.0037                      # work of the body: less than a period
    expected = 100.0 + 0.01 * np.arange(1, 1001)
    assert np.abs(np.array(wakes) - expected).max() < 1e-9
    assert loop.missed == 0 and loop.ticks == 1000


def test_rate_loop_sleeps_only_the_rest_of_the_period():
    clock = FakeClock(0.0)
    loop = rt.RateLoop(0.1, clock=clock, sleep=clock.sleep)
    loop.wait()
    clock.now += 0.03
    loop.wait()
    assert clock.sleeps == pytest.approx([0.1, 0.07])


def test_rate_loop_overrun_skips_to_next_future_slot_and_counts():
    clock = FakeClock(0.0)
    loop = rt.RateLoop(0.1, clock=clock, sleep=clock.sleep)
    assert loop.wait() and clock.now == pytest.approx(0.1)
    clock.now = 0.1 + 0.25                       # the body overran deadlines 0.2 and 0.3
    assert loop.wait()
    assert clock.now == pytest.approx(0.4) and loop.missed == 2
    clock.now = 0.45
    assert loop.wait() and clock.now == pytest.approx(0.5) and loop.missed == 2
    clock.now = 0.5 + 0.1                        # exactly on the next deadline: on time, not missed
    assert loop.wait() and clock.now == pytest.approx(0.6) and loop.missed == 2
    clock.now = 0.6 + 0.1 + 1e-6                 # just past it: one slot lost
    assert loop.wait() and clock.now == pytest.approx(0.8) and loop.missed == 3


def test_rate_loop_schedule_is_pure_arithmetic():
    loop = rt.RateLoop(0.25, clock=lambda: 10.0, sleep=lambda s: None)
    assert loop.schedule(10.0) == 10.25
    assert loop.schedule(10.1) == 10.5
    assert loop.schedule(11.3) == 11.5 and loop.missed == 3    # 10.75, 11.0, 11.25 passed
    assert loop.deadline_s(6) == 11.5


def test_rate_loop_rounding_just_before_a_boundary():
    # 1.7 / 0.1 rounds to 17.0 although the deadline 17·0.1 = 1.7000000000000002 is still ahead of 1.7
    loop = rt.RateLoop(0.1, clock=lambda: 0.0, sleep=lambda s: None)
    assert loop.schedule(1.7) == 17 * 0.1 and loop.missed == 16
    loop = rt.RateLoop(1 / 3, clock=lambda: 0.0, sleep=lambda s: None)
    assert loop.schedule(0.9999999999999999) == 3 * (1 / 3) and loop.missed == 2


def reference_schedule(start: float, period: float, last_k: int, now: float) -> tuple[int, int]:
    """Brute force: the first slot after `last_k` whose deadline is ahead of `now` (or `last_k`+1 if that one is
    not yet passed), and how many slots were skipped."""
    k = last_k + 1
    if now <= start + k * period:
        return k, 0
    skipped = 0
    while start + k * period <= now:
        k += 1
        skipped += 1
    return k, skipped


@settings(max_examples=300, deadline=None)
@given(st.floats(0.0, 1e6), st.sampled_from([0.001, 0.01, 0.1, 1 / 3, 0.25, 1.0]),
       st.lists(st.floats(0.0, 50.0), min_size=1, max_size=20), st.booleans())
def test_rate_loop_schedule_matches_brute_force(start, period, advances_in_periods, on_boundary):
    loop = rt.RateLoop(period, clock=lambda: start, sleep=lambda s: None)
    now, last_k, missed = start, 0, 0
    for advance in advances_in_periods:
        # optionally land exactly on a slot boundary, where rounding of (now - start) / period bites
        now = start + round(advance + last_k) * period if on_boundary else now + advance * period
        k, skipped = reference_schedule(start, period, last_k, now)
        assert loop.schedule(now) == start + k * period
        last_k, missed = k, missed + skipped
        assert loop.missed == missed
        now = max(now, start + k * period)       # the loop slept until that deadline


def test_rate_loop_stop_returns_false_promptly():
    stop = threading.Event()
    loop = rt.RateLoop(5.0, stop=stop)
    threading.Timer(0.05, stop.set).start()
    t0 = time.monotonic()
    assert loop.wait() is False
    assert time.monotonic() - t0 < 2.0           # woke by the event, not after the 5 s period


@pytest.mark.parametrize("period", [0, -1, float("nan"), float("inf"), "1"])
def test_rate_loop_refuses_bad_periods(period):
    with pytest.raises(InputError) as info:
        rt.RateLoop(period)
    assert info.value.field == "period_s"


# ---------------------------------------------------------------------------------------------------- counters

def test_counters_count_and_rate_limit_logging(caplog):
    log = logging.getLogger("hfmpc.test-counters")
    counters = rt.Counters(log)
    with caplog.at_level(logging.WARNING, logger=log.name):
        for i in range(2500):
            counters.malformed("hfmpc/cf1/mocap/pose", InputError("Pose.seq", i, "bad"))
    assert counters.get("malformed") == 2500
    logged = [r for r in caplog.records if "malformed" in r.getMessage()]
    assert len(logged) == rt.Counters.LOG_FIRST + 2      # first five, then #1000 and #2000
    assert counters.increment("replies", 3) == 3 and counters.snapshot() == {"malformed": 2500, "replies": 3}


def test_counters_are_thread_safe():
    counters = rt.Counters(logging.getLogger("hfmpc.test"))
    threads = [threading.Thread(target=lambda: [counters.increment("n") for _ in range(5000)]) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert counters.get("n") == 20000


def test_guarded_counts_an_exception_and_goes_on():
    counters = rt.Counters(logging.getLogger("hfmpc.test"))
    calls = []

    def handler(x):
        calls.append(x)
        if x < 0:
            raise ValueError("boom")

    guarded = rt.guarded(counters, logging.getLogger("hfmpc.test"), "handling", handler)
    for x in (1, -1, 2):
        guarded(x)
    assert calls == [1, -1, 2] and counters.get("internal_errors") == 1


# ---------------------------------------------------------------------------------------------------- sessions

def test_service_session_liveliness_status_signals_and_close():
    endpoint = free_endpoint()
    observer = peer(listen=endpoint)
    try:
        alive_events = []
        observer.liveliness().declare_subscriber("hfmpc/cf9/*/alive",
                                                 lambda s: alive_events.append((str(s.key_expr), str(s.kind))))
        statuses = observer.declare_subscriber("hfmpc/cf9/*/status", zenoh.handlers.FifoChannel(16))
        before = signal.getsignal(signal.SIGTERM)
        args = parse("--vehicle", "cf9", "--connect", endpoint, "--log-level", "warning")
        with rt.service_session("planner", args) as ctx:
            assert ctx.key("status") == "hfmpc/cf9/planner/status"
            assert ctx.key("pose") == "hfmpc/cf9/mocap/pose"
            assert ctx.key("field_query", field="f1") == "hfmpc/field/f1/query"
            assert wait_for(lambda: ("hfmpc/cf9/planner/alive", "SampleKind.PUT") in alive_events)
            tokens = list(observer.liveliness().get("hfmpc/cf9/**", timeout=1.0))
            assert [str(r.ok.key_expr) for r in tokens if r.ok] == ["hfmpc/cf9/planner/alive"]
            ctx.counters.increment("cycles", 7)
            assert wait_for(lambda: _published(ctx, statuses))
            assert not ctx.stop.is_set()
            os.kill(os.getpid(), signal.SIGTERM)
            assert ctx.stop.wait(2.0)
            session = ctx.session
        assert session.is_closed()
        assert signal.getsignal(signal.SIGTERM) is before
        assert wait_for(lambda: ("hfmpc/cf9/planner/alive", "SampleKind.DELETE") in alive_events)
    finally:
        observer.close()


def _published(ctx: rt.ServiceContext, statuses) -> bool:
    """Publish a status (again: the subscriber may not be matched yet) and check what arrived."""
    ctx.publish_status("degraded", fault="x" * 3000)
    sample = statuses.try_recv()
    if sample is None:
        return False
    status = decode(sample.payload.to_bytes(), Status)
    assert str(sample.key_expr) == "hfmpc/cf9/planner/status"
    assert (status.service, status.state) == ("planner", "degraded")
    assert status.counters["cycles"] == 7 and status.counters["refused_replay"] == 0
    assert status.fault == "x" * 2000
    return True


def test_service_session_can_defer_liveliness_until_ready():
    endpoint = free_endpoint()
    with peer(listen=endpoint) as observer:
        def tokens() -> list[str]:
            return [str(r.ok.key_expr) for r in observer.liveliness().get("hfmpc/**", timeout=1.0) if r.ok]

        args = parse("--vehicle", "cf3", "--connect", endpoint, "--log-level", "warning")
        with rt.service_session("field", args, alive=False) as ctx:
            assert wait_for(lambda: ctx.session.info.peers_zid() != [])
            assert tokens() == []
            ctx.declare_alive()
            ctx.declare_alive()
            assert wait_for(lambda: tokens() == ["hfmpc/cf3/field/alive"])
        assert wait_for(lambda: tokens() == [])


def test_service_session_closes_on_exception():
    args = parse("--listen", free_endpoint(), "--log-level", "warning")
    with pytest.raises(RuntimeError, match="boom"):
        with rt.service_session("validator", args) as ctx:
            session = ctx.session
            raise RuntimeError("boom")
    assert session.is_closed()


def test_service_session_refuses_busy_listen_port_and_unknown_service():
    endpoint = free_endpoint()
    holder = peer(listen=endpoint)
    try:
        with pytest.raises(InputError) as info:
            with rt.service_session("planner", parse("--listen", endpoint)):
                pass
        assert info.value.field == "zenoh" and "in use" in info.value.reason
    finally:
        holder.close()
    with pytest.raises(InputError) as info:
        with rt.service_session("plannr", parse()):
            pass
    assert info.value.field == "service"


def test_an_inbox_admits_through_the_gate_and_keeps_the_newest():
    endpoint = free_endpoint()
    log = logging.getLogger("hfmpc.test")
    counters = rt.Counters(log)
    ctx = argparse.Namespace(counters=counters, log=log, gate=InboundGate(EnvelopeConfig(), counters, log))
    inbox = rt.Inbox(ctx, "goals", capacity=2)
    key = "hfmpc/cf1/mission/goal"

    def goal(seq: int) -> Goal:
        return Goal(stamp_ns=wall_clock_ns(), seq=seq, center_m=[1, 2, 3], radius_m=0.3, field_id="f")

    with peer(listen=endpoint) as sub_side, peer(connect=endpoint) as pub_side:
        sub_side.declare_subscriber(key, inbox.callback(Goal))
        # until the subscription has reached the publisher, puts go nowhere: probe first
        assert wait_for(lambda: pub_side.put(key, encode(goal(0))) or inbox.get() is not None)
        time.sleep(0.05)
        inbox.take_all()
        first = goal(1)
        for payload in (encode(first), b"\x93hostile", encode(first), encode(goal(2)), encode(goal(3))):
            pub_side.put(key, payload)
        assert wait_for(lambda: counters.get("dropped_goals") >= 1)
        assert [g.seq for g in inbox.take_all()] == [2, 3]     # full: the oldest went
        assert counters.get("malformed") == 1 and counters.get("refused_replay") == 1
        assert inbox.get() is None


# ---------------------------------------------------------------------------------------------------- query worker

def test_query_worker_answers_off_the_callback_thread():
    endpoint = free_endpoint()
    log = logging.getLogger("hfmpc.test-worker")
    counters = rt.Counters(log)
    threads = []

    def answer(payload: bytes) -> bytes:
        threads.append(threading.current_thread().name)
        if payload == b"fail":
            raise ValueError("bad luck")
        return payload[::-1]

    with peer(listen=endpoint) as server, peer(connect=endpoint) as client:
        worker = rt.QueryWorker(counters, log)
        server.declare_queryable("t/echo", worker.callback("t/echo", answer))
        assert wait_for(lambda: bool(list(client.get("t/echo", payload=b"ping", timeout=0.5))))
        replies = list(client.get("t/echo", payload=b"abc", timeout=1.0))
        assert [r.ok.payload.to_bytes() for r in replies] == [b"cba"]
        failed = list(client.get("t/echo", payload=b"fail", timeout=1.0))
        assert failed[0].ok is None and b"internal error: ValueError: bad luck" in failed[0].err.payload.to_bytes()
        empty = list(client.get("t/echo", timeout=1.0))
        assert empty[0].ok.payload.to_bytes() == b""
        worker.close()
    assert set(threads) == {"query-worker"}
    assert counters.get("internal_errors") == 1 and counters.get("replies") >= 3


def test_query_worker_drops_when_full_instead_of_blocking():
    endpoint = free_endpoint()
    log = logging.getLogger("hfmpc.test-worker")
    counters = rt.Counters(log)
    release = threading.Event()
    started = threading.Event()

    def slow(payload: bytes) -> bytes:
        started.set()
        release.wait(5.0)
        return payload

    with peer(listen=endpoint) as server, peer(connect=endpoint) as client:
        worker = rt.QueryWorker(counters, log, capacity=1)
        server.declare_queryable("t/slow", worker.callback("t/slow", slow))
        time.sleep(0.2)
        first = client.get("t/slow", payload=b"1", timeout=5.0)        # taken by the worker, which then blocks
        assert started.wait(2.0)
        second = client.get("t/slow", payload=b"2", timeout=5.0)       # waits in the queue
        assert wait_for(lambda: worker._queue.full())
        t0 = time.monotonic()
        third = list(client.get("t/slow", payload=b"3", timeout=5.0))  # queue full: dropped at once
        assert third == [] and time.monotonic() - t0 < 2.0
        assert counters.get("queries_dropped") == 1
        release.set()
        assert [r.ok.payload.to_bytes() for r in first] == [b"1"]
        assert [r.ok.payload.to_bytes() for r in second] == [b"2"]
        worker.close()


# ------------------------------------------------------------------------------------------------ reconnecting

def test_config_reconnects_fast_unless_the_file_says_otherwise(tmp_path):
    retry = json.loads(rt.zenoh_config(parse()).get_json("connect/retry"))
    assert retry == {"period_init_ms": rt.RETRY_PERIOD_MS, "period_max_ms": rt.RETRY_PERIOD_MS,
                     "period_increase_factor": 1.0}
    assert rt.RETRY_PERIOD_MS < 1000                 # "well under a second" (bench/runtime.py --reconnect)
    path = tmp_path / "slow.json5"
    path.write_text("{ connect: { retry: { period_init_ms: 1000, period_max_ms: 4000, period_increase_factor: 2 } } }")
    kept = json.loads(rt.zenoh_config(parse("--config", str(path))).get_json("connect/retry"))
    assert kept == {"period_init_ms": 1000, "period_max_ms": 4000, "period_increase_factor": 2.0}


def test_rate_loop_sleeps_then_spins_the_last_stretch():
    clock = FakeClock(0.0)
    spins = []

    def spin():
        spins.append(clock.now)
        clock.now += 0.0003                      # one turn of the spin (yield + clock read)
    loop = rt.RateLoop(0.01, clock=clock, sleep=clock.sleep, spin_s=0.001, spin=spin)
    assert loop.wait()
    assert clock.sleeps == pytest.approx([0.009])                # sleeps until 1 ms before the deadline ...
    assert len(spins) == 4 and spins[0] == pytest.approx(0.009)  # ... then spins across it
    assert clock.now == pytest.approx(0.0102) and loop.late_s == pytest.approx(0.0002)
    clock.now = 0.0195                                           # the work ended inside the spin window
    spins.clear()
    assert loop.wait() and clock.sleeps == pytest.approx([0.009]) and len(spins) == 2
    assert loop.missed == 0 and loop.ticks == 2


@pytest.mark.parametrize("spin_s", [-0.001, 0.01, float("nan"), True])
def test_rate_loop_refuses_bad_spin(spin_s):
    with pytest.raises(InputError) as info:
        rt.RateLoop(0.01, spin_s=spin_s)
    assert info.value.field == "spin_s"


REALTIME_PROBE = """
import logging, os, sys
logging.basicConfig(stream=sys.stderr, format="%(message)s")
from hfmpc.common.runtime import apply_realtime
applied = apply_realtime(sys.argv[1], int(sys.argv[2]), logging.getLogger("probe"))
print(applied, os.sched_getscheduler(0) == os.SCHED_FIFO, os.sched_getparam(0).sched_priority,
      os.getpriority(os.PRIO_PROCESS, 0))
"""


def realtime_probe(mode: str, priority: int, *wrapper: str) -> tuple[list[str], str]:
    """apply_realtime in a fresh process (never in the test runner: it would keep the scheduling)."""
    import subprocess
    import sys
    done = subprocess.run([*wrapper, sys.executable, "-c", REALTIME_PROBE, mode, str(priority)],
                          cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return done.stdout.split(), done.stderr


def test_realtime_fifo_nice_and_off_where_permitted():
    if os.sched_getscheduler(0) != os.SCHED_OTHER or os.getpriority(os.PRIO_PROCESS, 0) != 0:
        pytest.skip("the test runner itself is not an ordinary process (its children inherit that)")
    fifo = realtime_probe("fifo", 20)
    if fifo[0][0] != "fifo":
        pytest.skip(f"SCHED_FIFO is not permitted here: {fifo[1].strip()}")
    assert fifo == (["fifo", "True", "20", "0"], "")
    assert realtime_probe("nice", 20) == (["nice", "False", "0", str(rt.NICE_LEVEL)], "")
    assert realtime_probe("off", 20) == (["off", "False", "0", "0"], "")


def test_realtime_falls_back_with_one_log_line_when_not_permitted():
    import shutil
    if shutil.which("setpriv") is None or os.geteuid() != 0:
        pytest.skip("needs root and setpriv to take CAP_SYS_NICE away")
    out, err = realtime_probe("fifo", 20, "setpriv", "--bounding-set", "-sys_nice")
    if out[0] == "fifo":
        pytest.skip("SCHED_FIFO permitted without CAP_SYS_NICE (RLIMIT_RTPRIO)")
    assert out[:3] == ["off", "False", "0"]
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "SCHED_FIFO 20" in lines[0] and "normal priority" in lines[0]


@pytest.mark.parametrize("mode, priority, field", [("rt", 20, "--realtime"), ("fifo", 0, "fifo_priority"),
                                                   ("fifo", 100, "fifo_priority"), ("fifo", True, "fifo_priority")])
def test_realtime_refuses_bad_input(mode, priority, field):
    with pytest.raises(InputError) as info:
        rt.apply_realtime(mode, priority, logging.getLogger("hfmpc.test-runtime"))
    assert info.value.field == field


def test_realtime_flag_defaults_per_service():
    for service, default in (("crazyflie", "fifo"), ("planner", "fifo"), ("recorder", "fifo"), ("viz", "off")):
        parser = argparse.ArgumentParser()
        rt.add_realtime_flag(parser, service)
        assert parser.parse_args([]).realtime == default
        assert parser.parse_args(["--realtime", "nice"]).realtime == "nice"
    assert rt.FIFO_PRIORITIES["crazyflie"] > rt.FIFO_PRIORITIES["mocap_sim"] > rt.FIFO_PRIORITIES["planner"] \
        > rt.FIFO_PRIORITIES["recorder"]
