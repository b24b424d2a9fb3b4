"""The package as a user installs it: a non-editable wheel built from this checkout, installed into a fresh venv and
run from outside the checkout. The fresh venv borrows the project venv's dependencies through one .pth line, so the
test needs no network; `hfmpc` itself comes from the wheel alone (checked through `hfmpc.__file__`)."""
from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

CHECKOUT = Path(__file__).resolve().parents[1]
OUTSIDE_THE_SOURCE = (".git", ".venv", "build", "fields", "runs", "out", "*.egg-info", "__pycache__", ".pytest_cache",
                      ".hypothesis")


def _run(command: list[str], cwd: Path, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in {"PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV"}}
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s)
    assert result.returncode == 0, f"{command} exited {result.returncode}:\n{result.stdout[-2000:]}\n{result.stderr[-4000:]}"
    return result


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The bin/ folder of a fresh venv holding only the wheel of this checkout."""
    root = tmp_path_factory.mktemp("wheel")
    source = root / "source"                        # setuptools writes build/ into the tree it builds
    shutil.copytree(CHECKOUT, source, ignore=shutil.ignore_patterns(*OUTSIDE_THE_SOURCE))
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(root / "dist"),
          str(source)], cwd=root)
    (wheel,) = (root / "dist").glob("hfmpc-*.whl")
    venv = root / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], cwd=root)
    purelib = Path(sysconfig.get_path("purelib", vars={"base": str(venv), "platbase": str(venv)}))
    (purelib / "project_dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    _run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], cwd=root)
    return venv / "bin"


@pytest.fixture()
def outside(tmp_path) -> Path:
    assert CHECKOUT not in tmp_path.parents
    return tmp_path


def test_the_package_comes_from_the_wheel(installed, outside):
    where = _run([str(installed / "python"), "-c", "import hfmpc; print(hfmpc.__file__)"], cwd=outside).stdout
    assert Path(where.strip()).is_relative_to(installed.parent), where


def test_scene_check_and_field_build_run_from_the_wheel(installed, outside):
    hfmpc = str(installed / "hfmpc")
    assert "structured3d" in _run([hfmpc, "scene", "check", "structured3d"], cwd=outside).stdout
    _run([hfmpc, "field", "build", "arena", "--method", "harmonic", "--out", "arena.npz"], cwd=outside)
    assert json.loads(_run([hfmpc, "field", "info", "arena.npz"], cwd=outside).stdout)["method"] == "harmonic"


# Slow (about 45 s, most of it compiling the planner's kernels afresh for the installed copy): the episode itself
# runs in the default suite from the checkout (test_episode.py).
@pytest.mark.slow
def test_an_episode_runs_from_the_wheel(installed, outside):
    hfmpc = str(installed / "hfmpc")
    _run([hfmpc, "field", "build", "arena", "--method", "harmonic", "--out", "arena.npz"], cwd=outside)
    _run([hfmpc, "sim", "arena", "--method", "hf", "--field", "arena.npz", "--json", "episode.json"], cwd=outside)
    assert json.loads((outside / "episode.json").read_text())["outcome"] == "success"


# Slow (about 50 s): the flight itself runs in the default suite from the checkout (test_flight_process.py); the
# wheel's scene check, field build and episode above already prove the installed package whole.
@pytest.mark.slow
@pytest.mark.process
def test_one_flight_of_the_main_job_runs_from_the_wheel(installed, outside):
    _run([str(installed / "hfmpc"), "fly", "--log", "run"], cwd=outside, timeout_s=240.0)
    summary = json.loads((outside / "run" / "summary.json").read_text())
    assert summary["success"] and summary["missions_completed"] >= 1
    assert (outside / "fields" / "arena.harmonic.npz").is_file() and (outside / "run" / "flight.mcap").is_file()
