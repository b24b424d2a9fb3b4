"""`python -m hfmpc.services.launch` (behind `deploy/run_all.sh`): start every service of the stack as its own process on
this machine, fly the scene's start → goal in real time, write `<log>/flight.mcap` and `<log>/summary.json`, and exit
0 on success. Ctrl-C (or any failure) stops all children cleanly.

The launcher itself only supervises: a Zenoh session of role `operator` watches liveliness tokens and Status
messages to sequence the start-up and to see the mission end; everything flight-related happens in the services.
`run_flight` takes an optional fault script (the process-level fault-injection tests): it runs on its own thread
from the moment every service is up, kills, stalls and restarts processes through the Stack, and the flight waits
for it to finish before the stack is stopped.
"""
from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path

import zenoh

from hfmpc.common.errors import InputError
from hfmpc.common.mcap_log import merge_logs
from hfmpc.common.resources import fields_dir, runs_dir, scene_argument, shipped_scene
from hfmpc.common.runtime import zenoh_config
from hfmpc.common.scene import load_scene, reachable_goal
from hfmpc.common.vehicles import load_vehicles
from hfmpc.services.field.build import build_field
from hfmpc.services.field.fieldfile import load_field, save_field
from hfmpc.services.flight_summary import flight_summary
from hfmpc.services.stack import Stack, wait_until
from hfmpc.services.monitor import Monitor
from hfmpc.services.mocap.source import SYSTEM_TYPES, parse_options
from hfmpc.services.mocap_sim.mocap import MocapConfig
from hfmpc.services.stack_config import (MOCAP_MODES, MocapBridge, StackConfig, endpoint, local_routing, operator_flags,
                                         router_ready_path)
from hfmpc.services.supervisor import RestartPolicy, Supervisor

START_TIMEOUT_S = 60.0      # per service: first start in a fresh clone compiles numba kernels into the cache
TAKEOFF_TIMEOUT_S = 30.0    # streamer: first mocap pose, estimator, high-level take-off to the start
# Services that need none of each other to come up (the validator fetches the map from the field in the
# background, the bridge waits for its system by itself): started one after the other without waiting, then
# awaited together. The streamer is not among them: its link to mocap_sim must be open when it connects.
START_TOGETHER = ("field", "validator", "mocap_sim", "mocap")
SETTLE_S = 1.0              # hover in the goal after the planner reports the mission complete
# How often the supervisor looks at the services (it also wakes at once when one of them exits).
SUPERVISION_POLL_S = 0.005
SCRIPT_JOIN_TIMEOUT_S = 60.0    # a fault script still running this long after the mission ended has hung


def _ensure_field(scene_path: Path, method: str, field_path: Path | None) -> Path:
    scene = load_scene(scene_path)
    want = {"hf": "harmonic", "dijkstra": "dijkstra"}[method]
    path = field_path or fields_dir() / f"{scene.name}.{want}.npz"
    if path.exists():
        field = load_field(path)
        if field.meta.get("scene_hash") == scene.content_hash and field.method == want:
            return path
        print(f"launch: {path} is stale for {scene_path}; rebuilding", file=sys.stderr)
    print(f"launch: building the {want} field of {scene.name} into {path}", file=sys.stderr)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_field(path, build_field(scene, want))
    return path


class FaultScript:
    """A fault script on its own thread: `script(stack, monitor, flight_over)`; `flight_over` is set when the flight
    ends early (failure, timeout, interrupt), and the script should then return. Its exception ends the flight."""

    def __init__(self, script: Callable[[Stack, Monitor, threading.Event], None], stack: Stack,
                 monitor: Monitor):
        self.flight_over = threading.Event()
        self.error = ""
        self._thread = threading.Thread(target=self._run, args=(script, stack, monitor), name="fault-script",
                                        daemon=True)
        self._thread.start()

    def _run(self, script, stack: Stack, monitor: Monitor) -> None:
        try:
            script(stack, monitor, self.flight_over)
        except BaseException as exc:    # reported as the flight's failure, with where it happened
            self.error = f"fault script failed: {exc!r}\n{traceback.format_exc()}"

    @property
    def failed(self) -> bool:
        return bool(self.error)

    def finish(self, timeout_s: float) -> str:
        """Wait for the script; '' when it ended cleanly, else why not."""
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            return f"the fault script did not finish within {timeout_s:.0f} s"
        return self.error


