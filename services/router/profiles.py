"""The Zenoh configuration files of a routed deployment (docs/security.md), generated from the role table so that
they cannot drift from the topic table.

Two kinds of deployment:
- the **loopback test profile** shipped in deploy/ (`python -m hfmpc.services.router.profiles --credentials
  deploy/test-credentials.txt --out deploy`): one router on `tcp/127.0.0.1`, usrpwd with the repository's public
  test credentials, and one client config per user. It serves one host, and `hfmpc router` refuses to serve it on
  any other address;
- a **deployment across machines**, written by `hfmpc secrets init` (hfmpc.services.router.secrets): generated
  credentials and a private CA; the ground router listens on TLS with mutual TLS plus usrpwd, the vehicle router
  dials it the same way, and every client presents its own certificate.

Files: `router.json5` (the ground router: usrpwd against the credentials file, ACL deny-by-default with one policy
per user and one for the vehicle router's link), `router-vehicle.json5` (with TLS only: the vehicle-side router,
its own clients' users, and its uplink, which trusts the ground router by its certificate), and
`clients/<user>.json5` (mode client, the local router, that user's password and certificate). A user is a role of
one vehicle (`planner@cf1`) or a fleet role (`recorder`): hfmpc.services.router.roles.
"""
from __future__ import annotations

import argparse
import base64
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh
from cryptography import x509

from hfmpc.common.errors import InputError
from hfmpc.common.runtime import MAX_ZENOH_MESSAGE_BYTES
from hfmpc.common.topics import validate_vehicle
from hfmpc.services.router.pki import Issued
from hfmpc.services.router.roles import (GROUND_SIDE, ROLES, VEHICLE_SIDE, AclItem, Principal, check_roles,
                                         client_items, link_items, principals)

ROUTER_PORT = 7447
GROUND_ROUTER = "ground-router"     # common name of the ground router's certificate: how the vehicle router knows it
VEHICLE_ROUTER_USER = "vehicle-router"
TEST_VEHICLES = ("cf1", "cf2")      # the users of the loopback test profile
LEASE_MS = 1000         # = hfmpc.common.runtime.LEASE_MS: a lost peer or host is seen after ~1 s (docs/architecture.md)
KEEP_ALIVE = 4
# A router whose uplink dropped retries quickly, so that a short outage costs little more than itself.
CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


def users(vehicles: Sequence[str], vehicle_router: bool = False) -> list[str]:
    """Every user of a deployment of `vehicles`: each role's (per vehicle where the role is), and with
    `vehicle_router` the vehicle router's, which logs in to the ground router."""
    return [p.user for p in principals(tuple(ROLES), vehicles)] + ([VEHICLE_ROUTER_USER] if vehicle_router else [])


def checked_vehicles(vehicles: Sequence[str], option: str = "vehicles") -> tuple[str, ...]:
    """Distinct vehicle ids usable in user names (`role@vehicle`) and credential lines (`user:password`)."""
    vehicles = tuple(vehicles)
    if not vehicles or len(set(vehicles)) != len(vehicles):
        raise InputError(option, ",".join(map(str, vehicles)), "must name one or more distinct vehicle ids")
    for vehicle in vehicles:
        try:
            validate_vehicle(vehicle)
        except InputError as exc:
            raise InputError(option, vehicle, exc.reason) from None
        if any(c in vehicle for c in ":@,"):
            raise InputError(option, vehicle, "must not contain ':', '@' or ','")
    return vehicles


def read_credentials(path: Path | str, required: Sequence[str]) -> dict[str, str]:
    """`user:password` per line (Zenoh's usrpwd dictionary); a password for every user of `required`."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise InputError("credentials", str(path), f"cannot read: {exc.strerror}") from None
    found: dict[str, str] = {}
    for number, line in enumerate(lines, 1):
        user, sep, password = line.partition(":")
        if not sep or not user or not password or user != user.strip() or password != password.strip():
            raise InputError("credentials", f"{path}:{number}", "expected user:password (no blanks around them)")
        if user in found:
            raise InputError("credentials", f"{path}:{number}", f"user {user!r} given twice")
        found[user] = password
    missing = [u for u in required if u not in found]
    if missing:
        raise InputError("credentials", str(path), f"no password for {', '.join(missing)}")
    return found


@dataclass(frozen=True)
class VehicleRouter:
    """The vehicle PC's router: its certificate, its own usrpwd dictionary, and the ground router's address."""
    issued: Issued
    dictionary: str
    ground_host: str


@dataclass(frozen=True)
class Tls:
    """A deployment's certificates (services/router/pki.py): the CA's, the ground router's, one per client user,
    and the vehicle router (None: a one-machine deployment, whose ground router serves every service)."""
    ca_pem: bytes
    ground: Issued
    clients: dict[str, Issued]
    vehicle_router: VehicleRouter | None = None


@dataclass(frozen=True)
class Deployment:
    vehicles: tuple[str, ...]
    credentials: dict[str, str]
    dictionary: str                     # the ground router's usrpwd dictionary file, as its config names it
    tls: Tls | None = None              # None: the loopback test profile (plain TCP)

    def __post_init__(self) -> None:
        checked_vehicles(self.vehicles)

    @property
    def local_router(self) -> str:
        """Where a client dials its host's router: an address every router certificate names."""
        return f"{'tcp' if self.tls is None else 'tls'}/127.0.0.1:{ROUTER_PORT}"


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _tls_section(tls: Tls, listen: Issued | None, connect: Issued | None) -> dict:
    """`transport/link/tls`: the CA that every peer's certificate must chain to, mutual TLS, and the key and
    certificate this side listens and dials with (inline, so that one file holds everything one process needs)."""
    section = {"root_ca_certificate_base64": _b64(tls.ca_pem), "enable_mtls": True, "verify_name_on_connect": True}
    if listen is not None:
        section |= {"listen_private_key_base64": _b64(listen.key_pem),
                    "listen_certificate_base64": _b64(listen.certificate_pem)}
    if connect is not None:
        section |= {"connect_private_key_base64": _b64(connect.key_pem),
                    "connect_certificate_base64": _b64(connect.certificate_pem)}
    return section


