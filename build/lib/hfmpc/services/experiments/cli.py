"""`hfmpc bench structured|maze|flight|all [--out DIR] [--workers N] [--starts LIST] [--maze-starts LIST]
[--methods hf,dijkstra,ipc] [--flights K] [--flight-logs DIR ...]` (docs/reference.md).

Top-level imports stay light: `hfmpc --help` builds this parser; the benchmark itself is imported by `run`.
"""
from __future__ import annotations

import argparse
from datetime import datetime, timezone
from pathlib import Path

from hfmpc.common.errors import InputError
from hfmpc.common.resources import runs_dir

SUITES = ("structured", "maze", "flight", "all")
METHODS = ("hf", "dijkstra", "ipc")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("suite", choices=SUITES, help="which experiments (all: structured, maze and flight)")
    parser.add_argument("--out", metavar="DIR", help="output folder (default runs/bench-<UTC time>); rerunning "
                                                     "into the same folder reuses finished episodes and flights")
    parser.add_argument("--workers", type=int, default=2, help="worker processes for episodes (default 2)")
    parser.add_argument("--starts", metavar="LIST", help="structured starts, e.g. 0,3,7 or 0-9 (default all)")
    parser.add_argument("--maze-starts", metavar="LIST", help="maze starts, e.g. 0-9 (default all)")
    parser.add_argument("--methods", help="comma-separated subset of hf,dijkstra,ipc (default all three)")
    parser.add_argument("--flights", type=int, default=3, help="distributed flights on the arena (default 3)")
    parser.add_argument("--flight-logs", nargs="+", metavar="DIR", default=(),
                        help="existing run folders (flight.mcap, summary.json) instead of new flights")


def parse_methods(text: str) -> tuple[str, ...]:
    methods = tuple(dict.fromkeys(m.strip() for m in text.split(",") if m.strip()))
    unknown = [m for m in methods if m not in METHODS]
    if not methods or unknown:
        raise InputError("--methods", text, f"must be a comma-separated subset of {','.join(METHODS)}")
    return methods


def run(args: argparse.Namespace) -> int:
    from hfmpc.common.scene import load_scene
    from hfmpc.services.experiments.bench import SCENES, BenchOptions, run_bench
    from hfmpc.services.experiments.lists import parse_index_list

    if args.workers < 1:
        raise InputError("--workers", args.workers, "must be >= 1")
    if args.flights < 0:
        raise InputError("--flights", args.flights, "must be >= 0")
    methods = METHODS if args.methods is None else parse_methods(args.methods)
    starts = maze_starts = None
    if args.starts is not None:
        starts = tuple(parse_index_list(args.starts, field="--starts",
                                        count=len(load_scene(SCENES["structured"]).starts)))
    if args.maze_starts is not None:
        maze_starts = tuple(parse_index_list(args.maze_starts, field="--maze-starts",
                                             count=len(load_scene(SCENES["maze"]).starts)))
    out_dir = Path(args.out) if args.out else \
        runs_dir() / f"bench-{datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%SZ')}"
    results = run_bench(BenchOptions(command=args.suite, out_dir=out_dir, workers=args.workers, starts=starts,
                                     maze_starts=maze_starts, methods=methods, flights=args.flights,
                                     flight_logs=tuple(args.flight_logs)))
    print(f"bench: results in {out_dir} (results.json, report.md, figures/) after {results['wall_s']:.1f} s")
    failed_flights = "flight" in results and results["flight"]["successes"] < results["flight"]["runs"]
    return 1 if results["errors"] or failed_flights else 0
