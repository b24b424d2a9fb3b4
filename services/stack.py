"""The distributed stack on one machine: which processes, with which flags, on which loopback endpoints.

Used by `deploy/run_all.sh` (through hfmpc.services.launch) and by the process-level fault-injection tests, which kill,
stall and restart single processes of a running stack. Imports no Zenoh: it only builds command lines and
supervises child processes.

A cold start of a service costs more than a second (interpreter, imports, numba cache loads, Zenoh's scouting
delay at open), longer than the 0.5 s the vehicle's firmware waits for setpoints before it levels out. A *spare*
(`Stack.prepare_spare`) is a standby process that has done the imports and warm-up already and waits for the word
to run the service (`Stack.swap_in_spare`); it opens its Zenoh session without the scouting delay (its endpoints
are explicit, the peers it connects to are already up). That standby process is
`python -m hfmpc.services.stack spare NAME READY-FILE SERVICE-ARGS...`.

Two topologies. The default is a loopback mesh of peers (every service listens on its own port and connects to
all the others). With `StackConfig.routing` the stack runs through routers with usrpwd and ACL (docs/architecture.md): one
`RouterHost` per machine, its router process (`python -m hfmpc.services.router`) started before the services, and every
service a client of its host's router with the role config `<clients_dir>/<service>.json5`. A host may carry a
command prefix (`ip netns exec NS`), which is how the two-host test puts ground and vehicle in network namespaces.
"""
from __future__ import annotations

import importlib
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hfmpc.common import resources
from hfmpc.common.errors import InputError
from hfmpc.common.scene import Scene

# Start order: the recorder first so that it sees everything; the field before its clients; the vehicle side before
# the planner so that the first plan finds the streamer ready.
SERVICE_ORDER = ("recorder", "field", "validator", "mocap_sim", "crazyflie", "planner")
# Services whose __main__ has `standby(argv, ready, go)`: their spare opens its session and subscribes before the
# word (see there), on a standby port of its own (StackConfig.standby_ports).
STANDBY_SERVICES = ("recorder", "crazyflie")
FIELD_ID = "main"
# Zenoh settings of a spare: no scouting delay at open (the default waits 0.5 s for peers to appear).
SPARE_ZENOH_JSON5 = "{ scouting: { delay: 0 } }\n"
SPARE_START_TIMEOUT_S = 30.0
ROUTER_PREFIX = "router@"         # Stack.procs name of a host's router: router@<host>


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@dataclass(frozen=True)
class RouterHost:
    """One machine of a routed stack: its router and the services that run on it."""
    name: str
    services: tuple[str, ...]
    profile: Path                       # router JSON5 (deploy/router.json5, deploy/router-vehicle.json5)
    listen: tuple[str, ...]             # the router's endpoints
    local_endpoint: str                 # where this host's services reach their router
    connect: tuple[str, ...] = ()       # other routers (the vehicle side's uplink)
    command_prefix: tuple[str, ...] = ()    # run this host's processes through it, e.g. ip netns exec NS

    @property
    def router_name(self) -> str:
        return ROUTER_PREFIX + self.name


@dataclass(frozen=True)
class Routing:
    hosts: tuple[RouterHost, ...]
    clients_dir: Path                   # <role>.json5 client configs (usrpwd credentials of each role)
    monitor_endpoint: str               # where the launcher (role operator) reaches a router

    def host_of(self, service: str) -> RouterHost:
        for host in self.hosts:
            if service in host.services:
                return host
        raise InputError("routing", service, "runs on no host")


def local_routing(port: int | None = None, deploy_dir: Path | None = None, *, reachable: bool = False
                  ) -> Routing:
    """Every service on this machine, through one router (deploy/router.json5) on a loopback port; `reachable`:
    the router listens on every interface at `port`, so a viz or operator on another machine can connect."""
    port = port or free_tcp_port()
    at = endpoint(port)
    listen = f"tcp/0.0.0.0:{port}" if reachable else at
    deploy_dir = deploy_dir or resources.deploy_dir()
    host = RouterHost("local", SERVICE_ORDER, deploy_dir / "router.json5", (listen,), at)
    return Routing((host,), deploy_dir / "clients", at)


