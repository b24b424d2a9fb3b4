"""Checks and normalises the numeric fields of a frozen config dataclass (PlannerConfig, IpcConfig): integers >= 1
stored as int, every other field a finite real > 0 (>= 0 where zero is allowed) stored as float."""
from __future__ import annotations

import math
import numbers
from dataclasses import fields

from hfmpc.common.errors import InputError


def normalise_numeric_fields(config: object, *, integers: tuple[str, ...], nonnegative: tuple[str, ...],
                             others: tuple[str, ...] = ()) -> None:
    """Raises InputError naming the first bad field; `config` is a frozen dataclass, set in place. Fields in
    `others` are not numbers and are checked by the caller."""
    for f in fields(config):
        if f.name in others:
            continue
        value = getattr(config, f.name)
        if f.name in integers:
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise InputError(f.name, value, "must be an integer")
            if value < 1:
                raise InputError(f.name, value, "must be >= 1")
            object.__setattr__(config, f.name, int(value))
            continue
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise InputError(f.name, value, "must be a number")
        if not math.isfinite(value):
            raise InputError(f.name, value, "must be finite")
        if f.name in nonnegative:
            if value < 0.0:
                raise InputError(f.name, value, "must be >= 0")
        elif value <= 0.0:
            raise InputError(f.name, value, "must be > 0")
        object.__setattr__(config, f.name, float(value))
