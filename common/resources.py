"""Where the package's data and a run's outputs live (docs/reference.md, "Files").

Scenes and deploy profiles ship inside the package (`hfmpc.scenes`, `hfmpc.deploy`) and are read through
importlib.resources, so an installed wheel finds them as a checkout does. Built fields and flight folders are
outputs: they go below the working directory unless a flag names another place.
"""
from __future__ import annotations

import argparse
from importlib import resources
from pathlib import Path

from hfmpc.common.errors import InputError


def _package_dir(package: str) -> Path:
    return Path(str(resources.files(package)))


def scenes_dir() -> Path:
    """The folder of the shipped scenes."""
    return _package_dir("hfmpc.scenes")


def shipped_scene(name: str) -> Path:
    """The shipped scene `name` (arena, structured3d, maze, ...), as a file path."""
    path = scenes_dir() / f"{name}.toml"
    if not path.is_file():
        shipped = sorted(p.stem for p in scenes_dir().glob("*.toml"))
        raise InputError("scene", name, f"is not a shipped scene (shipped: {', '.join(shipped)})")
    return path


def scene_argument(text: str) -> Path:
    """A scene named on a command line: a file path, or the name of a shipped scene (`arena`, `maze`, ...)."""
    path = Path(text)
    if path.exists() or path.suffix or len(path.parts) > 1:
        return path
    return shipped_scene(text)


def scene_flag(text: str) -> Path:
    """`scene_argument` as an argparse `type`: a bad name is reported by argparse with the reason."""
    try:
        return scene_argument(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def deploy_dir() -> Path:
    """The folder of the deploy profiles (Zenoh configs, router profiles, client credentials for loopback tests)."""
    return _package_dir("hfmpc.deploy")


def fields_dir() -> Path:
    """Where built fields are cached by default: `fields/` below the working directory."""
    return Path.cwd() / "fields"


def runs_dir() -> Path:
    """Where flight and bench folders go by default: `runs/` below the working directory."""
    return Path.cwd() / "runs"
