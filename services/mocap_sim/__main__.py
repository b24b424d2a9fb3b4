"""`python -m hfmpc.services.mocap_sim [--udp HOST:PORT] [--initial X,Y,Z] [--hovering] [...] [shared flags]`: a simulated
Crazyflie receiving CRTP setpoints over UDP (cflib's udp:// link) and a simulated motion capture publishing its
pose on `hfmpc/<v>/mocap/pose` at 120 Hz. Status on `hfmpc/<v>/mocap_sim/status` at 1 Hz and on change.
`--natnet HOST:PORT` streams the capture as an OptiTrack server instead (NatNet 3.1, unicast, command port PORT, data
port `--natnet-data-port`), in the vehicle's motion-capture frame and rigid body of `--vehicles FILE` (default: body
named as the vehicle, identity frame): a bridge (`python -m hfmpc.services.mocap --type optitrack`) then publishes
the poses.
`--link-log FILE.csv` records what reaches the simulated vehicle (hfmpc.services.mocap_sim.service.LinkEvent: external
poses with the frame they carry, full-state setpoints), one line each, for bench/runtime.py.
Bad flags: one line on stderr, exit 2. SIGINT/SIGTERM: exit 0.
"""
from __future__ import annotations

import argparse
import contextlib
import sys
import time
from typing import NamedTuple, TextIO

from hfmpc.common.errors import InputError
from hfmpc.common.flags import parse_xyz
from hfmpc.common.messages import encode, wall_clock_ns
from hfmpc.common.runtime import RateLoop, ServiceContext, add_realtime_flag, service_flags
from hfmpc.common.service_kit import StatusReporter, run_service
from hfmpc.common.vehicles import FrameTransform, load_vehicles
from hfmpc.services.mocap_sim.mocap import MocapConfig, MotionCapture
from hfmpc.services.mocap_sim.natnet import NatNetServer, NatNetStream
from hfmpc.services.mocap_sim.service import LinkEvent, VehicleSim
from hfmpc.services.mocap_sim.simulator import SimConfig, Simulator
from hfmpc.services.mocap_sim.udp import DatagramReceiver, parse_host_port

LINK_LOG_HEADER = "kind,arrival_wall_ns,pose_seq,pose_stamp_ns"
NATNET_DATA_PORT = 1511


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.mocap_sim", parents=[service_flags()],
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--udp", default="127.0.0.1:19850", metavar="HOST:PORT",
                        help="where the simulated Crazyflie listens for CRTP datagrams (default 127.0.0.1:19850)")
    parser.add_argument("--initial", default="0,0,0", metavar="X,Y,Z",
                        help="initial position, m (default 0,0,0: on the floor, motors off)")
    parser.add_argument("--hovering", action="store_true",
                        help="start airborne, holding --initial as after a high-level takeoff")
    parser.add_argument("--physics-rate", type=float, default=SimConfig.physics_rate_hz, metavar="HZ")
    parser.add_argument("--mocap-rate", type=float, default=MocapConfig.rate_hz, metavar="HZ")
    parser.add_argument("--position-noise", type=float, default=MocapConfig.position_noise_m, metavar="M",
                        help="standard deviation per axis")
    parser.add_argument("--orientation-noise", type=float, default=MocapConfig.orientation_noise_rad,
                        metavar="RAD")
    parser.add_argument("--velocity-noise", type=float, default=MocapConfig.velocity_noise_mps, metavar="MPS")
    parser.add_argument("--latency-ms", type=float, default=MocapConfig.latency_s * 1e3,
                        help="capture to publication")
    parser.add_argument("--dropout", type=float, default=MocapConfig.dropout_probability, metavar="P",
                        help="probability that a frame is lost")
    parser.add_argument("--blackout", action="append", default=[], metavar="START:DURATION",
                        help="no frames for DURATION s from START s after start-up (repeatable)")
    parser.add_argument("--seed", type=int, default=MocapConfig.seed)
    parser.add_argument("--link-log", metavar="FILE.csv", help="record what reaches the simulated vehicle")
    parser.add_argument("--natnet", metavar="HOST:PORT",
                        help="stream the capture over NatNet (an OptiTrack server's command port) instead of Zenoh")
    parser.add_argument("--natnet-data-port", type=int, default=NATNET_DATA_PORT, metavar="PORT",
                        help=f"the NatNet data port the clients listen on (default {NATNET_DATA_PORT})")
    parser.add_argument("--vehicles", metavar="FILE", help="vehicles file: the rigid body and frame of --natnet")
    add_realtime_flag(parser, "mocap_sim")
    return parser


def parse_blackout(text: str) -> tuple[float, float]:
    start, sep, duration = text.partition(":")
    try:
        window = (float(start), float(duration))
    except ValueError:
        raise InputError("--blackout", text, "expected START:DURATION in seconds") from None
    if not sep:
        raise InputError("--blackout", text, "expected START:DURATION in seconds")
    return window


