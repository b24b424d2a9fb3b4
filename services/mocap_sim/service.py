"""One tick of mocap_sim without Zenoh: received datagrams into the simulated Crazyflie, physics up to now, one
motion-capture frame out, and the health the Status reports.

The link as the vehicle sees it: every external pose that arrives (the streamer forwards each mocap frame with
cflib's extpos) is matched to the frame it carries — by its float32 position, the oldest unanswered frame with
those values — and becomes a `LinkEvent` with its publish → arrival latency; every full-state setpoint becomes
one with its arrival time. `take_link_events()` hands them over (the process logs them for bench/runtime.py).
"""
from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass

import numpy as np

from hfmpc.common.counters import EventCounter
from hfmpc.common.errors import InputError
from hfmpc.common.messages import Pose
from hfmpc.services.mocap_sim.crtp import (ExternalPose, FullStateSetpoint, HighLevelLand, HighLevelStop,
                                     HighLevelTakeoff, NotifySetpointStop, PositionSetpoint, StopSetpoint,
                                     UnsupportedPacket)
from hfmpc.services.mocap_sim.mocap import MotionCapture
from hfmpc.services.mocap_sim.simulator import Simulator

PACKET_COUNTERS = {
    FullStateSetpoint: "packets_full_state", PositionSetpoint: "packets_position", StopSetpoint: "packets_stop",
    NotifySetpointStop: "packets_notify_stop", HighLevelTakeoff: "packets_hl_takeoff",
    HighLevelLand: "packets_hl_land", HighLevelStop: "packets_hl_stop", ExternalPose: "packets_ext_pose",
    UnsupportedPacket: "packets_unsupported",
}
DATAGRAM_SOURCE = "crtp/udp"        # what malformed-packet log lines name as the source
FRAMES_MATCHED = 64                 # published frames an external pose can still be matched to (~0.5 s)
LINK_EVENTS_KEPT = 4096             # events not yet taken beyond this are dropped (nobody is taking them)


@dataclass(frozen=True)
class LinkEvent:
    kind: str                       # "ext_pose" or "full_state"
    arrival_wall_ns: int            # when the datagram reached the simulated vehicle
    pose_seq: int = -1              # ext_pose: the frame it carries ...
    pose_stamp_ns: int = -1         # ... and that frame's publish stamp


def _frame_key(position_m: np.ndarray) -> tuple[float, ...]:
    """What an external pose carries of a frame: its position as float32 (cflib packs '<f')."""
    return tuple(np.asarray(position_m, dtype=np.float32).tolist())


class VehicleSim:
    """Simulator + motion capture, driven by the service loop (or a test) with explicit times.

    `counters` is where it counts packets, frames and malformed datagrams.
    """

    def __init__(self, simulator: Simulator, mocap: MotionCapture, counters: EventCounter, start_s: float):
        self.simulator = simulator
        self.mocap = mocap
        self._counters = counters
        self._start_s = start_s
        self._last_state = simulator.supervisor_state()
        self._reported_ignored = 0
        self._frames: OrderedDict[tuple[float, ...], deque[tuple[int, int]]] = OrderedDict()
        self._frames_kept = 0
        self._events: deque[LinkEvent] = deque(maxlen=LINK_EVENTS_KEPT)

    def tick(self, now_s: float, now_wall_ns: int, datagrams: list[tuple[float, bytes]]) -> Pose | None:
        """Apply `datagrams` ((arrival s, bytes), in arrival order), advance to now_s, return this frame's Pose.
        `now_wall_ns` is the wall clock at `now_s` (the arrival times are on the `now_s` clock)."""
        for arrival_s, data in datagrams:
            try:
                packet = self.simulator.receive(data, arrival_s)
            except InputError as exc:
                self._counters.malformed(DATAGRAM_SOURCE, exc)
                continue
            self._counters.increment(PACKET_COUNTERS[type(packet)])
            arrival_wall_ns = now_wall_ns - round((now_s - arrival_s) * 1e9)
            if isinstance(packet, ExternalPose):
                self._match(packet, arrival_wall_ns)
            elif isinstance(packet, FullStateSetpoint):
                self._events.append(LinkEvent("full_state", arrival_wall_ns))
        self.simulator.advance_to(now_s)
        state = self.simulator.supervisor_state()
        if state != self._last_state:
            self._counters.increment(f"entered_{state}")
            self._last_state = state
        ignored = self.simulator.firmware.ignored_after_cut
        if ignored > self._reported_ignored:
            self._counters.increment("packets_ignored_after_cut", ignored - self._reported_ignored)
            self._reported_ignored = ignored
        # the state is known up to the last whole physics step: a latency below one step rounds up to it
        capture_s = min(max(now_s - self.mocap.config.latency_s, self.simulator.truth_window_start_s),
                        self.simulator.t_s)
        capture_wall_ns = now_wall_ns - round((now_s - capture_s) * 1e9)
        pose = self.mocap.frame(self.simulator.truth_at(capture_s), capture_s - self._start_s, capture_wall_ns,
                                now_wall_ns)
        self._counters.increment("poses" if pose is not None else "poses_lost")
        if pose is not None:
            self._remember(pose)
        return pose

    def take_link_events(self) -> list[LinkEvent]:
        """The link events since the last call, in arrival order."""
        events = list(self._events)
        self._events.clear()
        return events

    def _remember(self, pose: Pose) -> None:
        self._frames.setdefault(_frame_key(pose.position_m), deque()).append((pose.seq, pose.stamp_ns))
        self._frames_kept += 1
        while self._frames_kept > FRAMES_MATCHED:
            key, oldest = next(iter(self._frames.items()))
            oldest.popleft()
            self._frames_kept -= 1
            if not oldest:
                del self._frames[key]

    def _match(self, packet: ExternalPose, arrival_wall_ns: int) -> None:
        key = _frame_key(packet.position_m)
        frames = self._frames.get(key)
        if not frames:
            self._counters.increment("ext_pose_unmatched")
            return
        seq, stamp_ns = frames.popleft()
        self._frames_kept -= 1
        if not frames:
            del self._frames[key]
        self._events.append(LinkEvent("ext_pose", arrival_wall_ns, seq, stamp_ns))

    def health(self) -> tuple[str, str]:
        """(Status.state, Status.fault) of the simulated vehicle."""
        state = self._last_state
        timings = self.simulator.config.timings
        if state == "level_out":
            return "degraded", f"firmware watchdog: level-out, no setpoint for > {timings.level_out_after_s} s"
        if state == "motors_off":
            return "degraded", f"firmware watchdog: motors off, no setpoint for > {timings.motors_off_after_s} s"
        if state == "locked":
            impact = self.simulator.vehicle.last_impact_mps
            return "fault", (f"locked: the watchdog cut the motors in flight and the vehicle hit the floor at "
                             f"{impact:.1f} m/s; restart mocap_sim")
        return "ok", ""

    @property
    def supervisor_state(self) -> str:
        return self._last_state
