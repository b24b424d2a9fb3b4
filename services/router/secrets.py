"""`hfmpc secrets init [--vehicles cf1,cf2] [--out DIR] [--ground-host H]... [--force]`: the secrets of one
deployment across machines (docs/security.md).

Writes, into DIR (default `secrets/` below the working directory):
- `credentials.txt`: a random password for every user (one per role and vehicle, and the vehicle router), the
  usrpwd dictionary of the ground router; `credentials-vehicle.txt`: the vehicle router's, with its own clients'
  users only;
- `router.json5` (ground PC), `router-vehicle.json5` (vehicle PC) and `clients/<user>.json5`, from the role table,
  each holding its own key and certificate, signed by a private CA made for this deployment (its key is never
  written: see hfmpc.services.router.pki);
- `ca.pem`, the CA's certificate, for tools that want to check a certificate;
- `.gitignore` (`*`), so that the folder stays out of any repository it lies in.

Every file is 0600 and the folder 0700. An existing folder is refused unless `--force` says to replace it.
"""
from __future__ import annotations

import argparse
import os
import secrets as random
import sys
from collections.abc import Sequence
from pathlib import Path

from hfmpc.common.errors import InputError
from hfmpc.services.router.pki import CertificateAuthority, alternative_names
from hfmpc.services.router.roles import VEHICLE_SIDE, principals
from hfmpc.services.router.profiles import (GROUND_ROUTER, VEHICLE_ROUTER_USER, Deployment, Tls, deployment_files,
                                            users)

DEFAULT_OUT = Path("secrets")
CREDENTIALS = "credentials.txt"
VEHICLE_CREDENTIALS = "credentials-vehicle.txt"    # the vehicle router's clients only: what the vehicle PC holds
# Every router's certificate names these: its local clients dial them.
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
PASSWORD_BYTES = 24


def _vehicles(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(","))


def deployment(vehicles: Sequence[str], ground_hosts: Sequence[str]) -> Deployment:
    """Fresh credentials and certificates for `vehicles`; the ground router's certificate is valid for
    `ground_hosts` besides loopback, and the vehicle router dials the first of them (or localhost)."""
    alternative_names(ground_hosts, "--ground-host")     # a bad host is refused before anything is generated
    names = users(vehicles)
    credentials = {user: random.token_urlsafe(PASSWORD_BYTES) for user in names}
    ca = CertificateAuthority()
    tls = Tls(ca.certificate_pem,
              ground=ca.issue(GROUND_ROUTER, [*LOOPBACK_NAMES, *ground_hosts]),
              vehicle_router=ca.issue(VEHICLE_ROUTER_USER, LOOPBACK_NAMES),
              clients={user: ca.issue(user) for user in names if user != VEHICLE_ROUTER_USER})
    return Deployment(tuple(vehicles), credentials, CREDENTIALS, vehicle_dictionary=VEHICLE_CREDENTIALS, tls=tls,
                      ground_host=ground_hosts[0] if ground_hosts else "localhost")


def files(deployment_: Deployment, out: Path) -> dict[Path, bytes]:
    source = "`hfmpc secrets init`"
    written = {path: text.encode() for path, text in deployment_files(deployment_, out, source).items()}
    written[out / CREDENTIALS] = _dictionary(deployment_.credentials)
    vehicle_side = {p.user for p in principals(VEHICLE_SIDE, deployment_.vehicles)}
    written[out / VEHICLE_CREDENTIALS] = _dictionary({u: p for u, p in deployment_.credentials.items()
                                                      if u in vehicle_side})
    written[out / "ca.pem"] = deployment_.tls.ca_pem
    written[out / ".gitignore"] = b"# generated secrets: never commit them\n*\n"
    return written


def _dictionary(credentials: dict[str, str]) -> bytes:
    return "".join(f"{user}:{password}\n" for user, password in credentials.items()).encode()


def write(out: Path, contents: dict[Path, bytes], force: bool) -> None:
    """Write `contents` below `out` with 0600 files in 0700 folders; an existing `out` needs `force`."""
    if out.exists() and not force:
        raise InputError("--out", str(out), "exists: choose another folder, or pass --force to replace its secrets")
    if out.exists() and not out.is_dir():
        raise InputError("--out", str(out), "is not a folder")
    if out.exists():
        for stale in (out / "clients").glob("*.json5"):     # users of a vehicle no longer in the deployment
            stale.unlink()
    old_umask = os.umask(0o077)
    try:
        for path, data in contents.items():
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(descriptor, "wb") as f:
                f.write(data)
            os.chmod(path, 0o600)       # a file that existed keeps its mode through O_CREAT
        for folder in {p.parent for p in contents}:
            os.chmod(folder, 0o700)
    finally:
        os.umask(old_umask)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="init")
    init = sub.add_parser("init", help="generate credentials, a private CA and every router and client config")
    init.add_argument("--vehicles", type=_vehicles, default=("cf1",), metavar="V1,V2",
                      help="vehicle ids (default cf1): one user per role and vehicle")
    init.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder to write (default secrets/)")
    init.add_argument("--ground-host", action="append", default=[], metavar="HOST",
                      help="an address or DNS name of the ground PC that the vehicle PC and viewers dial "
                           "(repeatable; the first is the vehicle router's uplink); loopback is always included")
    init.add_argument("--force", action="store_true", help="replace the secrets of an existing folder")


def run(args: argparse.Namespace) -> int:
    made = deployment(args.vehicles, args.ground_host)
    out = args.out.resolve()
    contents = files(made, out)
    write(out, contents, args.force)
    print(f"secrets: wrote {len(contents)} files for {len(made.credentials)} users and vehicles "
          f"{', '.join(made.vehicles)} to {out} (0600; keep them off any repository)", file=sys.stderr)
    return 0
