"""PlannerConfig: paper Table I and docs/methods.md defaults; bad values name their field."""
import pytest

from hfmpc.common.errors import InputError
from hfmpc.services.planner.config import PlannerConfig


def test_defaults_are_table_one_and_spec():
    c = PlannerConfig()
    assert (c.horizon_stages, c.dt_s, c.rate_hz, c.committed_stages) == (12, 0.05, 10.0, 2)
    assert (c.q_par, c.q_perp, c.q_a, c.q_j, c.q_dj) == (8.0, 4.0, 0.15, 0.04, 0.12)
    assert (c.q_vN, c.q_aN, c.q_pN) == (2.0, 0.5, 3.0)
    assert (c.cruise_speed_mps, c.speed_floor_mps, c.terminal_ramp_m) == (0.95, 0.18, 0.75)
    assert (c.trust_region_m, c.replan_threshold_m) == (0.3, 0.15)
    assert 6 <= c.obstacle_slots <= 8
    assert c.period_s == pytest.approx(0.1)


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
