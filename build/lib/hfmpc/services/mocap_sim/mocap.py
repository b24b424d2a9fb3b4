"""Simulated motion capture: frames at a fixed rate, each a noisy view of the vehicle `latency_s` in the past,
some of them lost (independent dropouts with a probability, plus scheduled blackouts).

Noise: Gaussian on position (m, per axis), a random small rotation on orientation (rad, per axis, applied in the
body frame) and Gaussian on velocity (m/s, per axis): the velocity a tracking system's filter reports.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from hfmpc.common.errors import InputError
from hfmpc.common.messages import Pose
from hfmpc.services.mocap_sim.simulator import TruthSample


@dataclass(frozen=True)
class MocapConfig:
    rate_hz: float = 120.0
    position_noise_m: float = 0.0005
    orientation_noise_rad: float = 0.002
    velocity_noise_mps: float = 0.005
    latency_s: float = 0.004
    dropout_probability: float = 0.0
    blackouts: tuple[tuple[float, float], ...] = ()     # (start, duration) in s since the simulation start
    seed: int = 0

    def __post_init__(self) -> None:
        _number(self, "rate_hz", lo=1.0, hi=1000.0)
        for name in ("position_noise_m", "orientation_noise_rad", "velocity_noise_mps"):
            _number(self, name, lo=0.0, hi=1.0)
        _number(self, "latency_s", lo=0.0, hi=0.25)
        _number(self, "dropout_probability", lo=0.0, hi=1.0)
        if not isinstance(self.blackouts, tuple):
            raise InputError("blackouts", self.blackouts, "must be a tuple of (start_s, duration_s) pairs")
        for i, window in enumerate(self.blackouts):
            if not (isinstance(window, tuple) and len(window) == 2
                    and all(isinstance(v, (int, float)) and math.isfinite(v) for v in window)
                    and window[0] >= 0.0 and window[1] > 0.0):
                raise InputError(f"blackouts[{i}]", window, "must be (start_s >= 0, duration_s > 0)")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InputError("seed", self.seed, "must be an integer >= 0")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


def _number(obj: object, name: str, lo: float, hi: float) -> None:
    value = getattr(obj, name)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or not lo <= value <= hi:
        raise InputError(name, value, f"must be a number in [{lo}, {hi}]")


class MotionCapture:
    """Turns truth samples into Pose messages (or None for a lost frame)."""

    def __init__(self, config: MocapConfig = MocapConfig()):
        if not isinstance(config, MocapConfig):
            raise InputError("config", config, "must be a MocapConfig")
        self.config = config
        self._rng = np.random.default_rng(config.seed)
        self._seq = 0

    def frame(self, truth: TruthSample, capture_since_start_s: float, capture_ns: int, stamp_ns: int
              ) -> Pose | None:
        """The next frame: a noisy view of `truth` captured at wall time capture_ns (that long after the simulation
        start) and published at stamp_ns, or None when it is lost. `seq` counts frames, lost ones included."""
        seq = self._seq
        self._seq += 1
        if self._lost(capture_since_start_s):
            return None
        c, rng = self.config, self._rng
        turn = Rotation.from_rotvec(rng.normal(0.0, c.orientation_noise_rad, 3))
        orientation = (Rotation.from_quat(truth.orientation_xyzw) * turn).as_quat()
        return Pose(stamp_ns=stamp_ns, seq=seq, capture_ns=capture_ns,
                    position_m=truth.position_m + rng.normal(0.0, c.position_noise_m, 3),
                    orientation_xyzw=orientation / np.linalg.norm(orientation),
                    velocity_mps=truth.velocity_mps + rng.normal(0.0, c.velocity_noise_mps, 3))

    def _lost(self, capture_since_start_s: float) -> bool:
        for start, duration in self.config.blackouts:
            if start <= capture_since_start_s < start + duration:
                return True
        return self.config.dropout_probability > 0.0 and self._rng.random() < self.config.dropout_probability