def configs(args: argparse.Namespace) -> tuple[SimConfig, MocapConfig]:
    sim = SimConfig(physics_rate_hz=args.physics_rate)
    mocap = MocapConfig(rate_hz=args.mocap_rate, position_noise_m=args.position_noise,
                        orientation_noise_rad=args.orientation_noise, velocity_noise_mps=args.velocity_noise,
                        latency_s=args.latency_ms / 1e3, dropout_probability=args.dropout,
                        blackouts=tuple(parse_blackout(b) for b in args.blackout), seed=args.seed)
    if mocap.latency_s >= sim.history_s:
        raise InputError("--latency-ms", args.latency_ms, f"must be below the {sim.history_s * 1e3:.0f} ms history")
    return sim, mocap


def write_link_events(out: TextIO, events: list[LinkEvent]) -> None:
    out.writelines(f"{e.kind},{e.arrival_wall_ns},{e.pose_seq},{e.pose_stamp_ns}\n" for e in events)


def serve(ctx: ServiceContext, vsim: VehicleSim, receiver: DatagramReceiver, period_s: float,
          link_log: TextIO | None = None, natnet: NatNetStream | None = None) -> None:
    """The simulation's loop: each mocap period a frame, published on the pose key or sent over `natnet`."""
    publisher = ctx.session.declare_publisher(ctx.key("pose"))
    try:
        loop = RateLoop(period_s, stop=ctx.stop)
        status, reported_overflow = StatusReporter(ctx, loop), 0
        while loop.wait():
            datagrams = receiver.drain()
            now_s, now_wall_ns = time.monotonic(), wall_clock_ns()
            pose = vsim.tick(now_s, now_wall_ns, datagrams)
            if natnet is not None:
                natnet.send(pose, now_wall_ns)
            elif pose is not None:
                publisher.put(encode(pose))
            events = vsim.take_link_events()
            if link_log is not None:
                write_link_events(link_log, events)
            if receiver.overflowed > reported_overflow:
                ctx.counters.increment("datagrams_overflowed", receiver.overflowed - reported_overflow)
                reported_overflow = receiver.overflowed
            status.update(*vsim.health())
        status.publish("stopping")
    finally:
        publisher.undeclare()


class SimulatorSetup(NamedTuple):
    """What start-up made of the flags, before the session opens."""
    simulator: Simulator
    initial_m: list[float]
    mocap: MocapConfig
    udp: tuple[str, int]
    start_s: float
    link_log: TextIO | None
    natnet: NatNetStream | None


def _prepare(args: argparse.Namespace, closing: contextlib.ExitStack) -> SimulatorSetup:
    sim_config, mocap_config = configs(args)
    initial = parse_xyz("--initial", args.initial)
    udp = parse_host_port("--udp", args.udp)
    start_s = time.monotonic()
    simulator = Simulator(initial, start_s, hovering=args.hovering, config=sim_config)
    simulator.advance_to(start_s + sim_config.step_s)   # compiles (or loads) the physics kernel before serving
    link_log = None
    if args.link_log:
        try:
            link_log = closing.enter_context(open(args.link_log, "w", encoding="ascii"))
        except OSError as exc:
            raise InputError("--link-log", args.link_log, exc.strerror or str(exc)) from None
        link_log.write(LINK_LOG_HEADER + "\n")
    natnet = None
    if args.natnet:
        natnet = _natnet_stream(args)
        closing.callback(natnet.close)
    return SimulatorSetup(simulator, initial.tolist(), mocap_config, udp, start_s, link_log, natnet)


def _natnet_stream(args: argparse.Namespace) -> NatNetStream:
    host, port = parse_host_port("--natnet", args.natnet)
    if not 1 <= args.natnet_data_port <= 65535 or args.natnet_data_port == port:
        raise InputError("--natnet-data-port", args.natnet_data_port,
                         "must be a port in 1..65535 other than --natnet's")
    body, transform = args.vehicle, FrameTransform()
    if args.vehicles:
        spec = load_vehicles(args.vehicles).get(args.vehicle)
        body, transform = spec.rigid_body, spec.mocap_to_scene
    return NatNetStream(NatNetServer(host, port, args.natnet_data_port, body), transform)


def _serve(ctx: ServiceContext, args: argparse.Namespace, prepared: SimulatorSetup) -> None:
    # after the session applied --realtime: the receiver's thread stamps arrivals, it inherits it
    with contextlib.closing(DatagramReceiver(*prepared.udp)) as receiver:
        ctx.declare_alive()     # only now: alive means the vehicle's link is open
        vsim = VehicleSim(prepared.simulator, MotionCapture(prepared.mocap), ctx.counters, prepared.start_s)
        ctx.log.info("simulated Crazyflie on udp://%s:%d at %s%s", *prepared.udp, prepared.initial_m,
                     " (hovering)" if args.hovering else "")
        if prepared.natnet is not None:
            ctx.log.info("capture streamed over NatNet as rigid body %r", prepared.natnet.server.body)
        serve(ctx, vsim, receiver, prepared.mocap.period_s, prepared.link_log, prepared.natnet)


def main(argv: list[str] | None = None) -> int:
    return run_service("mocap_sim", build_parser(), argv, _serve, prepare=_prepare, alive=False)


if __name__ == "__main__":
    sys.exit(main())
