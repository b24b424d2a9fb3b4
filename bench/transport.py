"""Pose → vehicle latency through a router over plain TCP and over mutual TLS, in the same run.

    .venv/bin/python bench/transport.py [--rounds N] [--transports tcp,tls,mesh] [--out FILE]

Each round flies the arena once per transport, in turn (so that a slow spell of the machine hits every transport
alike): `tcp` is the loopback test profile (one router, usrpwd, plain TCP), `tls` a deployment from
`hfmpc secrets init` (one router, usrpwd plus mutual TLS, generated in a temporary folder), `mesh` the default
loopback peers (no router: a reference). Pose → vehicle is what bench/runtime.py measures: mocap_sim's frame stamp
to the arrival of the external-pose packet that carries it at the simulated vehicle, while the planner plans. It
crosses Zenoh twice through a router (mocap_sim → router → streamer) and once in the mesh. JSON on stdout (and in
--out): per transport the pooled p50/p99/max over every round and each round's own, and the TLS/TCP ratios of the
pooled p50 and p99. Target: TLS p99 ≤ 5 ms on one host.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

from hfmpc.common.mcap_log import messages_on
from hfmpc.common.messages import Trajectory
from hfmpc.common.resources import shipped_scene
from hfmpc.common.scene import load_scene
from hfmpc.common.topics import render
from hfmpc.services.field.build import build_field
from hfmpc.services.field.fieldfile import save_field
from hfmpc.services.launch import run_flight
from hfmpc.services.router.secrets import deployment, files, write
from hfmpc.services.stack_config import StackConfig, local_routing
from report_output import emit
from runtime import LINK_LOG, VEHICLE, ms_stats, read_link_log

ARENA = shipped_scene("arena")
TRANSPORTS = ("tcp", "tls", "mesh")
TARGET_TLS_P99_MS = 5.0


def _routing(transport: str, secrets: Path):
    return {"tcp": lambda: local_routing(), "tls": lambda: local_routing(secrets=secrets),
            "mesh": lambda: None}[transport]()


def fly_once(transport: str, log_dir: Path, field_path: Path, secrets: Path) -> tuple[np.ndarray, bool]:
    """One arena flight over `transport`: (pose → vehicle latencies in ns while planning, flight ok)."""
    scene = load_scene(ARENA)
    link_log = log_dir / LINK_LOG
    config = StackConfig(scene_path=ARENA, scene=scene, field_path=field_path, log_dir=log_dir,
                         mocap_args=("--link-log", str(link_log)), routing=_routing(transport, secrets))
    ok, _summary = run_flight(config, timeout_s=scene.timeout_s, stop=threading.Event())
    candidates = [m.stamp_ns for _t, m in messages_on(log_dir / "flight.mcap", render("candidate", vehicle=VEHICLE),
                                                     Trajectory)]
    if not candidates:
        return np.array([], dtype=np.int64), False
    arrival, carried, _seqs, _setpoints = read_link_log(link_log)
    planning = (carried >= min(candidates)) & (carried <= max(candidates))
    return arrival[planning] - carried[planning], ok


def measure(rounds: int, transports: tuple[str, ...], work: Path) -> dict:
    field_path = work / "arena.harmonic.npz"
    save_field(field_path, build_field(load_scene(ARENA), "harmonic"))
    secrets = work / "secrets"
    write(secrets, files(deployment(("cf1",), ()), secrets), force=False)
    latencies = {t: [] for t in transports}
    per_round = {t: [] for t in transports}
    flights_ok = True
    for round_index in range(rounds):
        for transport in transports:
            ns, ok = fly_once(transport, work / f"{transport}-{round_index}", field_path, secrets)
            flights_ok &= ok
            latencies[transport].append(ns)
            per_round[transport].append({**ms_stats(ns), "flight_ok": ok})
    pooled = {t: ms_stats(np.concatenate(latencies[t])) for t in transports}
    report = {"bench": "transport", "scene": "arena", "host": platform.node(), "python": platform.python_version(),
              "rounds": rounds, "flights_ok": flights_ok,
              "load_average_1_5_15_min_at_end": [round(v, 2) for v in os.getloadavg()],
              "pose_to_vehicle_ms": {t: {**pooled[t], "rounds": per_round[t]} for t in transports}}
    if "tcp" in pooled and "tls" in pooled and pooled["tcp"]["n"] and pooled["tls"]["n"]:
        report["tls_over_tcp"] = {q: pooled["tls"][q] / pooled["tcp"][q] for q in ("p50", "p99")}
    if "tls" in pooled and pooled["tls"]["n"]:
        report["target_tls_p99_ms"] = {"target": TARGET_TLS_P99_MS, "measured": pooled["tls"]["p99"],
                                       "pass": pooled["tls"]["p99"] <= TARGET_TLS_P99_MS}
    return report


def _transports(text: str) -> tuple[str, ...]:
    chosen = tuple(t.strip() for t in text.split(","))
    unknown = [t for t in chosen if t not in TRANSPORTS]
    if unknown or not chosen:
        raise argparse.ArgumentTypeError(f"--transports {text!r}: choose from {', '.join(TRANSPORTS)}")
    return chosen


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2, help="flights per transport, interleaved (default 2)")
    parser.add_argument("--transports", type=_transports, default=("tcp", "tls"),
                        help="comma-separated, of tcp, tls, mesh (default tcp,tls)")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args(argv)
    if args.rounds < 1:
        print(f"transport: error: --rounds {args.rounds}: must be >= 1", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="hfmpc-transport-") as tmp:
        report = measure(args.rounds, args.transports, Path(tmp))
    emit(report, args.out)
    return 0 if report["flights_ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
