"""What every service process shares: its command-line flags, the Zenoh configuration, the service session (Zenoh
session + liveliness token + SIGINT/SIGTERM → stop event + a close that always happens), admitting received samples
through the inbound gate, and a drift-free rate loop. The process around them (exit codes, hand-offs, Status) is
hfmpc.common.service_kit.

Rule for all services: a Zenoh callback never blocks and never calls back into Zenoh (a documented deadlock risk);
it hands its sample or query over (a Zenoh channel, a `service_kit.Inbox` or `service_kit.QueryWorker`) and returns.
"""
from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, TypeVar

import zenoh

from hfmpc.common.counters import Counters
from hfmpc.common.envelope import EnvelopeConfig
from hfmpc.common.errors import InputError
from hfmpc.common.exposure import check_service_exposure, option_of_flags
from hfmpc.common.inbound import InboundGate
from hfmpc.common.messages import MAX_PAYLOAD_BYTES, Message, Status, encode, wall_clock_ns
from hfmpc.common.topics import DEFAULT_VEHICLE, TOPICS, render, validate_service, validate_vehicle

LEASE_MS = 1000     # a stalled peer is detected after ~lease (docs/architecture.md); Zenoh's own default is 10 s
# A link closed by the lease (a stalled peer) or by a peer's death is re-established by the side that connects,
# retrying at this period. Zenoh's default backs off 1 s → 4 s: where only one side connects (a client of a router,
# a peer on another host that cannot connect back) a restarted peer carried data again only 0.45-1.2 s after it
# was up (up to 4 s after a longer outage); with 100 ms, 11-100 ms (bench/runtime.py --reconnect). In the local
# full mesh both sides connect and the restarted one connects at once: there it was fast either way.
RETRY_PERIOD_MS = 100
MAX_ZENOH_MESSAGE_BYTES = MAX_PAYLOAD_BYTES + 65536     # a payload plus the key and Zenoh's own headers
LOG_LEVELS = ("debug", "info", "warning", "error")
REALTIME_MODES = ("fifo", "nice", "off")
# SCHED_FIFO priority of each service whose latency matters (the others run as ordinary processes): the streamer's
# 100 Hz tick is what the vehicle feels; mocap_sim stands for the vehicle and its motion capture; field, planner and
# validator make up the planning cycle (a few ms of CPU per 100 ms: its latency is what counts). The recorder comes
# last: below every other real-time service, so writing never delays them, and above the ordinary processes, so
# that on a loaded host it is not starved by the real-time ones and falls behind by seconds (a killed recorder then
# loses those seconds). The viz is an ordinary process: drawing is best effort.
# A router of the routed profiles carries every message between them (poses to the streamer among them): it
# runs above everything but the streamer's tick (measured through a router at normal priority, pose → vehicle p99
# was 8–11 ms against 3.8 ms in the mesh).
FIFO_PRIORITIES = {"crazyflie": 50, "router": 40, "mocap_sim": 30, "field": 20, "planner": 20, "validator": 20,
                   "recorder": 10}
# Applied where the --config file leaves Zenoh's built-in default in place (json5 values).
_RUNTIME_DEFAULTS = {
    "mode": '"peer"',
    "transport/link/tx/lease": str(LEASE_MS),
    "connect/retry": json.dumps({"period_init_ms": RETRY_PERIOD_MS, "period_max_ms": RETRY_PERIOD_MS,
                                 "period_increase_factor": 1.0}),
    # Zenoh drops a bigger message at the receiving link (measured: the link stays up, later messages arrive);
    # the inbound gate refuses what is bigger than a payload may be.
    "transport/link/rx/max_message_size": str(MAX_ZENOH_MESSAGE_BYTES),
    # The mesh serves one host and authenticates nothing: no scouting, and a peer listens on loopback only.
    "scouting/multicast/enabled": "false",
    "scouting/gossip/enabled": "false",
    "listen/endpoints": json.dumps({"router": ["tcp/127.0.0.1:7447"], "peer": ["tcp/127.0.0.1:0"]}),
}

M = TypeVar("M", bound=Message)


# A service's exit codes: 0 done, 1 a link that cannot be opened (or a recorder that cannot write), 2 bad flags or
# input; and the streamer's EXIT_LANDED: it landed the vehicle without being asked (motion capture lost), so the
# mission is over and a supervisor must not restart it.
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_LANDED = 3


# ------------------------------------------------------------------------------------------------------------------
# Flags and configuration

