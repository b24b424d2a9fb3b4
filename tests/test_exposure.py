"""Who can reach a session (hfmpc.common.exposure): loopback endpoints against exposed ones, and a mesh peer, which
authenticates nothing, refused on any endpoint beyond loopback."""
from __future__ import annotations

import argparse

import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.exposure import endpoint_host, is_loopback, public_test_passwords
from hfmpc.common.runtime import zenoh_config
from router_rig import DEPLOY


@pytest.mark.parametrize("endpoint, protocol, host", [
    ("tcp/127.0.0.1:7447", "tcp", "127.0.0.1"),
    ("tls/localhost:7447", "tls", "localhost"),
    ("tcp/[::1]:0", "tcp", "::1"),
    ("tcp/10.0.0.1:7447#iface=eth0", "tcp", "10.0.0.1"),
    ("quic/ground.lab:7447?rel=1", "quic", "ground.lab"),
])
def test_endpoints_are_split_into_protocol_and_host(endpoint, protocol, host):
    assert endpoint_host(endpoint) == (protocol, host)


def test_loopback_is_told_from_every_other_address():
    assert all(map(is_loopback, ["tcp/127.0.0.1:1", "tcp/127.3.0.1:1", "tls/localhost:1", "tcp/[::1]:1"]))
    assert not any(map(is_loopback, ["tcp/0.0.0.0:1", "tcp/[::]:1", "tcp/192.168.1.2:1", "tls/ground.lab:1"]))
    with pytest.raises(InputError, match="endpoint"):
        endpoint_host("127.0.0.1:7447")


def test_the_test_passwords_are_the_shipped_ones():
    shipped = (DEPLOY / "test-credentials.txt").read_text()
    assert public_test_passwords() and all(f":{p}\n" in shipped for p in public_test_passwords())


def _args(**changes) -> argparse.Namespace:
    return argparse.Namespace(**({"connect": [], "listen": [], "config": None} | changes))


@pytest.mark.parametrize("listen", ["tcp/0.0.0.0:7447", "tcp/192.168.1.20:0", "tls/[::]:7447"])
def test_a_mesh_peer_never_listens_beyond_loopback(listen):
    with pytest.raises(InputError, match=r"--listen=.*the mesh authenticates nothing"):
        zenoh_config(_args(listen=[listen]))


def test_a_peer_config_file_that_listens_beyond_loopback_is_refused_naming_it(tmp_path):
    path = tmp_path / "peer.json5"
    path.write_text('{ mode: "peer", listen: { endpoints: ["tcp/0.0.0.0:7447"] } }')
    with pytest.raises(InputError, match="--config"):
        zenoh_config(_args(config=str(path)))


def test_loopback_peers_and_clients_of_a_remote_router_are_served():
    zenoh_config(_args(listen=["tcp/127.0.0.1:0"]))
    zenoh_config(_args())
    client = _args(config=str(DEPLOY / "clients" / "viz.json5"), connect=["tls/ground.lab:7447"])
    assert '"client"' == zenoh_config(client).get_json("mode")
