"""Validated float64 arrays of the planner's inputs: bad input raises InputError naming the field."""
from __future__ import annotations

import numpy as np

from hfmpc.common.errors import InputError


def finite_array(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """`value` as a new float64 array of `shape` (None: any length on that axis), every entry finite."""
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(name, value, "must be a numeric array") from None
    if array.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, array.shape)):
        raise InputError(name, array.shape, f"expected shape {tuple('any' if s is None else s for s in shape)}")
    if not np.all(np.isfinite(array)):
        raise InputError(name, value, "must be finite")
    return array
