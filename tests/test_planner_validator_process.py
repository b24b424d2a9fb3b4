"""The planner and validator as real processes (`python -m hfmpc.services.planner`, `python -m hfmpc.services.validator`) with
the field service, on loopback Zenoh (scouting off, explicit ports, a full mesh of explicit connections), flying
`scenes/arena.toml` with a fake vehicle in the test that follows the accepted plans exactly and publishes its pose
at 100 Hz. Mid-flight the validator is killed (-9): no plan is accepted any more, the planner keeps cycling and
says so, the vehicle finishes the last horizon and holds; a new validator resumes the mission to the goal. Then
hostile payloads and a goal for an unserved field are counted and dropped, and every process exits cleanly."""
from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from hfmpc.common.errors import InputError
from hfmpc.common.messages import Goal, Pose, Status, Trajectory, Verdict, decode, encode
from hfmpc.common.reference import plan_state_at
from hfmpc.common.runtime import RateLoop
from hfmpc.common.scene import load_scene
from hfmpc.common.trajectory import Segments
from hfmpc.services.field.build import build_field
from hfmpc.services.field.fieldfile import save_field
from loopback import free_endpoint, listening_session
from service_process import REPO, ServiceProcess, wait_for

pytestmark = pytest.mark.process

ARENA = REPO / "scenes" / "arena.toml"
VEHICLE = "cf1"
FIELD_ID = "arena-hf"
POSE_PERIOD_S = 0.01
# A verdict that has reached the test may still be leaving the validator for the planner (its own link, flushed
# by another thread); this long after it, it has. The validator's next candidate is still >= 45 ms away. A margin,
# not a wait for an event: the planner shows that it got the verdict only in its next candidate, and by then the
# validator is at work on that one.
VERDICT_DELIVERY_S = 0.02


class FakeVehicle:
    """Perfect tracking of the accepted plans, as the streamer buffers them: each plan from its t0 on, its braking
    tail after its horizon and then the tail's end at rest (`hfmpc.common.reference.plan_state_at`), the start at rest
    before any plan. Publishes Pose at 100 Hz."""

    def __init__(self, session: zenoh.Session, start_m: np.ndarray):
        self._session = session
        self._start = np.array(start_m, dtype=np.float64)
        self._lock = threading.Lock()
        self._plans: list[tuple[Trajectory, Segments]] = []
        self.accepted_at_ns: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def on_accepted(self, sample: zenoh.Sample) -> None:
        plan = decode(sample.payload.to_bytes(), Trajectory)
        with self._lock:
            self._plans.append((plan, Segments.from_plan(plan.x0, 0.0, plan.dt_s, plan.jerk_mps3)))
            self.accepted_at_ns.append(time.time_ns())

    def state(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            active = [(plan, seg) for plan, seg in self._plans if plan.t0_ns <= t_ns]
        if not active:
            return self._start.copy(), np.zeros(3)
        plan, _seg = active[-1]
        x = plan_state_at(plan, t_ns)
        return x[0:3], x[3:6]

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def _run(self) -> None:
        loop = RateLoop(POSE_PERIOD_S, stop=self._stop)
        seq = 0
        while loop.wait():
            now = time.time_ns()
            p, v = self.state(now)
            pose = Pose(stamp_ns=now, seq=seq, capture_ns=now, position_m=p,
                        orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]), velocity_mps=v)
            self._session.put(f"hfmpc/{VEHICLE}/mocap/pose", encode(pose))
            seq += 1


