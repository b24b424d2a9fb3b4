"""The two ways setpoints leave the streamer, both through cflib:

- `SimBackend`: cflib's `Commander`, `HighLevelCommander` and `Extpos` write their packets into cflib's UDP link
  driver (`UdpDriver`, one CRTP packet per datagram) toward mocap_sim. `Crazyflie().open_link()` never returns
  against a peer that does not speak the firmware's connection protocol, so a `LinkCrazyflie` stands in for the
  Crazyflie object: the part of it those classes use (`send_packet`, `add_port_callback`, `loc`), over the driver.
  Motion-capture poses go out with `extpos.send_extpose`, as on the radio.
- `RadioBackend`: a real Crazyflie through `SyncCrazyflie` on a radio URI: Kalman estimator and Mellinger
  controller selected, motion-capture poses forwarded with `extpos.send_extpose`, the estimator's position
  variances watched until they settle (Bitcraze's `wait_for_position_estimator` criterion), the vehicle armed.

Both offer the same operations to the streamer's flight sequence: takeoff, full-state setpoints, hand-back
(`send_notify_setpoint_stop`), land, stop.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import cflib.crtp
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.commander import Commander
from cflib.crazyflie.extpos import Extpos
from cflib.crazyflie.high_level_commander import HighLevelCommander
from cflib.crazyflie.localization import Localization
from cflib.crazyflie.log import LogConfig
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie
from cflib.crtp.udpdriver import UdpDriver

from hfmpc.common.errors import InputError
from hfmpc.common.messages import Pose, Setpoint
from hfmpc.services.crazyflie.setpoints import full_state_arguments

BACKENDS = ("sim", "radio")
DEFAULT_URIS = {"sim": "udp://127.0.0.1:19850", "radio": "radio://0/80/2M/E7E7E7E7E7"}

# Firmware parameters set on connect (radio): Kalman estimator (2), Mellinger controller (2, the one that uses
# the full-state feed-forward), high-level commander on, and how much the estimator trusts the mocap attitude.
RADIO_PARAMETERS = (("stabilizer.estimator", "2"), ("stabilizer.controller", "2"), ("commander.enHighLevel", "1"),
                    ("locSrv.extQuatStdDev", "0.008"))
VARIANCE_VARIABLES = ("kalman.varPX", "kalman.varPY", "kalman.varPZ")
VARIANCE_WINDOW = 10            # samples ...
VARIANCE_SPREAD = 0.001         # ... whose max − min must stay below this for every axis (Bitcraze's criterion)
VARIANCE_PERIOD_MS = 100
# After notify-setpoint-stop the last setpoint stays valid this long, so the high-level land that follows takes
# over before the firmware would cut the motors.
HAND_BACK_VALID_MS = 100


class LinkError(RuntimeError):
    """The link to the vehicle cannot be opened or broke."""


class Backend(Protocol):
    name: str

    def connect(self) -> None: ...
    def estimator_ready(self) -> bool: ...
    def forward_pose(self, pose: Pose) -> None: ...
    def takeoff(self, height_m: float, duration_s: float) -> None: ...
    def send(self, setpoint: Setpoint) -> None: ...
    def hand_back(self) -> None: ...
    def land(self, height_m: float, duration_s: float) -> None: ...
    def stop_motors(self) -> None: ...
    def close(self) -> None: ...
    @property
    def link_fault(self) -> str: ...


def check_uri(backend: str, uri: str) -> str:
    if backend not in BACKENDS:
        raise InputError("--backend", backend, f"must be one of {', '.join(BACKENDS)}")
    scheme = DEFAULT_URIS[backend].split("://")[0]
    if not isinstance(uri, str) or not uri.startswith(f"{scheme}://"):
        raise InputError("--uri", uri, f"the {backend} backend needs a {scheme}:// URI")
    return uri


class _LinkFaults:
    """Link errors reported by cflib threads: counted; the last one is the backend's fault while it is recent."""

    RECENT_S = 2.0

    def __init__(self, counters: Any, clock: Callable[[], float] = time.monotonic):
        self._counters = counters
        self._clock = clock
        self._lock = threading.Lock()
        self._last = ""
        self._last_s = -float("inf")

    def report(self, message: str) -> None:
        self._counters.increment("link_errors")
        text = str(message).strip()
        with self._lock:
            self._last = text.splitlines()[0][:300] if text else "link error"
            self._last_s = self._clock()

    @property
    def last(self) -> str:
        with self._lock:
            return self._last if self._clock() - self._last_s <= self.RECENT_S else ""


