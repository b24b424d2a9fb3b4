"""hfmpc.services.experiments.stats against hand-computed cases and a slow pure-Python type-7 quantile."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.services.experiments.stats import paired_differences, percentiles, quartiles


def reference_quantile(values: list[float], p: float) -> float:
    """Hyndman–Fan type 7, written out: the value at fractional rank (n − 1)·p of the sorted sample."""
    ordered = sorted(values)
    rank = (len(ordered) - 1) * p
    low = math.floor(rank)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (rank - low) * (ordered[high] - ordered[low])


def test_quartiles_of_four_values_by_hand():
    q = quartiles([4.0, 1.0, 3.0, 2.0])
    assert q == {"n": 4, "median": 2.5, "q1": 1.75, "q3": 3.25}


def test_quartiles_of_one_value_and_of_none():
    assert quartiles([0.7]) == {"n": 1, "median": 0.7, "q1": 0.7, "q3": 0.7}
    assert quartiles([]) == {"n": 0, "median": None, "q1": None, "q3": None}


@pytest.mark.parametrize("n", [2, 3, 7, 27, 50])
def test_quartiles_match_the_reference(n):
    values = np.random.default_rng(n).normal(size=n).tolist()
    q = quartiles(values)
    for key, p in (("q1", 0.25), ("median", 0.5), ("q3", 0.75)):
        assert q[key] == pytest.approx(reference_quantile(values, p), abs=1e-12)


def test_paired_differences_by_hand():
    d = paired_differences([3.0, 5.0, 7.0, 1.0], [1.0, 5.0, 4.0, 2.0])
    # Δ = [2, 0, 3, −1]; sorted [−1, 0, 2, 3]: median 1, Q1 at rank 0.75 → −0.25, Q3 at rank 2.25 → 2.25.
    assert d["differences"] == [2.0, 0.0, 3.0, -1.0]
    assert (d["n"], d["median"], d["q1"], d["q3"]) == (4, 1.0, -0.25, 2.25)
    assert d["fraction"] == {"positive": 0.5, "negative": 0.25, "zero": 0.25}


def test_paired_differences_all_of_one_sign():
    d = paired_differences([0.3, 0.31, 0.29], [0.1, 0.1, 0.1])
    assert d["fraction"]["positive"] == 1.0 and d["fraction"]["negative"] == 0.0
    assert d["median"] == pytest.approx(0.2)


def test_paired_differences_of_no_pairs():
    d = paired_differences([], [])
    assert d["n"] == 0 and d["median"] is None and math.isnan(d["fraction"]["positive"])


def test_paired_differences_reject_unpaired_and_nonfinite_input():
    with pytest.raises(InputError) as err:
        paired_differences([1.0, 2.0], [1.0])
    assert err.value.field == "b"
    with pytest.raises(InputError) as err:
        paired_differences([1.0, float("nan")], [1.0, 2.0])
    assert err.value.field == "a"
    with pytest.raises(InputError):
        quartiles(["x"])


def test_percentiles_of_1_to_100():
    p = percentiles(np.arange(1.0, 101.0))
    assert p["median"] == 50.5 and p["max"] == 100.0
    assert p["p95"] == pytest.approx(reference_quantile(list(range(1, 101)), 0.95))
    assert p["p99"] == pytest.approx(99.01)
    with pytest.raises(InputError):
        percentiles([])
