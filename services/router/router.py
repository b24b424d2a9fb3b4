"""Run a router profile: load it, apply endpoint/credential overrides, open the session in router mode, wait for
the stop event, close. The session's Rust threads do all the routing; Python only holds it open."""
from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from pathlib import Path

import zenoh

from hfmpc.common.errors import InputError
from hfmpc.common.exposure import check_router_exposure, option_of_flags

DICTIONARY_KEY = "transport/auth/usrpwd/dictionary_file"


def router_config(profile: Path | str, listen: Sequence[str] = (), connect: Sequence[str] = (),
                  credentials: Path | str | None = None) -> zenoh.Config:
    """The profile as a Zenoh config. `listen`/`connect` replace its endpoints; `credentials` its usrpwd
    dictionary. A relative dictionary path in the profile is taken relative to the profile's folder (Zenoh
    itself would resolve it against the working directory)."""
    profile = Path(profile)
    if not profile.is_file():
        raise InputError("--profile", str(profile), "no such file")
    try:
        config = zenoh.Config.from_file(str(profile))
    except zenoh.ZError as exc:
        raise InputError("--profile", str(profile), f"not a usable Zenoh config: {_first_line(exc)}") from None
    mode = json.loads(config.get_json("mode"))
    if mode != "router":
        raise InputError("--profile", str(profile), f"mode is {mode!r}, not 'router'")
    dictionary = credentials if credentials is not None else json.loads(config.get_json(DICTIONARY_KEY))
    if dictionary is None:
        raise InputError("--profile", str(profile), "has no usrpwd dictionary_file: every client must log in")
    dictionary_path = Path(dictionary) if credentials is not None else profile.parent / dictionary
    if not dictionary_path.is_file():
        if credentials is not None:
            raise InputError("--credentials", str(dictionary_path), "no such file")
        raise InputError("--profile", str(dictionary_path), "no such file (the profile's usrpwd dictionary_file)")
    config.insert_json5(DICTIONARY_KEY, json.dumps(str(dictionary_path.resolve())))
    for flag, key, endpoints in (("--listen", "listen/endpoints", listen), ("--connect", "connect/endpoints", connect)):
        if endpoints:
            try:
                config.insert_json5(key, json.dumps(list(endpoints)))
            except zenoh.ZError as exc:
                raise InputError(flag, list(endpoints), _first_line(exc)) from None
    check_router_exposure(config, dictionary_path, option_of_flags(listen, connect, "--profile"),
                          "--credentials" if credentials is not None else "--profile")
    return config


def serve(config: zenoh.Config, stop: threading.Event, ready_file: Path | None = None) -> None:
    """Route until `stop` is set; touch `ready_file` once the router listens."""
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        raise InputError("router", json.loads(config.get_json("listen/endpoints")), _first_line(exc)) from None
    try:
        if ready_file is not None:
            ready_file.touch()
        stop.wait()
    finally:
        session.close()


def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__