def _vehicle_arg(text: str) -> str:
    try:
        return validate_vehicle(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def service_flags() -> argparse.ArgumentParser:
    """Parent parser with the flags every service takes: `argparse.ArgumentParser(parents=[service_flags()])`."""
    parent = argparse.ArgumentParser(add_help=False)
    group = parent.add_argument_group("shared service flags")
    group.add_argument("--vehicle", default=DEFAULT_VEHICLE, type=_vehicle_arg, help="vehicle id (default cf1)")
    group.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                       help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    group.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                       help="Zenoh endpoint to listen on (repeatable)")
    group.add_argument("--config", metavar="FILE.json5", help="Zenoh json5 config; the flags above override it")
    group.add_argument("--log-level", default="info", choices=LOG_LEVELS)
    return parent


def default_scheduling(service: str) -> str:
    return "fifo" if service in FIFO_PRIORITIES else "off"


def add_realtime_flag(parser: argparse.ArgumentParser, service: str) -> None:
    """`--realtime {fifo,nice,off}` of `service`; `service_session` applies it (see `apply_realtime`) before Zenoh
    starts its threads, so that they inherit it. Its default is `default_scheduling(service)`. A session opened
    without the flag (a test, a tool) leaves the scheduling alone."""
    default = default_scheduling(validate_service(service))
    parser.add_argument("--realtime", choices=REALTIME_MODES, default=default,
                        help=f"scheduling of this process: SCHED_FIFO, a raised nice level, or normal "
                             f"(default {default}); falls back (one log line) where not permitted")


def zenoh_config(args: argparse.Namespace) -> zenoh.Config:
    """Zenoh config: the --config file (or Zenoh's defaults), then the runtime defaults, then the flags.

    Runtime defaults (peer mode, 1 s lease, reconnect every 100 ms, no scouting, loopback listen endpoints: the
    mesh serves one host) replace Zenoh's built-in values only where the file does not set them.
    Explicit --connect/--listen endpoints replace the file's and switch scouting off, multicast and gossip (whose
    autoconnect would dial peers the flags leave to the other side): the topology is then exactly what the flags
    say.
    """
    if args.config:
        try:
            config = zenoh.Config.from_file(args.config)
        except zenoh.ZError as exc:
            raise InputError("--config", args.config, f"not a usable Zenoh config: {_first_line(exc)}") from None
    else:
        config = zenoh.Config()
    builtin = zenoh.Config()
    for key, value in _RUNTIME_DEFAULTS.items():
        if config.get_json(key) == builtin.get_json(key):
            config.insert_json5(key, value)
    for flag, key, endpoints in (("--connect", "connect/endpoints", args.connect),
                                 ("--listen", "listen/endpoints", args.listen)):
        if endpoints:
            try:
                config.insert_json5(key, json.dumps(list(endpoints)))
            except zenoh.ZError as exc:
                raise InputError(flag, endpoints, _first_line(exc)) from None
    if args.connect or args.listen:
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
    check_service_exposure(config, option_of_flags(args.listen, args.connect, "--config"))
    return config


NICE_LEVEL = -10    # the fallback when SCHED_FIFO is not permitted


def apply_realtime(mode: str, fifo_priority: int, log: logging.Logger) -> str:
    """Schedule the calling thread (and the threads it starts from now on) as `mode` asks; returns what was
    applied: "fifo", "nice" or "off". Not permitted: fall back fifo → nice → off, saying so in one log line.

    Why: on a loaded 2-core host an ordinary thread that wakes for a deadline or a message waits behind the other
    processes' time slices (milliseconds); a SCHED_FIFO thread preempts them at once. Every such thread of ours
    sleeps most of the time (the streamer spins at most ~1 ms of each 10 ms period), and the kernel's RT throttling
    (sched_rt_runtime_us) bounds the rest.
    """
    if mode not in REALTIME_MODES:
        raise InputError("--realtime", mode, f"must be one of {', '.join(REALTIME_MODES)}")
    lowest, highest = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if isinstance(fifo_priority, bool) or not isinstance(fifo_priority, int) or not lowest <= fifo_priority <= highest:
        raise InputError("fifo_priority", fifo_priority, "must be an integer in the SCHED_FIFO priority range")
    refused = []
    if mode == "fifo":
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            return "fifo"
        except OSError as exc:
            refused.append(f"SCHED_FIFO {fifo_priority} ({exc.strerror or exc})")
    if mode in ("fifo", "nice"):
        try:
            os.setpriority(os.PRIO_PROCESS, 0, NICE_LEVEL)
            if refused:
                log.warning("real-time scheduling: %s not permitted; running at nice %d", refused[0], NICE_LEVEL)
            return "nice"
        except OSError as exc:
            refused.append(f"nice {NICE_LEVEL} ({exc.strerror or exc})")
        log.warning("real-time scheduling: %s not permitted; running at normal priority", " nor ".join(refused))
    return "off"


