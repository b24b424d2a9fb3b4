"""Who a Zenoh session can reach and be reached by (docs/security.md): an endpoint is on loopback, or it is exposed
to a network. A mesh peer authenticates nothing, so it neither listens nor dials beyond loopback, and it does not
scout. A router or a client may use an exposed endpoint only over TLS with mutual TLS, and only with credentials
that are not the repository's public test credentials.
"""
from __future__ import annotations

import ipaddress
import json
from collections.abc import Callable, Sequence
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
    if not sep or not rest:
        raise InputError("endpoint", endpoint, "expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if address.startswith("["):
        closing = address.find("]")
        if closing < 0:
            raise InputError("endpoint", endpoint, "an IPv6 address opened with '[' must close with ']'")
        return protocol, address[1:closing]
    if address.count(":") > 1:      # a bare IPv6 address, with no port
        return protocol, address
    return protocol, address.partition(":")[0]


def is_loopback(endpoint: str) -> bool:
    protocol, host = endpoint_host(endpoint)
    if protocol in ("unixsock-stream", "unixpipe") or host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False        # a DNS name, which may resolve anywhere


def endpoints(config: zenoh.Config, kind: str) -> list[str]:
    """The `kind` ("listen" or "connect") endpoints of `config` in its own mode (Zenoh's per-mode form included)."""
    found = json.loads(config.get_json(f"{kind}/endpoints"))
    if isinstance(found, dict):
        found = found.get(mode_of(config), [])
    return list(found or [])


def mode_of(config: zenoh.Config) -> str:
    return json.loads(config.get_json("mode")) or "peer"


@cache
def public_test_passwords() -> frozenset[str]:
    """The passwords of the repository's public test credentials (deploy/test-credentials.txt)."""
    lines = (resources.deploy_dir() / "test-credentials.txt").read_text().splitlines()
    return frozenset(line.partition(":")[2] for line in lines if ":" in line)


def _exposed(config: zenoh.Config) -> list[str]:
    kinds = ("connect",) if mode_of(config) == "client" else ("listen", "connect")
    return [e for kind in kinds for e in endpoints(config, kind) if not is_loopback(e)]


OptionOf = Callable[[str], str]      # the command-line option an endpoint came from ("" for the config's own)


def _check_tls(config: zenoh.Config, exposed: list[str], option_of: OptionOf) -> None:
    plain = [e for e in exposed if endpoint_host(e)[0] != "tls"]
    if plain:
        raise InputError(option_of(plain[0]), plain[0], "reaches beyond loopback without TLS: usrpwd encrypts "
                         "nothing; " + SECRETS_HINT)
    tls = json.loads(config.get_json(TLS_KEY)) or {}
    if not tls.get("enable_mtls"):
        raise InputError(option_of(exposed[0]), exposed[0], "reaches beyond loopback without mutual TLS "
                         f"({TLS_KEY}/enable_mtls): any host could connect; " + SECRETS_HINT)


def check_router_exposure(config: zenoh.Config, dictionary: Path, option_of: OptionOf,
                          dictionary_option: str) -> None:
    """Raises InputError when a router listens or dials beyond loopback without TLS on that endpoint or without
    mutual TLS (naming the option of that endpoint), or with credentials that hold a test password (naming
    `dictionary_option`)."""
    exposed = _exposed(config)
    if not exposed:
        return
    _check_tls(config, exposed, option_of)
    passwords = {line.partition(":")[2] for line in dictionary.read_text().splitlines()}
    passwords.add(json.loads(config.get_json("transport/auth/usrpwd/password")) or "")
    if passwords & public_test_passwords():
        raise InputError(dictionary_option, str(dictionary), "holds the repository's public test credentials: they "
                         f"would be used beyond loopback on {exposed[0]}; " + SECRETS_HINT)


def check_service_exposure(config: zenoh.Config, option_of: OptionOf) -> None:
    """Raises InputError naming the option at fault when a service's session would reach beyond loopback
    unprotected: a mesh peer (no authentication) with any such endpoint or with scouting on, or a client of a
    router dialling one without mutual TLS or with a test password."""
    exposed = _exposed(config)
    if mode_of(config) != "client":
        if exposed:
            raise InputError(option_of(exposed[0]), exposed[0], "the mesh authenticates nothing and serves one "
                             "host: use loopback endpoints, or run the services as clients of a router across "
                             "machines (deploy/README.md)")
        for scouting in ("multicast", "gossip"):
            if json.loads(config.get_json(f"scouting/{scouting}/enabled")):
                raise InputError(option_of(""), f"scouting/{scouting}/enabled", "the mesh serves one host: "
                                 "scouting would find and join peers beyond it; turn it off")
        return
    if exposed:
        _check_tls(config, exposed, option_of)
        if json.loads(config.get_json("transport/auth/usrpwd/password")) in public_test_passwords():
            raise InputError(option_of(exposed[0]), exposed[0], "dials beyond loopback with the repository's "
                             "public test credentials; " + SECRETS_HINT)


def option_of_flags(listen: Sequence[str], connect: Sequence[str], config_option: str) -> OptionOf:
    """Which flag an endpoint came from: `--listen`, `--connect`, or else the config (`config_option`)."""
    def option_of(endpoint: str) -> str:
        if endpoint in listen:
            return "--listen"
        if endpoint in connect:
            return "--connect"
        return config_option
    return option_of
