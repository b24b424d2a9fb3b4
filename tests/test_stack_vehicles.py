"""The stack with a vehicles file and a motion-capture bridge (hfmpc.services.stack_config, the launcher's flags):
which processes run, with which flags, and every combination that cannot fly refused in one line naming the flag."""
from __future__ import annotations

from pathlib import Path

import pytest

from hfmpc.common.errors import InputError
from hfmpc.services.launch import main
from hfmpc.services.stack_config import SERVICE_ORDER, MocapBridge, service_args
from fault_rig import arena_config

RADIO = """schema = 1
[vehicles.cf1]
backend = "radio"
uri = "radio://0/80/2M/E7E7E7E7E7"
rigid_body = "cf1"
start_m = [-1.5, -1.5, 0.6]
yaw_deg = 30.0
[vehicles.cf1.mocap_to_scene]
rotation_xyzw = [0.7071068, 0.0, 0.0, 0.7071068]
"""


def vehicles_file(tmp_path: Path, text: str = RADIO) -> Path:
    path = tmp_path / "vehicles.toml"
    path.write_text(text)
    return path


def flag(args: list[str], name: str) -> str:
    return args[args.index(name) + 1]


def test_the_default_stack_is_unchanged(tmp_path):
    config = arena_config(tmp_path)
    assert config.services == SERVICE_ORDER == config.order and config.pose_sources == ("mocap_sim",)
    assert "--natnet" not in service_args(config, "mocap_sim")


def test_the_sim_backend_with_a_bridge_streams_natnet_to_it(tmp_path):
    bridge = MocapBridge(latency_ms=4.0)
    config = arena_config(tmp_path, mocap=bridge, vehicles_path=vehicles_file(tmp_path, RADIO.replace(
        'backend = "radio"', 'backend = "sim"').replace("radio://0/80/2M/E7E7E7E7E7", "udp://127.0.0.1:1")))
    assert config.services == ("recorder", "field", "validator", "mocap_sim", "mocap", "crazyflie", "planner")
    assert config.pose_sources == ("mocap_sim", "mocap")
    sim = service_args(config, "mocap_sim")
    assert flag(sim, "--natnet") == f"127.0.0.1:{bridge.natnet_port}"
    assert flag(sim, "--natnet-data-port") == str(bridge.natnet_data_port)
    assert "--initial=-1.500000,-1.500000,0.000000" in sim      # below the file's start
    mocap = service_args(config, "mocap")
    assert flag(mocap, "--type") == "optitrack" and flag(mocap, "--option") == f"port_command={bridge.natnet_port}"
    assert "--latency-ms=4.0" in mocap and flag(mocap, "--vehicles") == str(config.vehicles_path)
    streamer = service_args(config, "crazyflie")
    assert "--start=-1.500000,-1.500000,0.600000" in streamer and "--yaw-deg=30.0" in streamer


def test_a_real_vehicle_runs_the_bridge_instead_of_the_simulator(tmp_path):
    config = arena_config(tmp_path, backend="radio", vehicles_path=vehicles_file(tmp_path),
                          mocap=MocapBridge("vicon", "192.168.1.20", (("enable_objects", "true"),)))
    assert "mocap_sim" not in config.services and config.pose_sources == ("mocap",)
    assert config.services.index("mocap") < config.services.index("crazyflie")
    mocap = service_args(config, "mocap")
    assert flag(mocap, "--type") == "vicon" and flag(mocap, "--host") == "192.168.1.20"
    assert flag(mocap, "--option") == "enable_objects=true"
    assert flag(service_args(config, "crazyflie"), "--uri") == "radio://0/80/2M/E7E7E7E7E7"


@pytest.mark.parametrize("changes, field", [
    ({"backend": "radio"}, "--mocap"),      # a real vehicle with simulated poses
    ({"mocap": MocapBridge("vicon")}, "--mocap-type"),      # the simulated vehicle is seen over NatNet only
])
def test_combinations_that_cannot_fly_are_refused(tmp_path, changes, field):
    with pytest.raises(InputError) as caught:
        arena_config(tmp_path, **changes)
    assert caught.value.field == field


def test_the_vehicles_file_decides_the_backend(tmp_path):
    with pytest.raises(InputError) as caught:
        arena_config(tmp_path, backend="sim", vehicles_path=vehicles_file(tmp_path))
    assert caught.value.field == "--backend" and "radio" in caught.value.reason
    with pytest.raises(InputError) as caught:
        arena_config(tmp_path, backend="radio", vehicle="cf9", vehicles_path=vehicles_file(tmp_path),
                     mocap=MocapBridge("vicon", "10.0.0.2"))
    assert caught.value.field == "--vehicle" and "cf9" in str(caught.value)


@pytest.mark.parametrize("argv, needle", [
    (["--mocap-type", "vicon"], "--mocap-type='vicon': needs --mocap motioncapture"),
    (["--mocap-host", "10.0.0.2"], "--mocap-host='10.0.0.2': needs --mocap motioncapture"),
    (["--mocap", "motioncapture", "--mocap-type", "kinect"], "--mocap-type='kinect': must be one of"),
    (["--mocap", "motioncapture", "--mocap-host", "10.0.0.2"], "the simulated vehicle is streamed on 127.0.0.1"),
    (["--mocap", "motioncapture", "--mocap-option", "nokey"], "--mocap-option='nokey': expected KEY=VALUE"),
    (["--backend", "radio"], "--mocap='sim': a real vehicle"),
    (["--vehicles", "RADIO", "--mocap", "motioncapture", "--mocap-type", "vicon"], "--mocap-host=None"),
    (["--vehicles", "RADIO", "--backend", "sim"], "--backend='sim': the vehicles file flies cf1 with the radio"),
    (["--vehicles", "OUTSIDE", "--mocap", "motioncapture", "--mocap-host", "10.0.0.2", "--mocap-type", "vicon"],
     "vehicles.cf1.start_m=[-1.5, -1.5, 9.0]: outside the workspace"),
    (["--vehicles", "missing.toml"], "vehicles='missing.toml': cannot read"),
])
def test_the_launcher_refuses_in_one_line_naming_the_flag(tmp_path, capsys, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)
    vehicles_file(tmp_path)
    (tmp_path / "outside.toml").write_text(RADIO.replace("start_m = [-1.5, -1.5, 0.6]", "start_m = [-1.5, -1.5, 9.0]"))
    argv = [{"RADIO": "vehicles.toml", "OUTSIDE": "outside.toml"}.get(a, a) for a in argv]
    assert main(["--log", str(tmp_path / "run"), *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not (tmp_path / "run").exists()
