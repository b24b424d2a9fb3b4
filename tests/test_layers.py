"""The layer contracts of pyproject.toml ([tool.importlinter]), checked by import-linter on the installed package."""
from __future__ import annotations

import subprocess
import tomllib
import sys
from pathlib import Path

CHECKOUT = Path(__file__).resolve().parents[1]


def test_the_import_contracts_are_kept():
    lint = Path(sys.executable).with_name("lint-imports")
    result = subprocess.run([str(lint), "--no-cache"], cwd=CHECKOUT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def test_every_package_of_the_tree_is_in_the_wheel():
    packages = set(tomllib.loads((CHECKOUT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    tree = {"hfmpc." + ".".join(init.parent.relative_to(CHECKOUT).parts)
            for folder in ("common", "services", "scenes", "deploy") for init in (CHECKOUT / folder).rglob("__init__.py")}
    assert tree - packages == set(), "packages missing from pyproject.toml [tool.setuptools] packages"