def monitor_args(config: StackConfig) -> argparse.Namespace:
    """The launcher's own Zenoh flags: in the mesh, a peer every service connects to; through routers, a client
    of role operator (it watches everything and may send goals)."""
    if config.routing is None:
        return argparse.Namespace(vehicle=config.vehicle, connect=[], listen=[endpoint(config.monitor_port)],
                                  config=None, log_level="warning")
    return argparse.Namespace(vehicle=config.vehicle, connect=[config.routing.monitor_endpoint], listen=[],
                              config=str(config.routing.clients_dir / "operator.json5"), log_level="warning")


def _start_routers(stack: Stack, stop: threading.Event) -> str:
    """Start the routers of a routed stack, each until it listens; '' when all are up (or in the mesh)."""
    for host in stack.config.routing.hosts if stack.config.routing is not None else ():
        name = host.router_name
        stack.start(name)
        print(f"launch: started {name} (pid {stack.procs[name].pid})", file=sys.stderr)
        ready = router_ready_path(stack.config.log_dir, host)
        if not wait_until(lambda: ready.exists() or not stack.alive(name) or stop.is_set(), START_TIMEOUT_S):
            return f"{name} did not come up within {START_TIMEOUT_S:.0f} s"
        if not stack.alive(name):
            return f"{name} exited with code {stack.procs[name].returncode} at start-up"
    return ""


def run_flight(config: StackConfig, timeout_s: float, stop: threading.Event,
               fault_script: Callable[[Stack, Monitor, threading.Event], None] | None = None,
               before_planner: Callable[[Stack, Monitor], None] | None = None,
               supervise: RestartPolicy | None = None, stay: bool = False) -> tuple[bool, dict]:
    """Start the stack, wait for the mission to end (or timeout/failure/stop), stop the stack, summarise.

    With `supervise`, dead services are restarted during the flight (hfmpc.services.supervisor; warm spares are
    prepared before the planner starts) and the summary counts the restarts; a mission that completes despite
    them is a success. Without it any unexpected exit ends the flight as a failure.

    `before_planner(stack, monitor)` runs once the streamer holds its start, before the planner is started: what a
    fault script needs ready mid-flight (a spare process, a witness) is prepared there, not during the flight.

    With `fault_script`, it runs from the moment every service is up (see FaultScript); the stack is stopped only
    after it has finished. Processes it killed on purpose (`Stack.killed`) are neither a failure while the flight
    runs nor an unclean exit at its end.
    """
    stack = Stack(config)
    launched_s = time.monotonic()
    mission_done = False
    supervisor = Supervisor(stack, supervise, say=lambda text: print(f"launch: {text}", file=sys.stderr)) \
        if supervise is not None else None
    failure, session = _start_routers(stack, stop), None
    if not failure:
        try:
            session = zenoh.open(zenoh_config(monitor_args(config)))
        except zenoh.ZError as exc:
            failure = f"the launcher's Zenoh session did not open: {str(exc).splitlines()[0]}"
    if session is None:
        codes = stack.stop_all()
    else:
        with session:
            monitor = Monitor(session, config.vehicle)
            script: FaultScript | None = None
            try:
                failure = _start_services(stack, monitor, stop, before_planner, supervisor)
                if not failure and not stop.is_set():
                    t_start = time.monotonic()
                    flags = " ".join(operator_flags(config))
                    print(f"launch: new goals: hfmpc goal X,Y,Z {flags}", file=sys.stderr)
                    print(f"launch: map changes: hfmpc map add-box NAME --min X,Y,Z --max X,Y,Z {flags}",
                          file=sys.stderr)
                    if fault_script is not None:
                        script = FaultScript(fault_script, stack, monitor)
                    failure = _await_mission(stack, monitor, stop, supervisor, script,
                                             math.inf if stay else timeout_s, t_start, stay)
                    if not failure:
                        mission_done = True
                        if not stay:
                            time.sleep(SETTLE_S)
            except RuntimeError as exc:     # a spare that would not start: the stack is stopped, and said why
                failure = str(exc)
            finally:
                if supervisor is not None:
                    supervisor.close()
                if script is not None:
                    if not mission_done:        # a script may still act after the mission, not after a failure
                        script.flight_over.set()
                    failure = failure or script.finish(SCRIPT_JOIN_TIMEOUT_S)
                    script.flight_over.set()
                codes = {}
                if "crazyflie" in stack.procs:
                    codes["crazyflie"] = stack.stop("crazyflie", timeout_s=15.0)     # lands the vehicle first
                codes.update(stack.stop_all())
    if stop.is_set() and not failure and not (stay and mission_done):
        failure = "interrupted"
    return _outcome(stack, codes, failure, supervisor, launched_s)


