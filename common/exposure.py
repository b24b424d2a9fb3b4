"""Who a Zenoh session can be reached by (docs/security.md): an endpoint is on loopback, or it is exposed to a
network. Exposed endpoints need what the network cannot forge: TLS with mutual TLS, and credentials that are not
the repository's public test credentials. A peer of the mesh authenticates nothing, so it never listens beyond
loopback.
"""
from __future__ import annotations

import ipaddress
import json
from functools import cache
from pathlib import Path

import zenoh

from hfmpc.common import resources
from hfmpc.common.errors import InputError

TLS_KEY = "transport/link/tls"
SECRETS_HINT = "generate a deployment with `hfmpc secrets init` (docs/security.md)"


def endpoint_host(endpoint: str) -> tuple[str, str]:
    """(protocol, host) of a Zenoh locator: `tls/localhost:7447`, `tcp/[::1]:0`, `tcp/10.0.0.1:7447#iface=eth0`."""
    protocol, sep, rest = endpoint.partition("/")
    if not sep:
        raise InputError("endpoint", endpoint, "expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return protocol, host.strip("[]")


def is_loopback(endpoint: str) -> bool:
    protocol, host = endpoint_host(endpoint)
    if protocol in ("unixsock-stream", "unixpipe"):
        return True
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False        # a DNS name, or an unspecified address (0.0.0.0, ::): every interface


def listen_endpoints(config: zenoh.Config) -> list[str]:
    """The endpoints `config` listens on in its own mode (Zenoh's per-mode form included)."""
    endpoints = json.loads(config.get_json("listen/endpoints"))
    if isinstance(endpoints, dict):
        mode = json.loads(config.get_json("mode")) or "peer"
        endpoints = endpoints.get(mode, [])
    return list(endpoints or [])


@cache
def public_test_passwords() -> frozenset[str]:
    """The passwords of the repository's public test credentials (deploy/test-credentials.txt)."""
    lines = (resources.deploy_dir() / "test-credentials.txt").read_text().splitlines()
    return frozenset(line.partition(":")[2] for line in lines if ":" in line)


def check_router_exposure(config: zenoh.Config, dictionary: Path, option: str, dictionary_option: str) -> None:
    """Raises InputError when a router listens beyond loopback without TLS on that endpoint or without mutual TLS
    (naming `option`), or with a dictionary that holds a test password (naming `dictionary_option`)."""
    exposed = [e for e in listen_endpoints(config) if not is_loopback(e)]
    if not exposed:
        return
    plain = [e for e in exposed if endpoint_host(e)[0] != "tls"]
    if plain:
        raise InputError(option, plain[0], "listens beyond loopback without TLS: usrpwd encrypts nothing; "
                         + SECRETS_HINT)
    tls = json.loads(config.get_json(TLS_KEY)) or {}
    if not tls.get("enable_mtls"):
        raise InputError(option, exposed[0], f"listens beyond loopback without mutual TLS ({TLS_KEY}/enable_mtls): "
                         "any host could connect; " + SECRETS_HINT)
    passwords = {line.partition(":")[2] for line in dictionary.read_text().splitlines()}
    if passwords & public_test_passwords():
        raise InputError(dictionary_option, str(dictionary), f"holds the repository's public test credentials: they "
                         f"would be served beyond loopback on {exposed[0]}; " + SECRETS_HINT)


def check_peer_exposure(config: zenoh.Config, option: str) -> None:
    """Raises InputError naming `option` when a peer (the mesh: no authentication) would listen beyond loopback."""
    if json.loads(config.get_json("mode")) == "client":
        return
    exposed = [e for e in listen_endpoints(config) if not is_loopback(e)]
    if exposed:
        raise InputError(option, exposed[0], "the mesh authenticates nothing and serves one host: listen on "
                         "loopback, or run the services as clients of a router across machines (deploy/README.md)")
