"""Who can reach a session (hfmpc.common.exposure): loopback endpoints against exposed ones, and a mesh peer, which
authenticates nothing, refused on any endpoint beyond loopback."""
from __future__ import annotations

import argparse

import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.exposure import endpoint_host, is_loopback, public_test_passwords
from hfmpc.common.runtime import zenoh_config
from router_rig import DEPLOY, make_secrets


@pytest.mark.parametrize("endpoint, protocol, host", [
    ("tcp/127.0.0.1:7447", "tcp", "127.0.0.1"),
    ("tls/localhost:7447", "tls", "localhost"),
    ("tcp/[::1]:0", "tcp", "::1"),
    ("tcp/10.0.0.1:7447#iface=eth0", "tcp", "10.0.0.1"),
    ("quic/ground.lab:7447?rel=1", "quic", "ground.lab"),
    ("tcp/[::1]", "tcp", "::1"),
    ("tcp/::1", "tcp", "::1"),
    ("tcp/fe80::1%eth0", "tcp", "fe80::1%eth0"),
])
def test_endpoints_are_split_into_protocol_and_host(endpoint, protocol, host):
    assert endpoint_host(endpoint) == (protocol, host)


def test_loopback_is_told_from_every_other_address():
    assert all(map(is_loopback, ["tcp/127.0.0.1:1", "tcp/127.3.0.1:1", "tls/localhost:1", "tcp/[::1]:1"]))
    assert not any(map(is_loopback, ["tcp/0.0.0.0:1", "tcp/[::]:1", "tcp/192.168.1.2:1", "tls/ground.lab:1"]))
    for bad in ("127.0.0.1:7447", "tcp/", "tcp/[::1:7447"):
        with pytest.raises(InputError, match="endpoint"):
            endpoint_host(bad)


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


def test_a_mesh_peer_never_dials_beyond_loopback_nor_scouts(tmp_path):
    with pytest.raises(InputError, match=r"--connect='tcp/10.9.9.9:7447': the mesh authenticates nothing"):
        zenoh_config(_args(connect=["tcp/10.9.9.9:7447"]))
    path = tmp_path / "scouting.json5"
    path.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } } }')
    with pytest.raises(InputError, match="--config='scouting/multicast/enabled'"):
        zenoh_config(_args(config=str(path)))


def test_a_client_dials_beyond_loopback_only_over_mutual_tls_with_its_own_credentials(tmp_path):
    test_profile = str(DEPLOY / "clients" / "viz.json5")
    with pytest.raises(InputError, match="--connect='tcp/ground.lab:7447': reaches beyond loopback without TLS"):
        zenoh_config(_args(config=test_profile, connect=["tcp/ground.lab:7447"]))
    with pytest.raises(InputError, match="without mutual TLS"):
        zenoh_config(_args(config=test_profile, connect=["tls/ground.lab:7447"]))
    generated = make_secrets(tmp_path / "secrets") / "clients"
    mtls_with_test_password = tmp_path / "leaky.json5"
    text = (generated / "viz.json5").read_text()
    password = text.split('"password": "')[1].split('"')[0]
    public = next(iter(public_test_passwords()))
    mtls_with_test_password.write_text(text.replace(password, public))
    with pytest.raises(InputError, match="public test credentials"):
        zenoh_config(_args(config=str(mtls_with_test_password), connect=["tls/ground.lab:7447"]))
    assert zenoh_config(_args(config=str(generated / "viz.json5"), connect=["tls/ground.lab:7447"]))


def test_loopback_peers_and_clients_of_the_local_router_are_served():
    zenoh_config(_args(listen=["tcp/127.0.0.1:0"], connect=["tcp/127.0.0.1:7447"]))
    zenoh_config(_args())
    client = _args(config=str(DEPLOY / "clients" / "viz.json5"), connect=["tcp/127.0.0.1:7447"])
    assert '"client"' == zenoh_config(client).get_json("mode")