def _start_services(stack: Stack, monitor: Monitor, stop: threading.Event,
                    before_planner: Callable[[Stack, Monitor], None] | None, supervisor: Supervisor | None) -> str:
    """Start the services in the configured order, each until it is alive (a run of START_TOGETHER services:
    started together, then awaited); '' when all are up (or stopped)."""
    order = stack.config.order
    unawaited: list[str] = []
    for index, name in enumerate(order):
        # (A custom order that starts the vehicle side after the planner opts out of this wait.)
        if name == "planner" and {"crazyflie", *stack.config.pose_sources} <= set(stack.procs) and not wait_until(
                lambda: monitor.state("crazyflie") not in (None, "starting") or stop.is_set()
                or not stack.alive("crazyflie"), TAKEOFF_TIMEOUT_S):
            # Plans are only flown once the streamer streams (after its take-off to the start); a planner started
            # earlier would build on plans the streamer refuses.
            return f"the streamer did not finish its take-off within {TAKEOFF_TIMEOUT_S:.0f} s"
        if name == "planner" and before_planner is not None:
            before_planner(stack, monitor)
        if name == "planner" and supervisor is not None:
            supervisor.prepare_spares()
        stack.start(name)
        print(f"launch: started {name} (pid {stack.procs[name].pid})", file=sys.stderr)
        unawaited.append(name)
        following = order[index + 1] if index + 1 < len(order) else ""
        if name in START_TOGETHER and following in START_TOGETHER:
            continue        # the next one starts at once; both are awaited together
        for waited in unawaited:
            if not wait_until(lambda: monitor.is_alive(waited) or not stack.alive(waited) or stop.is_set(),
                              START_TIMEOUT_S):
                return f"{waited} did not come up within {START_TIMEOUT_S:.0f} s"
            if not stack.alive(waited):
                return f"{waited} exited with code {stack.procs[waited].returncode} at start-up"
        unawaited.clear()
        if stop.is_set():
            break
    return ""


def _await_mission(stack: Stack, monitor: Monitor, stop: threading.Event, supervisor: Supervisor | None,
                   script: FaultScript | None, timeout_s: float, t_start: float, stay: bool = False) -> str:
    """Wait for the planner to report the last goal sent reached; '' when it did, else why the flight ends. With
    `stay`, the vehicle hovers there (or flies to the next goal sent) until `stop`: the mission then ends well if
    the last goal was reached."""
    lost = _supervision(stack, supervisor)
    done = wait_until(lambda: (monitor.last_goal_reached() and not stay)
                      or bool(lost()) or stop.is_set()
                      or (script is not None and script.failed), timeout_s,
                      poll_s=0.1 if supervisor is None else SUPERVISION_POLL_S,
                      sleep=time.sleep if supervisor is None else stack.sleep_until_an_exit)
    if lost():
        return lost()
    if script is not None and script.failed:
        return script.error
    if stay and stop.is_set() and monitor.last_goal_reached():
        done = True         # asked to stay until Ctrl-C: that is the mission's end, not an interruption
    if not done:
        return f"the mission did not complete within {timeout_s:.0f} s"
    print(f"launch: mission complete after {time.monotonic() - t_start:.1f} s", file=sys.stderr)
    return ""


