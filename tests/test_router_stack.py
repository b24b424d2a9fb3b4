"""hfmpc.services.stack with `routing`: command lines of services, spares and routers through routers, and the checks
on where services run (no processes started)."""
from __future__ import annotations

from dataclasses import replace

import pytest

from hfmpc.common.errors import InputError
from fault_rig import arena_config
from router_rig import DEPLOY, make_secrets
from hfmpc.services.router.profiles import client_path
from hfmpc.services.stack_config import (ROUTER_PREFIX, SERVICE_ORDER, RouterHost, local_routing, router_command,
                                   service_command, spare_command)


def test_routed_services_are_clients_of_their_hosts_router_with_their_role_config(tmp_path):
    config = arena_config(tmp_path, routing=local_routing(port=7999))
    for name in SERVICE_ORDER:
        command = service_command(config, name)
        at = command.index("--config")
        assert command[at + 1] == str(client_path(DEPLOY / "clients", name, "cf1"))
        assert command[at + 2:at + 4] == ["--connect", "tcp/127.0.0.1:7999"]
        assert "--listen" not in command and command.count("--connect") == 1
        spare = spare_command(config, name)
        assert spare.count("--config") == 1 and "spare-zenoh.json5" not in " ".join(spare)


def test_the_default_mesh_dials_each_pair_once(tmp_path):
    """Without routing: every service listens on its own port and dials the services started before it and the
    launcher, so each pair has exactly one connection, opened by the later one."""
    config = arena_config(tmp_path)
    command = service_command(config, "planner")
    assert "--config" not in command and command.count("--listen") == 1
    assert spare_command(config, "planner")[-2:] == ["--config", str(tmp_path / "spare-zenoh.json5")]
    dialled_by = {}
    for name in config.order:
        command = service_command(config, name)
        assert command[command.index("--listen") + 1] == f"tcp/127.0.0.1:{config.ports[name]}"
        dialled_by[name] = {command[i + 1] for i, arg in enumerate(command) if arg == "--connect"}
        assert f"tcp/127.0.0.1:{config.monitor_port}" in dialled_by[name]
    for i, a in enumerate(config.order):
        for b in config.order[i + 1:]:
            assert f"tcp/127.0.0.1:{config.ports[a]}" in dialled_by[b], (b, a)
            assert f"tcp/127.0.0.1:{config.ports[b]}" not in dialled_by[a], (a, b)


def test_a_host_prefix_wraps_its_services_and_its_router(tmp_path):
    local = local_routing(port=7999)
    host = replace(local.hosts[0], command_prefix=("ip", "netns", "exec", "ground"), connect=("tcp/10.0.0.1:7447",))
    config = arena_config(tmp_path, routing=replace(local, hosts=(host,)))
    assert service_command(config, "field")[:4] == ["ip", "netns", "exec", "ground"]
    router = router_command(config, host)
    assert router[:4] == ["ip", "netns", "exec", "ground"] and "hfmpc.services.router" in router
    assert router[router.index("--connect") + 1] == "tcp/10.0.0.1:7447"
    assert router[router.index("--ready-file") + 1] == str(tmp_path / f"{ROUTER_PREFIX}local.ready")


def test_every_service_must_run_on_exactly_one_host_and_the_vehicle_pair_on_one(tmp_path):
    local = local_routing(port=7999)
    ground = RouterHost("ground", ("recorder", "field", "validator", "planner", "mocap_sim"), local.hosts[0].profile,
                        ("tcp/127.0.0.1:1",), "tcp/127.0.0.1:1")
    vehicle = RouterHost("vehicle", ("crazyflie",), local.hosts[0].profile, ("tcp/127.0.0.1:2",), "tcp/127.0.0.1:2")
    with pytest.raises(InputError, match="must share a host"):
        arena_config(tmp_path, routing=replace(local, hosts=(ground, vehicle)))
    with pytest.raises(InputError, match="exactly one host"):
        arena_config(tmp_path, routing=replace(local, hosts=(ground,)))
    with pytest.raises(InputError, match="exactly one host"):
        arena_config(tmp_path, routing=replace(local, hosts=(local.hosts[0], vehicle)))


def test_a_local_router_listens_on_loopback_only_and_its_services_dial_it_there():
    host = local_routing(port=7999).hosts[0]
    assert host.listen == ("tcp/127.0.0.1:7999",) and host.local_endpoint == "tcp/127.0.0.1:7999"
    v6 = local_routing(port=7999, bind="::1").hosts[0]
    assert v6.listen == ("tcp/[::1]:7999",) and v6.local_endpoint == "tcp/[::1]:7999"


@pytest.mark.parametrize("address", ["0.0.0.0", "192.168.1.20", "::", "not-an-address"])
def test_a_router_bind_other_than_loopback_is_refused_in_one_line(address, capsys):
    from hfmpc.services.launch import main
    assert main(["--profile", "router", "--router-port", "7447", "--router-bind", address]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--router-bind" in err and address in err


def test_router_bind_needs_the_router_profile(capsys):
    from hfmpc.services.launch import main
    assert main(["--router-bind", "127.0.0.1"]) == 2
    assert "--router-bind" in capsys.readouterr().err


def test_router_port_needs_the_router_profile(capsys):
    from hfmpc.services.launch import main
    assert main(["--router-port", "7447"]) == 2
    assert "--router-port" in capsys.readouterr().err


@pytest.fixture(scope="module")
def secrets_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("secrets") / "secrets"
    return make_secrets(folder, vehicles=("cf1",), ground_hosts=("10.0.0.5",))


def test_with_generated_secrets_the_router_serves_tls_on_any_address(secrets_dir, tmp_path):
    local = local_routing(port=7999, secrets=secrets_dir).hosts[0]
    assert local.listen == ("tls/127.0.0.1:7999",) and local.local_endpoint == "tls/127.0.0.1:7999"
    every = local_routing(port=7999, bind="0.0.0.0", secrets=secrets_dir)
    assert every.hosts[0].listen == ("tls/0.0.0.0:7999",) and every.monitor_endpoint == "tls/127.0.0.1:7999"
    assert every.hosts[0].profile == secrets_dir / "router.json5"
    one = local_routing(port=7999, bind="10.0.0.5", secrets=secrets_dir).hosts[0]
    assert one.listen == ("tls/10.0.0.5:7999",) and one.local_endpoint == "tls/10.0.0.5:7999"
    with pytest.raises(InputError, match="--router-bind='10.0.0.6': the ground router's certificate names"):
        local_routing(port=7999, bind="10.0.0.6", secrets=secrets_dir)
    config = arena_config(tmp_path, routing=every)
    command = service_command(config, "planner")
    assert command[command.index("--config") + 1] == str(secrets_dir / "clients" / "planner@cf1.json5")


def test_a_vehicle_without_users_in_the_secrets_is_refused_before_the_flight(secrets_dir, capsys):
    from hfmpc.services.launch import main
    assert main(["--profile", "router", "--secrets", str(secrets_dir), "--vehicle", "cf2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--vehicle='cf2'" in err and "validator@cf2.json5" in err
    assert main(["--secrets", str(secrets_dir)]) == 2
    assert "--secrets" in capsys.readouterr().err
    assert main(["--profile", "router", "--secrets", str(secrets_dir.parent)]) == 2
    assert "hfmpc secrets init" in capsys.readouterr().err