@dataclass(frozen=True)
class StackConfig:
    scene_path: Path
    scene: Scene
    field_path: Path
    log_dir: Path
    method: str = "hf"                  # hf | dijkstra
    backend: str = "sim"                # sim | radio
    vehicle: str = "cf1"
    log_level: str = "info"
    mocap_args: tuple[str, ...] = ()    # extra mocap_sim flags (noise, dropouts) for experiments and tests
    planner_args: tuple[str, ...] = ()  # extra planner flags (e.g. --no-prepare for the runtime benchmark)
    monitor_port: int = field(default_factory=free_tcp_port)
    udp_port: int = field(default_factory=free_udp_port)
    ports: dict = field(default_factory=lambda: {name: free_tcp_port() for name in SERVICE_ORDER})
    # Where the standbys of the recorder and the streamer listen, in turn (the one replaced last is dead by then):
    # a service dials the standby ports of those it dials, so that a standby has every link before it is needed
    # and a restarted service has one at once.
    standby_ports: dict = field(default_factory=lambda: {name: (free_tcp_port(), free_tcp_port())
                                                         for name in STANDBY_SERVICES})
    # Start order; tests change it (e.g. mocap_sim last, so that its clock starts with the flight).
    order: tuple[str, ...] = SERVICE_ORDER
    routing: Routing | None = None      # None: the loopback mesh of peers

    def __post_init__(self) -> None:
        if sorted(self.order) != sorted(SERVICE_ORDER):
            raise InputError("order", self.order, f"must be an ordering of {', '.join(SERVICE_ORDER)}")
        if self.routing is not None:
            placed = sorted(s for host in self.routing.hosts for s in host.services)
            if placed != sorted(SERVICE_ORDER):
                raise InputError("routing", placed, f"every service on exactly one host: {', '.join(SERVICE_ORDER)}")
            if self.routing.host_of("mocap_sim") != self.routing.host_of("crazyflie"):
                raise InputError("routing", "mocap_sim, crazyflie", "must share a host (their CRTP link is UDP on "
                                                                    "127.0.0.1)")


def _xyz(p: np.ndarray) -> str:
    return ",".join(f"{float(v):.6f}" for v in p)


def log_segment_path(log_dir: Path, segment: int) -> Path:
    """Where the recorder of `segment` writes: flight.mcap, then flight.1.mcap, ... for each restarted recorder
    (a new recorder never replaces what the one before it wrote)."""
    return log_dir / ("flight.mcap" if segment == 0 else f"flight.{segment}.mcap")


def service_args(config: StackConfig, name: str, segment: int = 0, zenoh_args: list[str] | None = None) -> list[str]:
    """The flags of one service of the stack (its command line after `python -m hfmpc.services.<name>`); `segment`:
    the recorder's log segment; `zenoh_args`: instead of the service's own endpoints."""
    start = np.asarray(config.scene.starts[0], dtype=np.float64)
    scene = str(config.scene_path)
    specific = {
        "recorder": ["--out", str(log_segment_path(config.log_dir, segment)), "--scene", scene],
        "field": ["--field", f"{FIELD_ID}={config.field_path}"],
        "validator": ["--scene", scene],
        "mocap_sim": ["--udp", f"127.0.0.1:{config.udp_port}", f"--initial={_xyz([start[0], start[1], 0.0])}",
                      *config.mocap_args],
        "crazyflie": ["--backend", config.backend, "--scene", scene, f"--start={_xyz(start)}"]
                     + (["--uri", f"udp://127.0.0.1:{config.udp_port}"] if config.backend == "sim" else []),
        "planner": ["--scene", scene, "--field-id", FIELD_ID, "--method", config.method, *config.planner_args],
    }[name]
    zenoh_args = _zenoh_args(config, name) if zenoh_args is None else zenoh_args
    return ["--vehicle", config.vehicle, "--log-level", config.log_level, *zenoh_args, *specific]


def _zenoh_args(config: StackConfig, name: str) -> list[str]:
    if config.routing is not None:
        host = config.routing.host_of(name)
        return ["--config", str(config.routing.clients_dir / f"{name}.json5"), "--connect", host.local_endpoint]
    # One connection per pair, dialled by the later of the two in the start order (each listens on its own port, a
    # restarted one dials the earlier ones again, the later ones redial it): two peers that dial each other race on
    # every reconnect. Measured after a 2.5 s SIGSTOP of one of two peers: queries answered again within 0.2 s in
    # 30 of 30 trials dialled one way, 2.2–2.4 s in 2 of 35 dialled both ways; in the stack, once, never.
    return ["--listen", endpoint(config.ports[name])] + _connect_flags(_dialled(config, name))


