"""Shared command-line values: X,Y,Z points."""
from __future__ import annotations

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.flags import parse_xyz


def test_three_numbers_make_a_point():
    assert np.array_equal(parse_xyz("--start", "1,-2.5,3e-1"), [1.0, -2.5, 0.3])


@pytest.mark.parametrize("text", ["1,2", "1,2,3,4", "a,b,c", "nan,0,1", "inf,0,0", ""])
def test_anything_else_names_the_flag(text):
    with pytest.raises(InputError) as info:
        parse_xyz("--initial", text)
    assert info.value.field == "--initial" and info.value.value == text
