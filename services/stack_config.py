"""The distributed stack's configuration: which processes, with which flags, on which loopback endpoints, and their
command lines (services, spares, routers). `hfmpc.services.stack` runs them.

Two topologies. The default is a loopback mesh of peers (every service listens on its own port and connects to
all the others). With `StackConfig.routing` the stack runs through routers with usrpwd and ACL (docs/security.md):
one `RouterHost` per machine, its router process (`python -m hfmpc.services.router`) started before the services,
and every service a client of its host's router with its user's config `<clients_dir>/<user>.json5`
(`planner@cf1.json5`). A host may carry a command prefix (`ip netns exec NS`), which is how the two-host test puts
ground and vehicle in network namespaces.
"""
from __future__ import annotations

import ipaddress
import json
import socket
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hfmpc.common import resources
from hfmpc.common.errors import InputError
from hfmpc.common.scene import Scene
from hfmpc.common.topics import validate_vehicle
from hfmpc.common.vehicles import VehicleSpec, load_vehicles
from hfmpc.services.router.profiles import client_path, listen_certificate_names

# Start order: the recorder first so that it sees everything; the field before its clients; the vehicle side before
# the planner so that the first plan finds the streamer ready.
SERVICE_ORDER = ("recorder", "field", "validator", "mocap_sim", "crazyflie", "planner")
# Every service a stack may run: the default ones, and the motion-capture bridge of `StackConfig.mocap`.
STACK_SERVICES = (*SERVICE_ORDER, "mocap")
MOCAP_MODES = ("sim", "motioncapture")
# Services whose __main__ has `standby(argv, ready, go)`: their spare opens its session and subscribes before the
# word (see there), on a standby port of its own (StackConfig.standby_ports).
STANDBY_SERVICES = ("recorder", "crazyflie")
FIELD_ID = "main"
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


def module_command(name: str, args: Sequence[str], prefix: Sequence[str] = ()) -> list[str]:
    """`python -m hfmpc.services.<name> ARGS` in this interpreter, through `prefix` (e.g. `ip netns exec NS`)."""
    return [*prefix, sys.executable, "-m", f"hfmpc.services.{name}", *args]


@dataclass(frozen=True)
class RouterHost:
    """One machine of a routed stack: its router and the services that run on it."""
    name: str
    services: tuple[str, ...]
    profile: Path                       # router JSON5 (deploy/router.json5, secrets/router-vehicle.json5)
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
    clients_dir: Path                   # <user>.json5 client configs (hfmpc.services.router.profiles.client_path)
    monitor_endpoint: str               # where the launcher (role operator) reaches a router

    def check_vehicle(self, vehicle: str, services: Sequence[str] = SERVICE_ORDER) -> None:
        """Every service has a client config for `vehicle`; InputError naming --vehicle otherwise."""
        for name in services:
            path = client_path(self.clients_dir, name, validate_vehicle(vehicle))
            if not path.is_file():
                raise InputError("--vehicle", vehicle, f"has no user for {name} ({path} is missing): the "
                                 "deployment's configs were made for other vehicles")

    def host_of(self, service: str) -> RouterHost:
        for host in self.hosts:
            if service in host.services:
                return host
        raise InputError("routing", service, "runs on no host")


def checked_router_bind(address: str, secrets: Path | None = None) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    """The address a one-machine router may listen on. With the loopback test profile (`secrets` None): a loopback
    address, since that profile serves the repository's public test credentials over plain TCP (usrpwd encrypts
    nothing). With a deployment from `hfmpc secrets init`: any address, over TLS with mutual TLS."""
    try:
        ip = ipaddress.ip_address(address)
    except ValueError:
        raise InputError("--router-bind", address, "must be an IP address (default 127.0.0.1)") from None
    if secrets is None and not ip.is_loopback:
        raise InputError("--router-bind", address, "is not a loopback address: the router would serve the "
                         "repository's public test credentials over plain TCP; fly with `--secrets DIR` from "
                         "`hfmpc secrets init` (TLS with mutual TLS), or watch from another machine through an SSH "
                         "tunnel to the loopback port (README, 'Watching a flight from another machine')")
    return ip


