"""Restarts of dead services during a flight of the main job (docs/architecture.md, "Supervision").

The launcher polls `Supervisor.poll` while the mission runs. A supervised service that has exited without being
killed on purpose (`Stack.killed`, the fault scripts' own kills) is restarted after a backoff that grows with each
restart of that service, within a restart budget per service and flight. A warm spare (a standby process that has
done its imports and warm-up, `Stack.prepare_spare`) takes over at once where one is ready; otherwise a cold
process starts. Spares used up are prepared again on a thread of their own, so the next death finds one too.

Which services: the planner, validator and field hold no state the flight needs (the planner starts a new mission
from where the vehicle is; the streamer holds on its certified braking tail meanwhile), the recorder opens a new
log segment, the streamer finds the vehicle airborne and holds where it is, and the motion-capture bridge starts
its tracks afresh (the streamer flies its certified braking tail without poses meanwhile). The simulated vehicle
(mocap_sim) and the routers are not restarted: a new simulator would put a new vehicle on the floor, a router's
death is a network outage (the services reconnect when it is back). Their exit fails the flight. So does a streamer
that exits with EXIT_LANDED: it landed the vehicle after losing motion capture, and the mission is over.

No Zenoh here: the Stack is processes and files.
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from hfmpc.common.errors import InputError
from hfmpc.common.runtime import EXIT_LANDED
from hfmpc.services.stack import Stack

SUPERVISED = ("planner", "validator", "field", "recorder", "crazyflie", "mocap")


@dataclass(frozen=True)
class RestartPolicy:
    services: tuple[str, ...] = SUPERVISED
    # delay from the death to the n-th restart of one service (the last repeats): a crash loop backs off
    backoff_s: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0)
    budget: int = 5                     # restarts per service and flight; one more death fails the flight
    spares: tuple[str, ...] = SUPERVISED    # services kept with a warm spare

    def __post_init__(self) -> None:
        for name in ("services", "spares"):
            unknown = sorted(set(getattr(self, name)) - set(SUPERVISED))
            if unknown:
                raise InputError(name, unknown, f"can only name {', '.join(SUPERVISED)}")
        if not self.backoff_s or any(not (isinstance(b, (int, float)) and 0.0 <= b < 60.0) for b in self.backoff_s):
            raise InputError("backoff_s", self.backoff_s, "must be delays in [0, 60) s, at least one")
        if isinstance(self.budget, bool) or not isinstance(self.budget, int) or self.budget < 0:
            raise InputError("budget", self.budget, "must be an integer >= 0")

    def delay_s(self, restarts_so_far: int) -> float:
        return float(self.backoff_s[min(restarts_so_far, len(self.backoff_s) - 1)])


@dataclass
class Restart:
    service: str
    exit_code: int
    died_s: float           # time.monotonic when the death was seen
    restarted_s: float      # when the new process was started (or the spare swapped in)
    spare: bool             # a warm spare took over

    def as_json(self, t0_s: float) -> dict:
        return {"service": self.service, "exit_code": self.exit_code, "died_at_s": round(self.died_s - t0_s, 3),
                "restart_after_s": round(self.restarted_s - self.died_s, 3), "spare": self.spare}


class Supervisor:
    """Watches `stack`'s processes and restarts the supervised ones; `poll()` returns '' while the flight may go
    on, else why not. Call `poll` from one thread; spares are refilled on a background thread."""

    def __init__(self, stack: Stack, policy: RestartPolicy = RestartPolicy(), *,
                 clock: Callable[[], float] = time.monotonic, say: Callable[[str], None] = lambda _text: None):
        self.stack, self.policy = stack, policy
        self.restarts: list[Restart] = []
        self._clock, self._say = clock, say
        self._dead: dict[str, tuple[float, int]] = {}      # service → (seen dead at, exit code), restart pending
        self._refills: list[threading.Thread] = []
        self._closed = threading.Event()
        self.spare_failures: list[str] = []
        self.failure = ""       # why the flight cannot go on; once said, poll keeps saying it

    def prepare_spares(self) -> None:
        """Start a spare of every supervised service in `policy.spares` that has none, and wait until all are
        ready (they warm up in parallel)."""
        names = [n for n in self.policy.spares if n in self.policy.services and n in self.stack.config.services
                 and n not in self.stack.spares]
        self.stack.prepare_spares(names)

    def count(self, service: str) -> int:
        return sum(r.service == service for r in self.restarts)

    def poll(self) -> str:
        if not self.failure:
            self.failure = self._poll()
        return self.failure

    def _poll(self) -> str:
        now = self._clock()
        for name, code in self.stack.unexpected_exits().items():
            if name in self._dead:
                continue
            if name == "crazyflie" and code == EXIT_LANDED:
                return "the streamer landed the vehicle after losing motion capture: the mission is over"
            if name not in self.policy.services:
                return f"{name} exited with code {code} (not restartable)"
            if self.count(name) >= self.policy.budget:
                return f"{name} exited with code {code} after {self.count(name)} restarts (budget {self.policy.budget})"
            self._dead[name] = (now, code)
            self._say(f"{name} exited with code {code}; restart in {self.policy.delay_s(self.count(name)):.1f} s")
        for name, (died_s, code) in list(self._dead.items()):
            if now - died_s >= self.policy.delay_s(self.count(name)):
                del self._dead[name]
                self._restart(name, died_s, code)
        return ""

    def _restart(self, name: str, died_s: float, code: int) -> None:
        spare = name in self.stack.spares
        if spare:
            try:
                self.stack.swap_in_spare(name)
            except RuntimeError as exc:     # the spare died waiting: a cold start instead
                self._say(str(exc))
                spare = False
        if not spare:
            self.stack.restart(name)
        restart = Restart(name, code, died_s, self._clock(), spare)
        self.restarts.append(restart)
        self._say(f"restarted {name} (pid {self.stack.procs[name].pid}, "
                  f"{'spare' if spare else 'cold start'}, {restart.restarted_s - died_s:.2f} s after its death)")
        if name in self.policy.spares and name not in self.stack.spares and not self._closed.is_set():
            refill = threading.Thread(target=self._refill, args=(name,), name=f"spare-{name}", daemon=True)
            refill.start()
            self._refills.append(refill)

    def _refill(self, name: str) -> None:
        try:
            self.stack.prepare_spare(name)
        except RuntimeError as exc:     # the flight goes on; the next death of `name` is a cold start
            self.spare_failures.append(str(exc))
            self._say(str(exc))

    def close(self, timeout_s: float = 30.0) -> None:
        """No more restarts or refills; wait for refills under way (the stack then discards their spares)."""
        self._closed.set()
        for refill in self._refills:
            refill.join(timeout_s)

    def summary(self, t0_s: float) -> dict:
        return {"restarts": {name: self.count(name) for name in self.policy.services if self.count(name)},
                "restart_log": [r.as_json(t0_s) for r in self.restarts]}
