"""Handlers of `hfmpc field build|info|query` (docs/reference.md); parsing lives in services/cli.py."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.resources import scene_argument
from hfmpc.common.scene import load_scene
from hfmpc.services.field.build import build_field
from hfmpc.services.field.fieldfile import load_field, save_field


def run_build(args: argparse.Namespace) -> int:
    scene = load_scene(scene_argument(args.scene))
    for flag, target in (("--out", args.out), ("--json", args.json)):
        if target is not None and not Path(target).resolve().parent.is_dir():
            # fail before a long build, not after it
            raise InputError(flag, target, "cannot write: the directory does not exist")
    field = build_field(scene, args.method, resolution=args.resolution, tol=args.tol, solver=args.solver,
                        progress=_progress)
    save_field(args.out, field)
    info = field.info()
    print(f"wrote {args.out}: {field.method} field of {scene.name}, shape {info['shape']}, "
          f"build {info['build_seconds']:.2f} s")
    if args.json:
        _write_json(args.json, {"out": str(args.out), **info})
    return 0


def run_info(args: argparse.Namespace) -> int:
    print(json.dumps(load_field(args.field).info(), indent=2))
    return 0


def run_query(args: argparse.Namespace) -> int:
    field = load_field(args.field)
    points = _load_points(Path(args.points))
    directions = field.directions(points)
    try:
        with open(args.out, "wb") as f:        # a file object, so np.save adds no ".npy" suffix
            np.save(f, directions, allow_pickle=False)
    except OSError as exc:
        raise InputError("--out", args.out, f"cannot write: {exc.strerror or exc}") from None
    return 0


def _load_points(path: Path) -> np.ndarray:
    try:
        points = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError("--points", str(path), f"not a readable .npy array ({exc})") from None
    if not isinstance(points, np.ndarray):
        points.close()
        raise InputError("--points", str(path), "is an .npz archive, expected one .npy array")
    if points.dtype != np.float64 or points.ndim != 2 or points.shape[1] != 3:
        raise InputError("--points", str(path), f"must hold a (K, 3) float64 array, got {points.shape} {points.dtype}")
    return points


def _write_json(path: str, payload: dict) -> None:
    try:
        Path(path).write_text(json.dumps(payload, indent=2) + "\n")
    except OSError as exc:
        raise InputError("--json", path, f"cannot write: {exc.strerror or exc}") from None


def _progress(message: str) -> None:
    print(f"field build: {message}", file=sys.stderr, flush=True)