def checked_secrets(folder: Path | str) -> Path:
    """A deployment folder written by `hfmpc secrets init`: its ground router and clients configs exist."""
    folder = Path(folder).resolve()
    for needed in (folder / "router.json5", folder / "clients" / "operator.json5"):
        if not needed.is_file():
            raise InputError("--secrets", str(folder), f"has no {needed.relative_to(folder)}: not a folder written "
                             "by `hfmpc secrets init`")
    return folder


def _locator(scheme: str, ip: ipaddress.IPv4Address | ipaddress.IPv6Address | str, port: int) -> str:
    host = str(ip)
    return f"{scheme}/[{host}]:{port}" if ":" in host else f"{scheme}/{host}:{port}"


def local_routing(port: int | None = None, deploy_dir: Path | None = None, *, bind: str = "127.0.0.1",
                  secrets: Path | None = None) -> Routing:
    """Every service on this machine, through one router at `port` of `bind` (checked_router_bind): the loopback
    test profile of `deploy_dir` over TCP, or with `secrets` that deployment's ground router over TLS. The
    services dial it on loopback when it listens there or on every interface, else at `bind`, which its
    certificate must then name."""
    port = port or free_tcp_port()
    ip = checked_router_bind(bind, secrets)
    if secrets is None:
        folder = deploy_dir or resources.deploy_dir()
        at = _locator("tcp", ip, port)
        host = RouterHost("local", STACK_SERVICES, folder / "router.json5", (at,), at)
        return Routing((host,), folder / "clients", at)
    folder = checked_secrets(secrets)
    dial = ip
    if ip.is_unspecified or ip.is_loopback:
        dial = ipaddress.ip_address("127.0.0.1" if ip.version == 4 else "::1")
    names = listen_certificate_names(folder / "router.json5")
    if str(dial) not in names:
        raise InputError("--router-bind", bind, f"the ground router's certificate names {', '.join(names)}, not "
                         f"{dial}: run `hfmpc secrets init --ground-host {dial}`")
    host = RouterHost("local", STACK_SERVICES, folder / "router.json5", (_locator("tls", ip, port),),
                      _locator("tls", dial, port))
    return Routing((host,), folder / "clients", host.local_endpoint)


