"""Shared helpers of the process-level fault-injection tests (tests/test_faults_*.py, docs/architecture.md).

A test flies the whole stack (hfmpc.services.launch.run_flight: every service its own process on loopback Zenoh, the
arena scene) with a fault script that kills, stalls and restarts processes mid-flight, then asserts from what the
recorder wrote. Pieces:
- `fly`: one flight with a script; the script gets the Stack, a `Watch` (live counts of accepted plans and the
  latest setpoint, on the launcher's Zenoh session) and the list to append its `Fault`s to;
- `WitnessRecorder`: a second recorder next to the stack's own;
- `Recording` (tests/recording.py): everything of one MCAP log, read once;
- `hover_after`: the fallback that follows an outage of the plan supply (docs/architecture.md row 1: the braking tail of the
  last plan, then the hold where it ends), from the setpoints;
- `fuzz_corpus` (tests/hostile_payloads.py): malformed and hostile payloads, each of which `decode` must refuse.
"""
from __future__ import annotations

import dataclasses
import json
import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from hfmpc.common import dynamics
from hfmpc.common.braking import BrakingTail, braking_tail
from hfmpc.common.messages import Setpoint, Status, Trajectory, decode, wall_clock_ns
from hfmpc.common.scene import load_scene
from hfmpc.common.topics import render, status_key
from hfmpc.services import launch
from hfmpc.services.planner.config import PlannerConfig
from hfmpc.services.stack import Stack
from hfmpc.services.stack_config import SERVICE_ORDER, StackConfig, endpoint
from recording import VEHICLE, Recording
from service_process import REPO, ServiceProcess

ARENA = REPO / "scenes" / "arena.toml"
OUTAGE_S = 1.5                      # how long a killed service stays away before its restart
# How long a stalled (SIGSTOP) service stays stopped: beyond the 1 s liveliness lease, so that its peers see it go
# (docs/architecture.md), and long enough that the hover after the horizon (<= 0.6 s) and its braking tail (~0.8 s) can be
# judged (>= 1 s of hold).
STALL_S = 2.5
HORIZON_S = PlannerConfig().horizon_stages * PlannerConfig().dt_s
# When the horizon runs out the reference brakes from cruise (~1 m/s) to rest along the last plan's braking tail
# (~0.8 s, ~0.4 m; hfmpc.common.braking) and holds where it ends. Stepping the reference to rest at the horizon's end
# instead made the vehicle overshoot by 6.5-12.3 cm and settle in 0.9 s. Tracking the continuous tail, it must be
# at the hold point soon after the tail ends, and stay put.
HOVER_SETTLE_S = 0.25               # after the tail's end (measured: within 0.6 cm of the hold by then)
HOVER_OVERSHOOT_M = 0.05            # bound on |measured − held| from the tail's end on (a step to rest: 0.2)
BRAKE_TRACKING_M = 0.06             # bound on |measured − reference| during the brake (tracking a 1 m/s move)
HOVER_TOLERANCE_M = 0.05            # measured poses within this of the held position ("a few cm")
SETPOINT_GAP_MAX_S = 0.3           # well inside the firmware's 0.5 s watchdog
# mocap_sim started last, so that its clock (blackouts, dropouts) starts with the flight
MOCAP_LAST = tuple(name for name in SERVICE_ORDER if name != "mocap_sim") + ("mocap_sim",)
FLIGHT_TIMEOUT_S = 90.0             # generous: a loaded 2-core machine, several outages in one flight
WAIT_TIMEOUT_S = 60.0               # for any single condition a script waits for


class FlightOver(Exception):
    """The flight ended (failure, timeout) while the script was waiting."""


@dataclass(frozen=True)
class Fault:
    """One injected fault: `kind` is kill (kill -9, then a fresh process), stall (SIGSTOP, then SIGCONT), swap
    (kill -9, then a prepared spare) or kill_only (kill -9, never restarted). Times are wall clock ns, taken just
    before the signal (start) and just before the restart / SIGCONT (end; None for kill_only)."""
    service: str
    kind: str
    start_ns: int
    end_ns: int | None


