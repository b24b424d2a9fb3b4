"""The `hfmpc` command (docs/reference.md). Each subcommand's work lives in a library module; this file only parses.

Bad input of any kind (InputError) becomes one line on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from hfmpc.common.errors import InputError

# subcommand path -> "module:function"; the function takes the parsed argparse.Namespace and returns an exit code.
HANDLERS = {
    ("scene", "check"): "hfmpc.services.cli_scene:run_check",
    ("field", "build"): "hfmpc.services.field.cli:run_build",
    ("field", "info"): "hfmpc.services.field.cli:run_info",
    ("field", "query"): "hfmpc.services.field.cli:run_query",
    ("sim",): "hfmpc.services.cli_sim:run",
    ("plot",): "hfmpc.services.viz.plot_cli:run",
    ("router",): "hfmpc.services.router.cli:run",
    ("secrets", "init"): "hfmpc.services.router.secrets:run",
    ("goal",): "hfmpc.services.goal_cli:run",
    ("map", "add-box"): "hfmpc.services.map_cli:run",
    ("map", "remove-box"): "hfmpc.services.map_cli:run",
    ("bench",): "hfmpc.services.experiments.cli:run",
}

# subcommands whose flags live beside their handler: command -> (module with add_arguments, help)
EXTENSIONS = {
    "sim": ("hfmpc.services.cli_sim", "one in-process episode (hf, dijkstra or ipc)"),
    "plot": ("hfmpc.services.viz.plot_cli", "PNG figures of a recorded flight (MCAP)"),
    "router": ("hfmpc.services.router.cli", "Zenoh router with usrpwd authentication and access control"),
    "secrets": ("hfmpc.services.router.secrets", "credentials, a private CA and configs for a deployment"),
    "goal": ("hfmpc.services.goal_cli", "send the flying vehicle to a new goal (the operator's command)"),
    "map": ("hfmpc.services.map_cli", "add or remove an obstacle box while the vehicle flies (the operator's)"),
    "bench": ("hfmpc.services.experiments.cli", "the paper's experiments: results.json, report.md, figures"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hfmpc", description=__doc__.splitlines()[0])
    top = parser.add_subparsers(dest="command", required=True)
    top.add_parser("fly", help="the main job: a full flight of the distributed stack (flags: hfmpc fly --help)")

    scene = top.add_parser("scene", help="scene files").add_subparsers(dest="action", required=True)
    check = scene.add_parser("check", help="validate a scene and print its summary")
    check.add_argument("scene")
    check.add_argument("--json", metavar="PATH", help="write the summary as JSON")

    field = top.add_parser("field", help="guidance fields").add_subparsers(dest="action", required=True)
    build = field.add_parser("build", help="build a harmonic or Dijkstra field file")
    build.add_argument("scene")
    build.add_argument("--method", choices=["harmonic", "dijkstra"], required=True)
    build.add_argument("--out", required=True)
    build.add_argument("--resolution", type=float, help="grid spacing h in m (default: the scene's)")
    build.add_argument("--tol", type=float, help="relative residual tolerance of the harmonic solve")
    build.add_argument("--solver", help="harmonic solver: fast (default) or reference")
    build.add_argument("--json", metavar="PATH", help="write the build report as JSON")
    info = field.add_parser("info", help="print a field file's metadata as JSON")
    info.add_argument("field")
    query = field.add_parser("query", help="unit guidance directions at points")
    query.add_argument("field")
    query.add_argument("--points", required=True, help="(K,3) float64 .npy of positions")
    query.add_argument("--out", required=True, help="(K,3) float64 .npy of unit directions (zero rows: none)")

    for command, (module_name, help_text) in EXTENSIONS.items():
        module = importlib.import_module(module_name)
        shared = module.parents() if hasattr(module, "parents") else []
        module.add_arguments(top.add_parser(command, help=help_text, parents=shared))
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["fly"]:                  # the launcher parses its own flags (deploy/run_all.sh runs it too)
        return importlib.import_module("hfmpc.services.launch").main(argv[1:])
    args = build_parser().parse_args(argv)
    key = tuple(k for k in (args.command, getattr(args, "action", None)) if k)
    module_name, func_name = HANDLERS[key].split(":")
    try:
        handler = getattr(importlib.import_module(module_name), func_name)
        return int(handler(args) or 0)
    except InputError as exc:
        print(f"hfmpc: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
