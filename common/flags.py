"""Parsing of command-line values shared by the services and the CLI, with errors naming the flag."""
from __future__ import annotations

import math

import numpy as np

from hfmpc.common.errors import InputError


def parse_xyz(flag: str, text: str) -> np.ndarray:
    """`X,Y,Z` as a (3,) float64 array of finite numbers; InputError naming `flag` otherwise."""
    try:
        values = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise InputError(flag, text, "expected X,Y,Z (three numbers)") from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise InputError(flag, text, "expected X,Y,Z (three finite numbers)")
    return np.array(values)


def xyz_type(what: str):
    """An argparse `type` for `X,Y,Z` in m: the array, or argparse's one-line error naming `what`."""
    import argparse

    def parse(text: str) -> np.ndarray:
        try:
            return parse_xyz(what, text)
        except InputError as exc:
            raise argparse.ArgumentTypeError(f"{what} {text!r}: {exc.reason} in m") from None
    return parse
