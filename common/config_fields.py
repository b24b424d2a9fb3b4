"""Checks of a frozen config dataclass's numeric fields, shared by the configs in common (each names its fields)."""
from __future__ import annotations

import math
import numbers

from hfmpc.common.errors import InputError


def store_finite_nonnegative(config: object, names: tuple[str, ...]) -> None:
    """Each named field must be a finite real >= 0; it is stored back as float (`config` may be frozen)."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or value < 0.0:
            raise InputError(name, value, "must be a finite number >= 0")
        object.__setattr__(config, name, float(value))
