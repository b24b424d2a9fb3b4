"""The Zenoh configuration files of a routed deployment (docs/architecture.md), generated from the role table so that they
cannot drift from the topic table: `python -m hfmpc.services.router.profiles --credentials FILE --out DIR [--check]`.

- `router.json5`: the main (ground) router: usrpwd against the credentials file, ACL deny-by-default with one policy
  per role (`hfmpc.services.router.roles`), and a link policy for a vehicle-side router (user `vehicle-router`);
- `router-vehicle.json5`: the vehicle-side router: its own clients' roles, connects to the ground router as
  `vehicle-router` and recognises it by its fixed Zenoh id;
- `clients/<role>.json5`: one client config per role (mode client, the local router, that role's user/password).

The credentials file is Zenoh's usrpwd dictionary: one `user:password` per line, a user per role plus
`vehicle-router`. The operator owns it; the shipped `deploy/test-credentials.txt` is for tests only.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from hfmpc.common.errors import InputError
from hfmpc.common.runtime import MAX_ZENOH_MESSAGE_BYTES
from hfmpc.services.router.roles import GROUND_SIDE, ROLES, VEHICLE_SIDE, AclItem, check_roles, client_items, link_items

ROUTER_PORT = 7447
LOCAL_ROUTER = f"tcp/127.0.0.1:{ROUTER_PORT}"
GROUND_LISTEN = f"tcp/0.0.0.0:{ROUTER_PORT}"
GROUND_ENDPOINT = f"tcp/10.0.0.1:{ROUTER_PORT}"     # the vehicle router's uplink; replace with --connect
GROUND_ROUTER_ZID = "6866706d6367726e"              # fixed, so that the vehicle router can tell it by its id
VEHICLE_ROUTER_USER = "vehicle-router"
LEASE_MS = 1000         # = hfmpc.common.runtime.LEASE_MS: a lost peer or host is seen after ~1 s (docs/architecture.md)
KEEP_ALIVE = 4
# A router whose uplink dropped retries quickly, so that a short outage costs little more than itself.
CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
USERS = (*ROLES, VEHICLE_ROUTER_USER)


def read_credentials(path: Path | str) -> dict[str, str]:
    """`user:password` per line (Zenoh's usrpwd dictionary); every role's user and `vehicle-router` required."""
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
    missing = [u for u in USERS if u not in found]
    if missing:
        raise InputError("credentials", str(path), f"no password for {', '.join(missing)}")
    return found


def _rules(subject: str, items: list[AclItem]) -> list[dict]:
    return [{"id": f"{subject}-{i}", "permission": "allow", "flows": [item.flow], "messages": list(item.messages),
             "key_exprs": list(item.keys)} for i, item in enumerate(items)]


def access_control(roles: tuple[str, ...], links: list[tuple[dict, list[AclItem]]]) -> dict:
    """Deny by default; one subject and policy per role (matched by username) and per router link."""
    rules, subjects, policies = [], [], []
    entries = [({"id": name, "usernames": [name]}, client_items(ROLES[name])) for name in roles] + links
    for subject, items in entries:
        own = _rules(subject["id"], items)
        rules += own
        subjects.append(subject)
        policies.append({"id": subject["id"], "rules": [r["id"] for r in own], "subjects": [subject["id"]]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _link() -> dict:
    return {"tx": {"lease": LEASE_MS, "keep_alive": KEEP_ALIVE}, "rx": {"max_message_size": MAX_ZENOH_MESSAGE_BYTES}}


def ground_router(dictionary_file: str) -> dict:
    vehicle_link = ({"id": VEHICLE_ROUTER_USER, "usernames": [VEHICLE_ROUTER_USER]},
                    link_items(near=tuple(ROLES), far=VEHICLE_SIDE))
    return {"mode": "router", "id": GROUND_ROUTER_ZID,
            "listen": {"endpoints": [GROUND_LISTEN]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": _link(), "auth": {"usrpwd": {"dictionary_file": dictionary_file}}},
            "access_control": access_control(tuple(ROLES), [vehicle_link])}


def vehicle_router(dictionary_file: str, credentials: dict[str, str]) -> dict:
    ground_link = ({"id": "ground-router", "zids": [GROUND_ROUTER_ZID]},
                   link_items(near=VEHICLE_SIDE, far=GROUND_SIDE))
    return {"mode": "router",
            "listen": {"endpoints": [LOCAL_ROUTER]},
            "connect": {"endpoints": [GROUND_ENDPOINT], "retry": CONNECT_RETRY},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": _link(), "auth": {"usrpwd": {
                "dictionary_file": dictionary_file, "user": VEHICLE_ROUTER_USER,
                "password": credentials[VEHICLE_ROUTER_USER]}}},
            "access_control": access_control(VEHICLE_SIDE, [ground_link])}


def client(role: str, credentials: dict[str, str]) -> dict:
    if role not in ROLES:
        raise InputError("role", role, f"unknown role (known: {', '.join(ROLES)})")
    return {"mode": "client",
            "connect": {"endpoints": [LOCAL_ROUTER]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": _link(), "auth": {"usrpwd": {"user": role, "password": credentials[role]}}}}


def render(config: dict, what: str, credentials_name: str) -> str:
    header = (f"// {what}\n// Generated by `python -m hfmpc.services.router.profiles` from the role table and "
              f"{credentials_name}: do not edit, regenerate.\n")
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


def profiles(credentials_path: Path, out_dir: Path) -> dict[Path, str]:
    """Every file of the deployment (path → text) for the credentials file `credentials_path`, written to
    `out_dir`. The routers name the credentials file relative to their own folder when it lies inside it."""
    check_roles()
    credentials = read_credentials(credentials_path)
    credentials_path, out_dir = Path(credentials_path).resolve(), Path(out_dir).resolve()
    try:
        dictionary = credentials_path.relative_to(out_dir).as_posix()
    except ValueError:
        dictionary = str(credentials_path)
    name = credentials_path.name
    files = {out_dir / "router.json5": render(ground_router(dictionary), "Main (ground) router: usrpwd + ACL.", name),
             out_dir / "router-vehicle.json5": render(vehicle_router(dictionary, credentials),
                                                      "Vehicle-side router: its clients + the ground uplink.", name)}
    for role in ROLES:
        files[out_dir / "clients" / f"{role}.json5"] = render(client(role, credentials),
                                                              f"Client of role {role}.", name)
    return files


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.router.profiles", description=__doc__.splitlines()[0])
    parser.add_argument("--credentials", required=True, help="user:password per line (one per role)")
    parser.add_argument("--out", required=True, help="folder for router.json5, router-vehicle.json5, clients/")
    parser.add_argument("--check", action="store_true", help="only compare: exit 1 if a file differs")
    args = parser.parse_args(argv)
    try:
        files = profiles(Path(args.credentials), Path(args.out))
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
