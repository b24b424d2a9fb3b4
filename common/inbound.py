"""The inbound gate every service puts in front of its handlers (docs/architecture.md, "Inbound gate"): decoding
proves a message well formed, the envelope proves it plausible, and the replay window proves it new. No Zenoh:
`hfmpc.common.runtime` feeds it Zenoh samples, the log readers feed it recorded payloads with their receive times.

Every payload is counted as `received_<topic>` (the topic-table name of its key), then passes these steps, each
refusal counted by reason (`refused_flood`, `refused_oversize`, `malformed`, `refused_time`, `refused_replay`,
`refused_values`) and logged rate-limited:
1. size: the payload's length, read before any copy, at most `MAX_PAYLOAD_BYTES` (Zenoh's own
   `max_message_size` stops bigger ones earlier, see `hfmpc.common.runtime`);
2. repeat and rate: a payload whose exact bytes came on the key within the time window is a replay, refused
   before anything else costs, so that a flood of replays cannot spend the rate budget of the real messages
   (every payload's digest is kept, refused ones too: a digest can be claimed only by its own bytes); then a
   token bucket per key, refilled at `flood_factor` times the topic's nominal rate (the topic table's;
   `default_rate_hz` for topics sent on demand), holding half a second of it: a flood costs a counter increment
   per message beyond that, not a decode, so it cannot starve the service's own work of the CPU and the GIL;
3. decode (`hfmpc.common.messages.decode`: types, shapes, finiteness);
4. time: `stamp_ns` within ±`clock_skew_s` of the receiver's wall clock; a Pose's `capture_ns` not after
   now + `clock_skew_s` nor older than `max_age_s`; a Trajectory's `t0_ns` not after now + two planner periods
   (a plan for the far future would make every real plan look out of order) nor older than `max_age_s`;
5. replay: a (`stamp_ns`, `seq`) pair already admitted on this key within the time window is a duplicate or a
   replay. A pair is only recorded once the message is admitted, so a hostile message can never claim the pair
   of a real one; a restarted publisher, whose seq starts again at 0, has new stamps and passes;
6. values (`check_values`): positions inside the workspace grown by `workspace_margin_m` and inside the ±32.767 m
   a setpoint packet carries, |v| ≤ 2·v_max, |a| ≤ 2·a_max, |j| ≤ 2·j_max, `dt_s` in [1 ms, 1 s], at most
   `max_stages` stages, and for a Trajectory its whole rollout (exact per-stage extrema) and its braking tail.
Time and replay come before values because they cost microseconds and the rollout of a plan costs ~0.1 ms.

The replay window is per key, not per publisher (Zenoh does not tell a subscriber who published a sample). A
publisher with the right to the key can therefore still send new hostile values; what it cannot do is make a
real message look old (every pair it sends is its own) or fill the window without bound (`max_window_entries`,
oldest evicted first).
"""
from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import TypeVar

from hfmpc.common.counters import EventCounter
from hfmpc.common.envelope import EnvelopeConfig, check_time, check_values, warm_up_value_checks
from hfmpc.common.errors import InputError
from hfmpc.common.messages import MAX_PAYLOAD_BYTES, Message, decode, wall_clock_ns
from hfmpc.common.topics import parse

REASONS = ("flood", "oversize", "malformed", "time", "replay", "values")
COUNTER_OF = {reason: ("malformed" if reason == "malformed" else f"refused_{reason}") for reason in REASONS}
M = TypeVar("M", bound=Message)


class TokenBucket:
    """`rate_hz` tokens a second, at most `capacity` kept; `take` spends one if there is one."""

    def __init__(self, rate_hz: float, capacity: float, now_s: float):
        self._rate, self._capacity = rate_hz, capacity
        self._tokens, self._last_s = capacity, now_s

    def take(self, now_s: float) -> bool:
        self._tokens = min(self._capacity, self._tokens + max(now_s - self._last_s, 0.0) * self._rate)
        self._last_s = now_s
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True


