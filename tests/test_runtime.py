"""Shared service runtime: flags, Zenoh config, the rate loop's deadline arithmetic (injected clock), guarded
handlers, and the service session against real in-process Zenoh sessions on loopback (counters, real-time
scheduling and the service kit have files of their own)."""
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
from hfmpc.common.messages import Status, decode
from hfmpc.services.stack import wait_until
from loopback import free_endpoint

REPO = Path(__file__).resolve().parents[1]


def parse(*argv: str) -> argparse.Namespace:
    return argparse.ArgumentParser(parents=[rt.service_flags()]).parse_args(list(argv))


def peer(listen: str | None = None, connect: str | None = None) -> zenoh.Session:
    return zenoh.open(rt.zenoh_config(parse(*(["--listen", listen] if listen else []),
                                            *(["--connect", connect] if connect else []))))


WAIT_S = 3.0        # for a delivery on loopback, or a session's peer to show up


# ---------------------------------------------------------------------------------------------------- flags, config

def test_flag_values():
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


def test_config_explicit_endpoints_switch_scouting_off():
    config = rt.zenoh_config(parse("--connect", "tcp/127.0.0.1:7000", "--listen", "tcp/127.0.0.1:7001"))
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7000"]
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("scouting/gossip/enabled")) is False      # no autoconnect beyond the flags
    only_listen = rt.zenoh_config(parse("--listen", "tcp/127.0.0.1:7001"))
    assert json.loads(only_listen.get_json("scouting/multicast/enabled")) is False
    assert json.loads(only_listen.get_json("scouting/gossip/enabled")) is False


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


def _stays_on_this_host(config) -> bool:
    listen = json.loads(config.get_json("listen/endpoints"))
    endpoints = listen["peer"] if isinstance(listen, dict) else listen
    return (json.loads(config.get_json("scouting/multicast/enabled")) is False
            and json.loads(config.get_json("scouting/gossip/enabled")) is False
            and all(e.startswith("tcp/127.0.0.1:") for e in endpoints))


def test_shipped_peer_profile_loads_and_stays_on_this_host():
    config = rt.zenoh_config(parse("--config", str(REPO / "deploy" / "zenoh-peer.json5")))
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("transport/link/tx/lease")) == rt.LEASE_MS
    assert _stays_on_this_host(config)


def test_without_a_profile_a_service_neither_scouts_nor_listens_beyond_loopback():
    assert _stays_on_this_host(rt.zenoh_config(parse()))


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


# ---------------------------------------------------------------------------------------------------- guarded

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
            assert wait_until(lambda: ("hfmpc/cf9/planner/alive", "SampleKind.PUT") in alive_events, WAIT_S)
            tokens = list(observer.liveliness().get("hfmpc/cf9/**", timeout=1.0))
            assert [str(r.ok.key_expr) for r in tokens if r.ok] == ["hfmpc/cf9/planner/alive"]
            ctx.counters.increment("cycles", 7)
            assert wait_until(lambda: _published(ctx, statuses), WAIT_S)
            assert not ctx.stop.is_set()
            os.kill(os.getpid(), signal.SIGTERM)
            assert ctx.stop.wait(2.0)
            session = ctx.session
        assert session.is_closed()
        assert signal.getsignal(signal.SIGTERM) is before
        assert wait_until(lambda: ("hfmpc/cf9/planner/alive", "SampleKind.DELETE") in alive_events, WAIT_S)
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
            assert wait_until(lambda: ctx.session.info.peers_zid() != [], WAIT_S)
            assert tokens() == []
            ctx.declare_alive()
            ctx.declare_alive()
            assert wait_until(lambda: tokens() == ["hfmpc/cf3/field/alive"], WAIT_S)
        assert wait_until(lambda: tokens() == [], WAIT_S)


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
