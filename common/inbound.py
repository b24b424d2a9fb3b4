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
import math
import numbers
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import numpy as np

from hfmpc.common.braking import braking_tail
from hfmpc.common.errors import InputError
from hfmpc.common.geometry import checked_workspace
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.messages import (MAX_PAYLOAD_BYTES, DirectionQuery, Goal, Message, Pose, Setpoint, Trajectory, decode,
                             wall_clock_ns)
from hfmpc.common.topics import parse
from hfmpc.common.trajectory import Segments

PACKET_LIMIT_M = 32.767         # int16 mm: the position range of a full-state setpoint packet
REASONS = ("flood", "oversize", "malformed", "time", "replay", "values")
COUNTER_OF = {reason: ("malformed" if reason == "malformed" else f"refused_{reason}") for reason in REASONS}
M = TypeVar("M", bound=Message)


class EventCounter(Protocol):
    def increment(self, name: str, n: int = 1) -> int: ...


@dataclass(frozen=True)
class EnvelopeConfig:
    """What a plausible message looks like to this receiver. Without a workspace only the packet range bounds
    positions (a service that loads no scene)."""
    workspace_min_m: tuple[float, float, float] | None = None
    workspace_max_m: tuple[float, float, float] | None = None
    workspace_margin_m: float = 1.0
    limits: VehicleLimits = field(default_factory=VehicleLimits)
    limit_factor: float = 2.0           # values up to this multiple of the vehicle limits are plausible
    clock_skew_s: float = 0.5
    max_age_s: float = 1.0              # captures and plan starts older than this are of no use to anyone
    planner_period_s: float = 0.1
    min_dt_s: float = 1e-3
    max_dt_s: float = 1.0
    max_stages: int = 64
    max_window_entries: int = 65536     # per key
    flood_factor: float = 10.0          # messages a key may bring per second, in multiples of its nominal rate
    default_rate_hz: float = 20.0       # the nominal rate of topics sent on demand (goals, map updates)
    min_budget_hz: float = 50.0         # no key's budget is below this (status: 1 Hz and on every change)
    live: bool = True                   # False: recorded traffic replayed to a display; no time or replay checks

    def __post_init__(self) -> None:
        if (self.workspace_min_m is None) != (self.workspace_max_m is None):
            raise InputError("workspace_min_m", self.workspace_min_m, "give both workspace corners or neither")
        if self.workspace_min_m is not None:
            lo, hi = checked_workspace(self.workspace_min_m, self.workspace_max_m)
            object.__setattr__(self, "workspace_min_m", tuple(float(v) for v in lo))
            object.__setattr__(self, "workspace_max_m", tuple(float(v) for v in hi))
        if not isinstance(self.live, bool):
            raise InputError("live", self.live, "must be True or False")
        if not isinstance(self.limits, VehicleLimits):
            raise InputError("limits", self.limits, "must be a VehicleLimits")
        for name in ("workspace_margin_m", "limit_factor", "clock_skew_s", "max_age_s", "planner_period_s",
                     "min_dt_s", "max_dt_s", "flood_factor", "default_rate_hz", "min_budget_hz"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
                    or value < 0.0:
                raise InputError(name, value, "must be a finite number >= 0")
            object.__setattr__(self, name, float(value))
        if not 0.0 < self.min_dt_s <= self.max_dt_s:
            raise InputError("min_dt_s", self.min_dt_s, f"must lie in (0, max_dt_s = {self.max_dt_s}]")
        for name in ("max_stages", "max_window_entries"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise InputError(name, value, "must be an integer >= 1")

    @classmethod
    def for_scene(cls, scene, **changes) -> EnvelopeConfig:
        return cls(workspace_min_m=tuple(scene.workspace_min), workspace_max_m=tuple(scene.workspace_max),
                   **changes)

    @property
    def window_s(self) -> float:
        """How long a payload's digest and a (stamp, seq) pair are remembered: stamps up to clock_skew_s in the
        future stay in the window that long, so twice the skew."""
        return 2.0 * self.clock_skew_s

    @property
    def position_bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of a plausible position: the grown workspace, clipped to the packet range."""
        packet = np.full(3, PACKET_LIMIT_M)
        if self.workspace_min_m is None:
            return -packet, packet
        margin = self.workspace_margin_m
        return (np.maximum(np.asarray(self.workspace_min_m) - margin, -packet),
                np.minimum(np.asarray(self.workspace_max_m) + margin, packet))


# ------------------------------------------------------------------------------------------------------ values

def check_values(msg: Message, config: EnvelopeConfig) -> str:
    """'' when the values of `msg` are plausible (module docstring), else what is not, naming the field."""
    checker = _VALUE_CHECKS.get(type(msg))
    return checker(msg, config) if checker else ""


def _positions(name: str, points: np.ndarray, config: EnvelopeConfig) -> str:
    lo, hi = config.position_bounds_m
    bad = np.flatnonzero(((points < lo) | (points > hi)).any(axis=-1).reshape(-1))
    if len(bad):
        return f"{name} {np.round(points.reshape(-1, 3)[bad[0]], 3).tolist()} outside {lo.tolist()}..{hi.tolist()}"
    return ""


def _norm(name: str, vectors: np.ndarray, limit: float, unit: str) -> str:
    top = float(np.max(np.linalg.norm(vectors.reshape(-1, 3), axis=1))) if vectors.size else 0.0
    return f"|{name}| = {top:.4g} {unit} beyond {limit:.4g} {unit}" if not top <= limit else ""


def _check_pose(pose: Pose, config: EnvelopeConfig) -> str:
    limits, k = config.limits, config.limit_factor
    return (_positions("Pose.position_m", pose.position_m, config)
            or _norm("Pose.velocity_mps", pose.velocity_mps, k * limits.v_max_mps, "m/s"))


def _check_setpoint(sp: Setpoint, config: EnvelopeConfig) -> str:
    limits, k = config.limits, config.limit_factor
    return (_positions("Setpoint.position_m", sp.position_m, config)
            or _norm("Setpoint.velocity_mps", sp.velocity_mps, k * limits.v_max_mps, "m/s")
            or _norm("Setpoint.acceleration_mps2", sp.acceleration_mps2, k * limits.a_max_mps2, "m/s²"))


def _check_goal(goal: Goal, config: EnvelopeConfig) -> str:
    lo, hi = config.position_bounds_m
    if not goal.radius_m <= float(np.linalg.norm(hi - lo)):
        return f"Goal.radius_m {goal.radius_m:.4g} larger than the workspace"
    return _positions("Goal.center_m", goal.center_m, config)


def _check_query(query: DirectionQuery, config: EnvelopeConfig) -> str:
    return _positions("DirectionQuery.points_m", query.points_m, config)


def _check_trajectory(plan: Trajectory, config: EnvelopeConfig) -> str:
    limits, k = config.limits, config.limit_factor
    v_max, a_max, j_max = k * limits.v_max_mps, k * limits.a_max_mps2, k * limits.j_max_mps3
    if not config.min_dt_s <= plan.dt_s <= config.max_dt_s:
        return f"Trajectory.dt_s {plan.dt_s!r} outside [{config.min_dt_s}, {config.max_dt_s}] s"
    if plan.stages > config.max_stages:
        return f"Trajectory.jerk_mps3 has {plan.stages} stages, more than {config.max_stages}"
    problem = (_positions("Trajectory.x0[0:3]", plan.x0[0:3], config)
               or _norm("Trajectory.x0[3:6]", plan.x0[3:6], v_max, "m/s")
               or _norm("Trajectory.x0[6:9]", plan.x0[6:9], a_max, "m/s²")
               or _norm("Trajectory.jerk_mps3", plan.jerk_mps3, j_max, "m/s³"))
    if problem:
        return problem
    # With every input bounded the rollout is finite; its exact extrema must stay plausible too.
    traj = Segments.from_plan(plan.x0, 0.0, plan.dt_s, plan.jerk_mps3)
    problem = _rollout_problem("rollout", traj, config, v_max, a_max)
    if problem:
        return problem
    tail = braking_tail(traj.end_state())
    if tail.empty:
        return ""
    return _rollout_problem("braking tail", tail.trajectory(traj.end_s), config, v_max, a_max)


def _rollout_problem(what: str, traj: Segments, config: EnvelopeConfig, v_max: float, a_max: float) -> str:
    lo, hi = traj.position_bounds()
    problem = _positions(f"Trajectory {what} position", np.concatenate([lo, hi]), config)
    if problem:
        return problem
    speed = float(np.max(traj.max_speed_mps()))
    if not speed <= v_max:
        return f"Trajectory {what} reaches |v| = {speed:.4g} m/s beyond {v_max:.4g} m/s"
    accel = float(np.max(traj.max_acceleration_mps2()))
    if not accel <= a_max:
        return f"Trajectory {what} reaches |a| = {accel:.4g} m/s² beyond {a_max:.4g} m/s²"
    return ""


_VALUE_CHECKS: dict[type, Callable[[Message, EnvelopeConfig], str]] = {
    Pose: _check_pose, Setpoint: _check_setpoint, Goal: _check_goal, DirectionQuery: _check_query,
    Trajectory: _check_trajectory}


# -------------------------------------------------------------------------------------------------------- time

def check_time(msg: Message, now_ns: int, config: EnvelopeConfig) -> str:
    """'' when the stamps of `msg` are plausible at the receiver's wall time `now_ns`, else what is not."""
    skew_ns = round(config.clock_skew_s * 1e9)
    age_ns = round(config.max_age_s * 1e9)
    name = type(msg).__name__
    if abs(msg.stamp_ns - now_ns) > skew_ns:
        return f"{name}.stamp_ns is {(msg.stamp_ns - now_ns) * 1e-9:+.3f} s from now (skew ±{config.clock_skew_s} s)"
    if isinstance(msg, Pose):
        if msg.capture_ns > now_ns + skew_ns:
            return f"Pose.capture_ns is {(msg.capture_ns - now_ns) * 1e-9:+.3f} s in the future"
        if msg.capture_ns < now_ns - age_ns:
            return f"Pose.capture_ns is {(now_ns - msg.capture_ns) * 1e-9:.3f} s old (max {config.max_age_s} s)"
    if isinstance(msg, Trajectory):
        lead_ns = round(2 * config.planner_period_s * 1e9)
        if msg.t0_ns > now_ns + lead_ns:
            return (f"Trajectory.t0_ns is {(msg.t0_ns - now_ns) * 1e-9:+.3f} s ahead (at most two planner periods, "
                    f"{2 * config.planner_period_s} s)")
        if msg.t0_ns < now_ns - age_ns:
            return f"Trajectory.t0_ns is {(now_ns - msg.t0_ns) * 1e-9:.3f} s old (max {config.max_age_s} s)"
    return ""


def warm_up_value_checks(config: EnvelopeConfig) -> None:
    """Load the kernels the value checks use (compiled or from numba's cache) on a throwaway plan, so that the
    first real plan is not delayed by them inside a Zenoh callback or a writer thread."""
    lo, hi = config.position_bounds_m
    x0 = np.concatenate([0.5 * (lo + hi), [0.3, 0.0, 0.0, 0.1, 0.0, 0.0]])
    check_values(Trajectory(stamp_ns=0, seq=0, plan_id=0, epoch_ns=0, t0_ns=0, dt_s=0.05, x0=x0,
                            jerk_mps3=np.full((12, 3), 0.1), committed_stages=2, method="hf", solve_ms=0.0,
                            x0_source="reference"), config)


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
