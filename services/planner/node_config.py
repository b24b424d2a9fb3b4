"""The planner node's settings (`PlannerNodeConfig`): the MPC, the vehicle limits, the success rule, and how long
poses, the reference and unanswered candidates are kept (`hfmpc.services.planner.node`)."""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

from hfmpc.common.errors import InputError
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.metrics import SuccessRule
from hfmpc.services.planner.config import PlannerConfig


@dataclass(frozen=True)
class PlannerNodeConfig:
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    limits: VehicleLimits = field(default_factory=VehicleLimits)
    success: SuccessRule = field(default_factory=SuccessRule)   # mission complete: this rule on the reference
    mocap_stale_s: float = 0.25         # no candidates while the latest pose is older than this (docs/architecture.md)
    history_s: float = 2.0              # reference kept behind the newest accepted plan's start
    candidates_kept: int = 8            # candidates a late answer is still matched to (bookkeeping)

    def __post_init__(self) -> None:
        for name, kind in (("planner", PlannerConfig), ("limits", VehicleLimits), ("success", SuccessRule)):
            if not isinstance(getattr(self, name), kind):
                raise InputError(name, getattr(self, name), f"must be a {kind.__name__}")
        for name in ("mocap_stale_s", "history_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
                    or value <= 0.0:
                raise InputError(name, value, "must be a finite number > 0")
            object.__setattr__(self, name, float(value))
        # Poses up to mocap_stale_s old are compared with the reference at their capture time: it must be kept.
        needed_s = self.mocap_stale_s + self.planner.period_s
        if self.history_s <= needed_s:
            raise InputError("history_s", self.history_s, f"must exceed mocap_stale_s + one period = {needed_s} s")
        if isinstance(self.candidates_kept, bool) or not isinstance(self.candidates_kept, numbers.Integral) \
                or self.candidates_kept < 1:
            raise InputError("candidates_kept", self.candidates_kept, "must be an integer >= 1")
        for name, value, seconds in (("planner.dt_s", self.planner.dt_s, self.planner.dt_s),
                                     ("planner.rate_hz", self.planner.rate_hz, self.planner.period_s)):
            if abs(round(seconds * 1e9) - seconds * 1e9) > 1e-3:
                raise InputError(name, value, f"{seconds} s is not a whole number of nanoseconds (plans start on a "
                                              f"ns grid)")

    @property
    def dt_ns(self) -> int:
        return round(self.planner.dt_s * 1e9)

    @property
    def period_ns(self) -> int:
        return round(self.planner.period_s * 1e9)
