"""Passage class (docs/reference.md `[[passage]]`): which designated openings a trajectory passes through, in order.

A trajectory crosses a passage when its position enters the passage's box. Positions are sampled so that
consecutive samples are at most `spacing_m` apart along the path (bounded by the segment's maximum speed), which
cannot miss a box thicker than `spacing_m` in the direction of travel — shipped passage boxes are ≥ 0.3 m thick.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from hfmpc.common.scene import Passage
from hfmpc.common.trajectory import Segments


def passages_crossed(traj: Segments, passages: Sequence[Passage], spacing_m: float = 0.01) -> list[str]:
    """Names of the passages the trajectory enters, ordered by the time of first entry."""
    if not passages:
        return []
    speed = traj.max_speed_mps()
    samples = np.maximum(2, np.ceil(speed * traj.dt_s / spacing_m).astype(np.int64) + 1)
    t = np.concatenate([t0 + np.linspace(0.0, dt, k) for t0, dt, k in zip(traj.t0_s, traj.dt_s, samples)])
    t = np.minimum(t, traj.end_s)
    p = traj.sample(t)[0]
    first_entry = []
    for passage in passages:
        inside = np.all((p >= passage.box_min) & (p <= passage.box_max), axis=1)
        if inside.any():
            first_entry.append((float(t[np.argmax(inside)]), passage.name))
    return [name for _, name in sorted(first_entry)]
