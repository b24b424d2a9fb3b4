"""One real distributed flight (docs/architecture.md): every service of the stack as its own process on loopback Zenoh, the
arena flown start → goal through `hfmpc.services.launch.run_flight`, shared by the tests of this module. Checked from the
outside: the summary, the MCAP log read back with `hfmpc.common.mcap_log` (the mcap package's own readers), the nominal
rate of every topic the flight uses, the Foxglove channels, exit codes, and a replay of the planner's candidates from
that log (tests/test_replay.py)."""
from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np
import pytest

from hfmpc.common.mcap_log import VIZ_SCENE_TOPIC, channels, is_complete, read_messages, viz_topic
from hfmpc.common.scene import load_scene
from hfmpc.common.topics import TOPICS, render, status_key
from hfmpc.services.field.build import build_field
from hfmpc.services.field.fieldfile import save_field
from hfmpc.services.launch import run_flight
from hfmpc.services.stack_config import SERVICE_ORDER, StackConfig
from test_replay import assert_replays, load_flight_log

pytestmark = pytest.mark.process

ROOT = Path(__file__).resolve().parents[1]
ARENA = ROOT / "scenes" / "arena.toml"
VEHICLE = "cf1"
RATE_TOLERANCE = 0.15
# Services whose Status the flight publishes (docs/architecture.md; viz is not part of the stack).
STATUS_SERVICES = SERVICE_ORDER
SUMMARY_KEYS = {"scene", "vehicle", "accepted_plans", "candidates", "rejected_updates", "qp_ms", "missed_deadlines",
                "missions_completed", "poses", "success", "collision", "duration_s", "planned_path_length_m",
                "min_planned_clearance_m", "min_measured_clearance_m", "tracking_error_m", "exit_codes"}


class Flight:
    def __init__(self, ok: bool, summary: dict, log_dir: Path):
        self.ok, self.summary, self.log_dir = ok, summary, log_dir
        self.mcap = log_dir / "flight.mcap"


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Flight:
    root = tmp_path_factory.mktemp("flight")
    scene = load_scene(ARENA)
    field_path = root / "arena.harmonic.npz"
    save_field(field_path, build_field(scene, "harmonic"))
    config = StackConfig(scene_path=ARENA, scene=scene, field_path=field_path, log_dir=root / "log")
    ok, summary = run_flight(config, timeout_s=scene.timeout_s, stop=threading.Event())
    return Flight(ok, summary, config.log_dir)


@pytest.fixture(scope="module")
def log_times(flight) -> dict[str, np.ndarray]:
    """Receive times (ns) per topic, as the recorder wrote them."""
    times: dict[str, list[int]] = {}
    for topic, log_ns, _value in read_messages(flight.mcap):
        times.setdefault(topic, []).append(log_ns)
    return {topic: np.array(t, dtype=np.int64) for topic, t in times.items()}


def test_flight_succeeds_and_every_process_exits_0(flight):
    s = flight.summary
    assert flight.ok, s.get("failure")
    assert s["success"] is True and "failure" not in s
    assert set(s["exit_codes"]) == set(SERVICE_ORDER)
    assert all(code == 0 for code in s["exit_codes"].values()), s["exit_codes"]


def test_summary_keys_and_values(flight):
    s = flight.summary
    assert SUMMARY_KEYS <= set(s), sorted(SUMMARY_KEYS - set(s))
    assert s["scene"] == "arena" and s["vehicle"] == VEHICLE
    assert s["collision"] is False and s["min_measured_clearance_m"] > 0.0 and s["min_planned_clearance_m"] > 0.0
    tracking = s["tracking_error_m"]
    assert math.isfinite(tracking["rms"]) and math.isfinite(tracking["max"]) and tracking["poses"] > 100
    # The planner starts only once the streamer streams, so the vehicle flies every accepted plan: the error is
    # the tracking controller's alone (a few cm), from the first plan on.
    assert tracking["rms"] < 0.05 and tracking["max"] < 0.10
    assert s["missions_completed"] == 1 and s["accepted_plans"] >= 30 and s["candidates"] >= s["accepted_plans"]
    assert set(s["qp_ms"]) == {"median", "p95", "max"} and 0.0 < s["qp_ms"]["median"] <= s["qp_ms"]["max"]


def test_the_log_reads_back_complete(flight):
    assert is_complete(flight.mcap)
    assert sum(1 for _ in read_messages(flight.mcap)) > 1000


def _mean_rate_hz(t_ns: np.ndarray) -> float:
    return (len(t_ns) - 1) / ((t_ns[-1] - t_ns[0]) * 1e-9)


@pytest.mark.parametrize("name", ["pose", "setpoint", "candidate", "verdict", "accepted"])
def test_stream_topics_at_their_nominal_rate(log_times, name):
    """The typical interval (median) is the topic's period and no publisher runs faster than its rate. How close the
    mean comes to the nominal rate depends on the machine's load (missed slots are skipped, not caught up): that is
    measured by bench/runtime.py, not asserted here."""
    key = render(name, vehicle=VEHICLE)
    nominal = TOPICS[name].rate_hz
    assert key in log_times and len(log_times[key]) > 20
    period_s = float(np.median(np.diff(log_times[key]))) * 1e-9
    assert 1.0 / period_s == pytest.approx(nominal, rel=RATE_TOLERANCE)
    assert _mean_rate_hz(log_times[key]) <= nominal * (1.0 + RATE_TOLERANCE)


@pytest.mark.parametrize("service", STATUS_SERVICES)
def test_status_at_1_hz_per_service(log_times, service):
    """Status goes out at 1 Hz and on every change: the typical interval (median) is the period."""
    key = status_key(VEHICLE, service)
    assert key in log_times and len(log_times[key]) >= 5
    period_s = float(np.median(np.diff(log_times[key]))) * 1e-9
    assert 1.0 / period_s == pytest.approx(TOPICS["status"].rate_hz, rel=RATE_TOLERANCE)


def test_foxglove_channels(flight):
    found = channels(flight.mcap)
    wanted = {VIZ_SCENE_TOPIC: "foxglove.SceneUpdate", viz_topic(VEHICLE, "vehicle"): "foxglove.PoseInFrame",
              viz_topic(VEHICLE, "planned_path"): "foxglove.SceneUpdate",
              viz_topic(VEHICLE, "executed_path"): "foxglove.SceneUpdate"}
    for topic, schema in wanted.items():
        assert topic in found, topic
        info = found[topic]
        assert (info.message_encoding, info.schema_name, info.schema_encoding) == ("protobuf", schema, "protobuf")
        assert info.schema_data       # the FileDescriptorSet of foxglove-sdk's message
    raw = found[render("pose", vehicle=VEHICLE)]
    assert (raw.message_encoding, raw.schema_name) == ("msgpack", "hfmpc.Pose")


def test_live_flight_replays_exactly(flight):
    scene = load_scene(ARENA)
    assert_replays(load_flight_log(flight.mcap), scene, build_field(scene, "harmonic"))
