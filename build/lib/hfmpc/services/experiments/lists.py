"""Index lists of the command line: `0,3,7`, `0-9`, or a mix such as `0-2,5`."""
from __future__ import annotations

from hfmpc.common.errors import InputError


def parse_index_list(text: str, *, field: str, count: int) -> list[int]:
    """Sorted, distinct indices in 0..count−1 from a list like `0,3,7` or `0-9` (ranges inclusive)."""
    if not isinstance(text, str) or not text.strip():
        raise InputError(field, text, "must be a list like 0,3,7 or 0-9")
    chosen: set[int] = set()
    for item in text.split(","):
        item = item.strip()
        low_text, dash, high_text = item.partition("-")
        try:
            low = int(low_text)
            high = int(high_text) if dash else low
        except ValueError:
            raise InputError(field, text, f"{item!r} is neither an index nor a range a-b") from None
        if low > high:
            raise InputError(field, text, f"range {item!r} runs backwards")
        if low < 0 or high >= count:
            raise InputError(field, text, f"indices must lie in 0..{count - 1}")
        chosen.update(range(low, high + 1))
    return sorted(chosen)
