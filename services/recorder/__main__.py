"""`python -m hfmpc.services.recorder --out FILE [--scene PATH] [shared flags]`: the MCAP recorder process.

Subscribes `hfmpc/**` and the liveliness of `hfmpc/**`; the Zenoh callbacks only stamp the receive time and
enqueue, one writer thread owns the McapRecorder. As a spare (`standby`, run by `python -m hfmpc.services.stack spare`)
it subscribes long before it records and keeps the last few seconds, so that its log segment begins before the
death of the recorder it replaces. Publishes Status at 1 Hz (per-key counts, malformed, queue
drops), and on SIGINT/SIGTERM drains the queue, writes the summary and exits 0. Bad flags or files: one line on
stderr, exit 2. Killed outright, the file stays readable up to its last flushed chunk (≤ ~0.5 s behind).
"""
from __future__ import annotations

import argparse
import collections
import itertools
import queue
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from hfmpc.common.errors import InputError
from hfmpc.common.messages import MAX_PAYLOAD_BYTES, Status, encode, wall_clock_ns
from hfmpc.common.inbound import EnvelopeConfig, FloodScreen
from hfmpc.common.runtime import RateLoop, ServiceContext, add_realtime_flag, service_flags, service_session
from hfmpc.common.scene import load_scene
from hfmpc.common.topics import RECORD_ALL
from hfmpc.services.recorder.recorder import DEFAULT_CHUNK_BYTES, DEFAULT_FLUSH_PERIOD_S, McapRecorder

STATUS_PERIOD_S = 1.0
QUEUE_CAPACITY = 20_000         # ~1 min of the whole system's traffic: the writer only falls behind on a stall
# A standby recorder keeps this much of the past: more than the dead recorder may have left unflushed (its flush
# period, and its queue on a loaded host) plus the time to see the death and swap the standby in.
STANDBY_KEEP_S = 5.0
_IDLE_WAIT_S = 0.25             # writer wake-up when nothing is pending (it waits less when a flush is due)
_STOP = object()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.recorder", parents=[service_flags()],
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, metavar="FILE.mcap", help="log file to write (replaced)")
    parser.add_argument("--scene", metavar="SCENE.toml", help="scene whose obstacles and goal to draw")
    parser.add_argument("--chunk-kib", type=int, default=DEFAULT_CHUNK_BYTES // 1024,
                        help=f"chunk size in KiB (default {DEFAULT_CHUNK_BYTES // 1024})")
    parser.add_argument("--flush-period", type=float, default=DEFAULT_FLUSH_PERIOD_S, metavar="S",
                        help=f"longest a message waits unflushed, s (default {DEFAULT_FLUSH_PERIOD_S})")
    add_realtime_flag(parser, "recorder")
    return parser


class Intake:
    """The Zenoh callbacks' side: stamps the receive time, screens floods and hands each item on: to the writer,
    or, in a standby recorder (a spare, before it is asked to record), to a buffer of the last `keep_s`, which the
    writer gets first once there is one (`attach`): what the dead recorder had not flushed is recorded again.

    A flood is recorded as counts, not bytes: exact repeats of a payload within the time window
    (`repeats_not_recorded`), what comes beyond ten times a key's nominal rate (`flood_not_recorded`) and payloads
    bigger than any message may be (`oversize_not_recorded`: every service refuses them unread, and an insider
    could fill the disk with them at a megabyte each). Real traffic stays far inside all three, so nothing a
    service took is missing from the log."""

    def __init__(self, ctx: ServiceContext, keep_s: float = 0.0):
        self._ctx = ctx
        self._screen = FloodScreen(EnvelopeConfig())
        self._lock = threading.Lock()
        self._writer: WriterThread | None = None
        self._held: collections.deque = collections.deque()
        self._keep_ns = round(keep_s * 1e9)

    def on_sample(self, sample: Any) -> None:
        if len(sample.payload) > MAX_PAYLOAD_BYTES:        # its length, read before any copy
            self._ctx.counters.increment("oversize_not_recorded")
            return
        key, payload, now_ns = str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()
        flooding = self._screen.screen(key, payload, now_ns, time.monotonic())
        if flooding:
            self._ctx.counters.increment("repeats_not_recorded" if flooding == "replay" else "flood_not_recorded")
            return
        self._offer(("sample", key, payload, now_ns))

    def on_liveliness(self, sample: Any) -> None:
        self._offer(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time_ns()))

    def _offer(self, item: tuple) -> None:
        with self._lock:
            if self._writer is not None:
                self._writer.offer(item)
                return
            self._held.append(item)
            while self._held and self._held[0][3] < item[3] - self._keep_ns:
                self._held.popleft()

    def attach(self, writer: WriterThread) -> int:
        """From now on every item goes to `writer`, the buffered ones first; returns how many were buffered."""
        with self._lock:
            held = len(self._held)
            for item in self._held:
                writer.offer(item)
            self._held.clear()
            self._writer = writer
        return held


