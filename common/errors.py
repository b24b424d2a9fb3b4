"""The one error type for bad input: it names the offending field and value."""
from __future__ import annotations

import numpy as np


class InputError(ValueError):
    """Raised for any invalid user input (scene files, CLI arguments, messages, field files).

    The CLI turns it into a one-line message and exit status 2; services count and drop it.
    """

    def __init__(self, field: str, value: object, reason: str):
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"{field}={_short(value)}: {reason}")


def _short(value: object, limit: int = 120) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def describe(value: object) -> object:
    """Arrays by shape and dtype (error messages stay one line), anything else as itself."""
    if isinstance(value, np.ndarray):
        return f"array(shape={value.shape}, dtype={value.dtype})"
    return value
