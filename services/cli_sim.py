"""`hfmpc sim SCENE --method hf|dijkstra|ipc ...`: one in-process episode, written as docs/reference.md `--json` / `--traj`.

Top-level imports stay light (`hfmpc --help` builds every parser); the planners load inside `run`.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hfmpc.common.errors import InputError
from hfmpc.common.flags import parse_xyz
from hfmpc.common.resources import scene_argument

FIELD_METHOD = {"hf": "harmonic", "dijkstra": "dijkstra"}
METHODS = (*FIELD_METHOD, "ipc")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene")
    parser.add_argument("--method", choices=METHODS, required=True)
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--start", type=int, help="index of the scene's start (default 0)")
    where.add_argument("--from", dest="from_xyz", help="start position x,y,z")
    parser.add_argument("--field", help="field file for hf/dijkstra (default: built in memory from the scene)")
    parser.add_argument("--json", required=True, metavar="OUT")
    parser.add_argument("--traj", metavar="OUT.npz")
    parser.add_argument("--events", metavar="EVENTS.toml",
                        help="timed goal changes and box adds/removes (hf and dijkstra; docs/reference.md)")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from hfmpc.common.grid import build_domain
    from hfmpc.common.scene import load_scene

    scene = load_scene(scene_argument(args.scene))
    if args.method not in METHODS:
        raise InputError("--method", args.method, f"must be one of {', '.join(METHODS)}")
    if args.method == "ipc" and args.field is not None:
        raise InputError("--field", args.field, "Adapted IPC plans on the scene's own map; it takes no field")
    if args.method == "ipc" and args.events is not None:
        raise InputError("--events", args.events, "goal and map changes run with hf and dijkstra")
    start, start_index = _start_of(scene, args)
    progress = _progress_printer(scene.timeout_s)
    if args.method == "ipc":
        from hfmpc.services.planner.ipc.episode import run_ipc_episode

        build_domain(scene).require_in_omega(start, _start_name(start_index))
        result = run_ipc_episode(scene, start, start_index=start_index, progress=progress)
    else:
        from hfmpc.services.planner.episode import run_episode

        field = _field_for(scene, args.method, args.field)
        build_domain(scene, field.h).require_in_omega(start, _start_name(start_index))
        events = None
        if args.events is not None:
            from hfmpc.services.planner.events import load_events

            events = load_events(args.events)
        result = run_episode(scene, field.directions, start, method=args.method, start_index=start_index,
                             progress=progress, events=events,
                             build=lambda changed: _build_for(changed, field).directions)
    print(file=sys.stderr)
    _write_json(args.json, result.report)
    if args.traj:
        np.savez(args.traj, **result.trajectory.to_npz_arrays())
    r = result.report
    print(f"{scene.name} {args.method} start {start_index if start_index is not None else start.tolist()}: "
          f"{r['outcome']} in {r['duration_s']:.2f} s, path {r['path_length_m']:.2f} m, clearance "
          f"{r['min_clearance_m']:.3f} m, RMS jerk {r['rms_jerk']:.3f}, rejected {r['rejected']}, "
          f"failed solves {r['failed_solves']}, QP median {r['qp_ms']['median']:.2f} ms")
    for event in r.get("events", []):
        print(f"  event at {event['t_s']:.2f} s: {event['kind']} {event.get('name', event.get('center_m'))}: "
              f"{event['outcome']}{_event_details(event)}")
    return 0 if r["success"] else 1


def _event_details(event: dict) -> str:
    parts = []
    if "brake" in event:
        brake = event["brake"]
        parts.append(f"braked{'' if brake['certified'] else ' (uncertified)'}, clearance {brake['clearance_m']:.3f} m")
    field = event.get("field", {})
    if "in_use_s" in field:
        parts.append(f"field of map {field['map_version']} in use at {field['in_use_s']:.2f} s")
    elif "outcome" in field:
        parts.append(f"field {field['outcome']}")
    return "; " + "; ".join(parts) if parts else ""


def _start_name(start_index: int | None) -> str:
    return "start" if start_index is None else f"start[{start_index}]"


def _field_for(scene, method: str, path: str | None):
    from hfmpc.services.field.build import build_field
    from hfmpc.services.field.fieldfile import load_field

    want = FIELD_METHOD[method]
    if path is None:
        return build_field(scene, want)
    field = load_field(path)
    if field.method != want:
        raise InputError("--field", path, f"is a {field.method} field; --method {method} needs {want}")
    if field.meta.get("scene_hash") != scene.content_hash:
        raise InputError("--field", path, f"was built for another scene or version of it "
                                          f"({field.meta.get('scene_name')!r}); rebuild it")
    return field


def _build_for(scene, like):
    """The field of `like`'s kind and grid for a scene the events changed."""
    from hfmpc.services.field.build import build_field

    return build_field(scene, like.method, resolution=like.h)


def _start_of(scene, args: argparse.Namespace):
    import numpy as np

    if args.from_xyz is not None:
        return parse_xyz("--from", args.from_xyz), None
    index = 0 if args.start is None else args.start
    if not 0 <= index < len(scene.starts):
        raise InputError("--start", index, f"scene {scene.name!r} has starts 0..{len(scene.starts) - 1}")
    return np.array(scene.starts[index], dtype=np.float64), index


def _write_json(path: str, report: dict) -> None:
    try:
        Path(path).write_text(json.dumps(report, indent=2, allow_nan=True) + "\n")
    except OSError as exc:
        raise InputError("--json", path, f"cannot be written ({exc.strerror})") from None


def _progress_printer(timeout_s: float):
    def show(t_s: float) -> None:
        if round(t_s * 100) % 100 == 0:
            print(f"\rsim t = {t_s:6.1f} s / {timeout_s:.0f} s", end="", file=sys.stderr, flush=True)
    return show