BACKGROUND_NICE = 0     # long work inside a real-time service (a field build) runs as an ordinary process


def run_in_background(log: logging.Logger) -> None:
    """Schedule the calling thread (only it: Linux schedules threads) as ordinary work, whatever its process runs
    at: a second of computation at SCHED_FIFO would starve every process below it for that second."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.setpriority(os.PRIO_PROCESS, 0, BACKGROUND_NICE)
    except OSError as exc:
        log.warning("could not lower this thread's priority: %s", exc.strerror or exc)


def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def configure_logging(service: str, level: str) -> logging.Logger:
    if level not in LOG_LEVELS:
        raise InputError("--log-level", level, f"must be one of {', '.join(LOG_LEVELS)}")
    logging.basicConfig(stream=sys.stderr, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    log = logging.getLogger(f"hfmpc.{service}")
    log.setLevel(level.upper())
    return log


# ------------------------------------------------------------------------------------------------------------------
# Admitting received payloads

def admit(gate: InboundGate, sample: Any, expected_type: type[M], now_ns: int | None = None) -> M | None:
    """The message of a Zenoh sample through `gate`: its size is read before the payload is copied."""
    payload = sample.payload
    return gate.admit(str(sample.key_expr), len(payload), payload.to_bytes, expected_type, now_ns)


def admit_latest(gate: InboundGate, subscriber: Any, expected_type: type[M]) -> M | None:
    """The newest sample waiting in a keep-latest channel subscriber (`zenoh.handlers.RingChannel(1)`), through
    `gate`; None when none is waiting or it is refused. For a fast stream of which only the newest matters at a
    slower pace (poses at a 10 Hz planner): Zenoh keeps it without waking Python for every sample."""
    sample = subscriber.try_recv()
    return None if sample is None else admit(gate, sample, expected_type)


def guarded(counters: Counters, log: logging.Logger, what: str, handler: Callable[..., None]
            ) -> Callable[..., None]:
    """`handler` such that an exception it raises is counted (`internal_errors`) and logged, never propagated:
    one message must not end a Zenoh callback thread or a service loop."""
    def run(*args: Any) -> None:
        try:
            handler(*args)
        except Exception:
            total = counters.increment("internal_errors")
            if total <= Counters.LOG_FIRST or total % Counters.LOG_EVERY == 0:
                log.exception("%s failed (internal error #%d)", what, total)
    return run


# ------------------------------------------------------------------------------------------------------------------
# The service session

@dataclass
class ServiceContext:
    service: str
    vehicle: str
    session: zenoh.Session
    stop: threading.Event            # set by SIGINT/SIGTERM; every loop of the service watches it
    counters: Counters
    log: logging.Logger
    scheduling: str = "off"          # what apply_realtime could apply: fifo, nice or off
    gate: InboundGate | None = None  # every inbound message passes it (hfmpc.common.inbound)
    _status_seq: Iterator[int] = field(default_factory=itertools.count)
    _alive_token: Any = None

    def key(self, topic: str, **ids: str) -> str:
        """Key of `topic`, with this service's vehicle (and service name, for status/alive) filled in."""
        placeholders = TOPICS[topic].placeholders if topic in TOPICS else ()
        if "vehicle" in placeholders:
            ids.setdefault("vehicle", self.vehicle)
        if "service" in placeholders:
            ids.setdefault("service", self.service)
        return render(topic, **ids)

    def declare_alive(self) -> None:
        """Declare `hfmpc/<v>/<service>/alive` (once; it lasts until the session closes)."""
        if self._alive_token is None:
            self._alive_token = self.session.liveliness().declare_token(self.key("alive"))

    def publish_status(self, state: str, fault: str = "", extra: Mapping[str, int] | None = None) -> Status:
        """Put a Status on `hfmpc/<v>/<service>/status`: the counters, and `extra` ones (the service's own figures)."""
        status = Status(stamp_ns=wall_clock_ns(), seq=next(self._status_seq), service=self.service, state=state,
                        counters={**self.counters.snapshot(), **(extra or {})}, fault=fault[:2000])
        self.session.put(self.key("status"), encode(status))
        return status


