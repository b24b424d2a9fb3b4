"""Certified landings (docs/architecture.md, "Landing"): where a vehicle at rest may come down, and how it gets there.
Library only: no Zenoh.

- The descent column below a point p at rest is the vertical segment from p down to the floor. Its clearance is
  exact: to a box [lo, hi] the segment's distance is sqrt(d_xy² + d_z²) with d_xy the distance of p's (x, y) to
  the box's footprint and d_z = max(lo_z − p_z, floor_z − hi_z, 0); the clearance is the smallest of those minus
  the inflation r, and of p's horizontal margins to the inflated workspace walls. A column with clearance >= 0
  is certified: the high-level commander's straight-down land may fly it.
- Above an obstacle (a low box) the column is not clear. The landing then flies a leg first: a horizontal
  rest-to-rest move at the start's height to the nearest point whose column is clear by `leg_column_margin_m`. Candidates lie on rings
  (`search_step_m` apart, up to `search_radius_m`, `bearings` per ring), nearest first; each leg is certified by the
  validator's continuous-time check (`validate`: limits, inflated workspace, inflated obstacles) before it is
  taken. The leg's jerk profile is +J, −J, −J, +J along its direction for four equal phases τ: it travels 2Jτ³,
  peaks at speed Jτ² and acceleration Jτ, and ends at rest; τ is the smallest that keeps those within
  `limit_fraction` of the vehicle limits.
- No certified landing (no clear column within reach, or legs not allowed) is an answer too: the caller holds
  and says why.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.limits import VehicleLimits
from hfmpc.common.reference import at_rest
from hfmpc.common.trajectory import Segments
from hfmpc.common.validate import ValidatorConfig, ValidatorGeometry, landing_column_clearance, validate

_MAX_STAGE_S = 0.5          # a leg's phases are split into stages no longer than this (the validator's dt range)


@dataclass(frozen=True)
class LandingConfig:
    limits: VehicleLimits = field(default_factory=VehicleLimits)
    limit_fraction: float = 0.5     # a leg uses at most this fraction of v_max, a_max and j_max
    search_step_m: float = 0.1      # candidate landing points: rings this far apart ...
    search_radius_m: float = 2.0    # ... out to this distance ...
    bearings: int = 16              # ... with this many points per ring
    max_leg_checks: int = 24        # legs certified (nearest first) before giving up
    leg_column_margin_m: float = 0.05   # a leg ends above a column at least this clear (room to track the descent)

    def __post_init__(self) -> None:
        if not isinstance(self.limits, VehicleLimits):
            raise InputError("limits", self.limits, "must be a VehicleLimits")
        for name in ("limit_fraction", "search_step_m", "search_radius_m", "leg_column_margin_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
                    or value < 0.0 or (value == 0.0 and name != "leg_column_margin_m"):
                raise InputError(name, value, "must be a finite number > 0" if name != "leg_column_margin_m"
                                 else "must be a finite number >= 0")
        if self.limit_fraction > 1.0:
            raise InputError("limit_fraction", self.limit_fraction, "must be <= 1")
        for name in ("bearings", "max_leg_checks"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 1 <= value <= 4096:
                raise InputError(name, value, "must be an integer in [1, 4096]")


@dataclass(frozen=True, eq=False)
class Landing:
    """A certified landing from rest at `start_m`: the leg (None: straight down), then the column at its end."""
    start_m: np.ndarray             # (3,) at rest here when the landing begins
    touchdown_m: np.ndarray         # (3,) on the floor, below the end of the leg
    leg: Segments | None          # rest-to-rest horizontal move starting at t = 0 s
    column_clearance_m: float       # of the descent column, >= 0

    @property
    def kind(self) -> str:
        return "column" if self.leg is None else "leg"

    def describe(self) -> str:
        where = np.round(self.touchdown_m, 3).tolist()
        if self.leg is None:
            return f"straight down to {where} (column clearance {self.column_clearance_m:.3f} m)"
        return (f"a {float(np.linalg.norm(self.touchdown_m[:2] - self.start_m[:2])):.2f} m leg, then down to "
                f"{where} (column clearance {self.column_clearance_m:.3f} m)")


def column_clearance(points_m: np.ndarray, geometry: ValidatorGeometry, floor_z_m: float) -> np.ndarray:
    """Clearance (m; >= 0 certified) of the descent columns below points (..., 3) (module docstring)."""
    return landing_column_clearance(_points("points_m", points_m), geometry, _finite("floor_z_m", floor_z_m))


def leg_trajectory(start_m: np.ndarray, end_m: np.ndarray, limits: VehicleLimits, limit_fraction: float
                   ) -> Segments:
    """The rest-to-rest straight move from start to end (module docstring), starting at t = 0 s."""
    a, b = _points("start_m", start_m), _points("end_m", end_m)
    if a.shape != (3,) or b.shape != (3,):
        raise InputError("start_m", start_m, "start_m and end_m must be single points (3,)")
    delta = b - a
    distance = float(np.linalg.norm(delta))
    if distance == 0.0:
        raise InputError("end_m", end_m, "a leg needs an end point away from its start")
    v, acc, j = (limit_fraction * x for x in (limits.v_max_mps, limits.a_max_mps2, limits.j_max_mps3))
    tau = max((distance / (2.0 * j)) ** (1.0 / 3.0), math.sqrt(distance / (2.0 * acc)), distance / (2.0 * v))
    per_phase = max(1, math.ceil(tau / _MAX_STAGE_S))
    jerk = distance / (2.0 * tau ** 3) * delta / distance
    signs = np.repeat([1.0, -1.0, -1.0, 1.0], per_phase)
    return Segments.from_plan(at_rest(a), 0.0, tau / per_phase, signs[:, None] * jerk[None, :])


def certify_landing(geometry: ValidatorGeometry, start_m: np.ndarray, floor_z_m: float, *, legs: bool = True,
                    config: LandingConfig = LandingConfig()) -> tuple[Landing | None, str]:
    """(landing, '') from rest at `start_m`, or (None, why there is none). `legs`: a leg may precede the descent."""
    if not isinstance(geometry, ValidatorGeometry):
        raise InputError("geometry", type(geometry).__name__, "must be a ValidatorGeometry")
    if not isinstance(config, LandingConfig):
        raise InputError("config", type(config).__name__, "must be a LandingConfig")
    start = _points("start_m", start_m)
    if start.shape != (3,):
        raise InputError("start_m", start_m, "must be one point (3,)")
    floor = _finite("floor_z_m", floor_z_m)
    here = float(column_clearance(start, geometry, floor))
    touchdown = np.array([start[0], start[1], floor])
    if here >= 0.0:
        return Landing(start, touchdown, None, here), ""
    blocked = f"the column below {np.round(start, 3).tolist()} is blocked (clearance {here:.3f} m)"
    if not legs:
        return None, blocked
    radii = np.arange(1, int(config.search_radius_m / config.search_step_m + 1e-9) + 1) * config.search_step_m
    angles = np.arange(config.bearings) * (2.0 * math.pi / config.bearings)
    offsets = np.stack([np.outer(radii, np.cos(angles)), np.outer(radii, np.sin(angles)),
                        np.zeros((len(radii), len(angles)))], axis=-1).reshape(-1, 3)
    targets = start + offsets
    clear = column_clearance(targets, geometry, floor)
    order = [k for k in np.lexsort((-clear, np.repeat(radii, len(angles)))) if clear[k] >= config.leg_column_margin_m]
    validator = ValidatorConfig(limits=config.limits)
    for k in order[:config.max_leg_checks]:
        leg = leg_trajectory(start, targets[k], config.limits, config.limit_fraction)
        verdict = validate((leg.x0[0], 0.0, float(leg.dt_s[0]), leg.jerk), geometry, reference_state_at_t0=None,
                           now_s=0.0, config=validator)
        if verdict.accepted:
            return Landing(start, np.array([targets[k][0], targets[k][1], floor]), leg, float(clear[k])), ""
    tried = min(len(order), config.max_leg_checks)
    return None, (f"{blocked}, and no certified leg reaches a clear column within {config.search_radius_m:g} m "
                  f"({tried} legs tried)")


def _points(name: str, value: object) -> np.ndarray:
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(name, value, "must be numeric points (..., 3)") from None
    if p.ndim == 0 or p.shape[-1] != 3 or not np.isfinite(p).all():
        raise InputError(name, value, "must be finite points (..., 3)")
    return p


def _finite(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise InputError(name, value, "must be a finite number")
    return float(value)