class RecentDigests:
    """Digests of the payloads that came on one key within the last `window_ns`."""

    def __init__(self, window_ns: int, max_entries: int):
        self._window_ns = window_ns
        self._max = max_entries
        self._counts: dict[int, int] = {}
        self._order: collections.deque[tuple[int, int]] = collections.deque()

    def seen_else_add(self, digest: int, now_ns: int) -> bool:
        horizon = now_ns - self._window_ns
        while self._order and (self._order[0][0] < horizon or len(self._order) >= self._max):
            _t, old = self._order.popleft()
            left = self._counts[old] - 1
            if left:
                self._counts[old] = left
            else:
                del self._counts[old]
        if digest in self._counts:
            return True
        self._counts[digest] = 1
        self._order.append((now_ns, digest))
        return False


class ReplayWindow:
    """The (stamp_ns, seq) pairs admitted on one key whose stamps are still inside the time window."""

    def __init__(self, window_ns: int, max_entries: int):
        self._window_ns = window_ns
        self._max = max_entries
        self._seen: set[tuple[int, int]] = set()
        self._order: collections.deque[tuple[int, int]] = collections.deque()

    def seen(self, stamp_ns: int, seq: int) -> bool:
        return (stamp_ns, seq) in self._seen

    def record(self, stamp_ns: int, seq: int, now_ns: int) -> None:
        horizon = now_ns - self._window_ns
        while self._order and (self._order[0][0] < horizon or len(self._order) >= self._max):
            self._seen.discard(self._order.popleft())
        pair = (stamp_ns, seq)
        self._seen.add(pair)
        self._order.append(pair)


# -------------------------------------------------------------------------------------------------------- gate

class FloodScreen:
    """Step 2 of the gate on its own (the recorder screens with it too): per key, exact repeats within the time
    window and a token bucket of `flood_factor` times the topic's nominal rate."""

    MAX_KEYS = 1024     # keys outside the table cannot grow the tables without bound

    def __init__(self, config: EnvelopeConfig):
        self.config = config
        self._window_ns = round(config.window_s * 1e9)
        self._lock = threading.Lock()
        self._buckets: dict[str, TokenBucket] = {}
        self._digests: dict[str, RecentDigests] = {}

    def screen(self, key: str, payload: bytes, now_ns: int, now_s: float) -> str:
        """'' to let `payload` through, else "replay" (its exact bytes came already) or "flood" (over budget).
        `now_ns`: wall clock; `now_s`: monotonic (a log's receive times when reading one)."""
        if self.config.live and self._repeated(key, hash(payload), now_ns):
            return "replay"
        return "" if self._within_rate(key, now_s) else "flood"

    def _repeated(self, key: str, digest: int, now_ns: int) -> bool:
        with self._lock:
            recent = self._digests.get(key)
            if recent is None:
                if len(self._digests) >= self.MAX_KEYS:
                    return False
                recent = self._digests[key] = RecentDigests(self._window_ns, self.config.max_window_entries)
            return recent.seen_else_add(digest, now_ns)

    def _within_rate(self, key: str, now_s: float) -> bool:
        """Whether the key's bucket has a token at `now_s` (monotonic; a log's receive times when reading one)."""
        with self._lock:
            bucket = self._buckets.get(key)
            if bucket is None:
                if len(self._buckets) >= self.MAX_KEYS:
                    return False
                rate = max(self._nominal_rate(key) * self.config.flood_factor, self.config.min_budget_hz)
                bucket = self._buckets[key] = TokenBucket(rate, 0.5 * rate, now_s)
            return bucket.take(now_s)

    def _nominal_rate(self, key: str) -> float:
        try:
            rate = parse(key)[0].rate_hz
        except InputError:
            rate = None
        return float(rate) if rate else self.config.default_rate_hz