def _connect_flags(endpoints: list[str]) -> list[str]:
    return [arg for e in endpoints for arg in ("--connect", e)]


def _dialled(config: StackConfig, name: str) -> list[str]:
    earlier = config.order[:config.order.index(name)]
    standbys = [endpoint(port) for other in earlier for port in config.standby_ports.get(other, ())]
    return [endpoint(config.ports[other]) for other in earlier] + [endpoint(config.monitor_port)] + standbys


def _standby_zenoh_args(config: StackConfig, name: str, generation: int) -> list[str]:
    """The endpoints of a standby (recorder, streamer), which serves on the session it opened before the word,
    while the one it stands by for still listened on the service's port: a standby port of its own, in turn (the
    services that dial this one dial both), and what the service dials."""
    ports = config.standby_ports[name]
    own = ports[generation % len(ports)]
    return ["--listen", endpoint(own)] + _connect_flags(_dialled(config, name))


def _prefix(config: StackConfig, name: str) -> list[str]:
    return list(config.routing.host_of(name).command_prefix) if config.routing is not None else []


def service_command(config: StackConfig, name: str, segment: int = 0) -> list[str]:
    """The full command line of one service of the stack."""
    return [*_prefix(config, name), sys.executable, "-m", f"hfmpc.services.{name}", *service_args(config, name, segment)]


def spare_command(config: StackConfig, name: str, generation: int = 0) -> list[str]:
    """The command line of a standby process for `name` (see the module docstring). Through a router, the spare
    uses its role's client config as it is (a client opens without the peers' scouting delay). A standby
    (STANDBY_SERVICES) opens its session before the word, while the one it stands by for still listens on the
    service's port: in the mesh it gets a standby port instead (`_standby_zenoh_args`) and keeps it. `generation`:
    which standby of that service this is (the recorder's: its log segment)."""
    fast_open = [] if config.routing is not None else ["--config", str(config.log_dir / "spare-zenoh.json5")]
    standby = _standby_zenoh_args(config, name, generation) if name in STANDBY_SERVICES and config.routing is None \
        else None
    argv = service_args(config, name, generation if name == "recorder" else 0, standby)
    return [*_prefix(config, name), sys.executable, "-m", "hfmpc.services.stack", "spare", name,
            str(_spare_ready_path(config.log_dir, name)), *argv, *fast_open]


def router_command(config: StackConfig, host: RouterHost) -> list[str]:
    """The command line of `host`'s router; it touches `router_ready_path` once it listens."""
    endpoints = [arg for e in host.listen for arg in ("--listen", e)]
    endpoints += [arg for e in host.connect for arg in ("--connect", e)]
    return [*host.command_prefix, sys.executable, "-m", "hfmpc.services.router", "--profile", str(host.profile),
            *endpoints, "--ready-file", str(router_ready_path(config.log_dir, host))]


def router_ready_path(log_dir: Path, host: RouterHost) -> Path:
    return log_dir / f"{host.router_name}.ready"