def _outcome(stack: Stack, codes: dict, failure: str, supervisor: Supervisor | None,
             launched_s: float) -> tuple[bool, dict]:
    """(ok, summary) of a flight that has ended: its log merged and summarised, with exit codes and failure."""
    config = stack.config
    bad_exit = {n: c for n, c in codes.items() if c not in (0, None) and n not in stack.killed}
    segments: list[Path] = []
    try:
        segments = _merge_segments(stack)
        summary = flight_summary(config.log_dir / "flight.mcap", config.scene, config.vehicle)
    except Exception as exc:    # a log that cannot be merged or read is reported, never a traceback instead of a summary
        summary = {"success": False, "reason": f"the flight log could not be summarised: {exc!r}"}
    summary["exit_codes"] = codes
    if supervisor is not None:
        summary.update(supervisor.summary(launched_s))
    if len(segments) > 1:
        summary["log_segments"] = [p.name for p in segments]
    if stack.killed:
        summary["killed_on_purpose"] = sorted(stack.killed)
    if failure:
        summary["failure"] = failure
    if bad_exit:
        summary.setdefault("failure", f"unclean exits: {bad_exit}")
    ok = bool(summary.get("success")) and not failure and not bad_exit
    return ok, summary


def _supervision(stack: Stack, supervisor: Supervisor | None) -> Callable[[], str]:
    """What ends the flight early because a process is gone: with a supervisor, only what it cannot restart."""
    if supervisor is not None:
        return supervisor.poll
    return lambda: f"processes exited during the flight: {stack.unexpected_exits()}" \
        if stack.unexpected_exits() else ""


def _merge_segments(stack: Stack) -> list[Path]:
    """With restarted recorders the log is in segments (Stack.log_segments): flight.mcap becomes flight.0.mcap
    and flight.mcap the merge of them all, so that the summary and every reader see one flight."""
    segments = [p for p in stack.log_segments() if p.exists()]
    if len(segments) < 2:
        return segments
    first = segments[0].with_name("flight.0.mcap")
    segments[0].replace(first)
    segments[0] = first
    merge_logs(segments, stack.config.log_dir / "flight.mcap")
    return segments


def _mocap_bridge(args: argparse.Namespace, backend: str) -> MocapBridge | None:
    given = {"--mocap-type": args.mocap_type != "optitrack", "--mocap-host": args.mocap_host is not None,
             "--mocap-option": bool(args.mocap_option), "--mocap-latency-ms": args.mocap_latency_ms is not None}
    if args.mocap == "sim":
        for flag, set_ in given.items():
            if set_:
                raise InputError(flag, getattr(args, flag[2:].replace("-", "_")), "needs --mocap motioncapture")
        return None
    if args.mocap_type not in SYSTEM_TYPES:
        raise InputError("--mocap-type", args.mocap_type, f"must be one of {', '.join(SYSTEM_TYPES)}")
    if backend == "sim" and args.mocap_host not in (None, "127.0.0.1"):
        raise InputError("--mocap-host", args.mocap_host, "the simulated vehicle is streamed on 127.0.0.1")
    if backend == "radio" and args.mocap_host is None and args.mocap_type != "mock":
        raise InputError("--mocap-host", None, f"the {args.mocap_type} system's host is needed")
    options = tuple(parse_options(args.mocap_option, "--mocap-option").items())
    default_latency_ms = MocapConfig.latency_s * 1e3 if backend == "sim" else 0.0
    latency_ms = default_latency_ms if args.mocap_latency_ms is None else args.mocap_latency_ms
    return MocapBridge(args.mocap_type, args.mocap_host or "127.0.0.1", options, latency_ms)


