"""PlannerConfig: bad values name their field, cross-field rules, number normalisation."""
import pytest

from hfmpc.common.errors import InputError
from hfmpc.services.planner.config import PlannerConfig


@pytest.mark.parametrize("field, value", [
    ("q_par", -1.0), ("dt_s", 0.0), ("trust_region_m", float("nan")), ("cruise_speed_mps", float("inf")),
    ("obstacle_slots", 0), ("obstacle_slots", 2.5), ("horizon_stages", True), ("q_perp", "4"),
    ("osqp_time_limit_s", -0.1), ("limit_margin_fraction", 0.6),
])
def test_bad_values_name_the_field(field, value):
    with pytest.raises(InputError) as err:
        PlannerConfig(**{field: value})
    assert err.value.field == field


def test_cross_field_rules():
    with pytest.raises(InputError) as err:
        PlannerConfig(committed_stages=12)
    assert err.value.field == "committed_stages"
    with pytest.raises(InputError, match="replanning period"):
        PlannerConfig(committed_stages=3)                # 3 × 0.05 s is not the 0.1 s period
    with pytest.raises(InputError) as err:
        PlannerConfig(speed_floor_mps=1.0)
    assert err.value.field == "speed_floor_mps"


def test_zero_weight_allowed_and_ints_normalised():
    c = PlannerConfig(q_j=0, rate_hz=20, committed_stages=1)
    assert c.q_j == 0.0 and isinstance(c.q_j, float)
    assert c.period_s == pytest.approx(0.05)