class Watch:
    """Live view of the flight for a script: arrival times of accepted plans, the latest setpoint, the latest
    Status per service. Callbacks only decode and store (they run on Zenoh threads)."""

    def __init__(self, session: zenoh.Session, flight_over: threading.Event, vehicle: str = VEHICLE):
        self.session = session
        self._lock = threading.Lock()
        self._flight_over = flight_over
        self._accepted_ns: list[int] = []
        self.setpoint: Setpoint | None = None
        self._status: dict[str, Status] = {}
        self._subs = [session.declare_subscriber(render("accepted", vehicle=vehicle), self._on_accepted),
                      session.declare_subscriber(render("setpoint", vehicle=vehicle), self._on_setpoint),
                      session.declare_subscriber(f"hfmpc/{vehicle}/*/status", self._on_status)]

    def _on_accepted(self, _sample: zenoh.Sample) -> None:
        with self._lock:
            self._accepted_ns.append(wall_clock_ns())

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        setpoint = decode(sample.payload.to_bytes(), Setpoint)
        with self._lock:
            self.setpoint = setpoint

    def _on_status(self, sample: zenoh.Sample) -> None:
        status = decode(sample.payload.to_bytes(), Status)
        with self._lock:
            self._status[status.service] = status

    def status(self, service: str) -> Status | None:
        with self._lock:
            return self._status.get(service)

    def counter(self, service: str, name: str) -> int:
        status = self.status(service)
        return int(status.counters.get(name, 0)) if status else 0

    def accepted_after(self, t_ns: int) -> int:
        with self._lock:
            return sum(t > t_ns for t in self._accepted_ns)

    def wait(self, predicate: Callable[[], bool], what: str, timeout_s: float = WAIT_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if self._flight_over.is_set():
                raise FlightOver(f"the flight ended while waiting for {what}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            time.sleep(0.01)

    def flying_on_plans(self, after_ns: int, plans: int) -> None:
        """Until `plans` plans were accepted after `after_ns` and the streamer tracks one (mid-flight)."""
        self.wait(lambda: self.accepted_after(after_ns) >= plans
                  and self.setpoint is not None and self.setpoint.mode == "track",
                  f"{plans} accepted plans after {after_ns}")

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def kill_and_restart(stack: Stack, service: str, outage_s: float = OUTAGE_S) -> Fault:
    start_ns = wall_clock_ns()
    stack.kill(service)
    time.sleep(outage_s)        # the outage itself: how long the service stays away is the fault
    end_ns = wall_clock_ns()
    stack.restart(service)
    return Fault(service, "kill", start_ns, end_ns)


def stall_and_continue(stack: Stack, service: str, outage_s: float = STALL_S) -> Fault:
    start_ns = wall_clock_ns()
    stack.signal(service, signal.SIGSTOP)
    time.sleep(outage_s)        # the stall itself: how long the service stays stopped is the fault
    end_ns = wall_clock_ns()
    stack.signal(service, signal.SIGCONT)
    return Fault(service, "stall", start_ns, end_ns)


@dataclass
class ScriptLog:
    """What a fault script did: its faults in order, and whatever else it measured (wall clock ns, paths)."""
    faults: list[Fault] = field(default_factory=list)
    notes: dict = field(default_factory=dict)


Script = Callable[[Stack, Watch, ScriptLog], None]


@dataclass
class Flight:
    config: StackConfig
    ok: bool
    summary: dict
    faults: list[Fault]
    notes: dict

    @property
    def mcap(self) -> Path:
        return self.config.log_dir / "flight.mcap"

    def fault(self, service: str, kind: str) -> Fault:
        matches = [f for f in self.faults if f.service == service and f.kind == kind]
        assert len(matches) == 1, f"expected one {kind} of {service} in {self.faults} ({self.summary})"
        return matches[0]

    def describe(self) -> str:
        return json.dumps({"ok": self.ok, "summary": self.summary, "notes": self.notes,
                           "faults": [dataclasses.asdict(f) for f in self.faults]}, indent=1, default=str)


def arena_config(log_dir: Path, **changes) -> StackConfig:
    scene = load_scene(ARENA)
    return StackConfig(scene_path=ARENA, scene=scene, field_path=launch._ensure_field(ARENA, "hf", None),
                       log_dir=log_dir, **changes)


def fly(log_dir: Path, script: Script, *, timeout_s: float = FLIGHT_TIMEOUT_S,
        before_planner: Callable[[Stack, Watch, ScriptLog], None] | None = None,
        supervise: launch.RestartPolicy | None = None, **config_changes) -> Flight:
    """One flight of the arena with `script(stack, watch, log)` running from the moment every service is up;
    `before_planner(stack, watch, log)` runs once the streamer holds its start, before the planner starts (what a
    script needs ready before take-off, a witness recording, is prepared there); `supervise`:
    the main job's supervisor restarts dead services (launch.run_flight)."""
    config = arena_config(log_dir, **config_changes)
    log = ScriptLog()

    def prepare(stack: Stack, monitor: launch.Monitor) -> None:
        watch = Watch(monitor.session, threading.Event(), config.vehicle)
        try:
            before_planner(stack, watch, log)
        finally:
            watch.close()

    def fault_script(stack: Stack, monitor: launch.Monitor, flight_over: threading.Event) -> None:
        watch = Watch(monitor.session, flight_over, config.vehicle)
        try:
            script(stack, watch, log)
        finally:
            watch.close()

    ok, summary = launch.run_flight(config, timeout_s, threading.Event(), fault_script,
                                    None if before_planner is None else prepare, supervise)
    (log_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return Flight(config, ok, summary, log.faults, log.notes)


# ------------------------------------------------------------------------------------------------------------------
# A second recorder (a witness) next to the stack's own

class WitnessRecorder:
    """`python -m hfmpc.services.recorder` next to a running stack, under its own vehicle id so that its Status and
    liveliness keys do not mix with the stack recorder's (it still records `hfmpc/**`). By default it connects to
    every process of the stack's loopback mesh; `zenoh_args` and `prefix` place it elsewhere (a router's client in
    a network namespace)."""

    VEHICLE = "witness"

    def __init__(self, config: StackConfig, out: Path, *, vehicle: str = VEHICLE, zenoh_args: list[str] | None = None,
                 prefix: tuple[str, ...] = (), log_name: str = "witness.log"):
        self.out = out
        self.vehicle = vehicle
        if zenoh_args is None:
            standbys = [port for pair in config.standby_ports.values() for port in pair]
            zenoh_args = [arg for port in [*config.ports.values(), *standbys, config.monitor_port]
                          for arg in ("--connect", endpoint(port))]
        self.proc = ServiceProcess("recorder", ["--vehicle", vehicle, "--out", str(out), "--scene",
                                                str(config.scene_path), *zenoh_args],
                                   config.log_dir / log_name, prefix)

    def wait_recording(self, watch: Watch) -> None:
        """Until its first Status "ok" (it has declared its subscribers)."""
        states: list[str] = []
        sub = watch.session.declare_subscriber(status_key(self.vehicle, "recorder"),
                                               lambda s: states.append(decode(s.payload.to_bytes(), Status).state))
        try:
            watch.wait(lambda: "ok" in states or not self.proc.alive(), f"the {self.vehicle} recorder")
        finally:
            sub.undeclare()
        assert self.proc.alive(), f"the {self.vehicle} recorder exited with {self.proc.returncode}"

    def stop(self) -> int:
        return self.proc.stop(timeout_s=30.0)


# ------------------------------------------------------------------------------------------------------------------
# The recorded flight

@dataclass(frozen=True)
class Hover:
    """The fallback after an outage: the streamer ran out of validated plan, flew the last plan's braking tail and
    holds where it ends, at rest."""
    plan: Trajectory                    # the plan whose horizon ran out
    tail: BrakingTail                   # its braking tail
    position_m: np.ndarray              # where the reference holds: the tail's end position
    start_ns: int                       # the plan's horizon end (reference time): the brake begins
    rest_ns: int                        # the tail's end: the hold begins
    end_ns: int                         # reference time of the first setpoint of a later plan (or the log's end)
    setpoints: list[Setpoint]           # every setpoint of [start_ns, end_ns)
    pose_deviation_m: float             # max |measured − held| over [rest_ns + HOVER_SETTLE_S, end_ns)
    pose_count: int                     # poses in that span
    overshoot_m: float                  # max |measured − held| over [rest_ns, end_ns)
    brake_tracking_m: float             # max |measured − tail reference at capture| over [start_ns, rest_ns)

    @property
    def duration_s(self) -> float:
        """From the horizon's end (brake and hold)."""
        return (self.end_ns - self.start_ns) * 1e-9

    @property
    def hold_s(self) -> float:
        return (self.end_ns - self.rest_ns) * 1e-9

    def reference_at(self, t_ns: int) -> np.ndarray:
        """The fallback reference state [p, v, a] (9,) at t_ns in [start_ns, end_ns)."""
        tau = (t_ns - self.start_ns) * 1e-9
        if self.tail.empty or tau >= self.tail.duration_s:
            return np.concatenate([self.position_m, np.zeros(6)])
        k = min(int(tau // self.tail.stage_s), len(self.tail.jerks) - 1)
        return dynamics.step(self.tail.states[k], self.tail.jerks[k], tau - k * self.tail.stage_s)


def hover_after(rec: Recording, fault: Fault) -> Hover:
    """The fallback that began after `fault` started: the first brake or hold setpoint after it names the plan that
    ran out."""
    fallback = [s for _t, s in rec.setpoints if s.t_ns > fault.start_ns and s.mode in ("brake", "hold")]
    assert fallback, f"no brake or hold setpoint after the {fault.kind} of {fault.service}"
    plan = rec.plan(fallback[0].plan_id)
    start_ns = plan.t0_ns + round(plan.stages * plan.dt_s * 1e9)
    tail = braking_tail(dynamics.rollout(plan.x0, plan.jerk_mps3, plan.dt_s)[-1])
    rest_ns = start_ns + round(tail.duration_s * 1e9)
    later = [s.t_ns for _t, s in rec.setpoints if s.t_ns >= start_ns and s.plan_id != plan.plan_id]
    # no later plan: the fallback lasts until streaming stops (the landing after it is not a hold)
    end_ns = min(later) if later else max(s.t_ns for _t, s in rec.setpoints) + 1
    during = [s for _t, s in rec.setpoints if start_ns <= s.t_ns < end_ns]
    held = tail.rest_position_m
    capture, positions = rec.pose_array(start_ns, end_ns)
    hover = Hover(plan, tail, held, start_ns, rest_ns, end_ns, during, math.nan, 0, math.nan, math.nan)
    braking = capture < rest_ns
    tracking = [np.linalg.norm(p - hover.reference_at(int(c))[0:3]) for c, p in zip(capture[braking],
                                                                                     positions[braking])]
    deviation = np.linalg.norm(positions[~braking] - held, axis=1)
    settled = capture[~braking] >= rest_ns + round(HOVER_SETTLE_S * 1e9)
    return dataclasses.replace(
        hover, pose_deviation_m=float(deviation[settled].max()) if settled.any() else math.nan,
        pose_count=int(settled.sum()), overshoot_m=float(deviation.max()) if len(deviation) else math.nan,
        brake_tracking_m=float(max(tracking)) if tracking else math.nan)


def assert_hover(rec: Recording, fault: Fault) -> Hover:
    """docs/architecture.md: no new plan during the outage; the streamer finishes the last validated horizon, brakes along its
    braking tail (mode brake, the tail's exact states: no step), then holds the tail's end position at rest (mode
    hold, zero velocity and acceleration); the vehicle follows and stays there, and the streamer's Status says
    why."""
    hover = hover_after(rec, fault)
    assert hover.start_ns <= fault.start_ns + round((HORIZON_S + 0.4) * 1e9), \
        f"the brake began {(hover.start_ns - fault.start_ns) * 1e-9:.2f} s after the fault: more than a horizon"
    assert hover.end_ns > fault.end_ns, "a new plan was streamed before the outage ended"
    assert hover.end_ns > hover.rest_ns, "a new plan was streamed before the braking tail ended"
    assert hover.setpoints, "no setpoint during the fallback"
    assert hover.tail.within_limits
    for s in hover.setpoints:
        mode = "brake" if s.t_ns < hover.rest_ns else "hold"
        assert s.mode == mode and s.plan_id == hover.plan.plan_id, (s.mode, mode, s.plan_id)
        reference = hover.reference_at(s.t_ns)
        np.testing.assert_allclose(s.position_m, reference[0:3], rtol=0, atol=1e-9)
        np.testing.assert_allclose(s.velocity_mps, reference[3:6], rtol=0, atol=1e-9)
        np.testing.assert_allclose(s.acceleration_mps2, reference[6:9], rtol=0, atol=1e-9)
        if mode == "hold":
            assert not s.velocity_mps.any() and not s.acceleration_mps2.any(), (s.velocity_mps, s.acceleration_mps2)
    gaps_s = np.diff([s.t_ns for s in hover.setpoints]) * 1e-9     # 10 ms nominal; a loaded core delays some
    assert gaps_s.max() < SETPOINT_GAP_MAX_S, f"the fallback setpoints stalled for {gaps_s.max():.3f} s"
    # a 2 s stall leaves ~0.5 s of hold after horizon and tail (0.6 s + ~0.8 s): enough to judge
    assert hover.hold_s > HOVER_SETTLE_S + 0.15, f"a hold of {hover.hold_s:.2f} s is too short to judge"
    assert hover.pose_count > 0.5 * 120 * (hover.hold_s - HOVER_SETTLE_S), "poses missing during the hold"
    assert hover.brake_tracking_m <= BRAKE_TRACKING_M, f"tracked the brake within {hover.brake_tracking_m:.3f} m"
    assert hover.pose_deviation_m <= HOVER_TOLERANCE_M, f"drifted {hover.pose_deviation_m:.3f} m from the hold"
    assert hover.overshoot_m <= HOVER_OVERSHOOT_M, f"overshot the hold by {hover.overshoot_m:.3f} m"
    faults = [s.fault for s in rec.statuses("crazyflie", hover.start_ns, hover.end_ns)]
    assert any(f"horizon of plan {hover.plan.plan_id} ran out" in f for f in faults), faults
    return hover


def assert_token_lost_and_back(rec: Recording, fault: Fault) -> tuple[float, float]:
    """The service's liveliness token vanished during the outage (at once for a kill, after the lease for a stall)
    and came back after it; returns (s from the fault to the loss, s from the restart / SIGCONT to the return)."""
    lost = [c.log_ns for c in rec.liveliness
            if c.service == fault.service and not c.alive and fault.start_ns <= c.log_ns <= fault.end_ns]
    assert lost, f"the {fault.service}'s token did not vanish during its {fault.kind}"
    back = [c.log_ns for c in rec.liveliness if c.service == fault.service and c.alive and c.log_ns > lost[0]]
    assert back and back[0] > fault.end_ns, f"the {fault.service}'s token did not come back after its {fault.kind}"
    return (lost[0] - fault.start_ns) * 1e-9, (back[0] - fault.end_ns) * 1e-9


def assert_resumed(rec: Recording, fault: Fault, hover: Hover) -> list[Trajectory]:
    """After the outage new plans are accepted and streamed again, tracked, not held."""
    resumed = [p for t, p in rec.accepted if t > fault.end_ns and p.t0_ns >= hover.start_ns]
    assert len(resumed) >= 5, f"only {len(resumed)} plans accepted after the {fault.kind} of {fault.service}"
    tracked = [s for _t, s in rec.setpoints if s.t_ns >= hover.end_ns and s.mode == "track"]
    assert tracked and tracked[0].plan_id != hover.plan.plan_id
    return resumed


def assert_flight_succeeded(flight: Flight) -> None:
    summary = flight.summary
    assert summary.get("success") is True, flight.describe()
    assert summary["collision"] is False and summary["min_measured_clearance_m"] > 0.0, flight.describe()
    assert summary["missions_completed"] == 1, flight.describe()