class LinkCrazyflie:
    """What cflib's Commander, HighLevelCommander, Localization and Extpos use of a `Crazyflie`, over a bare link
    driver. Packets are sent one at a time (the streamer's tick and its pose forwarder share the link), as
    `Crazyflie.send_packet` does. Nothing is read back from the simulator: port callbacks are accepted (Localization
    registers one) and never called."""

    def __init__(self, driver: Any):
        self._driver = driver
        self._send_lock = threading.Lock()
        self.loc = Localization(self)
        self.extpos = Extpos(self)
        self.commander = Commander(self)
        self.high_level_commander = HighLevelCommander(self)

    def send_packet(self, packet: Any) -> None:
        with self._send_lock:
            self._driver.send_packet(packet)

    def add_port_callback(self, _port: int, _callback: Callable[[Any], None]) -> None:
        """Incoming packets are never read from the simulator's link: nothing to route."""


class _CflibCommands:
    """What both backends send, through cflib's own classes on `self._cf` (a cflib Crazyflie, or LinkCrazyflie
    on the simulator's UDP link): the same packets either way. The simulated vehicle knows its state exactly; it
    times the link with the forwarded poses."""
    _cf: Any

    def forward_pose(self, pose: Pose) -> None:
        x, y, z = (float(v) for v in pose.position_m)
        qx, qy, qz, qw = (float(v) for v in pose.orientation_xyzw)
        self._cf.extpos.send_extpose(x, y, z, qx, qy, qz, qw)

    def takeoff(self, height_m: float, duration_s: float) -> None:
        self._cf.high_level_commander.takeoff(height_m, duration_s)

    def send(self, setpoint: Setpoint) -> None:
        self._cf.commander.send_full_state_setpoint(**full_state_arguments(setpoint))

    def hand_back(self) -> None:
        self._cf.commander.send_notify_setpoint_stop(HAND_BACK_VALID_MS)

    def land(self, height_m: float, duration_s: float) -> None:
        self._cf.high_level_commander.land(height_m, duration_s)

    def stop_motors(self) -> None:
        self._cf.high_level_commander.stop()


class SimBackend(_CflibCommands):
    name = "sim"

    def __init__(self, uri: str, counters: Any, link: Any = None):
        """`link`: cflib's UdpDriver unless given another CRTP link driver (connect(uri, stats_cb, error_cb),
        send_packet(packet), close()), e.g. one that hands the packets to an in-process simulator."""
        self.uri = check_uri("sim", uri)
        self._faults = _LinkFaults(counters)
        self._driver = UdpDriver() if link is None else link
        self._cf = LinkCrazyflie(self._driver)
        self._connected = False

    @property
    def link_fault(self) -> str:
        return self._faults.last

    def connect(self) -> None:
        self._driver.connect(self.uri, None, self._faults.report)
        self._connected = True

    def estimator_ready(self) -> bool:
        return True                     # the simulated vehicle knows its state exactly

    def close(self) -> None:
        if self._connected:
            self._driver.close()
            self._connected = False


