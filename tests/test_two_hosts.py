"""A real two-host deployment (deploy/README.md) in two network namespaces joined by a veth pair, with the secrets
of `hfmpc secrets init --ground-host <ground address>...`: the ground (router.json5 listening on every interface
over mutual TLS; field, planner, validator, recorder) and the vehicle side (router-vehicle.json5 and its mutual-TLS
uplink to the ground, crazyflie, mocap_sim, and a black-box recorder). The launcher watches from a third machine
(this test's own namespace, on a second veth into the ground).

Mid-flight the uplink goes down: the vehicle side finishes its validated horizon and holds it at rest (asserted
from the vehicle's own recording: its poses and the streamer's setpoints); up again, the mission resumes and
reaches the goal (asserted from the ground's recording and summary). Needs root and `ip`; skipped otherwise.
In the slow tier (`-m slow`, about 40 s): the suite's default tier flies the routed stack over mutual TLS on one
host (test_router_flight.py); this is the deployment of two machines."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from hfmpc.common.messages import wall_clock_ns
from fault_rig import (HORIZON_S, HOVER_SETTLE_S, HOVER_TOLERANCE_M, SETPOINT_GAP_MAX_S, Fault, Recording,
                       WitnessRecorder, assert_flight_succeeded, fly)
from router_rig import make_secrets
from hfmpc.services.stack_config import ROUTER_PREFIX, SERVICE_ORDER, RouterHost, Routing

pytestmark = [pytest.mark.process, pytest.mark.slow]

_TAG = os.getpid() % 10000
GROUND_NS, VEHICLE_NS = f"hfmpc-ground-{_TAG}", f"hfmpc-vehicle-{_TAG}"
UPLINK_GROUND, UPLINK_VEHICLE = f"hfg{_TAG}", f"hfv{_TAG}"       # the ground ↔ vehicle link
OPERATOR_HERE, OPERATOR_GROUND = f"hfo{_TAG}", f"hfp{_TAG}"      # this test's namespace ↔ the ground
GROUND_IP, VEHICLE_IP = "10.231.0.1", "10.231.0.2"
OPERATOR_NET = f"10.232.{_TAG % 250}"
PORT = 7447
LINK_DOWN_S = 3.0       # beyond the 1 s lease: both routers drop the link; then the vehicle router reconnects
VEHICLE_SERVICES = ("mocap_sim", "crazyflie")
WITNESS_VEHICLE = "blackbox"    # the vehicle-side recorder's own id (its status/alive keys); it records hfmpc/**


def _ip(*args: str, ns: str | None = None) -> None:
    command = ["ip", "netns", "exec", ns, "ip", *args] if ns else ["ip", *args]
    subprocess.run(command, check=True, capture_output=True, timeout=10)


def _in(ns: str) -> tuple[str, ...]:
    return ("ip", "netns", "exec", ns)


@pytest.fixture(scope="module")
def hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 (`ip netns`, veth) for the two-host namespaces")
    try:
        _ip("netns", "add", GROUND_NS)
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"cannot create network namespaces here: {exc.stderr.decode().strip()}")
    try:
        _ip("netns", "add", VEHICLE_NS)
        _ip("link", "add", UPLINK_GROUND, "netns", GROUND_NS, "type", "veth", "peer", UPLINK_VEHICLE,
            "netns", VEHICLE_NS)
        _ip("link", "add", OPERATOR_HERE, "type", "veth", "peer", OPERATOR_GROUND, "netns", GROUND_NS)
        for ns, dev, address in ((GROUND_NS, UPLINK_GROUND, GROUND_IP), (VEHICLE_NS, UPLINK_VEHICLE, VEHICLE_IP),
                                 (GROUND_NS, OPERATOR_GROUND, f"{OPERATOR_NET}.2")):
            _ip("addr", "add", f"{address}/24", "dev", dev, ns=ns)
            _ip("link", "set", dev, "up", ns=ns)
            _ip("link", "set", "lo", "up", ns=ns)
        _ip("addr", "add", f"{OPERATOR_NET}.1/24", "dev", OPERATOR_HERE)
        _ip("link", "set", OPERATOR_HERE, "up")
        yield
    finally:
        for args in (("link", "del", OPERATOR_HERE), ("netns", "del", VEHICLE_NS), ("netns", "del", GROUND_NS)):
            subprocess.run(["ip", *args], capture_output=True, timeout=10)


def two_host_routing(secrets: Path) -> Routing:
    local = f"tls/127.0.0.1:{PORT}"
    ground = RouterHost("ground", tuple(s for s in SERVICE_ORDER if s not in VEHICLE_SERVICES),
                        secrets / "router.json5", listen=(f"tls/0.0.0.0:{PORT}",), local_endpoint=local,
                        command_prefix=_in(GROUND_NS))
    vehicle = RouterHost("vehicle", VEHICLE_SERVICES, secrets / "router-vehicle.json5",
                         listen=(f"tls/127.0.0.1:{PORT}",), local_endpoint=local,
                         connect=(f"tls/{GROUND_IP}:{PORT}",), command_prefix=_in(VEHICLE_NS))
    return Routing((ground, vehicle), secrets / "clients", monitor_endpoint=f"tls/{OPERATOR_NET}.2:{PORT}")


def vehicle_recorder(stack, out) -> WitnessRecorder:
    """The vehicle side's black-box recorder: `hfmpc.services.recorder` in the vehicle namespace, a client of the
    vehicle router with the recorder role."""
    clients = stack.config.routing.clients_dir
    return WitnessRecorder(stack.config, out, vehicle=WITNESS_VEHICLE, prefix=_in(VEHICLE_NS), log_name="blackbox.log",
                           zenoh_args=["--config", str(clients / "recorder.json5"),
                                       "--connect", f"tls/127.0.0.1:{PORT}"])


@pytest.fixture(scope="module")
def flight(hosts, tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("two_hosts")

    def start_blackbox(stack, watch, log) -> None:
        """Recording before take-off: started mid-flight, a loaded machine may finish the mission first."""
        log.notes["blackbox"] = blackbox = vehicle_recorder(stack, log_dir / "vehicle.mcap")
        try:
            blackbox.wait_recording(watch)
        except BaseException:
            log.notes["blackbox_exit"] = log.notes.pop("blackbox").stop()
            raise

    def uplink_outage(stack, watch, log) -> None:
        blackbox = log.notes.pop("blackbox")
        try:
            watch.flying_on_plans(wall_clock_ns(), 5)
            start_ns = wall_clock_ns()
            _ip("link", "set", UPLINK_VEHICLE, "down", ns=VEHICLE_NS)
            try:
                time.sleep(LINK_DOWN_S)     # the outage itself
            finally:
                end_ns = wall_clock_ns()
                _ip("link", "set", UPLINK_VEHICLE, "up", ns=VEHICLE_NS)
            log.faults.append(Fault("uplink", "link_down", start_ns, end_ns))
            (log_dir / "outage.json").write_text(json.dumps({"start_ns": start_ns, "end_ns": end_ns}) + "\n")
            watch.wait(lambda: watch.counter("planner", "missions_completed") > 0, "the mission's end")
            time.sleep(0.5)         # a span of the goal hover for the blackbox to record (no event marks its end)
        finally:
            log.notes["blackbox_exit"] = blackbox.stop()

    secrets = make_secrets(log_dir / "secrets", vehicles=("cf1",), ground_hosts=(GROUND_IP, f"{OPERATOR_NET}.2"))
    flight = fly(log_dir, uplink_outage, before_planner=start_blackbox, routing=two_host_routing(secrets))
    if "blackbox" in flight.notes:      # the script never ran
        flight.notes["blackbox_exit"] = flight.notes.pop("blackbox").stop()
    return flight


def test_the_two_host_flight_reaches_the_goal_and_every_process_exits_0(flight):
    assert_flight_succeeded(flight)
    assert flight.ok, flight.describe()
    codes = flight.summary["exit_codes"]
    assert set(codes) == {*SERVICE_ORDER, ROUTER_PREFIX + "ground", ROUTER_PREFIX + "vehicle"}, codes
    assert set(codes.values()) == {0} and flight.notes["blackbox_exit"] == 0, codes


def _assert_held_then_resumed(rec: Recording, outage: Fault) -> tuple[int, np.ndarray]:
    """From the vehicle's own recording: the streamer flew its last validated plan P to the end of P's horizon
    (at most a horizon after the cut), then only P's brake/hold setpoints, 100 Hz, until after the link was back;
    the hold is one position at rest and the vehicle stayed there; then newer plans were tracked again.
    Returns (P's plan id, the held position)."""
    holds = [s for _t, s in rec.setpoints if s.t_ns > outage.start_ns and s.mode == "hold"]
    assert holds, "the streamer never held during the outage"
    plan = rec.plan(holds[0].plan_id)
    horizon_end_ns = plan.t0_ns + round(plan.stages * plan.dt_s * 1e9)
    assert horizon_end_ns <= outage.start_ns + round((HORIZON_S + 0.4) * 1e9), "more than a horizon after the cut"
    newer = [s.t_ns for _t, s in rec.setpoints if s.t_ns > horizon_end_ns and s.plan_id != plan.plan_id]
    resume_ns = min(newer) if newer else rec.last_log_ns
    assert resume_ns > outage.end_ns, "a new plan reached the vehicle while the link was down"
    after = [s for _t, s in rec.setpoints if horizon_end_ns <= s.t_ns < resume_ns]
    assert {s.mode for s in after} <= {"brake", "hold"} and {s.plan_id for s in after} == {plan.plan_id}
    held = [s for s in after if s.mode == "hold"]
    position = held[0].position_m
    for s in held:
        np.testing.assert_allclose(s.position_m, position, rtol=0, atol=1e-9)
        assert not s.velocity_mps.any() and not s.acceleration_mps2.any()
    stamps = [s.t_ns for _t, s in rec.setpoints if outage.start_ns <= s.t_ns <= resume_ns]
    assert np.diff(stamps).max() * 1e-9 < SETPOINT_GAP_MAX_S, "the streamer stalled during the outage"
    settled_ns = held[0].t_ns + round(HOVER_SETTLE_S * 1e9)
    capture, positions = rec.pose_array(settled_ns, resume_ns)
    assert len(capture) > 0.5 * 120 * (resume_ns - settled_ns) * 1e-9, "poses missing on the vehicle side"
    drift_m = float(np.linalg.norm(positions - position, axis=1).max())
    assert drift_m <= HOVER_TOLERANCE_M, f"the vehicle drifted {drift_m:.3f} m from its hold"
    states = {s.state for s in rec.statuses("crazyflie", horizon_end_ns, resume_ns)}
    assert "degraded" in states, states
    tracked = [s for _t, s in rec.setpoints if s.t_ns >= resume_ns and s.mode == "track"]
    assert tracked and tracked[0].plan_id > plan.plan_id, "no newer plan was tracked after the link came back"
    assert len([p for t, p in rec.accepted if t > outage.end_ns]) >= 5
    return plan.plan_id, position


def test_uplink_down_the_vehicle_holds_its_last_validated_horizon_then_resumes(flight):
    outage = flight.fault("uplink", "link_down")
    _plan_id, held_m = _assert_held_then_resumed(Recording(flight.mcap.parent / "vehicle.mcap"), outage)
    ground = Recording(flight.mcap)
    # The ground heard nothing from the vehicle while the link was down (a real network cut) ...
    cut = [p for t, p in ground.poses if outage.start_ns + 0.3e9 < t < outage.end_ns]
    assert cut == [], f"{len(cut)} poses crossed a link that was down"
    # ... saw the vehicle's services go with the link and come back with it ...
    for service in VEHICLE_SERVICES:
        changes = [c for c in ground.liveliness if c.service == service and c.log_ns >= outage.start_ns]
        assert changes and not changes[0].alive and changes[0].log_ns <= outage.end_ns, (service, changes[:2])
        assert any(c.alive and c.log_ns > outage.end_ns for c in changes), (service, changes)
    # ... and after the link was back, the vehicle's poses show it where it held.
    back = [p for t, p in ground.poses if t > outage.end_ns]
    assert back and np.linalg.norm(back[0].position_m - held_m) <= HOVER_TOLERANCE_M
