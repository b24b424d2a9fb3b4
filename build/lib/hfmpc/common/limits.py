"""Vehicle motion limits (paper Table I): Euclidean bounds on speed, acceleration and jerk."""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from hfmpc.common.errors import InputError


@dataclass(frozen=True)
class VehicleLimits:
    v_max_mps: float = 1.4
    a_max_mps2: float = 2.5
    j_max_mps3: float = 6.0

    def __post_init__(self) -> None:
        for name in ("v_max_mps", "a_max_mps2", "j_max_mps3"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise InputError(name, value, "must be a number")
            if not math.isfinite(value) or value <= 0.0:
                raise InputError(name, value, "must be finite and > 0")
            object.__setattr__(self, name, float(value))
