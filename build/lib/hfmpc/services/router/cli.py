"""`hfmpc router [--profile deploy/router.json5] [--listen E]... [--connect E]... [--credentials FILE]`: run a
Zenoh router with usrpwd and ACL (docs/architecture.md) until SIGINT/SIGTERM, then close it cleanly (exit 0)."""
from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from hfmpc.common.resources import deploy_dir

DEFAULT_PROFILE = deploy_dir() / "router.json5"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default=str(DEFAULT_PROFILE),
                        help="router JSON5 (default deploy/router.json5; deploy/router-vehicle.json5 on the vehicle "
                             "side)")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="replace the profile's listen endpoints (repeatable), e.g. tcp/0.0.0.0:7447")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="replace the profile's connect endpoints (repeatable): the vehicle router's uplink")
    parser.add_argument("--credentials", metavar="FILE",
                        help="usrpwd dictionary (user:password per line) instead of the profile's")
    parser.add_argument("--ready-file", metavar="PATH", help="touched once the router listens (for supervisors)")


def run(args: argparse.Namespace) -> int:
    from hfmpc.services.router.router import router_config, serve

    config = router_config(args.profile, args.listen, args.connect, args.credentials)
    print(f"router: {args.profile}, listening on {config.get_json('listen/endpoints')}", file=sys.stderr)
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda _signum, _frame: stop.set())
    serve(config, stop, Path(args.ready_file) if args.ready_file else None)
    return 0