class Rig:
    """The test's listening session, the fake vehicle and the service processes, each listening on its own port
    and connected to everything started before it."""

    def __init__(self, field_file: Path, log_dir: Path):
        self.scene = load_scene(ARENA)
        self.endpoint = free_endpoint()
        self.session = listening_session(self.endpoint)
        self.endpoints = {"test": self.endpoint}
        self.log_dir = log_dir
        self.procs: dict[str, ServiceProcess] = {}     # the newest of each service
        self._started: list[ServiceProcess] = []
        self.alive: dict[str, bool] = {}
        self.verdicts: list[Verdict] = []
        self.verdict_arrived = threading.Event()
        self.candidates: list[Trajectory] = []
        self.undecodable: dict[str, int] = {}
        self.statuses: list[Status] = []
        self.validator_statuses: list[Status] = []
        self.vehicle = FakeVehicle(self.session, self.scene.starts[0])
        self._declared = [
            self.session.liveliness().declare_subscriber(f"hfmpc/{VEHICLE}/*/alive", self._on_alive, history=True),
            self.session.declare_subscriber(f"hfmpc/{VEHICLE}/validator/accepted", self.vehicle.on_accepted),
            self.session.declare_subscriber(f"hfmpc/{VEHICLE}/validator/verdict",
                                            self._collect(self.verdicts, Verdict, self.verdict_arrived)),
            self.session.declare_subscriber(f"hfmpc/{VEHICLE}/planner/candidate",
                                            self._collect(self.candidates, Trajectory)),
            self.session.declare_subscriber(f"hfmpc/{VEHICLE}/planner/status", self._collect(self.statuses, Status)),
            self.session.declare_subscriber(f"hfmpc/{VEHICLE}/validator/status",
                                            self._collect(self.validator_statuses, Status)),
        ]
        self.field_file = field_file

    def _collect(self, into: list, message_type: type, arrived: threading.Event | None = None):
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                into.append(decode(sample.payload.to_bytes(), message_type))
            except InputError:      # the test's own hostile payloads
                self.undecodable[message_type.__name__] = self.undecodable.get(message_type.__name__, 0) + 1
                return
            if arrived is not None:
                arrived.set()
        return on_sample

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self.alive[str(sample.key_expr).split("/")[2]] = sample.kind == zenoh.SampleKind.PUT

    def launch(self, service: str, *flags: str) -> ServiceProcess:
        listen = free_endpoint()
        connect = sum((["--connect", e] for name, e in self.endpoints.items() if name != service), [])
        nth = 1 + sum(p.name == service for p in self._started)
        proc = ServiceProcess(service, [*flags, "--listen", listen, *connect, "--vehicle", VEHICLE,
                                        "--log-level", "warning"], self.log_dir / f"{service}-{nth}.log")
        self._started.append(proc)
        self.endpoints[service] = listen
        self.procs[service] = proc
        return proc

    def launch_validator(self) -> ServiceProcess:
        return self.launch("validator", "--scene", str(ARENA))

    def wait_alive(self, *services: str) -> None:
        wait_for(lambda: all(self.alive.get(s) for s in services), f"the liveliness of {', '.join(services)}",
                 [self.procs[s] for s in services])

    def planner_status(self) -> Status:
        return self.statuses[-1]

    def close(self) -> None:
        self.vehicle.stop()
        for proc in self._started:
            proc.close()
        for declared in self._declared:
            declared.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def field_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("arena") / "arena-hf.npz"
    save_field(path, build_field(load_scene(ARENA), "harmonic"))
    return path


@pytest.fixture
def rig(field_file, tmp_path):
    running = Rig(field_file, tmp_path)
    try:
        yield running
    finally:
        running.close()


def test_flight_to_the_goal_survives_a_killed_validator(rig):
    t_start = time.monotonic()
    rig.vehicle.start()
    rig.launch("field", "--field", f"{FIELD_ID}={rig.field_file}")
    rig.wait_alive("field")
    rig.launch_validator()
    rig.launch("planner", "--scene", str(ARENA), "--field-id", FIELD_ID, "--method", "hf")
    rig.wait_alive("validator", "planner")
    t_alive = time.monotonic()
    planner = rig.procs["planner"]

    # flying: plans are accepted at the cycle rate
    wait_for(lambda: len(rig.vehicle.accepted_at_ns) >= 20, "20 accepted plans", [planner], 15.0)
    position, _ = rig.vehicle.state(time.time_ns())
    assert np.linalg.norm(position - rig.scene.starts[0]) > 0.3          # it moved

    before_kill, killed_ns = _kill_the_validator_between_answers(rig)
    accepted_before_kill = len(rig.vehicle.accepted_at_ns)
    _assert_holding_while_the_validator_is_dead(rig, before_kill, killed_ns)
    final = _resume_to_the_goal(rig, accepted_before_kill)
    _assert_hostile_input_is_counted(rig)
    _assert_clean_exits(rig)
    print(f"start-up {t_alive - t_start:.1f} s, whole run {time.monotonic() - t_start:.1f} s, "
          f"{len(rig.vehicle.accepted_at_ns)} plans accepted, planner counters {final.counters}")