def _link(deployment: Deployment, listen: Issued | None = None, connect: Issued | None = None) -> dict:
    link = {"tx": {"lease": LEASE_MS, "keep_alive": KEEP_ALIVE}, "rx": {"max_message_size": MAX_ZENOH_MESSAGE_BYTES}}
    if deployment.tls is not None:
        link["tls"] = _tls_section(deployment.tls, listen, connect)
    return link


def _subject(user: str, deployment: Deployment) -> dict:
    """A client of the router: its username and, over TLS, the common name of its certificate, both required."""
    subject = {"id": user, "usernames": [user]}
    if deployment.tls is not None:
        subject["cert_common_names"] = [user]
    return subject


def _rules(subject: str, items: list[AclItem]) -> list[dict]:
    return [{"id": f"{subject}-{i}", "permission": "allow", "flows": [item.flow], "messages": list(item.messages),
             "key_exprs": list(item.keys)} for i, item in enumerate(items)]


def access_control(entries: list[tuple[dict, list[AclItem]]]) -> dict:
    """Deny by default; one policy per (subject, items): a client user or a router link."""
    rules, subjects, policies = [], [], []
    for subject, items in entries:
        own = _rules(subject["id"], items)
        rules += own
        subjects.append(subject)
        policies.append({"id": subject["id"], "rules": [r["id"] for r in own], "subjects": [subject["id"]]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _clients(roles: Sequence[str], deployment: Deployment) -> list[tuple[dict, list[AclItem]]]:
    return [(_subject(p.user, deployment), client_items(p)) for p in principals(roles, deployment.vehicles)]


def ground_router(deployment: Deployment) -> dict:
    entries = _clients(tuple(ROLES), deployment)
    tls = deployment.tls
    if tls is not None and tls.vehicle_router is not None:     # the vehicle router's link: its user and certificate
        entries.append((_subject(VEHICLE_ROUTER_USER, deployment),
                        link_items(near=principals(GROUND_SIDE, deployment.vehicles),
                                   far=principals(VEHICLE_SIDE, deployment.vehicles))))
    listen = f"tcp/127.0.0.1:{ROUTER_PORT}" if tls is None else f"tls/0.0.0.0:{ROUTER_PORT}"
    return {"mode": "router",
            "listen": {"endpoints": [listen]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": _link(deployment, listen=None if tls is None else tls.ground),
                          "auth": {"usrpwd": {"dictionary_file": deployment.dictionary}}},
            "access_control": access_control(entries)}


def vehicle_router(deployment: Deployment) -> dict:
    """The vehicle side's router (TLS deployments only): it trusts the ground router by the common name of a
    certificate that the deployment's CA signed, and logs in to it as `vehicle-router`."""
    tls = deployment.tls
    if tls is None or tls.vehicle_router is None:
        raise InputError("tls", None, "a vehicle router needs the deployment's certificates and the ground "
                                      "router's address (hfmpc secrets init --ground-host)")
    vehicle = tls.vehicle_router
    ground_link = ({"id": GROUND_ROUTER, "cert_common_names": [GROUND_ROUTER]},
                   link_items(near=principals(VEHICLE_SIDE, deployment.vehicles),
                              far=principals(GROUND_SIDE, deployment.vehicles)))
    return {"mode": "router",
            "listen": {"endpoints": [f"tls/127.0.0.1:{ROUTER_PORT}"]},
            "connect": {"endpoints": [f"tls/{_host(vehicle.ground_host)}:{ROUTER_PORT}"], "retry": CONNECT_RETRY},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": _link(deployment, listen=vehicle.issued, connect=vehicle.issued),
                          "auth": {"usrpwd": {"dictionary_file": vehicle.dictionary,
                                              "user": VEHICLE_ROUTER_USER,
                                              "password": deployment.credentials[VEHICLE_ROUTER_USER]}}},
            "access_control": access_control(_clients(VEHICLE_SIDE, deployment) + [ground_link])}


def _host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def client(principal: Principal, deployment: Deployment) -> dict:
    user = principal.user
    issued = None if deployment.tls is None else deployment.tls.clients[user]
    return {"mode": "client",
            "connect": {"endpoints": [deployment.local_router]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": _link(deployment, connect=issued),
                          "auth": {"usrpwd": {"user": user, "password": deployment.credentials[user]}}}}


def client_path(clients_dir: Path, role: str, vehicle: str) -> Path:
    """The client config that `role` uses when it runs for `vehicle`."""
    principal = Principal(role, vehicle if ROLES[role].per_vehicle else None)
    return clients_dir / f"{principal.user}.json5"


def listen_certificate_names(profile: Path) -> list[str]:
    """The addresses and DNS names of the certificate a router profile listens with ([] without TLS)."""
    try:
        encoded = json.loads(zenoh.Config.from_file(str(profile)).get_json(
            "transport/link/tls/listen_certificate_base64"))
    except zenoh.ZError as exc:
        raise InputError("--profile", str(profile), f"not a usable Zenoh config: {exc}") from None
    if not encoded:
        return []
    certificate = x509.load_pem_x509_certificate(base64.b64decode(encoded))
    try:
        names = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return []
    return [*names.get_values_for_type(x509.DNSName), *map(str, names.get_values_for_type(x509.IPAddress))]


def render(config: dict, what: str, source: str) -> str:
    header = f"// {what}\n// Generated by {source}: do not edit, regenerate.\n"
    return header + _json(config, 0) + "\n"


def _json(value: object, depth: int, width: int = 116) -> str:
    """JSON (valid JSON5), one short object or list per line, so that every rule reads on one line."""
    flat = json.dumps(value, separators=(", ", ": "))
    if len(flat) + 2 * depth <= width or not isinstance(value, (dict, list)) or not value:
        return flat
    pad, inner = "  " * depth, "  " * (depth + 1)
    if isinstance(value, dict):
        rows = [f"{inner}{json.dumps(k)}: {_json(v, depth + 1, width - len(k) - 4)}" for k, v in value.items()]
        return "{\n" + ",\n".join(rows) + f"\n{pad}}}"
    rows = [f"{inner}{_json(v, depth + 1, width)}" for v in value]
    return "[\n" + ",\n".join(rows) + f"\n{pad}]"


def deployment_files(deployment: Deployment, out_dir: Path, source: str) -> dict[Path, str]:
    """Every config file of `deployment` (path → text) below `out_dir`."""
    check_roles()
    files = {out_dir / "router.json5": render(ground_router(deployment), "Ground router.", source)}
    if deployment.tls is not None and deployment.tls.vehicle_router is not None:
        files[out_dir / "router-vehicle.json5"] = render(vehicle_router(deployment),
                                                         "Vehicle-side router: its clients + the ground uplink.",
                                                         source)
    for principal in principals(tuple(ROLES), deployment.vehicles):
        files[out_dir / "clients" / f"{principal.user}.json5"] = render(
            client(principal, deployment), f"Client {principal.user} (role {principal.role}).", source)
    return files


def loopback_profile(credentials_path: Path, out_dir: Path,
                     vehicles: Sequence[str] = TEST_VEHICLES) -> dict[Path, str]:
    """The loopback test profile for the credentials file `credentials_path`, written to `out_dir`. The router
    names the credentials file relative to its own folder when it lies inside it."""
    credentials_path, out_dir = Path(credentials_path).resolve(), Path(out_dir).resolve()
    credentials = read_credentials(credentials_path, users(vehicles))
    try:
        dictionary = credentials_path.relative_to(out_dir).as_posix()
    except ValueError:
        dictionary = str(credentials_path)
    deployment = Deployment(tuple(vehicles), credentials, dictionary)
    source = f"`python -m hfmpc.services.router.profiles` from the role table and {credentials_path.name}"
    return deployment_files(deployment, out_dir, source)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hfmpc.services.router.profiles",
        description="Write the loopback test profile (router.json5, clients/) from a credentials file. "
                    "Deployments across machines: hfmpc secrets init.")
    parser.add_argument("--credentials", required=True, help="user:password per line (one per user)")
    parser.add_argument("--out", required=True, help="folder for router.json5 and clients/")
    parser.add_argument("--vehicles", default=",".join(TEST_VEHICLES), help="vehicle ids, comma-separated")
    parser.add_argument("--check", action="store_true", help="only compare: exit 1 if a file differs")
    args = parser.parse_args(argv)
    try:
        files = loopback_profile(Path(args.credentials), Path(args.out), tuple(args.vehicles.split(",")))
    except InputError as exc:
        print(f"profiles: error: {exc}", file=sys.stderr)
        return 2
    stale = [p for p, text in files.items() if not p.exists() or p.read_text() != text]
    if args.check:
        for path in stale:
            print(f"profiles: out of date: {path}", file=sys.stderr)
        return 1 if stale else 0
    for path in stale:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(files[path])
        os.chmod(path, 0o600)       # they hold passwords
        print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