def _check_start(config: StackConfig) -> None:
    """The vehicle's start, when the vehicles file gives one, lies where a plan may be: inside the inflated
    workspace, clear of inflated obstacles."""
    spec = config.vehicle_spec
    if spec is not None and spec.start_m is not None:
        reachable_goal(config.scene, spec.start_m, 0.0, field=f"vehicles.{spec.vehicle}.start_m")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hfmpc fly", description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(shipped_scene("arena")), help="scene file or shipped scene name")
    parser.add_argument("--log", help="output folder (default runs/<UTC time>)")
    parser.add_argument("--timeout", type=float, help="mission timeout in s (default: the scene's episode timeout)")
    parser.add_argument("--backend", choices=["sim", "radio"],
                        help="sim (default) or radio; with --vehicles, the file's backend of --vehicle")
    parser.add_argument("--vehicles", metavar="FILE",
                        help="vehicles file (deploy/vehicles.toml, docs/hardware.md): the backend, link, rigid body, "
                             "start and motion-capture frame of --vehicle")
    parser.add_argument("--mocap", choices=MOCAP_MODES, default="sim",
                        help="sim: mocap_sim publishes the simulated vehicle's poses (default); motioncapture: the "
                             "bridge does, from a motion-capture system (with the sim backend: mocap_sim streamed "
                             "as an OptiTrack server over NatNet on loopback)")
    parser.add_argument("--mocap-type", default="optitrack", metavar="TYPE",
                        help="libmotioncapture backend of --mocap motioncapture (default optitrack)")
    parser.add_argument("--mocap-host", metavar="HOST", help="the motion-capture system's host (default 127.0.0.1)")
    parser.add_argument("--mocap-option", action="append", default=[], metavar="KEY=VALUE",
                        help="a libmotioncapture option of the bridge (repeatable)")
    parser.add_argument("--mocap-latency-ms", type=float, metavar="MS",
                        help="capture-to-hand-over latency of the system (default: mocap_sim's 4 ms with the sim "
                             "backend; measure a real system's)")
    parser.add_argument("--method", choices=["hf", "dijkstra"], default="hf")
    parser.add_argument("--field", help="field file (default fields/<scene>.<method>.npz, built if missing)")
    parser.add_argument("--vehicle", default="cf1")
    parser.add_argument("--profile", choices=["mesh", "router"], default="mesh",
                        help="mesh: loopback peers (default); router: every service a client of one router with "
                             "usrpwd + ACL (the loopback test profile deploy/router.json5, or --secrets)")
    parser.add_argument("--stay", action="store_true",
                        help="hover at a reached goal until the next goal (hfmpc goal) or Ctrl-C, instead of ending "
                             "when the last goal sent has been reached")
    parser.add_argument("--secrets", metavar="DIR",
                        help="with --profile router: a deployment from `hfmpc secrets init` (TLS with mutual TLS, "
                             "generated credentials) instead of the loopback test profile")
    parser.add_argument("--router-port", type=int, metavar="PORT",
                        help="with --profile router: the router's port (e.g. 7447, for a viz through an SSH tunnel; "
                             "default: a free port)")
    parser.add_argument("--router-bind", metavar="ADDR",
                        help="with --profile router: the address the router listens on (default 127.0.0.1); "
                             "beyond loopback only with --secrets, since the test profile's credentials are public "
                             "and travel over plain TCP")
    args = parser.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        if args.router_port is not None and (args.profile != "router" or not 0 < args.router_port < 65536):
            raise InputError("--router-port", args.router_port, "needs --profile router and a port in 1..65535")
        for option, value in (("--router-bind", args.router_bind), ("--secrets", args.secrets)):
            if value is not None and args.profile != "router":
                raise InputError(option, value, "needs --profile router")
        routing = local_routing(args.router_port, bind=args.router_bind or "127.0.0.1",
                                secrets=Path(args.secrets) if args.secrets else None) \
            if args.profile == "router" else None
        if routing is not None:
            routing.check_vehicle(args.vehicle)
        scene_path = scene_argument(args.scene).resolve()
        scene = load_scene(scene_path)
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        log_dir = Path(args.log or runs_dir() / stamp).resolve()
        timeout_s = args.timeout if args.timeout is not None else scene.timeout_s
        if not timeout_s > 0:
            raise InputError("--timeout", args.timeout, "must be > 0")
        vehicles = load_vehicles(args.vehicles) if args.vehicles else None     # errors name the path as given
        backend = args.backend or (vehicles.get(args.vehicle).backend if vehicles else "sim")
        vehicle_setup = dict(method=args.method, backend=backend, vehicle=args.vehicle, routing=routing,
                             vehicles_path=vehicles.path.resolve() if vehicles else None,
                             mocap=_mocap_bridge(args, backend))
        _check_start(StackConfig(scene_path=scene_path, scene=scene, field_path=scene_path, log_dir=log_dir,
                                 **vehicle_setup))
        field_path = _ensure_field(scene_path, args.method, Path(args.field).resolve() if args.field else None)
        config = StackConfig(scene_path=scene_path, scene=scene, field_path=field_path, log_dir=log_dir,
                             **vehicle_setup)
    except InputError as exc:
        print(f"run_all: error: {exc}", file=sys.stderr)
        return 2
    ok, summary = run_flight(config, timeout_s, stop, supervise=RestartPolicy(), stay=args.stay)
    (log_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    print(f"run_all: {'success' if ok else 'FAILED'}; log in {log_dir}", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
