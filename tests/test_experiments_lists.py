"""Index lists (`--starts`, `--maze-starts`) and the progress line."""
from __future__ import annotations

import io

import pytest

from common.errors import InputError
from services.experiments.lists import parse_index_list
from services.experiments.progress import ProgressBar, format_duration, progress_line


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


def test_format_duration():
    assert format_duration(0.4) == "00:00"
    assert format_duration(75) == "01:15"
    assert format_duration(3725) == "1:02:05"


def test_progress_line_counts_and_eta():
    line = progress_line("structured", 2, 8, 10.0)
    assert "2/8" in line and "elapsed 00:10" in line and "ETA 00:30" in line
    assert progress_line("x", 0, 8, 3.0).endswith("ETA --:--")
    assert progress_line("x", 8, 8, 3.0).count("#") == 24


def test_progress_bar_writes_one_updating_line():
    stream = io.StringIO()
    bar = ProgressBar("maze", 2, stream=stream)
    bar.advance("maze hf 0: success")
    bar.advance()
    bar.close()
    text = stream.getvalue()
    assert text.count("\r") == 3 and text.endswith("\n")
    assert "1/2" in text and "2/2" in text and "maze hf 0: success" in text