class Stack:
    """Child processes of one stack; each writes its stdout/stderr to `<log_dir>/<name>.log`.

    Faults: `kill` (SIGKILL), `signal` (e.g. SIGSTOP / SIGCONT), `restart` (a fresh process), `swap_in_spare`.
    A process killed on purpose is recorded in `killed` until it is restarted, so that supervisors can tell its
    exit from a crash (`unexpected_exits`).
    """

    def __init__(self, config: StackConfig):
        self.config = config
        self.procs: dict[str, subprocess.Popen] = {}
        self.killed: set[str] = set()
        self.spares: dict[str, subprocess.Popen] = {}
        self.segments = 0           # recorder log segments begun (log_segment_path)
        self._generations: dict[str, int] = {}     # spares prepared per service (the recorder counts segments)
        self._pidfds: dict[int, int] = {}           # pid → pidfd (sleep_until_an_exit)
        config.log_dir.mkdir(parents=True, exist_ok=True)

    def _spawn(self, name: str, command: list[str], stdin: int) -> subprocess.Popen:
        log = open(self.config.log_dir / f"{name}.log", "ab")
        env = dict(os.environ, NUMBA_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        try:
            return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=stdin, env=env)
        finally:
            log.close()

    def start(self, name: str) -> subprocess.Popen:
        """Start service `name`, or the router `router@<host>` of a routed stack."""
        if name in self.procs and self.procs[name].poll() is None:
            raise RuntimeError(f"{name} is already running")
        routers = {h.router_name: h for h in self.config.routing.hosts} if self.config.routing else {}
        if name in routers:
            router_ready_path(self.config.log_dir, routers[name]).unlink(missing_ok=True)
            command = router_command(self.config, routers[name])
        else:
            command = service_command(self.config, name, self._next_segment() if name == "recorder" else 0)
        proc = self._spawn(name, command, subprocess.DEVNULL)
        self.procs[name] = proc
        self.killed.discard(name)
        return proc

    def alive(self, name: str) -> bool:
        return name in self.procs and self.procs[name].poll() is None

    def exited(self) -> dict[str, int]:
        """Processes that have ended, with their exit codes."""
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def unexpected_exits(self) -> dict[str, int]:
        """Processes that have ended without being killed on purpose."""
        return {n: code for n, code in self.exited().items() if n not in self.killed}

    def signal(self, name: str, signum: int) -> None:
        self.procs[name].send_signal(signum)

    def kill(self, name: str) -> int:
        """kill -9 of `name` (on purpose: see `killed`); returns once it is gone, with its exit code."""
        self.killed.add(name)
        proc = self.procs[name]
        proc.kill()
        return proc.wait()

    def restart(self, name: str) -> subprocess.Popen:
        """A fresh process for `name`, which must have ended (killed or exited)."""
        if self.alive(name):
            raise RuntimeError(f"{name} is still running")
        return self.start(name)

    def log_segments(self) -> list[Path]:
        """The recorder log segments begun so far, in order (each exists once its recorder has started)."""
        return [log_segment_path(self.config.log_dir, k) for k in range(self.segments)]

    def _next_generation(self, name: str) -> int:
        """1, 2, …: the how-manyth spare of `name` this is (a standby's port alternates with it)."""
        self._generations[name] = self._generations.get(name, 0) + 1
        return self._generations[name]

    def _next_segment(self) -> int:
        self.segments += 1
        return self.segments - 1

    def prepare_spare(self, name: str, timeout_s: float = SPARE_START_TIMEOUT_S) -> None:
        """Start a standby process for `name` and wait until it has imported and warmed up everything."""
        self.prepare_spares([name], timeout_s)

    def prepare_spares(self, names: list[str], timeout_s: float = SPARE_START_TIMEOUT_S) -> None:
        """Start standby processes for `names` at once and wait until every one is ready (they warm up in
        parallel). A spare recorder is given the next log segment."""
        for name in names:
            if name in self.spares:
                raise RuntimeError(f"a spare {name} is already prepared")
        self._write_spare_zenoh_config()
        started = []
        for name in names:
            ready = _spare_ready_path(self.config.log_dir, name)
            ready.unlink(missing_ok=True)
            generation = self._next_segment() if name == "recorder" else self._next_generation(name)
            proc = self._spawn(name, spare_command(self.config, name, generation), subprocess.PIPE)
            self.spares[name] = proc
            started.append((name, ready, proc))
        for name, ready, proc in started:
            if not wait_until(lambda: ready.exists() or proc.poll() is not None, timeout_s):
                raise RuntimeError(f"the spare {name} did not get ready within {timeout_s:.0f} s")
            if proc.poll() is not None:
                self.spares.pop(name, None)
                raise RuntimeError(f"the spare {name} exited with code {proc.returncode} while getting ready")

    def _write_spare_zenoh_config(self) -> None:
        """Once, and whole (written beside, then renamed): a spare reads it when it opens its session, which may
        be while another spare is being prepared; rewriting it in place showed that one an empty file."""
        path = self.config.log_dir / "spare-zenoh.json5"
        if path.exists():
            return
        partial = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.partial")
        partial.write_text(SPARE_ZENOH_JSON5)
        os.replace(partial, path)

    def swap_in_spare(self, name: str) -> subprocess.Popen:
        """The prepared spare becomes `name` and starts serving (`name` itself must have ended)."""
        if self.alive(name):
            raise RuntimeError(f"{name} is still running")
        proc = self.spares.pop(name)
        try:
            proc.stdin.write(b"go\n")
            proc.stdin.close()
        except OSError:     # the spare itself has died meanwhile: nothing took over
            proc.wait()
            raise RuntimeError(f"the spare {name} had exited with code {proc.returncode}") from None
        self.procs[name] = proc
        self.killed.discard(name)
        return proc

    def sleep_until_an_exit(self, timeout_s: float) -> None:
        """Sleep up to `timeout_s`, waking at once when one of the stack's processes exits (pidfds): a supervisor
        that sleeps in this sees a death when it happens, not at its next poll."""
        fds = []
        for proc in self.procs.values():
            if proc.poll() is not None:     # reaped: its pidfd would read ready forever
                fd = self._pidfds.pop(proc.pid, None)
                if fd is not None:
                    os.close(fd)
                continue
            fd = self._pidfds.get(proc.pid)
            if fd is None:
                try:
                    fd = self._pidfds[proc.pid] = os.pidfd_open(proc.pid)
                except OSError:         # exited and reaped meanwhile, or no pidfds here: the poll still sees it
                    continue
            fds.append(fd)
        if fds:
            select.select(fds, [], [], timeout_s)
        else:
            time.sleep(timeout_s)

    def _close_pidfds(self) -> None:
        for fd in self._pidfds.values():
            os.close(fd)
        self._pidfds.clear()

    def stop(self, name: str, timeout_s: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL after `timeout_s`; returns the exit code."""
        proc = self.procs.get(name)
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)     # a stalled process must be able to handle SIGTERM
            proc.terminate()
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return proc.returncode

    def stop_all(self, timeout_s: float = 10.0) -> dict[str, int | None]:
        self._discard_spares()
        codes = {name: self.stop(name, timeout_s) for name in reversed(list(self.procs))}
        self._close_pidfds()
        return codes

    def kill_all(self) -> None:
        self._discard_spares()
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
        for proc in self.procs.values():
            proc.wait()

    def _discard_spares(self) -> None:
        """Spares never used: closing their stdin without the word ends them (exit 0)."""
        for proc in self.spares.values():
            proc.stdin.close()
        for proc in self.spares.values():
            try:
                proc.wait(SPARE_START_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.spares.clear()


def wait_until(predicate, timeout_s: float, poll_s: float = 0.05,
               sleep: Callable[[float], object] = time.sleep) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        sleep(poll_s)
    return bool(predicate())


def _spare_ready_path(log_dir: Path, name: str) -> Path:
    return log_dir / f"{name}.spare-ready"


# What a spare runs ahead of time beyond importing the service (module, function without arguments).
SPARE_WARM_UPS = {"crazyflie": ("hfmpc.services.crazyflie.buffer", "warm_up"),
                  "recorder": ("hfmpc.services.recorder.recorder", "warm_up")}


def _run_spare(name: str, ready_path: Path, service_argv: list[str]) -> int:
    """The standby process: import the service (and run its argument-free warm-up), say ready (touch
    `ready_path`), wait for the word on stdin, then run the service's main with `service_argv`. Stdin closed
    without the word: exit 0."""
    if name not in SERVICE_ORDER:
        print(f"stack: error: unknown service {name!r}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"hfmpc.services.{name}.__main__")
    if name in SPARE_WARM_UPS:
        warm_module, function = SPARE_WARM_UPS[name]
        getattr(importlib.import_module(warm_module), function)()
    if name in STANDBY_SERVICES:        # a service that does part of its work before the word
        return module.standby(service_argv, ready_path.touch, lambda: sys.stdin.readline().strip() == "go")
    ready_path.touch()
    if sys.stdin.readline().strip() != "go":
        return 0
    return module.main(service_argv)


if __name__ == "__main__":
    if len(sys.argv) < 4 or sys.argv[1] != "spare":
        print("usage: python -m hfmpc.services.stack spare NAME READY-FILE SERVICE-ARGS...", file=sys.stderr)
        sys.exit(2)
    sys.exit(_run_spare(sys.argv[2], Path(sys.argv[3]), sys.argv[4:]))
