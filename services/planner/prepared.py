"""A plan made ahead (`PreparedPlan`): the planner node's next cycle takes it if its own inputs are bit for bit the
ones it was made from (the "Preparation" paragraph of `hfmpc.services.planner.node`)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hfmpc.services.planner.core import PlannerCore, PlanResult


@dataclass(frozen=True)
class PreparedPlan:
    """A plan made ahead for the cycle whose inputs are these (see the module docstring)."""
    core: PlannerCore                   # the goal and field it is for (a new goal makes a new core)
    t0_ns: int
    x0: np.ndarray
    prev_jerks: np.ndarray | None
    applied_jerk: np.ndarray | None
    result: PlanResult

    def serves(self, core: PlannerCore, t0_ns: int, x0: np.ndarray, prev_jerks: np.ndarray | None,
               applied_jerk: np.ndarray | None) -> bool:
        return (core is self.core and t0_ns == self.t0_ns and np.array_equal(x0, self.x0)
                and _same(prev_jerks, self.prev_jerks) and _same(applied_jerk, self.applied_jerk))


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
