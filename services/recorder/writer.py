"""The recorder's writer thread, the one owner of the McapRecorder, and the hand-over to it of what the Zenoh
callbacks received: straight to the writer, or in a standby recorder first to a buffer of the last seconds, which
the writer gets first once there is one: what the dead recorder had not flushed is recorded again."""
from __future__ import annotations

import collections
import threading
from typing import Protocol

from hfmpc.common.runtime import ServiceContext
from hfmpc.common.service_kit import Inbox
from hfmpc.services.recorder.recorder import McapRecorder

QUEUE_CAPACITY = 20_000         # ~1 min of the whole system's traffic: the writer only falls behind on a stall
_IDLE_WAIT_S = 0.25             # writer wake-up when nothing is pending (it waits less when a flush is due)


class WriterThread:
    """Owns the recorder: takes (kind, key, value, receive ns) items off its inbox and writes them. Full, the inbox
    refuses new items (`queue_dropped`): the log stays whole up to a stall of the writer."""

    def __init__(self, recorder: McapRecorder, ctx: ServiceContext):
        self.recorder = recorder
        self.inbox = Inbox(ctx, "writer", QUEUE_CAPACITY, counter="queue_dropped", keep="oldest")
        self.error: BaseException | None = None
        self._ctx = ctx
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def offer(self, item: tuple) -> None:
        self.inbox.put(item)

    def close(self) -> None:
        """Write what is queued, then stop (the caller finishes the recorder afterwards)."""
        self.inbox.close()
        self._thread.join()

    def _run(self) -> None:
        try:
            while not self.inbox.finished:
                wait_s = self.recorder.seconds_until_flush()
                item = self.inbox.get(timeout_s=_IDLE_WAIT_S if wait_s is None else max(wait_s, 1e-3))
                if item is None:
                    self.recorder.flush_if_due()
                    continue
                kind, key, value, receive_ns = item
                if kind == "sample":
                    self.recorder.record(key, value, receive_ns)
                else:
                    self.recorder.record_liveliness(key, value, receive_ns)
        except BaseException as exc:    # e.g. disk full: stop the process loudly instead of recording nothing
            self.error = exc
            self._ctx.log.exception("writing %s failed", self.recorder.path)
            self._ctx.stop.set()


class ItemSink(Protocol):
    """Where the hand-over puts items (a WriterThread)."""

    def offer(self, item: tuple) -> None: ...


class Handover:
    """(kind, key, value, receive ns) items to the writer once there is one (`attach`); until then the items of the
    last `keep_s` (by receive time) are kept for it."""

    def __init__(self, keep_s: float = 0.0):
        self._lock = threading.Lock()
        self._writer: ItemSink | None = None
        self._held: collections.deque = collections.deque()
        self._keep_ns = round(keep_s * 1e9)

    def offer(self, item: tuple) -> None:
        with self._lock:
            if self._writer is not None:
                self._writer.offer(item)
                return
            self._held.append(item)
            while self._held and self._held[0][3] < item[3] - self._keep_ns:
                self._held.popleft()

    def attach(self, writer: ItemSink) -> int:
        """From now on every item goes to `writer`, the kept ones first; returns how many were kept."""
        with self._lock:
            held = len(self._held)
            for item in self._held:
                writer.offer(item)
            self._held.clear()
            self._writer = writer
        return held
