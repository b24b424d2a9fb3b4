"""The process around a service's work: `run_service` (flags, start-up, session, exit codes), the hand-offs from
Zenoh callbacks to worker code (`Inbox`, `InboxWorker`, `QueryWorker`) and the Status of a service loop
(`StatusReporter`). What each daemon's `__main__` has left is its own wiring.

Exit codes (hfmpc.common.runtime): 0 done, `EXIT_BAD_INPUT` for bad flags or input at start-up (one line on stderr),
what the daemon maps its own failures to (`failures`, e.g. a vehicle link that cannot be opened: `EXIT_FAILED`), or
what its serve function returns (the streamer's `EXIT_LANDED`).
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import logging
import math
import queue
import sys
import threading
import time
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any, TypeVar

import zenoh

from hfmpc.common.counters import Counters
from hfmpc.common.envelope import EnvelopeConfig
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Message, Status
from hfmpc.common.runtime import EXIT_BAD_INPUT, RateLoop, ServiceContext, admit, guarded, service_session

STATUS_PERIOD_S = 1.0
M = TypeVar("M", bound=Message)
P = TypeVar("P")
NO_FAILURES: Mapping[type[Exception], int] = MappingProxyType({})


# ------------------------------------------------------------------------------------------------------------------
# The process

class _FlagError(Exception):
    """argparse's complaint about the command line, turned into the one-line error of every bad input."""


def _refuse_flags(message: str) -> None:
    raise _FlagError(message)


def run_main(name: str, parser: argparse.ArgumentParser, argv: list[str] | None,
             body: Callable[[argparse.Namespace], int | None],
             failures: Mapping[type[Exception], int] = NO_FAILURES) -> int:
    """The exit code of `body(flags)`: 0 when it returns None. Bad flags (the parser's `error` is replaced for
    this) and an InputError become one line `<name>: error: ...` on stderr and `EXIT_BAD_INPUT`; an exception of a
    type in `failures` becomes such a line and its code. `--help` still prints and exits 0."""
    parser.error = _refuse_flags    # type: ignore[method-assign]
    try:
        code = body(parser.parse_args(argv))
    except (_FlagError, InputError) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except tuple(failures) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return next(code for kind, code in failures.items() if isinstance(exc, kind))
    return 0 if code is None else code


def _prepare_nothing(_args: argparse.Namespace, _closing: contextlib.ExitStack) -> None:
    return None


def run_service(service: str, parser: argparse.ArgumentParser, argv: list[str] | None,
                serve: Callable[[ServiceContext, argparse.Namespace, P], int | None], *,
                prepare: Callable[[argparse.Namespace, contextlib.ExitStack], P] = _prepare_nothing,
                envelope: Callable[[argparse.Namespace, P], EnvelopeConfig | None] | None = None,
                alive: bool = True, failures: Mapping[type[Exception], int] = NO_FAILURES) -> int:
    """A service process, in this order: its flags (`parser`); `prepare(flags, closing)`, which loads files and
    warms up before there is a session (what it enters into `closing` is closed after the session); the session
    (`service_session`: SIGINT/SIGTERM set `ctx.stop`, the gate of `envelope(flags, prepared)`, the liveliness
    token at once unless `alive=False`: then `serve` declares it once it is ready); then
    `serve(ctx, flags, prepared)`, whose result is the exit code (None: 0). Errors as `run_main` says."""
    def body(args: argparse.Namespace) -> int | None:
        with contextlib.ExitStack() as closing:
            prepared = prepare(args, closing)
            gate_envelope = envelope(args, prepared) if envelope is not None else None
            with service_session(service, args, alive=alive, envelope=gate_envelope) as ctx:
                return serve(ctx, args, prepared)
    return run_main(service, parser, argv, body, failures)


# ------------------------------------------------------------------------------------------------------------------
# Hand-offs from Zenoh callbacks

class Inbox:
    """Items handed from Zenoh callbacks to a service's worker: bounded, so that a flood can delay nothing by more
    than the inbox's length. Full, it keeps the newest (`keep="newest"`: the oldest is dropped; the latest real
    message is never the one lost) or what it holds (`keep="oldest"`: the new item is refused, for a log that
    should stay whole up to a stall). Each drop is counted as `counter` (default `dropped_<name>`, zero from the
    start). The callback only gates and appends."""

    def __init__(self, ctx: ServiceContext, name: str, capacity: int, *, counter: str | None = None,
                 keep: str = "newest"):
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise InputError("capacity", capacity, "must be an integer >= 1")
        if keep not in ("newest", "oldest"):
            raise InputError("keep", keep, "must be 'newest' or 'oldest'")
        self._ctx, self._name = ctx, name
        self._counter = counter or f"dropped_{name}"
        self._keep_newest = keep == "newest"
        self._items: collections.deque = collections.deque()
        self._capacity = capacity
        self._closed = False
        self._ready = threading.Condition()
        ctx.counters.increment(self._counter, 0)

    def callback(self, expected_type: type[M]) -> Callable[[Any], None]:
        """A subscriber callback that admits samples of `expected_type` through the context's gate."""
        def on_sample(sample: Any) -> None:
            message = admit(self._ctx.gate, sample, expected_type)
            if message is not None:
                self.put(message)
        return guarded(self._ctx.counters, self._ctx.log, f"receiving on {self._name}", on_sample)

    def put(self, item: Any) -> None:
        with self._ready:
            if len(self._items) >= self._capacity:
                self._ctx.counters.increment(self._counter)
                if not self._keep_newest:
                    return
                self._items.popleft()
            self._items.append(item)
            self._ready.notify()

    def get(self, timeout_s: float = 0.0) -> Any | None:
        """The oldest waiting item, waiting up to `timeout_s` for one (not once closed); None when none came."""
        with self._ready:
            if not self._items and timeout_s > 0 and not self._closed:
                self._ready.wait(timeout_s)
            return self._items.popleft() if self._items else None

    def take_all(self) -> list:
        with self._ready:
            items = list(self._items)
            self._items.clear()
            return items

    def close(self) -> None:
        """No more waiting: a worker takes what is left without waiting, then sees `finished`."""
        with self._ready:
            self._closed = True
            self._ready.notify_all()

    @property
    def finished(self) -> bool:
        """Closed, and nothing left to take."""
        with self._ready:
            return self._closed and not self._items

    def __len__(self) -> int:
        with self._ready:
            return len(self._items)