def _kill_the_validator_between_answers(rig) -> tuple:
    # kill -9 the validator: nothing is accepted any more, the planner keeps cycling and reports it. The kill comes
    # between two answers, once a verdict has been delivered: a validator killed after publishing a plan to the
    # streamer but before its verdict reached the planner leaves the vehicle flying a plan the planner never hears
    # of (its count would then never match the vehicle's).
    before_kill = rig.planner_status()
    rig.verdict_arrived.clear()
    assert rig.verdict_arrived.wait(2.0), "no verdict while flying"
    time.sleep(VERDICT_DELIVERY_S)
    rig.procs["validator"].send_signal(signal.SIGKILL)
    killed_ns = time.time_ns()
    rig.procs["validator"].wait(5.0)
    return before_kill, killed_ns


def _assert_holding_while_the_validator_is_dead(rig, before_kill, killed_ns: int) -> None:
    planner = rig.procs["planner"]

    def holding() -> bool:
        """The last horizon (<= 0.6 s) and its braking tail (~0.8-1.1 s) have run out, and a periodic planner
        Status (1 s after the one on the change to degraded) has reported the cycles since the kill."""
        _, velocity = rig.vehicle.state(time.time_ns())
        return bool(np.all(velocity == 0.0)) and rig.planner_status().stamp_ns > killed_ns + 1_000_000_000
    wait_for(holding, "the vehicle at rest and a planner Status a second after the kill", [planner], 2.0)
    assert all(t <= killed_ns + 50_000_000 for t in rig.vehicle.accepted_at_ns)
    assert planner.alive()
    during = rig.planner_status()
    flown = len(rig.vehicle.accepted_at_ns)
    assert during.counters["accepted"] == flown, f"the vehicle got {flown} plans: a verdict was lost in the kill"
    assert during.counters["cycles"] - before_kill.counters["cycles"] >= 10
    assert during.counters["candidates"] > before_kill.counters["candidates"]
    assert during.counters["unanswered"] - before_kill.counters["unanswered"] >= 5
    assert during.state == "degraded" and "validator silent" in during.fault


def _resume_to_the_goal(rig, accepted_before_kill: int):
    planner = rig.procs["planner"]
    # a new validator: the mission resumes from the held reference and reaches the goal
    rig.launch_validator()
    rig.wait_alive("validator")
    goal = rig.scene.goal

    def arrived() -> bool:
        position, _ = rig.vehicle.state(time.time_ns())
        done = rig.statuses and rig.planner_status().counters.get("missions_completed", 0) >= 1
        return bool(done) and np.linalg.norm(position - goal.center) <= goal.radius
    wait_for(arrived, "the goal", [planner], 25.0)
    assert len(rig.vehicle.accepted_at_ns) > accepted_before_kill + 10

    # every candidate passes; only one that reached the validator too late may be refused as stale (a loaded host)
    late = [v for v in rig.verdicts if v.failed == ("stale",)]
    assert rig.verdicts and all(v.accepted or v in late for v in rig.verdicts), \
        [v for v in rig.verdicts if not v.accepted]
    assert len(late) <= 0.1 * len(rig.verdicts), late
    # Until a first plan is accepted (early candidates may be lost while the mesh connects), candidates start at the
    # pose at rest; after it, always from the reference: the vehicle never deviates from it.
    accepted_ids = {v.plan_id for v in rig.verdicts}
    first = next(i for i, c in enumerate(rig.candidates) if c.plan_id in accepted_ids)
    sources = [c.x0_source for c in rig.candidates]
    assert set(sources[:first + 1]) == {"measured"} and set(sources[first + 1:]) == {"reference"}
    # the planner has counted every accepted plan (a verdict that missed its cycle is counted at a later one)
    wait_for(lambda: rig.planner_status().counters["accepted"] == len(rig.vehicle.accepted_at_ns),
             "the planner to count every accepted plan", [planner], 3.0)
    final = rig.planner_status()
    assert final.counters["rejected"] == len(late) and final.state == "ok"
    return final


