"""`hfmpc scene check SCENE [--json PATH]`: validate a scene, build its domain, print a summary and warnings.

Route lengths are the reverse-Dijkstra cost-to-goal (26-connected over Ω, docs/methods.md) at each start's voxel.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.geometry import clearance
from hfmpc.common.grid import Domain, build_domain
from hfmpc.common.resources import scene_argument
from hfmpc.common.scene import Scene, load_scene
from hfmpc.common.dijkstra import solve_dijkstra

START_CLEARANCE_WARN_VOXELS = 1.0   # warn when a start is within r + this many voxels of an obstacle or face


def run_check(args: argparse.Namespace) -> int:
    scene = load_scene(scene_argument(args.scene))
    domain = build_domain(scene)
    domain.require_in_omega(scene.starts, "start")
    report = check_report(scene, domain)
    print(format_report(report))
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
        except OSError as exc:
            raise InputError("--json", args.json, f"cannot write: {exc.strerror or exc}") from None
    return 0


def check_report(scene: Scene, domain: Domain) -> dict:
    """The machine-readable summary of a scene whose starts are all in Ω."""
    grid = domain.grid
    routes = np.zeros(0)
    if len(scene.starts):
        cost = solve_dijkstra(domain.omega, domain.goal, grid.h).cost
        idx = grid.voxel_of(scene.starts, "start")
        routes = cost[idx[:, 0], idx[:, 1], idx[:, 2]]
    return {
        "scene": scene.name,
        "source": str(scene.source),
        "content_hash": scene.content_hash,
        "workspace": {"min": scene.workspace_min.tolist(), "max": scene.workspace_max.tolist()},
        "obstacles": len(scene.obstacles_lo),
        "image": None if scene.image is None else {
            "path": str(scene.image.path), "pixels": list(scene.image.pixels.shape),
            "meters_per_pixel": scene.image.meters_per_pixel, "goal_rectangles": len(scene.goal_pixels_xy)},
        "goal": {"center": scene.goal.center.tolist(), "radius": scene.goal.radius},
        "resolution": grid.h,
        "inflation": domain.inflation,
        "grid": {"origin": grid.origin.tolist(), "shape": list(grid.shape)},
        "voxels": {"total": int(np.prod(grid.shape)), "unsafe": int(np.count_nonzero(domain.unsafe)),
                   "omega": int(np.count_nonzero(domain.omega)), "goal": int(np.count_nonzero(domain.goal))},
        "free_volume_m3": domain.free_volume_m3,
        "timeout_s": scene.timeout_s,
        "passages": [p.name for p in scene.passages],
        "starts": [{"index": i, "position": p.tolist(), "route_length_m": float(length)}
                   for i, (p, length) in enumerate(zip(scene.starts, routes))],
        "warnings": scene_warnings(scene, domain),
    }


def scene_warnings(scene: Scene, domain: Domain) -> list[str]:
    """Things that are legal but probably not intended."""
    warnings = []
    ws_lo, ws_hi = scene.workspace_min, scene.workspace_max
    for name, lo, hi in zip(scene.obstacle_names, scene.obstacles_lo, scene.obstacles_hi):
        if np.any(hi <= ws_lo) or np.any(lo >= ws_hi):
            warnings.append(f"obstacle '{name}' lies entirely outside the workspace")
        elif np.any(lo < ws_lo) or np.any(hi > ws_hi):
            warnings.append(f"obstacle '{name}' extends outside the workspace")
    for passage in scene.passages:
        if np.any(passage.box_min < ws_lo) or np.any(passage.box_max > ws_hi):
            warnings.append(f"passage '{passage.name}' extends outside the workspace")
    r, h = domain.inflation, domain.grid.h
    if len(scene.starts):
        gaps = clearance(scene.starts, scene.obstacles_lo, scene.obstacles_hi, ws_lo, ws_hi) - r
        for i in np.flatnonzero(gaps < START_CLEARANCE_WARN_VOXELS * h):
            warnings.append(f"start[{i}] is {gaps[i]:.3f} m from the inflated boundary (less than one voxel, "
                            f"h = {h:g} m)")
    if domain.near_ties:
        warnings.append(f"{domain.near_ties} voxels lie within 1e-6 m of distance r = {r:g} m from an obstacle or "
                        "workspace face: their safety is decided by the tie rule (choose h so r is not a multiple "
                        "of h/2 and faces avoid voxel-centre offsets of r)")
    stranded = np.count_nonzero(~domain.unsafe & ~domain.omega)
    if stranded:
        warnings.append(f"{stranded} free voxels ({stranded * domain.grid.voxel_volume:.3f} m^3) are not connected "
                        "to the goal and are treated as boundary")
    return warnings


def format_report(report: dict) -> str:
    def vec(v: list[float]) -> str:
        return "(" + ", ".join(f"{x:g}" for x in v) + ")"

    vox = report["voxels"]
    lines = [
        f"scene      {report['scene']}  ({report['source']})",
        f"workspace  {vec(report['workspace']['min'])} .. {vec(report['workspace']['max'])} m",
        f"obstacles  {report['obstacles']} boxes" + (
            f" ({report['image']['pixels'][0]}x{report['image']['pixels'][1]} px image map)" if report["image"]
            else ""),
        f"goal       {vec(report['goal']['center'])} m, radius {report['goal']['radius']:g} m, "
        f"{vox['goal']} voxels",
        f"grid       h = {report['resolution']:g} m, shape {tuple(report['grid']['shape'])}, "
        f"inflation r = {report['inflation']:g} m",
        f"free       {report['free_volume_m3']:.3f} m^3 in omega ({vox['omega']} of {vox['total']} voxels, "
        f"{vox['unsafe']} unsafe)",
        f"timeout    {report['timeout_s']:g} s",
    ]
    if report["passages"]:
        lines.append("passages   " + ", ".join(report["passages"]))
    for start in report["starts"]:
        length = start["route_length_m"]
        shown = f"{length:.2f} m" if math.isfinite(length) else "unreachable"
        lines.append(f"start[{start['index']}]  {vec(start['position'])}  route {shown}")
    lines += [f"warning: {w}" for w in report["warnings"]]
    return "\n".join(lines)
