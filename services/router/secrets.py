"""`hfmpc secrets init [--vehicles cf1,cf2] [--out DIR] [--ground-host H]... [--force]`: the secrets of one
deployment (docs/security.md).

Writes, into DIR (default `secrets/` below the working directory):
- `credentials.txt`: a random password for every user (one per role and vehicle, and the vehicle router), the
  usrpwd dictionary of the ground router;
- `router.json5` and `clients/<user>.json5`, from the role table, each holding its own key and certificate, signed
  by a private CA made for this deployment (its key is never written: see services/router/pki.py);
- with `--ground-host` (the ground PC's addresses or names, which the vehicle PC and viewers dial):
  `router-vehicle.json5` for the vehicle PC, which dials the first of them, and `credentials-vehicle.txt`, its
  dictionary, with its own clients' users only. Without it, the deployment is one machine's: every service on the
  ground router;
- `ca.pem`, the CA's certificate, for tools that want to check a certificate;
- `.gitignore` (`*`), so that the folder stays out of any repository it lies in, and marks it as a secrets folder.

Every file is 0600 (written to a private temporary file, then renamed into place) and the folder 0700. An existing
folder is refused unless `--force` says to replace it, and `--force` replaces only a folder this command wrote.
"""
from __future__ import annotations

import argparse
import ipaddress
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from secrets import token_urlsafe

from hfmpc.common.errors import InputError
from hfmpc.services.router.pki import CertificateAuthority, alternative_names
from hfmpc.services.router.profiles import (GROUND_ROUTER, VEHICLE_ROUTER_USER, Deployment, Tls, VehicleRouter,
                                            checked_vehicles, deployment_files, users)
from hfmpc.services.router.roles import VEHICLE_SIDE, principals

DEFAULT_OUT = Path("secrets")
CREDENTIALS = "credentials.txt"
VEHICLE_CREDENTIALS = "credentials-vehicle.txt"
MARKER = ".gitignore"
MARKER_TEXT = b"# hfmpc secrets init: generated secrets, never commit them\n*\n"
# Every router's certificate names these: its local clients dial them.
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
PASSWORD_BYTES = 24


def _vehicles(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(","))


def checked_ground_hosts(hosts: Sequence[str]) -> tuple[str, ...]:
    """Addresses or DNS names a client can dial: an unspecified address (0.0.0.0, ::) names no host."""
    alternative_names(hosts, "--ground-host")
    for host in hosts:
        try:
            address = ipaddress.ip_address(host)
        except ValueError:
            continue        # a DNS name
        if address.is_unspecified:
            raise InputError("--ground-host", host, "is no host's address: name the ground PC's address")
    return tuple(hosts)


def deployment(vehicles: Sequence[str], ground_hosts: Sequence[str]) -> Deployment:
    """Fresh credentials and certificates for `vehicles`. The ground router's certificate is valid for loopback and
    `ground_hosts`; with `ground_hosts` there is a vehicle router, which dials the first of them."""
    vehicles = checked_vehicles(vehicles, "--vehicles")
    ground_hosts = checked_ground_hosts(ground_hosts)
    names = users(vehicles, vehicle_router=bool(ground_hosts))
    credentials = {user: token_urlsafe(PASSWORD_BYTES) for user in names}
    ca = CertificateAuthority()
    vehicle_router = None
    if ground_hosts:
        vehicle_router = VehicleRouter(ca.issue(VEHICLE_ROUTER_USER, LOOPBACK_NAMES), VEHICLE_CREDENTIALS,
                                       ground_hosts[0])
    tls = Tls(ca.certificate_pem, ground=ca.issue(GROUND_ROUTER, [*LOOPBACK_NAMES, *ground_hosts], dials=False),
              clients={user: ca.issue(user) for user in names if user != VEHICLE_ROUTER_USER},
              vehicle_router=vehicle_router)
    return Deployment(vehicles, credentials, CREDENTIALS, tls=tls)


def _dictionary(credentials: dict[str, str]) -> bytes:
    return "".join(f"{user}:{password}\n" for user, password in credentials.items()).encode()


def files(made: Deployment, out: Path) -> dict[Path, bytes]:
    """Every file of `made` below `out` (path → bytes)."""
    written = {path: text.encode() for path, text in deployment_files(made, out, "`hfmpc secrets init`").items()}
    written[out / CREDENTIALS] = _dictionary(made.credentials)
    if made.tls.vehicle_router is not None:
        vehicle_side = {p.user for p in principals(VEHICLE_SIDE, made.vehicles)}
        written[out / VEHICLE_CREDENTIALS] = _dictionary({u: p for u, p in made.credentials.items()
                                                          if u in vehicle_side})
    written[out / "ca.pem"] = made.tls.ca_pem
    written[out / MARKER] = MARKER_TEXT
    return written


def _check_replaceable(out: Path, force: bool) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError("--out", str(out), "is not a folder")
    if not force:
        raise InputError("--out", str(out), "exists: choose another folder, or pass --force to replace its secrets")
    marker = out / MARKER
    if not (marker.is_file() and marker.read_bytes() == MARKER_TEXT):
        raise InputError("--out", str(out), "was not written by `hfmpc secrets init`: --force replaces only such "
                                            "a folder")


def _write_private(path: Path, data: bytes) -> None:
    """`data` into `path`, never readable by others: a 0600 temporary file beside it, renamed into place."""
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")     # mkstemp: 0600
    try:
        with os.fdopen(descriptor, "wb") as f:
            f.write(data)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def write(out: Path, contents: dict[Path, bytes], force: bool) -> None:
    """Write `contents` below `out` with 0600 files in 0700 folders; an existing `out` needs `force` and must be a
    folder this command wrote (then the client configs it no longer lists are removed)."""
    _check_replaceable(out, force)
    for folder in sorted({p.parent for p in contents}, key=lambda p: len(p.parts)):
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(folder, 0o700)
    for path, data in contents.items():
        _write_private(path, data)
    for stale in (out / "clients").glob("*.json5"):     # users of a vehicle no longer in the deployment
        if stale not in contents:
            stale.unlink()
    if (out / VEHICLE_CREDENTIALS) not in contents:
        for stale in (out / VEHICLE_CREDENTIALS, out / "router-vehicle.json5"):
            stale.unlink(missing_ok=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="init")
    init = sub.add_parser("init", help="generate credentials, a private CA and every router and client config")
    init.add_argument("--vehicles", type=_vehicles, default=("cf1",), metavar="V1,V2",
                      help="vehicle ids (default cf1): one user per role and vehicle")
    init.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder to write (default secrets/)")
    init.add_argument("--ground-host", action="append", default=[], metavar="HOST",
                      help="an address or DNS name of the ground PC that the vehicle PC and viewers dial "
                           "(repeatable; the first is the vehicle router's uplink); without it, no vehicle router")
    init.add_argument("--force", action="store_true", help="replace the secrets of a folder this command wrote")


def run(args: argparse.Namespace) -> int:
    made = deployment(args.vehicles, args.ground_host)
    out = args.out.resolve()
    contents = files(made, out)
    write(out, contents, args.force)
    vehicle = "" if made.tls.vehicle_router is None else \
        f"; the vehicle router dials {made.tls.vehicle_router.ground_host}"
    print(f"secrets: wrote {len(contents)} files for {len(made.credentials)} users and vehicles "
          f"{', '.join(made.vehicles)} to {out} (0600; keep them off any repository){vehicle}", file=sys.stderr)
    return 0
