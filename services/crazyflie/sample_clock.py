"""The instant the streamer samples its reference at (`SampleClock`): monotonic time that follows the wall clock
slowly, and takes a large step of it at once."""
from __future__ import annotations

import math


class SampleClock:
    """The wall-clock instant the reference is sampled at: monotonic time plus an offset that follows the wall
    clock at most `slew` seconds per second. A small step of the wall clock (NTP) therefore never steps the
    setpoints: it is absorbed gradually, and while the two disagree by more than `STEP_S` plans stamped by the
    stepped clock are refused as stale or early by the buffer, so the vehicle brakes and holds. A step beyond
    `REANCHOR_S` (a clock set by hand, a host that booted with a wrong clock) would take hours to absorb, a hold
    for hours: the offset takes it at once instead, and says so (`take_reanchor`), so that the streamer can brake
    from its last setpoint in the new time base and take the plans stamped in it."""

    STEP_S = 0.05
    REANCHOR_S = 1.0

    def __init__(self, slew: float):
        self._slew = slew
        self._offset_ns: int | None = None
        self._last_s = -math.inf
        self._now_ns = 0
        self.stepped = False        # the wall clock is further than STEP_S from the sample clock
        self._reanchored_ns = 0     # the last step taken at once, not yet taken by the streamer

    def latest(self, now_wall_ns: int) -> int:
        return now_wall_ns if self._offset_ns is None else self._now_ns

    def take_reanchor(self) -> int:
        """The step (ns) the offset took at once since the last call (0: none)."""
        step, self._reanchored_ns = self._reanchored_ns, 0
        return step

    def at(self, now_s: float, now_wall_ns: int) -> int:
        """The sample instant (wall clock ns) of monotonic `now_s`; the offset moves only when time advances."""
        mono_ns = round(now_s * 1e9)
        if self._offset_ns is None:
            self._offset_ns = now_wall_ns - mono_ns
        elif now_s > self._last_s:
            error_ns = now_wall_ns - (mono_ns + self._offset_ns)
            if abs(error_ns) > self.REANCHOR_S * 1e9:
                self._offset_ns += error_ns
                self._reanchored_ns += error_ns
                error_ns = 0
            limit_ns = round(self._slew * (now_s - self._last_s) * 1e9)
            self._offset_ns += max(-limit_ns, min(limit_ns, error_ns))
            self.stepped = abs(error_ns) > self.STEP_S * 1e9
        if now_s >= self._last_s:
            self._last_s = now_s
            self._now_ns = mono_ns + self._offset_ns
        return self._now_ns