class InboundGate:
    """Size → decode → time → replay → values for every inbound payload; thread-safe (Zenoh callbacks of several
    subscribers may run at once). `admit` returns the message or None after counting why not."""

    LOG_FIRST = 5
    LOG_EVERY = 1000

    def __init__(self, config: EnvelopeConfig, counters: EventCounter, log: logging.Logger | None = None,
                 clock: Callable[[], int] = wall_clock_ns, monotonic: Callable[[], float] = time.monotonic):
        if not isinstance(config, EnvelopeConfig):
            raise InputError("config", config, "must be an EnvelopeConfig")
        self.config = config
        self._counters = counters
        self._log = log or logging.getLogger("hfmpc.inbound")
        self._clock = clock
        self._lock = threading.Lock()
        self._windows: dict[str, ReplayWindow] = {}
        self._received: dict[str, str] = {}     # key → its counter
        self._screen = FloodScreen(config)
        self._monotonic = monotonic
        self._window_ns = round(config.window_s * 1e9)
        for reason in REASONS:
            counters.increment(COUNTER_OF[reason], 0)

    def admit(self, key: str, size: int, read: Callable[[], bytes], expected_type: type[M],
              now_ns: int | None = None) -> M | None:
        """The message of `expected_type` in the payload of `size` bytes that `read()` returns, or None."""
        self._counters.increment(self._received_counter(key))
        if size > MAX_PAYLOAD_BYTES:
            return self._refuse("oversize", key, f"{size} bytes, more than {MAX_PAYLOAD_BYTES}")
        payload = read()
        now = self._clock() if now_ns is None else int(now_ns)
        flooding = self._screen.screen(key, payload, now, self._monotonic() if now_ns is None else now * 1e-9)
        if flooding:
            return self._refuse(flooding, key, "the same bytes came already" if flooding == "replay" else
                                f"more than {self.config.flood_factor:g}× the key's nominal rate")
        try:
            msg = decode(payload, expected_type)
        except InputError as exc:
            return self._refuse("malformed", key, str(exc))
        if not self.config.live:
            problem = check_values(msg, self.config)
            return self._refuse("values", key, problem) if problem else msg
        problem = check_time(msg, now, self.config)
        if problem:
            return self._refuse("time", key, problem)
        with self._lock:
            window = self._windows.get(key)
            if window is None:
                window = self._windows[key] = ReplayWindow(self._window_ns, self.config.max_window_entries)
            if window.seen(msg.stamp_ns, msg.seq):
                return self._refuse("replay", key, f"{type(msg).__name__} stamp_ns={msg.stamp_ns} seq={msg.seq} "
                                                   f"was admitted already")
        problem = check_values(msg, self.config)
        if problem:
            return self._refuse("values", key, problem)
        with self._lock:
            if window.seen(msg.stamp_ns, msg.seq):      # the same pair admitted meanwhile on another thread
                return self._refuse("replay", key, f"stamp_ns={msg.stamp_ns} seq={msg.seq} was admitted already")
            window.record(msg.stamp_ns, msg.seq, now)
        return msg

    def _received_counter(self, key: str) -> str:
        name = self._received.get(key)
        if name is None:
            try:
                name = f"received_{parse(key)[0].name}"
            except InputError:
                name = "received_other"
            if len(self._received) < 1024:      # keys outside the table cannot grow it without bound
                self._received[key] = name
        return name

    def warm_up(self) -> None:
        warm_up_value_checks(self.config)

    def admit_bytes(self, key: str, payload: bytes, expected_type: type[M], now_ns: int | None = None) -> M | None:
        return self.admit(key, len(payload), lambda: payload, expected_type, now_ns)

    def _refuse(self, reason: str, key: str, detail: str) -> None:
        total = self._counters.increment(COUNTER_OF[reason])
        if total <= self.LOG_FIRST or total % self.LOG_EVERY == 0:
            self._log.warning("refused (%s #%d) on %s: %s", reason, total, key, detail)
        return None