@dataclass(frozen=True)
class MocapBridge:
    """The stack's motion-capture bridge (`python -m hfmpc.services.mocap`): the system it reads. With the sim
    backend, mocap_sim streams its vehicle as an OptiTrack server (NatNet on loopback, these ports) and the bridge
    reads it there: the real bridge, the real backend and a real wire in the loop."""
    system_type: str = "optitrack"
    host: str = "127.0.0.1"
    options: tuple[tuple[str, str], ...] = ()
    latency_ms: float = 0.0
    natnet_port: int = field(default_factory=lambda: free_udp_port())
    natnet_data_port: int = field(default_factory=lambda: free_udp_port())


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
    ports: dict = field(default_factory=lambda: {name: free_tcp_port() for name in STACK_SERVICES})
    # Where the standbys of the recorder and the streamer listen, in turn (the one replaced last is dead by then):
    # a service dials the standby ports of those it dials, so that a standby has every link before it is needed
    # and a restarted service has one at once.
    standby_ports: dict = field(default_factory=lambda: {name: (free_tcp_port(), free_tcp_port())
                                                         for name in STANDBY_SERVICES})
    # Start order (default: `services` in SERVICE_ORDER's order); tests change it (e.g. mocap_sim last, so that
    # its clock starts with the flight).
    order: tuple[str, ...] | None = None
    routing: Routing | None = None      # None: the loopback mesh of peers
    # The vehicles file (docs/hardware.md): this vehicle's backend, link, rigid body, start and frame.
    vehicles_path: Path | None = None
    # Poses from a motion-capture system through the bridge (`mocap`) instead of mocap_sim's own.
    mocap: MocapBridge | None = None
    vehicle_spec: VehicleSpec | None = field(default=None, init=False, compare=False)

    def __post_init__(self) -> None:
        if self.vehicles_path is not None:
            spec = load_vehicles(self.vehicles_path).get(self.vehicle)
            object.__setattr__(self, "vehicle_spec", spec)
            if spec.backend != self.backend:
                raise InputError("--backend", self.backend, f"the vehicles file flies {self.vehicle} with the "
                                 f"{spec.backend} backend")
        if self.backend == "radio" and self.mocap is None:
            raise InputError("--mocap", "sim", "a real vehicle (backend radio) is seen by a real motion-capture "
                             "system: --mocap motioncapture")
        if self.backend == "sim" and self.mocap is not None and self.mocap.system_type != "optitrack":
            raise InputError("--mocap-type", self.mocap.system_type, "the simulated vehicle is seen over NatNet: "
                             "--mocap-type optitrack")
        services = self.services
        if self.order is None:
            object.__setattr__(self, "order", services)
        if sorted(self.order) != sorted(services):
            raise InputError("order", self.order, f"must be an ordering of {', '.join(services)}")
        if self.routing is not None:
            placed = [s for host in self.routing.hosts for s in host.services if s in services]
            if sorted(placed) != sorted(services):
                raise InputError("routing", sorted(placed), f"every service on exactly one host: "
                                                            f"{', '.join(services)}")
            vehicle_side = [s for s in ("mocap_sim", "crazyflie") if s in services]
            if len({self.routing.host_of(s).name for s in vehicle_side}) > 1:
                raise InputError("routing", "mocap_sim, crazyflie", "must share a host (their CRTP link is UDP on "
                                                                    "127.0.0.1)")
            self.routing.check_vehicle(self.vehicle, services)

    @property
    def services(self) -> tuple[str, ...]:
        """The processes of this stack, in start order: with a bridge it follows mocap_sim (the vehicle it sees,
        simulated) or stands in its place (a real vehicle)."""
        if self.mocap is None:
            return SERVICE_ORDER
        if self.backend == "radio":
            return tuple("mocap" if s == "mocap_sim" else s for s in SERVICE_ORDER)
        at = SERVICE_ORDER.index("mocap_sim") + 1
        return (*SERVICE_ORDER[:at], "mocap", *SERVICE_ORDER[at:])

    @property
    def pose_sources(self) -> tuple[str, ...]:
        """The services the streamer's poses come through."""
        return tuple(s for s in ("mocap_sim", "mocap") if s in self.services)

    @property
    def start_m(self) -> np.ndarray:
        spec = self.vehicle_spec
        if spec is not None and spec.start_m is not None:
            return spec.start_m
        return np.asarray(self.scene.starts[0], dtype=np.float64)


def _xyz(p: np.ndarray) -> str:
    return ",".join(f"{float(v):.6f}" for v in p)


def log_segment_path(log_dir: Path, segment: int) -> Path:
    """Where the recorder of `segment` writes: flight.mcap, then flight.1.mcap, ... for each restarted recorder
    (a new recorder never replaces what the one before it wrote)."""
    return log_dir / ("flight.mcap" if segment == 0 else f"flight.{segment}.mcap")