class WriterThread:
    """Owns the recorder: takes (kind, key, value, receive ns) items off the queue and writes them."""

    def __init__(self, recorder: McapRecorder, ctx: ServiceContext):
        self.recorder = recorder
        self.queue: queue.Queue = queue.Queue(QUEUE_CAPACITY)
        self.error: BaseException | None = None
        self._ctx = ctx
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def offer(self, item: tuple) -> None:
        try:
            self.queue.put_nowait(item)
        except queue.Full:
            self._ctx.counters.increment("queue_dropped")

    def close(self) -> None:
        """Write what is queued, then stop (the caller finishes the recorder afterwards)."""
        self.queue.put(_STOP)
        self._thread.join()

    def _run(self) -> None:
        try:
            while True:
                wait_s = self.recorder.seconds_until_flush()
                try:
                    item = self.queue.get(timeout=_IDLE_WAIT_S if wait_s is None else max(wait_s, 1e-3))
                except queue.Empty:
                    self.recorder.flush_if_due()
                    continue
                if item is _STOP:
                    return
                kind, key, value, receive_ns = item
                if kind == "sample":
                    self.recorder.record(key, value, receive_ns)
                else:
                    self.recorder.record_liveliness(key, value, receive_ns)
        except BaseException as exc:    # e.g. disk full: stop the process loudly instead of recording nothing
            self.error = exc
            self._ctx.log.exception("writing %s failed", self.recorder.path)
            self._ctx.stop.set()


def subscribe(ctx: ServiceContext, intake: Intake) -> list:
    return [ctx.session.declare_subscriber(RECORD_ALL, intake.on_sample),
            ctx.session.liveliness().declare_subscriber(RECORD_ALL, intake.on_liveliness, history=True)]


def publish_status(ctx: ServiceContext, seq: int, state: str, writer: WriterThread, fault: str = "") -> None:
    counters = {**ctx.counters.snapshot(), **writer.recorder.counts(), "queued": writer.queue.qsize()}
    status = Status(stamp_ns=wall_clock_ns(), seq=seq, service=ctx.service, state=state, counters=counters,
                    fault=fault[:2000])
    ctx.session.put(ctx.key("status"), encode(status))


def run(ctx: ServiceContext, recorder: McapRecorder, intake: Intake | None = None,
        subscribers: list | None = None) -> int:
    """Record until `ctx.stop`; 0 after a clean stop, 1 when writing failed (said on stderr). A standby recorder
    passes its `intake` and `subscribers`, declared long before."""
    writer = WriterThread(recorder, ctx)
    seqs = itertools.count()
    if intake is None:
        intake = Intake(ctx)
    try:
        held = intake.attach(writer)
        if subscribers is None:
            subscribers = subscribe(ctx, intake)
        else:
            ctx.log.info("standby over: recording the %d messages of the last %.0f s first", held, STANDBY_KEEP_S)
        ctx.log.info("recording %s to %s", RECORD_ALL, recorder.path)
        publish_status(ctx, next(seqs), "ok", writer)     # "ok" = subscribed: what a test waits for
        loop = RateLoop(STATUS_PERIOD_S, stop=ctx.stop)
        while loop.wait():
            publish_status(ctx, next(seqs), "ok", writer)
        fault = "" if writer.error is None else f"writer failed: {writer.error}"
        publish_status(ctx, next(seqs), "fault" if fault else "stopping", writer, fault)
    finally:
        for subscriber in subscribers or ():
            subscriber.undeclare()
        if writer.error is None:
            writer.close()
    if writer.error is not None:
        print(f"recorder: error: writing {recorder.path} failed: {writer.error}", file=sys.stderr)
        return 1
    return 0


def standby(argv: list[str], ready: Callable[[], None], go: Callable[[], bool]) -> int:
    """A spare recorder that is already subscribed: it keeps the last STANDBY_KEEP_S of everything it receives,
    calls `ready()`, and once `go()` says so (False: exit 0 without recording) records into `--out`, starting with
    what it kept. Its session must not listen where the recorder it replaces listened (that one is alive until
    then): the stack gives it only endpoints to connect to. Its liveliness token is declared on `go`."""
    args = build_parser().parse_args(argv)
    try:
        scene = load_scene(args.scene) if args.scene else None
        with service_session("recorder", args, alive=False) as ctx:
            intake = Intake(ctx, keep_s=STANDBY_KEEP_S)
            subscribers = subscribe(ctx, intake)
            ready()
            if not go():
                for subscriber in subscribers:
                    subscriber.undeclare()
                return 0
            with McapRecorder(args.out, scene, chunk_size=args.chunk_kib * 1024,
                              flush_period_s=args.flush_period) as recorder:
                ctx.declare_alive()
                return run(ctx, recorder, intake, subscribers)
    except InputError as exc:
        print(f"recorder: error: {exc}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        scene = load_scene(args.scene) if args.scene else None
        with McapRecorder(args.out, scene, chunk_size=args.chunk_kib * 1024,
                          flush_period_s=args.flush_period) as recorder:
            with service_session("recorder", args) as ctx:
                return run(ctx, recorder)
    except InputError as exc:
        print(f"recorder: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