def _assert_hostile_input_is_counted(rig) -> None:
    planner = rig.procs["planner"]
    # hostile and bad input on the keys they listen to: counted, dropped or refused, nobody falls over
    hostile = msgpack.packb({"plan_id": 123, "x0": "nonsense"})
    rig.session.put(f"hfmpc/{VEHICLE}/planner/candidate", hostile)
    rig.session.put(f"hfmpc/{VEHICLE}/planner/candidate", b"\xc1\xc1")
    rig.session.put(f"hfmpc/{VEHICLE}/mocap/pose", b"\x00")
    rig.session.put(f"hfmpc/{VEHICLE}/validator/verdict", b"")
    for field_id in ("unserved", "no/key"):
        rig.session.put(f"hfmpc/{VEHICLE}/mission/goal", encode(Goal(
            stamp_ns=time.time_ns(), seq=0, center_m=np.array([1.4, -1.4, 1.0]), radius_m=0.25, field_id=field_id)))
    wait_for(lambda: any(v.plan_id == 123 and v.failed == ("well_formed",) for v in rig.verdicts),
             "the well_formed rejection", [planner], 5.0)
    # (the bad pose may never be read: the pose channel keeps only the newest sample, and poses come at 100 Hz)
    # (two goals in one cycle: the newer is judged, the older superseded; apart, each is judged)
    wait_for(lambda: rig.planner_status().counters.get("malformed", 0) >= 1
             and rig.planner_status().counters.get("goals_rejected", 0) >= 1
             and rig.planner_status().counters.get("goals_rejected", 0)
             + rig.planner_status().counters.get("goals_superseded", 0) == 2
             and rig.planner_status().counters.get("unknown_verdicts") == 1, "the planner's counts", [planner], 5.0)
    # two candidates, and the pose if it was read (the validator takes the newest pose when a candidate comes)
    wait_for(lambda: rig.validator_statuses and rig.validator_statuses[-1].counters["malformed"] in (2, 3),
             "the validator's counts", [rig.procs["validator"]], 5.0)
    assert rig.undecodable == {"Trajectory": 2, "Verdict": 1}


def _assert_clean_exits(rig) -> None:
    planner = rig.procs["planner"]
    # clean exits
    planner.send_signal(signal.SIGINT)
    for service in ("validator", "field"):
        rig.procs[service].send_signal(signal.SIGTERM)
    for service, proc in rig.procs.items():
        code = proc.wait(timeout_s=10.0)
        assert code == 0, (service, proc.output())


@pytest.mark.parametrize("service, flags, fragment", [
    ("planner", ["--scene", "missing.toml", "--field-id", "x"], "missing.toml"),
    ("planner", ["--scene", str(ARENA), "--field-id", "a/b"], "a/b"),
    ("validator", ["--scene", "missing.toml"], "missing.toml"),
])
def test_bad_input_exits_2_with_one_line(service, flags, fragment):
    proc = subprocess.run([sys.executable, "-m", f"hfmpc.services.{service}", *flags], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{service}: error:") and fragment in lines[0]


def test_a_planner_whose_field_is_of_the_other_method_exits_2(rig):
    """The start-up check of its own field: `--method dijkstra` refuses the served harmonic field by name."""
    rig.launch("field", "--field", f"{FIELD_ID}={rig.field_file}")
    rig.wait_alive("field")
    planner = rig.launch("planner", "--scene", str(ARENA), "--field-id", FIELD_ID, "--method", "dijkstra")
    code = planner.wait(timeout_s=60)
    err = planner.output()
    assert code == 2, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("planner: error: field_id=") and FIELD_ID in last and "harmonic field" in last, last