def service_args(config: StackConfig, name: str, segment: int = 0, zenoh_args: list[str] | None = None) -> list[str]:
    """The flags of one service of the stack (its command line after `python -m hfmpc.services.<name>`); `segment`:
    the recorder's log segment; `zenoh_args`: instead of the service's own endpoints."""
    start = config.start_m
    scene = str(config.scene_path)
    spec, vehicles = config.vehicle_spec, str(config.vehicles_path) if config.vehicles_path else None
    if config.backend == "sim":
        link = ["--uri", f"udp://127.0.0.1:{config.udp_port}"]
    else:
        link = ["--uri", spec.uri] if spec is not None else []
    heading = [f"--yaw-deg={spec.yaw_deg}"] if spec is not None else []
    specific = {
        "recorder": ["--out", str(log_segment_path(config.log_dir, segment)), "--scene", scene],
        "field": ["--field", f"{FIELD_ID}={config.field_path}", "--scene", scene],
        "validator": ["--scene", scene],
        "mocap_sim": ["--udp", f"127.0.0.1:{config.udp_port}", f"--initial={_xyz([start[0], start[1], 0.0])}",
                      *_natnet_flags(config), *config.mocap_args],
        "mocap": _bridge_flags(config, scene) if name == "mocap" else [],
        "crazyflie": ["--backend", config.backend, "--scene", scene, f"--start={_xyz(start)}", *heading, *link],
        "planner": ["--scene", scene, "--field-id", FIELD_ID, "--method", config.method, *config.planner_args],
    }[name]
    if vehicles is not None and name in ("mocap_sim", "mocap"):
        specific = [*specific, "--vehicles", vehicles]
    zenoh_args = _zenoh_args(config, name) if zenoh_args is None else zenoh_args
    return ["--vehicle", config.vehicle, "--log-level", config.log_level, *zenoh_args, *specific]


def _natnet_flags(config: StackConfig) -> list[str]:
    """mocap_sim as an OptiTrack server for the stack's bridge (sim backend with a bridge)."""
    if config.mocap is None:
        return []
    return ["--natnet", f"127.0.0.1:{config.mocap.natnet_port}", "--natnet-data-port",
            str(config.mocap.natnet_data_port)]


def _bridge_flags(config: StackConfig, scene: str) -> list[str]:
    bridge = config.mocap
    if bridge is None:
        raise InputError("mocap", None, "this stack has no motion-capture bridge (StackConfig.mocap)")
    options = dict(bridge.options)
    if config.backend == "sim":
        options.setdefault("port_command", str(bridge.natnet_port))
    return ["--type", bridge.system_type, "--host", bridge.host, "--scene", scene,
            f"--latency-ms={bridge.latency_ms}", *(arg for k, v in options.items() for arg in ("--option", f"{k}={v}"))]


def _zenoh_args(config: StackConfig, name: str) -> list[str]:
    if config.routing is not None:
        host = config.routing.host_of(name)
        return ["--config", str(client_path(config.routing.clients_dir, name, config.vehicle)),
                "--connect", host.local_endpoint]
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
    return module_command(name, service_args(config, name, segment), _prefix(config, name))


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
    return module_command("stack", ["spare", name, str(spare_ready_path(config.log_dir, name)), *argv, *fast_open],
                          _prefix(config, name))


def operator_flags(config: StackConfig) -> list[str]:
    """The Zenoh flags with which an operator tool (`hfmpc goal`) reaches this stack: through routers, the operator
    client's config and the launcher's router; in the mesh, where peers do not forward for each other, a peer
    config (written to the log folder) that dials every service and the launcher."""
    if config.routing is not None:
        return ["--config", str(config.routing.clients_dir / "operator.json5"),
                "--connect", config.routing.monitor_endpoint]
    ports = [*config.ports.values(), *(p for pair in config.standby_ports.values() for p in pair), config.monitor_port]
    peer = {"mode": "peer", "connect": {"endpoints": [endpoint(p) for p in ports]}, "listen": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    path = config.log_dir / "operator-peer.json5"
    path.write_text(json.dumps(peer, indent=1) + "\n")
    return ["--config", str(path)]


def router_command(config: StackConfig, host: RouterHost) -> list[str]:
    """The command line of `host`'s router; it touches `router_ready_path` once it listens."""
    endpoints = [arg for e in host.listen for arg in ("--listen", e)]
    endpoints += [arg for e in host.connect for arg in ("--connect", e)]
    return module_command("router", ["--profile", str(host.profile), *endpoints,
                                     "--ready-file", str(router_ready_path(config.log_dir, host))], host.command_prefix)


def router_ready_path(log_dir: Path, host: RouterHost) -> Path:
    return log_dir / f"{host.router_name}.ready"


def spare_ready_path(log_dir: Path, name: str) -> Path:
    """The file a spare of `name` touches once it is ready for the word."""
    return log_dir / f"{name}.spare-ready"
