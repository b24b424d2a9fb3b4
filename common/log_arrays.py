"""Array views of a recorded flight (`hfmpc.common.mcap_log`): the poses and the accepted plans of one vehicle as
numpy arrays, one row per message in file order, optionally only what a service's inbound gate admits."""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.mcap_log import messages_on
from hfmpc.common.messages import Pose, Trajectory
from hfmpc.common.topics import DEFAULT_VEHICLE, render


@dataclass(frozen=True, eq=False)
class PoseLog:
    """The recorded poses of one vehicle, one row per message (in file order)."""
    log_ns: np.ndarray              # (M,) int64 receive time
    stamp_ns: np.ndarray            # (M,) int64
    capture_ns: np.ndarray          # (M,) int64
    seq: np.ndarray                 # (M,) int64
    position_m: np.ndarray          # (M, 3)
    orientation_xyzw: np.ndarray    # (M, 4)
    velocity_mps: np.ndarray        # (M, 3)
    messages: tuple[Pose, ...]

    def __len__(self) -> int:
        return len(self.log_ns)

    def subset(self, keep: np.ndarray) -> PoseLog:
        """The rows where `keep` (M,) bool is true."""
        return _subset(self, keep)


def poses(path: str | os.PathLike, vehicle: str = DEFAULT_VEHICLE, gate: Any = None) -> PoseLog:
    rows = messages_on(path, render("pose", vehicle=vehicle), Pose, gate)
    msgs = [m for _t, m in rows]
    return PoseLog(
        log_ns=np.array([t for t, _m in rows], dtype=np.int64),
        stamp_ns=np.array([m.stamp_ns for m in msgs], dtype=np.int64),
        capture_ns=np.array([m.capture_ns for m in msgs], dtype=np.int64),
        seq=np.array([m.seq for m in msgs], dtype=np.int64),
        position_m=np.array([m.position_m for m in msgs]).reshape(-1, 3),
        orientation_xyzw=np.array([m.orientation_xyzw for m in msgs]).reshape(-1, 4),
        velocity_mps=np.array([m.velocity_mps for m in msgs]).reshape(-1, 3),
        messages=tuple(msgs),
    )


@dataclass(frozen=True, eq=False)
class PlanLog:
    """The accepted plans of one vehicle (validator/accepted), one row per plan (in file order)."""
    log_ns: np.ndarray              # (K,) int64 receive time
    plan_id: np.ndarray             # (K,) int64
    epoch_ns: np.ndarray            # (K,) int64
    t0_ns: np.ndarray               # (K,) int64
    dt_s: np.ndarray                # (K,)
    committed_stages: np.ndarray    # (K,) int64
    x0: np.ndarray                  # (K, 9) start state [p, v, a]
    jerk_mps3: tuple[np.ndarray, ...]   # K arrays (N_k, 3): horizons may differ in length
    messages: tuple[Trajectory, ...]

    def __len__(self) -> int:
        return len(self.log_ns)

    def subset(self, keep: np.ndarray) -> PlanLog:
        """The rows where `keep` (K,) bool is true."""
        return _subset(self, keep)


def _subset(log: Any, keep: np.ndarray) -> Any:
    keep = np.asarray(keep, dtype=bool)
    if keep.shape != (len(log),):
        raise InputError("keep", keep.shape, f"must be ({len(log)},) booleans")
    values = {}
    for f in dataclasses.fields(log):
        value = getattr(log, f.name)
        values[f.name] = value[keep] if isinstance(value, np.ndarray) else tuple(
            v for v, k in zip(value, keep) if k)
    return type(log)(**values)


def accepted_plans(path: str | os.PathLike, vehicle: str = DEFAULT_VEHICLE, gate: Any = None) -> PlanLog:
    rows = messages_on(path, render("accepted", vehicle=vehicle), Trajectory, gate)
    msgs = tuple(m for _t, m in rows)
    return PlanLog(
        log_ns=np.array([t for t, _m in rows], dtype=np.int64),
        plan_id=np.array([m.plan_id for m in msgs], dtype=np.int64),
        epoch_ns=np.array([m.epoch_ns for m in msgs], dtype=np.int64),
        t0_ns=np.array([m.t0_ns for m in msgs], dtype=np.int64),
        dt_s=np.array([m.dt_s for m in msgs], dtype=np.float64),
        committed_stages=np.array([m.committed_stages for m in msgs], dtype=np.int64),
        x0=np.array([m.x0 for m in msgs]).reshape(-1, 9),
        jerk_mps3=tuple(m.jerk_mps3 for m in msgs),
        messages=msgs,
    )
