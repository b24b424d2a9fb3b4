"""`hfmpc router` / `python -m hfmpc.services.router`: bad input is one InputError naming the flag; a real router
process listens (ready file), lets a client of a role in, and exits 0 on SIGTERM."""
from __future__ import annotations

import argparse

import pytest
import zenoh

from hfmpc.common.errors import InputError
from loopback import free_endpoint
from router_rig import DEPLOY, open_client
from service_process import ServiceProcess
from hfmpc.services.router.cli import add_arguments, run
from hfmpc.services.router.router import DICTIONARY_KEY, router_config


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(argv)


def test_bad_profiles_are_refused_naming_the_flag(tmp_path):
    with pytest.raises(InputError, match="--profile"):
        run(_parse(["--profile", str(tmp_path / "missing.json5")]))
    (tmp_path / "broken.json5").write_text("{ mode: ")
    with pytest.raises(InputError, match="not a usable Zenoh config"):
        run(_parse(["--profile", str(tmp_path / "broken.json5")]))
    with pytest.raises(InputError, match="not 'router'"):
        run(_parse(["--profile", str(DEPLOY / "zenoh-peer.json5")]))
    (tmp_path / "open.json5").write_text('{ mode: "router" }')
    with pytest.raises(InputError, match="dictionary_file"):
        run(_parse(["--profile", str(tmp_path / "open.json5")]))
    with pytest.raises(InputError, match="--credentials"):
        run(_parse(["--credentials", str(tmp_path / "none.txt")]))


@pytest.mark.parametrize("listen, match", [
    ("tcp/0.0.0.0:7447", "--listen='tcp/0.0.0.0:7447': reaches beyond loopback without TLS"),
    ("tcp/192.168.1.20:7447", "without TLS"),
    ("tcp/[::]:7447", "without TLS"),
    ("tls/10.0.0.1:7447", "without mutual TLS"),
    ("tcp/ground.lab:7447", "without TLS")])
def test_the_test_profile_is_refused_beyond_loopback_naming_the_option(listen, match):
    with pytest.raises(InputError, match=match.replace("[", r"\[")):
        router_config(DEPLOY / "router.json5", listen=[listen])


def test_a_router_dialling_beyond_loopback_needs_mutual_tls_too():
    with pytest.raises(InputError, match="--connect='tcp/10.0.0.1:7447': reaches beyond loopback without TLS"):
        router_config(DEPLOY / "router.json5", connect=["tcp/10.0.0.1:7447"])
    router_config(DEPLOY / "router.json5", connect=["tcp/127.0.0.1:7448"])


def test_loopback_endpoints_of_the_test_profile_are_served():
    for listen in ("tcp/127.0.0.1:7447", "tcp/[::1]:0", "tcp/localhost:7447", "tcp/127.0.0.2:1"):
        router_config(DEPLOY / "router.json5", listen=[listen])


def test_the_dictionary_is_found_next_to_the_profile_and_can_be_replaced(tmp_path):
    config = router_config(DEPLOY / "router.json5", listen=["tcp/127.0.0.1:0"])
    assert config.get_json(DICTIONARY_KEY) == f'"{DEPLOY / "test-credentials.txt"}"'
    assert config.get_json("listen/endpoints") == '["tcp/127.0.0.1:0"]'
    other = tmp_path / "credentials.txt"
    other.write_text("planner:x\n")
    assert router_config(DEPLOY / "router.json5", credentials=other).get_json(DICTIONARY_KEY) == f'"{other}"'


@pytest.mark.process
def test_router_process_serves_clients_and_stops_cleanly_on_sigterm(tmp_path):
    at = free_endpoint()
    ready = tmp_path / "ready"
    with ServiceProcess("router", ["--listen", at, "--ready-file", str(ready)], tmp_path / "router.log") as router:
        router.wait_for(ready.exists, "the ready file")
        client = open_client("operator", at)
        assert len(client.info.routers_zid()) == 1
        client.close()
        with pytest.raises(zenoh.ZError):
            open_client("operator", at, password="wrong")
        assert router.stop() == 0, router.output()