class EstimatorMonitor:
    """Kalman position variances (from a cflib log callback thread) → settled or not."""

    def __init__(self, window: int = VARIANCE_WINDOW, spread: float = VARIANCE_SPREAD):
        self._lock = threading.Lock()
        self._history = {name: deque(maxlen=window) for name in VARIANCE_VARIABLES}
        self._spread = spread

    def on_log_data(self, _timestamp: int, data: dict, _log_config: Any) -> None:
        with self._lock:
            for name, history in self._history.items():
                if name in data:
                    history.append(float(data[name]))

    def settled(self) -> bool:
        with self._lock:
            return all(len(h) == h.maxlen and max(h) - min(h) < self._spread for h in self._history.values())

    def reset(self) -> None:
        with self._lock:
            for history in self._history.values():
                history.clear()


class RadioBackend(_CflibCommands):
    name = "radio"

    def __init__(self, uri: str, counters: Any, *, cache_dir: str | None = None,
                 sync_factory: Callable[..., Any] = SyncCrazyflie, crazyflie_factory: Callable[..., Any] = Crazyflie,
                 log_config_factory: Callable[..., Any] = LogConfig,
                 init_drivers: Callable[[], None] = cflib.crtp.init_drivers,
                 sleep: Callable[[float], None] = time.sleep):
        """The factories are cflib's classes; tests pass MagicMock(spec=...) stand-ins (no radio here)."""
        self.uri = check_uri("radio", uri)
        self._faults = _LinkFaults(counters)
        self._sync_factory = sync_factory
        self._crazyflie_factory = crazyflie_factory
        self._log_config_factory = log_config_factory
        self._init_drivers = init_drivers
        self._cache_dir = cache_dir
        self._sleep = sleep
        self._estimator = EstimatorMonitor()
        self._scf: Any = None
        self._log_config: Any = None

    @property
    def link_fault(self) -> str:
        return self._faults.last

    @property
    def _cf(self) -> Any:
        if self._scf is None:
            raise LinkError(f"not connected to {self.uri}")
        return self._scf.cf

    def connect(self) -> None:
        self._init_drivers()
        cf = self._crazyflie_factory(rw_cache=self._cache_dir)
        scf = self._sync_factory(self.uri, cf=cf)
        try:
            scf.open_link()
        except Exception as exc:    # cflib raises a bare Exception carrying its error message
            raise LinkError(f"cannot open {self.uri}: {exc}") from None
        self._scf = scf
        cf.connection_lost.add_callback(lambda _uri, msg: self._faults.report(f"connection lost: {msg}"))
        for name, value in RADIO_PARAMETERS:
            cf.param.set_value(name, value)
        self._start_variance_log(cf)
        self._reset_estimator(cf)
        cf.supervisor.send_arming_request(True)

    def _start_variance_log(self, cf: Any) -> None:
        log_config = self._log_config_factory(name="hfmpc_kalman_variance", period_in_ms=VARIANCE_PERIOD_MS)
        for name in VARIANCE_VARIABLES:
            log_config.add_variable(name, "float")
        try:
            cf.log.add_config(log_config)
        except (KeyError, AttributeError) as exc:   # cflib's answers for a variable missing from the log TOC
            raise LinkError(f"{self.uri}: cannot log the Kalman variances ({exc}); is the Kalman estimator in "
                            f"the firmware?") from None
        log_config.data_received_cb.add_callback(self._estimator.on_log_data)
        log_config.start()
        self._log_config = log_config

    def _reset_estimator(self, cf: Any) -> None:
        cf.param.set_value("kalman.resetEstimation", "1")
        self._sleep(0.1)
        cf.param.set_value("kalman.resetEstimation", "0")
        self._estimator.reset()

    def estimator_ready(self) -> bool:
        return self._estimator.settled()

    def close(self) -> None:
        if self._scf is None:
            return
        if self._log_config is not None:
            self._log_config.stop()
        self._scf.cf.supervisor.send_arming_request(False)
        self._scf.close_link()
        self._scf = None


def make_backend(backend: str, uri: str, counters: Any) -> Backend:
    if backend == "sim":
        return SimBackend(uri, counters)
    if backend == "radio":
        return RadioBackend(uri, counters)
    raise InputError("--backend", backend, f"must be one of {', '.join(BACKENDS)}")
