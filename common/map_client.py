"""Which map version the fleet holds (`hfmpc/map/current`): the field service, the planner and the validator each
answer with the newest they adopted, so that one restarted after a map change adopts it again, and `hfmpc map`
edits the newest any of them holds. Replies are decoded like every message (trusted for nothing but being a valid
MapUpdate); the newest version among them wins."""
from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

from hfmpc.common.errors import InputError
from hfmpc.common.messages import MapUpdate, decode
from hfmpc.common.topics import MAP_CURRENT_KEY

if TYPE_CHECKING:
    import zenoh

MAP_FETCH_TIMEOUT_S = 2.0


def fetch_map(session: zenoh.Session, timeout_s: float = MAP_FETCH_TIMEOUT_S) -> MapUpdate | None:
    """The newest MapUpdate a field service answers with, or None when none answers in `timeout_s`."""
    newest = None
    for reply in session.get(MAP_CURRENT_KEY, timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            update = decode(reply.ok.payload.to_bytes(), MapUpdate)
        except InputError:
            continue
        if newest is None or update.map_version > newest.map_version:
            newest = update
    return newest


def serve_map(session: zenoh.Session, current: Callable[[], MapUpdate], counters, log: logging.Logger):
    """Answer `hfmpc/map/current` with `current()` (on a worker thread, never in the Zenoh callback): (queryable,
    worker), both to be closed by the caller."""
    from hfmpc.common.messages import encode
    from hfmpc.common.service_kit import QueryWorker

    worker = QueryWorker(counters, log, capacity=8, name="map-current")
    queryable = session.declare_queryable(MAP_CURRENT_KEY, worker.callback(MAP_CURRENT_KEY,
                                                                          lambda _payload: encode(current())))
    return queryable, worker


def fetch_map_in_background(session: zenoh.Session, take: Callable[[MapUpdate], None], log: logging.Logger,
                            timeout_s: float = MAP_FETCH_TIMEOUT_S) -> threading.Thread:
    """`fetch_map` on a thread of its own, handing the answer (if any) to `take` (which must not block)."""
    def run() -> None:
        try:
            update = fetch_map(session, timeout_s)
        except Exception:       # a closing session: nothing to adopt
            log.debug("asking for the current map failed", exc_info=True)
            return
        if update is not None:
            take(update)
    thread = threading.Thread(target=run, name="map-fetch", daemon=True)
    thread.start()
    return thread
