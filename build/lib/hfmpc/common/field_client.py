"""Client of the field service for other processes (the planner): directions and info over a Zenoh session.

Takes an open session; imports no Zenoh itself.
"""
from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from hfmpc.common.errors import InputError
from hfmpc.common.messages import DirectionQuery, DirectionReply, FieldInfo, decode, encode, wall_clock_ns
from hfmpc.common.topics import field_info_key, field_query_key, validate_id

# Zenoh's payload of the error reply it makes itself when a queryable does not answer within the timeout.
_ZENOH_TIMEOUT_PAYLOAD = b"Timeout"


class FieldQueryError(RuntimeError):
    """The field service refused the query (its error text is the message), or nothing usable came back."""


class FieldTimeout(FieldQueryError):
    """A field service exists but did not answer within the timeout."""


class FieldClient:
    def __init__(self, session: Any, field_id: str):
        self.field_id = validate_id("field_id", field_id)
        self._session = session
        self._query_key = field_query_key(field_id)
        self._info_key = field_info_key(field_id)
        self._seq = itertools.count()

    def directions(self, points: np.ndarray, timeout_s: float = 0.05) -> np.ndarray:
        """(K, 3) unit directions (zero rows: no guidance) at (K, 3) points. Bad points raise InputError before
        anything is sent; a refused or missing answer raises FieldQueryError / FieldTimeout."""
        query = DirectionQuery(stamp_ns=wall_clock_ns(), seq=next(self._seq), field_id=self.field_id,
                               points_m=points)
        reply = self._decode(self._ask(self._query_key, encode(query), timeout_s), DirectionReply)
        if reply.error:
            raise FieldQueryError(f"field {self.field_id!r}: {reply.error}")
        if reply.query_seq != query.seq or reply.directions.shape != query.points_m.shape:
            raise FieldQueryError(f"field {self.field_id!r}: reply to query {reply.query_seq} with "
                                  f"{len(reply.directions)} rows, expected query {query.seq} with "
                                  f"{len(query.points_m)}")
        return np.array(reply.directions)

    def info(self, timeout_s: float = 1.0) -> FieldInfo:
        return self._decode(self._ask(self._info_key, b"", timeout_s), FieldInfo)

    def _ask(self, key: str, payload: bytes, timeout_s: float) -> bytes:
        if not (isinstance(timeout_s, (int, float)) and 0 < timeout_s < float("inf")):
            raise InputError("timeout_s", timeout_s, "must be a finite number > 0")
        replies = self._session.get(key, payload=payload, timeout=timeout_s)
        reply = next(iter(replies), None)       # the first answer; the channel closes empty when none can come
        if reply is None:
            raise FieldQueryError(f"no field service answers on {key}")
        if reply.ok is None:
            text = reply.err.payload.to_bytes()
            if text == _ZENOH_TIMEOUT_PAYLOAD:
                raise FieldTimeout(f"no answer on {key} within {timeout_s * 1e3:.0f} ms")
            raise FieldQueryError(f"error reply on {key}: {text.decode('utf-8', 'replace')}")
        return reply.ok.payload.to_bytes()

    def _decode(self, payload: bytes, expected_type: type) -> Any:
        try:
            return decode(payload, expected_type)
        except InputError as exc:
            raise FieldQueryError(f"field {self.field_id!r}: unreadable reply ({exc})") from None
