"""Reading a TOML input file (vehicles file, events file) with the one error style of every bad input: the field
that named the file, the path, and why it cannot be read."""
from __future__ import annotations

import tomllib
from pathlib import Path

from hfmpc.common.errors import InputError


def read_toml(path: str | Path, field: str) -> dict:
    """The parsed document of `path`; InputError(field, path, why) when it cannot be read, is not UTF-8 text or is
    not valid TOML."""
    source = Path(path)
    try:
        return tomllib.loads(source.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(field, str(source), f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise InputError(field, str(source), f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(field, str(source), f"malformed TOML: {exc}") from None
