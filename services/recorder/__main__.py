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
import sys
import time
from collections.abc import Callable
from typing import Any

import zenoh

from hfmpc.common.resources import scene_flag
from hfmpc.common.envelope import EnvelopeConfig
from hfmpc.common.inbound import FloodScreen
from hfmpc.common.messages import MAX_PAYLOAD_BYTES
from hfmpc.common.runtime import EXIT_FAILED, RateLoop, ServiceContext, add_realtime_flag, service_flags
from hfmpc.common.scene import Scene, load_scene
from hfmpc.common.service_kit import STATUS_PERIOD_S, run_service
from hfmpc.common.topics import RECORD_ALL
from hfmpc.services.recorder.recorder import DEFAULT_CHUNK_BYTES, DEFAULT_FLUSH_PERIOD_S, McapRecorder
from hfmpc.services.recorder.writer import Handover, WriterThread

# A standby recorder keeps this much of the past: more than the dead recorder may have left unflushed (its flush
# period, and its queue on a loaded host) plus the time to see the death and swap the standby in.
STANDBY_KEEP_S = 5.0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.recorder", parents=[service_flags()],
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, metavar="FILE.mcap", help="log file to write (replaced)")
    parser.add_argument("--scene", metavar="SCENE", type=scene_flag,
                        help="scene file or shipped scene name, whose obstacles and goal to draw")
    parser.add_argument("--chunk-kib", type=int, default=DEFAULT_CHUNK_BYTES // 1024,
                        help=f"chunk size in KiB (default {DEFAULT_CHUNK_BYTES // 1024})")
    parser.add_argument("--flush-period", type=float, default=DEFAULT_FLUSH_PERIOD_S, metavar="S",
                        help=f"longest a message waits unflushed, s (default {DEFAULT_FLUSH_PERIOD_S})")
    add_realtime_flag(parser, "recorder")
    return parser


class Intake:
    """The Zenoh callbacks' side: stamps the receive time, screens floods and hands each item on (`Handover`: to
    the writer, or in a standby recorder, before it is asked to record, to a buffer of the last `keep_s`).

    A flood is recorded as counts, not bytes: exact repeats of a payload within the time window
    (`repeats_not_recorded`), what comes beyond ten times a key's nominal rate (`flood_not_recorded`) and payloads
    bigger than any message may be (`oversize_not_recorded`: every service refuses them unread, and an insider
    could fill the disk with them at a megabyte each). Real traffic stays far inside all three, so nothing a
    service took is missing from the log."""

    def __init__(self, ctx: ServiceContext, keep_s: float = 0.0):
        self._ctx = ctx
        self._screen = FloodScreen(EnvelopeConfig())
        self._handover = Handover(keep_s)

    def attach(self, writer: WriterThread) -> int:
        """From now on every item goes to `writer`, the kept ones first; returns how many were kept."""
        return self._handover.attach(writer)

    def on_sample(self, sample: Any) -> None:
        if len(sample.payload) > MAX_PAYLOAD_BYTES:        # its length, read before any copy
            self._ctx.counters.increment("oversize_not_recorded")
            return
        key, payload, now_ns = str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()
        flooding = self._screen.screen(key, payload, now_ns, time.monotonic())
        if flooding:
            self._ctx.counters.increment("repeats_not_recorded" if flooding == "replay" else "flood_not_recorded")
            return
        self._handover.offer(("sample", key, payload, now_ns))

    def on_liveliness(self, sample: Any) -> None:
        self._handover.offer(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time_ns()))


def subscribe(ctx: ServiceContext, intake: Intake) -> list:
    return [ctx.session.declare_subscriber(RECORD_ALL, intake.on_sample),
            ctx.session.liveliness().declare_subscriber(RECORD_ALL, intake.on_liveliness, history=True)]


def publish_status(ctx: ServiceContext, state: str, writer: WriterThread, fault: str = "") -> None:
    ctx.publish_status(state, fault, extra={**writer.recorder.counts(), "queued": len(writer.inbox)})


def run(ctx: ServiceContext, recorder: McapRecorder, intake: Intake | None = None,
        subscribers: list | None = None) -> int:
    """Record until `ctx.stop`; 0 after a clean stop, 1 when writing failed (said on stderr). A standby recorder
    passes its `intake` and `subscribers`, declared long before."""
    writer = WriterThread(recorder, ctx)
    if intake is None:
        intake = Intake(ctx)
    try:
        held = intake.attach(writer)
        if subscribers is None:
            subscribers = subscribe(ctx, intake)
        else:
            ctx.log.info("standby over: recording the %d messages of the last %.0f s first", held, STANDBY_KEEP_S)
        ctx.log.info("recording %s to %s", RECORD_ALL, recorder.path)
        publish_status(ctx, "ok", writer)     # "ok" = subscribed: what a test waits for
        loop = RateLoop(STATUS_PERIOD_S, stop=ctx.stop)
        while loop.wait():
            publish_status(ctx, "ok", writer)
        fault = "" if writer.error is None else f"writer failed: {writer.error}"
        publish_status(ctx, "fault" if fault else "stopping", writer, fault)
    finally:
        for subscriber in subscribers or ():
            subscriber.undeclare()
        if writer.error is None:
            writer.close()
    if writer.error is not None:
        print(f"recorder: error: writing {recorder.path} failed: {writer.error}", file=sys.stderr)
        return EXIT_FAILED
    return 0


def _scene(args: argparse.Namespace) -> Scene | None:
    return load_scene(args.scene) if args.scene else None


def _log_file(args: argparse.Namespace, scene: Scene | None) -> McapRecorder:
    return McapRecorder(args.out, scene, chunk_size=args.chunk_kib * 1024, flush_period_s=args.flush_period)


def standby(argv: list[str], ready: Callable[[], None], go: Callable[[], bool]) -> int:
    """A spare recorder that is already subscribed: it keeps the last STANDBY_KEEP_S of everything it receives,
    calls `ready()`, and once `go()` says so (False: exit 0 without recording) records into `--out`, starting with
    what it kept. Its session must not listen where the recorder it replaces listened (that one is alive until
    then): the stack gives it only endpoints to connect to. Its liveliness token is declared on `go`."""
    def serve(ctx: ServiceContext, args: argparse.Namespace, scene: Scene | None) -> int:
        intake = Intake(ctx, keep_s=STANDBY_KEEP_S)
        subscribers = subscribe(ctx, intake)
        ready()
        if not go():
            for subscriber in subscribers:
                subscriber.undeclare()
            return 0
        with _log_file(args, scene) as recorder:
            ctx.declare_alive()
            return run(ctx, recorder, intake, subscribers)
    return run_service("recorder", build_parser(), argv, serve, prepare=lambda args, _closing: _scene(args),
                       alive=False)


def main(argv: list[str] | None = None) -> int:
    return run_service("recorder", build_parser(), argv, lambda ctx, _args, recorder: run(ctx, recorder),
                       prepare=lambda args, closing: closing.enter_context(_log_file(args, _scene(args))))


if __name__ == "__main__":
    sys.exit(main())