class InboxWorker:
    """One thread that hands every item of `inbox` to `handle` (guarded: an exception is counted, the next item
    follows), in order, until `close()`: that hands over what is left, then ends the thread."""

    def __init__(self, ctx: ServiceContext, inbox: Inbox, what: str, handle: Callable[[Any], None],
                 thread_name: str):
        self._inbox = inbox
        self._handle = guarded(ctx.counters, ctx.log, what, handle)
        self._thread = threading.Thread(target=self._run, name=thread_name, daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 2.0) -> None:
        """Call it once the subscriber feeding the inbox is undeclared."""
        self._inbox.close()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while not self._inbox.finished:
            item = self._inbox.get(timeout_s=1.0)
            if item is not None:
                self._handle(item)


_STOP = object()


class QueryWorker:
    """Answers Zenoh queries on one worker thread: the queryable callback only enqueues (never blocks, never
    replies), the worker computes, replies and finalises the query.

    Usage: `session.declare_queryable(key, worker.callback(key, answer))` with `answer(payload) -> reply bytes`.
    A full queue drops the query (counted as `queries_dropped`): the querier sees no reply instead of a stalled
    Zenoh thread. `close()` answers what is queued and stops the thread; call it before closing the session.
    """

    def __init__(self, counters: Counters, log: logging.Logger, capacity: int = 64, name: str = "query-worker"):
        self._counters = counters
        self._log = log
        self._queue: queue.Queue = queue.Queue(capacity)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def callback(self, reply_key: str, answer: Callable[[bytes], bytes]) -> Callable[[Any], None]:
        def on_query(query: Any) -> None:
            try:
                self._queue.put_nowait((reply_key, answer, query))
            except queue.Full:
                self._counters.increment("queries_dropped")
                query.drop()    # releases the query at once (no network wait): the querier's get ends
        return on_query

    def close(self, timeout_s: float = 2.0) -> None:
        self._queue.put(_STOP, timeout=timeout_s)
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while (item := self._queue.get()) is not _STOP:
            reply_key, answer, query = item
            with query:     # finalises the query however this block is left
                payload = b"" if query.payload is None else query.payload.to_bytes()
                try:
                    reply = answer(payload)
                except Exception as exc:  # a bug in `answer`: keep serving the others, but say so loudly
                    self._counters.increment("internal_errors")
                    self._log.exception("query on %s failed", reply_key)
                    query.reply_err(f"internal error: {type(exc).__name__}: {exc}".encode())
                    continue
                try:
                    query.reply(reply_key, reply)
                except zenoh.ZError as exc:     # e.g. the querier went away
                    self._counters.increment("reply_failures")
                    self._log.warning("reply on %s failed: %s", reply_key, exc)
                    continue
                self._counters.increment("replies")


# ------------------------------------------------------------------------------------------------------------------
# Status of a service loop

class StatusReporter:
    """The Status of a service loop: `update(state, fault)` once per turn publishes it when (state, fault) changed
    (logging a new fault once) or `period_s` has passed since the last one, and first counts the deadlines `loop`
    missed since the last turn (`missed_deadlines`)."""

    def __init__(self, ctx: ServiceContext, loop: RateLoop | None = None, period_s: float = STATUS_PERIOD_S,
                 clock: Callable[[], float] = time.monotonic):
        if isinstance(period_s, bool) or not isinstance(period_s, (int, float)) or not period_s > 0:
            raise InputError("period_s", period_s, "must be a number > 0")
        self._ctx, self._loop, self._period_s, self._clock = ctx, loop, float(period_s), clock
        self._last: tuple[str, str] | None = None
        self._last_s = -math.inf
        self._missed = 0

    def publish(self, state: str, fault: str = "") -> Status:
        """Publish now (the first Status, the last one) and count the next period from now."""
        self._last, self._last_s = (state, fault), self._clock()
        return self._ctx.publish_status(state, fault)

    def update(self, state: str, fault: str = "") -> Status | None:
        """The Status published this turn, if one was due."""
        if self._loop is not None and self._loop.missed > self._missed:
            self._ctx.counters.increment("missed_deadlines", self._loop.missed - self._missed)
            self._missed = self._loop.missed
        changed = (state, fault) != self._last
        if not changed and self._clock() - self._last_s < self._period_s:
            return None
        if changed and fault:
            self._ctx.log.warning("%s", fault)
        return self.publish(state, fault)

    def due_in_s(self) -> float:
        """Seconds until the periodic Status is due (0 when it is due now)."""
        return max(0.0, self._last_s + self._period_s - self._clock())
