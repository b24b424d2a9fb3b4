"""`hfmpc router [--profile deploy/router.json5] [--listen E]... [--connect E]... [--credentials FILE]`: run a
Zenoh router with usrpwd and ACL (docs/architecture.md) until SIGINT/SIGTERM, then close it cleanly (exit 0)."""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from hfmpc.common.resources import deploy_dir
from hfmpc.common.runtime import FIFO_PRIORITIES, REALTIME_MODES, apply_realtime

DEFAULT_PROFILE = deploy_dir() / "router.json5"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default=str(DEFAULT_PROFILE),
                        help="router JSON5 (default: the loopback test profile deploy/router.json5; across machines "
                             "secrets/router.json5, and secrets/router-vehicle.json5 on the vehicle PC)")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="replace the profile's listen endpoints (repeatable), e.g. tls/0.0.0.0:7447; beyond "
                             "loopback only over TLS with mutual TLS and generated credentials (hfmpc secrets init)")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="replace the profile's connect endpoints (repeatable): the vehicle router's uplink")
    parser.add_argument("--credentials", metavar="FILE",
                        help="usrpwd dictionary (user:password per line) instead of the profile's")
    parser.add_argument("--ready-file", metavar="PATH", help="touched once the router listens (for supervisors)")
    parser.add_argument("--realtime", choices=REALTIME_MODES, default="fifo",
                        help=f"scheduling: SCHED_FIFO {FIFO_PRIORITIES['router']} (default), a raised nice level, "
                             "or normal; falls back (one log line) where not permitted")


def run(args: argparse.Namespace) -> int:
    from hfmpc.services.router.router import router_config, serve

    config = router_config(args.profile, args.listen, args.connect, args.credentials)
    # Before the session starts its threads, which inherit the scheduling.
    apply_realtime(args.realtime, FIFO_PRIORITIES["router"], logging.getLogger("hfmpc.router"))
    print(f"router: {args.profile}, listening on {config.get_json('listen/endpoints')}", file=sys.stderr)
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda _signum, _frame: stop.set())
    serve(config, stop, Path(args.ready_file) if args.ready_file else None)
    return 0
