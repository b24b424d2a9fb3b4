"""The service kit (hfmpc.common.service_kit): the process around a service (flags, start-up, session, exit codes),
the hand-offs from Zenoh callbacks (Inbox, InboxWorker, QueryWorker) and the Status of a loop, against real
in-process Zenoh sessions on loopback (explicit endpoints, scouting off)."""
from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
import time

import pytest
import zenoh

from hfmpc.common import runtime as rt
from hfmpc.common import service_kit as kit
from hfmpc.common.envelope import EnvelopeConfig
from hfmpc.common.errors import InputError
from hfmpc.common.inbound import InboundGate
from hfmpc.common.messages import Goal, Status, decode, encode, wall_clock_ns
from loopback import free_endpoint, listening_session


def wait_for(predicate, timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m test-service", parents=[rt.service_flags()])
    parser.add_argument("--scene", required=True)
    return parser


def peer(listen: str | None = None, connect: str | None = None) -> zenoh.Session:
    flags = [*(["--listen", listen] if listen else []), *(["--connect", connect] if connect else [])]
    return zenoh.open(rt.zenoh_config(argparse.ArgumentParser(parents=[rt.service_flags()]).parse_args(flags)))


def tokens(observer: zenoh.Session) -> list[str]:
    return [str(r.ok.key_expr) for r in observer.liveliness().get("hfmpc/**", timeout=1.0) if r.ok]


def bare_context(name: str = "hfmpc.test-kit") -> argparse.Namespace:
    """What an Inbox needs of a service context, without a session."""
    log = logging.getLogger(name)
    counters = rt.Counters(log)
    return argparse.Namespace(counters=counters, log=log, gate=InboundGate(EnvelopeConfig(), counters, log))


# ---------------------------------------------------------------------------------------------------- the process

def test_run_service_prepares_serves_in_a_session_and_closes_in_order():
    endpoint = free_endpoint()
    events = []
    with listening_session(endpoint) as observer:
        def prepare(args, closing):
            events.append(("prepare", args.scene))
            closing.callback(lambda: events.append(("closed after the session", seen["session"].is_closed())))
            return "prepared"

        def envelope(args, prepared):
            events.append(("envelope", prepared))
            return EnvelopeConfig(max_stages=7)

        seen = {}

        def serve(ctx, args, prepared):
            seen["session"] = ctx.session
            events.append(("serve", prepared, ctx.vehicle, ctx.gate.config.max_stages))
            assert wait_for(lambda: tokens(observer) == ["hfmpc/cf7/planner/alive"])
            return 5

        code = kit.run_service("planner", parser(), ["--scene", "s.toml", "--vehicle", "cf7", "--connect", endpoint,
                                                     "--log-level", "warning"],
                               serve, prepare=prepare, envelope=envelope)
        assert code == 5
        assert events == [("prepare", "s.toml"), ("envelope", "prepared"), ("serve", "prepared", "cf7", 7),
                          ("closed after the session", True)]
        assert wait_for(lambda: tokens(observer) == [])


def test_run_service_without_alive_leaves_the_token_to_serve():
    endpoint = free_endpoint()
    with listening_session(endpoint) as observer:
        def serve(ctx, _args, _prepared):
            assert wait_for(lambda: ctx.session.info.peers_zid() != [])
            assert tokens(observer) == []
            ctx.declare_alive()
            assert wait_for(lambda: tokens(observer) == ["hfmpc/cf1/field/alive"])

        assert kit.run_service("field", parser(), ["--scene", "x", "--connect", endpoint, "--log-level", "warning"],
                               serve, alive=False) == 0


def test_sigterm_stops_the_service_and_it_exits_0():
    def serve(ctx, _args, _prepared):
        os.kill(os.getpid(), signal.SIGTERM)
        assert ctx.stop.wait(2.0)

    before = signal.getsignal(signal.SIGTERM)
    assert kit.run_service("validator", parser(), ["--scene", "x", "--listen", free_endpoint(),
                                                   "--log-level", "warning"], serve) == 0
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.parametrize("argv, fragment", [
    ([], "--scene"),                                   # a required flag missing
    (["--scene", "x", "--vehicle", "a/b"], "vehicle"),  # a flag's own check
    (["--scene", "x", "--no-such-flag"], "--no-such-flag"),
])
def test_bad_flags_are_one_line_and_exit_2(argv, fragment, capsys):
    served = []
    assert kit.run_service("planner", parser(), argv, lambda *a: served.append(a)) == rt.EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("planner: error:") and fragment in err[0], err
    assert served == []


def test_help_still_prints_and_exits_0(capsys):
    with pytest.raises(SystemExit) as info:
        kit.run_main("planner", parser(), ["--help"], lambda args: 1)
    assert info.value.code == 0 and "--scene" in capsys.readouterr().out


def test_input_error_at_start_up_or_while_serving_is_one_line_and_exit_2(capsys):
    def bad_prepare(_args, _closing):
        raise InputError("--scene", "x", "no such file")

    assert kit.run_service("planner", parser(), ["--scene", "x"], lambda *a: 0, prepare=bad_prepare) == 2
    assert capsys.readouterr().err.strip().splitlines() == ["planner: error: --scene='x': no such file"]
    sessions = []

    def bad_serve(ctx, _args, _prepared):
        sessions.append(ctx.session)
        raise InputError("field_id", "f", "of the other method")

    argv = ["--scene", "x", "--listen", free_endpoint(), "--log-level", "warning"]
    assert kit.run_service("planner", parser(), argv, bad_serve) == 2
    assert capsys.readouterr().err.strip().splitlines() == ["planner: error: field_id='f': of the other method"]
    assert sessions[0].is_closed()


class LinkDown(Exception):
    pass


def test_a_mapped_failure_is_one_line_and_its_code_and_anything_else_propagates(capsys):
    def down(_args):
        raise LinkDown("radio://0/80/2M: no dongle")

    assert kit.run_main("crazyflie", parser(), ["--scene", "x"], down, {LinkDown: rt.EXIT_FAILED}) == 1
    assert capsys.readouterr().err.strip().splitlines() == ["crazyflie: error: radio://0/80/2M: no dongle"]
    with pytest.raises(LinkDown):
        kit.run_main("crazyflie", parser(), ["--scene", "x"], down)


# ---------------------------------------------------------------------------------------------------- inbox

def test_an_inbox_admits_through_the_gate_and_keeps_the_newest():
    endpoint = free_endpoint()
    ctx = bare_context()
    counters = ctx.counters
    inbox = kit.Inbox(ctx, "goals", capacity=2)
    assert counters.snapshot()["dropped_goals"] == 0        # a zero is visible as a zero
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


def test_an_inbox_that_keeps_the_oldest_refuses_what_comes_when_full():
    ctx = bare_context()
    inbox = kit.Inbox(ctx, "samples", capacity=2, counter="queue_dropped", keep="oldest")
    for item in ("a", "b", "c", "d"):
        inbox.put(item)
    assert len(inbox) == 2 and ctx.counters.get("queue_dropped") == 2
    assert "dropped_samples" not in ctx.counters.snapshot()
    assert [inbox.get(), inbox.get(), inbox.get()] == ["a", "b", None]


def test_a_closed_inbox_no_longer_waits_and_is_finished_once_empty():
    inbox = kit.Inbox(bare_context(), "items", capacity=4)
    inbox.put(1)
    waiter = threading.Thread(target=lambda: got.append(inbox.get(timeout_s=1.0)))
    got: list = []
    assert inbox.get(timeout_s=1.0) == 1
    t0 = time.monotonic()
    waiter.start()
    time.sleep(0.05)
    inbox.close()
    waiter.join(2.0)
    assert got == [None] and time.monotonic() - t0 < 0.5     # woken by the close, not the timeout
    inbox.put(2)
    assert not inbox.finished
    t0 = time.monotonic()
    assert inbox.get(timeout_s=1.0) == 2 and inbox.get(timeout_s=1.0) is None and time.monotonic() - t0 < 0.5
    assert inbox.finished


@pytest.mark.parametrize("capacity, keep, field", [(0, "newest", "capacity"), (True, "newest", "capacity"),
                                                   (2, "latest", "keep")])
def test_an_inbox_refuses_bad_settings(capacity, keep, field):
    with pytest.raises(InputError) as info:
        kit.Inbox(bare_context(), "x", capacity, keep=keep)
    assert info.value.field == field


def test_an_inbox_worker_hands_over_in_order_survives_a_failure_and_drains_on_close():
    ctx = bare_context("hfmpc.test-kit-worker")
    inbox = kit.Inbox(ctx, "poses", capacity=100)
    handled, threads = [], set()
    release = threading.Event()

    def handle(item: int) -> None:
        release.wait(2.0)
        threads.add(threading.current_thread().name)
        if item == 3:
            raise ValueError("boom")
        handled.append(item)

    worker = kit.InboxWorker(ctx, inbox, "forwarding", handle, thread_name="test-forwarder")
    for item in range(6):
        inbox.put(item)
    threading.Timer(0.1, release.set).start()
    worker.close()          # before the worker got through them: what is queued is handed over, then it ends
    assert handled == [0, 1, 2, 4, 5]
    assert threads == {"test-forwarder"} and ctx.counters.get("internal_errors") == 1


# ---------------------------------------------------------------------------------------------------- status

class FakeClock:
    def __init__(self, start: float = 100.0):
        self.now = start

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


def test_status_reporter_publishes_on_change_and_each_period_and_counts_missed_deadlines(caplog):
    endpoint = free_endpoint()
    with listening_session(endpoint) as observer:
        statuses = observer.declare_subscriber("hfmpc/cf1/planner/status", zenoh.handlers.FifoChannel(64))
        args = argparse.ArgumentParser(parents=[rt.service_flags()]).parse_args(
            ["--connect", endpoint, "--log-level", "warning"])
        with rt.service_session("planner", args) as ctx:
            clock = FakeClock()
            loop = rt.RateLoop(0.1, clock=clock, sleep=clock.sleep)
            status = kit.StatusReporter(ctx, loop, period_s=1.0, clock=clock)
            # until the subscription has reached the service, its puts go nowhere: publish until one arrives
            assert wait_for(lambda: status.publish("ok") is not None and statuses.try_recv() is not None)
            time.sleep(0.05)
            while statuses.try_recv() is not None:
                pass
            sent = []
            assert status.due_in_s() == pytest.approx(1.0)
            clock.now += 0.5
            sent.append(status.update("ok"))                        # same, within the period: nothing
            with caplog.at_level(logging.WARNING, logger=ctx.log.name):
                sent.append(status.update("degraded", "no pose"))  # a change: at once, and said once
                sent.append(status.update("degraded", "no pose"))
            assert [r.getMessage() for r in caplog.records] == ["no pose"]
            clock.now += 0.35                                        # the loop overran its deadlines
            assert loop.wait()
            clock.now += 1.0
            sent.append(status.update("degraded", "no pose"))       # the period passed: again
            assert [s and (s.state, s.fault) for s in sent] == [None, ("degraded", "no pose"), None,
                                                                ("degraded", "no pose")]
            assert sent[-1].counters["missed_deadlines"] == loop.missed > 0
            assert status.due_in_s() == pytest.approx(1.0)
            extra = ctx.publish_status("ok", extra={"queued": 4})
            assert extra.counters["queued"] == 4 and extra.counters["missed_deadlines"] == loop.missed
            received = []
            deadline = time.monotonic() + 3.0
            while len(received) < 3 and time.monotonic() < deadline:
                sample = statuses.try_recv()
                if sample is None:
                    time.sleep(0.01)
                else:
                    received.append(decode(sample.payload.to_bytes(), Status))
            assert [(s.state, s.seq) for s in received] == [(s.state, s.seq) for s in [sent[1], sent[3], extra]]


def test_status_reporter_refuses_a_bad_period():
    with pytest.raises(InputError) as info:
        kit.StatusReporter(bare_context(), period_s=0.0)
    assert info.value.field == "period_s"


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
        worker = kit.QueryWorker(counters, log)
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
        worker = kit.QueryWorker(counters, log, capacity=1)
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
