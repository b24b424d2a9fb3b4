"""Index lists (`--starts`, `--maze-starts`)."""
from __future__ import annotations

import pytest

from hfmpc.common.errors import InputError
from hfmpc.services.experiments.lists import parse_index_list


@pytest.mark.parametrize("text, expected", [
    ("0,3,7", [0, 3, 7]), ("0-9", list(range(10))), ("5, 0-2 ,1", [0, 1, 2, 5]), ("49", [49]), ("3-3", [3]),
])
def test_lists_parse(text, expected):
    assert parse_index_list(text, field="--starts", count=50) == expected


@pytest.mark.parametrize("text", ["", " ", "a", "1,,2", "3-1", "0-50", "50", "-1", "1-", "1.5", "0-2-4"])
def test_bad_lists_name_the_flag_and_value(text):
    with pytest.raises(InputError) as err:
        parse_index_list(text, field="--maze-starts", count=50)
    assert err.value.field == "--maze-starts" and err.value.value == text