@contextmanager
def service_session(service: str, args: argparse.Namespace, *, alive: bool = True,
                    envelope: EnvelopeConfig | None = None) -> Iterator[ServiceContext]:
    """Open the Zenoh session of `service`, declare `hfmpc/<v>/<service>/alive`, route SIGINT/SIGTERM to `stop`.

    With `alive=False` the token waits for `ctx.declare_alive()`: a service whose peers take the token to mean
    "ready" (the field service: its queryables) declares it once its own declarations are made.
    The session is closed on every way out (a process with declared callbacks hangs at exit otherwise), and the
    previous signal handlers are restored. Signal handlers can only be installed from the main thread; from any
    other thread the caller sets `stop` itself. `args.realtime` (`add_realtime_flag`), when there, is applied
    before the session opens. `envelope` configures `ctx.gate` (default: no workspace known, packet bounds only).
    """
    validate_service(service)
    vehicle = validate_vehicle(args.vehicle)
    log = configure_logging(service, args.log_level)
    config = zenoh_config(args)
    scheduling = apply_realtime(getattr(args, "realtime", "off"), FIFO_PRIORITIES.get(service, 1), log)
    stop = threading.Event()
    previous = _route_signals_to(stop) if threading.current_thread() is threading.main_thread() else {}
    try:
        try:
            session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise InputError("zenoh", {"connect": args.connect, "listen": args.listen}, _first_line(exc)) from None
        try:
            counters = Counters(log)
            gate = InboundGate(envelope or EnvelopeConfig(), counters, log)
            if envelope is not None:    # a service that judges plans: before it is alive, not in its first callback
                gate.warm_up()
            ctx = ServiceContext(service, vehicle, session, stop, counters, log, scheduling, gate)
            if alive:
                ctx.declare_alive()
            yield ctx
        finally:
            session.close()     # undeclares the token and everything else the service declared
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _route_signals_to(stop: threading.Event) -> dict[int, Any]:
    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        previous[signum] = signal.signal(signum, lambda _signum, _frame: stop.set())
    return previous


# ------------------------------------------------------------------------------------------------------------------
# Rate loop

class RateLoop:
    """Periodic deadlines start + k·period on a monotonic clock: no drift, overruns skip slots and are counted.

    `wait()` sleeps until the next deadline and returns True, or returns False as soon as `stop` is set. When the
    work since the last deadline overran one or more later deadlines, those slots are skipped (counted in
    `missed`) and the loop waits for the first future slot, so the schedule never shifts.

    With `spin_s` > 0 the wait is hybrid: it sleeps until `spin_s` before the deadline (a timed sleep wakes up to a
    few hundred µs late, more on a loaded host), then spins on the clock, yielding the GIL and the CPU on every turn
    (`spin`, time.sleep(0) by default), so that the deadline is met to within microseconds. `late_s` is how late
    the last deadline was met.
    """

    def __init__(self, period_s: float, *, stop: threading.Event | None = None,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] | None = None,
                 spin_s: float = 0.0, spin: Callable[[], None] = lambda: time.sleep(0)):
        if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
            raise InputError("period_s", period_s, "must be a finite number > 0")
        if isinstance(spin_s, bool) or not isinstance(spin_s, (int, float)) or not 0.0 <= spin_s < period_s:
            raise InputError("spin_s", spin_s, f"must be a number in [0, period_s = {period_s})")
        self.period_s = float(period_s)
        self.spin_s = float(spin_s)
        self.missed = 0             # deadlines passed while the work was still running
        self.ticks = 0              # deadlines reached
        self.late_s = 0.0           # how late the last deadline was met
        self._stop = stop or threading.Event()
        self._clock = clock
        self._sleep = sleep or self._stop.wait
        self._spin = spin
        self._start_s = clock()
        self._k = 0                 # index of the deadline last reached (0 = the start)

    def deadline_s(self, k: int) -> float:
        return self._start_s + k * self.period_s

    def schedule(self, now_s: float) -> float:
        """Advance to the next deadline after the current one that is still in the future at `now_s`; count
        the skipped ones. Returns that deadline."""
        k = self._k + 1
        if now_s > self.deadline_s(k):
            first_future = max(k + 1, math.floor((now_s - self._start_s) / self.period_s) + 1)
            # The division rounds: step to the exact first slot whose deadline is still ahead of now_s.
            while self.deadline_s(first_future) <= now_s:
                first_future += 1
            while first_future - 1 > k and self.deadline_s(first_future - 1) > now_s:
                first_future -= 1
            self.missed += first_future - k
            k = first_future
        self._k = k
        return self.deadline_s(k)

    def wait(self) -> bool:
        deadline = self.schedule(self._clock())
        while not self._stop.is_set():
            remaining = deadline - self._clock()
            if remaining <= 0:
                self.ticks += 1
                self.late_s = -remaining
                return True
            if remaining > self.spin_s:
                self._sleep(remaining - self.spin_s)
            else:
                self._spin()
        return False
