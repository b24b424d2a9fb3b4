"""The field service's work, without Zenoh: loaded fields by id, DirectionQuery bytes → DirectionReply bytes, and
FieldInfo bytes. Whatever a query holds, the answer is a reply (an error reply for bad queries), never an exception.
"""
from __future__ import annotations

import itertools
import json
from collections.abc import Mapping

import numpy as np

from hfmpc.common.counters import EventCounter
from hfmpc.common.errors import InputError
from hfmpc.common.messages import DirectionQuery, DirectionReply, FieldInfo, decode, encode, wall_clock_ns
from hfmpc.common.topics import field_query_key, validate_id
from hfmpc.services.field.fieldfile import Field, load_field


def parse_field_spec(spec: str) -> tuple[str, str]:
    """`ID=PATH` → (id, path)."""
    if not isinstance(spec, str) or "=" not in spec:
        raise InputError("--field", spec, "expected ID=PATH")
    field_id, path = spec.split("=", 1)
    if not path:
        raise InputError("--field", spec, "empty PATH")
    return validate_id("--field", field_id), path


def load_fields(specs: list[str]) -> dict[str, Field]:
    """Load every `ID=PATH` field file; ids must be unique."""
    fields: dict[str, Field] = {}
    for spec in specs:
        field_id, path = parse_field_spec(spec)
        if field_id in fields:
            raise InputError("--field", spec, f"field id {field_id!r} given twice")
        fields[field_id] = load_field(path)
    if not fields:
        raise InputError("--field", specs, "at least one field is needed")
    return fields


def warm_up(fields: Mapping[str, Field]) -> None:
    """Query every field once at its grid centre, so that kernel compilation/loading happens before serving."""
    for field in fields.values():
        centre = np.asarray(field.origin) + field.h * np.asarray(field.shape) / 2.0
        field.directions(centre[None, :])


class FieldServer:
    """Answers direction and info queries for fields by id.

    Counters: `queries` answered, `query_errors` (readable queries that cannot be answered: unknown field, a point
    outside the grid), `malformed` (unreadable payloads), `info_queries`.
    """

    def __init__(self, fields: Mapping[str, Field], counters: EventCounter):
        if not fields:
            raise InputError("fields", dict(fields), "at least one field is needed")
        self._fields = {validate_id("field_id", field_id): field for field_id, field in fields.items()}
        self._counters = counters
        self._seq = itertools.count()

    @property
    def field_ids(self) -> tuple[str, ...]:
        return tuple(self._fields)

    def fields(self) -> dict[str, Field]:
        return dict(self._fields)

    def add(self, field_id: str, field: Field) -> None:
        """Serve `field` as `field_id` from now on (a field built for a new goal); an id is never replaced."""
        field_id = validate_id("field_id", field_id)
        if field_id in self._fields:
            raise InputError("field_id", field_id, "is served already")
        field.directions(np.asarray(field.origin)[None, :] + field.h)     # loaded before its first query
        self._fields = {**self._fields, field_id: field}     # one rebinding: a reader sees the old or the new dict

    def handle_query(self, payload: bytes, key_field_id: str | None = None) -> bytes:
        """DirectionReply bytes for DirectionQuery bytes. `key_field_id` is the field whose key the query came on;
        a query naming another field is refused (it would otherwise be answered by the wrong field)."""
        key = field_query_key(key_field_id) if key_field_id is not None else "direction query"
        try:
            query = decode(payload, DirectionQuery)
        except InputError as exc:
            self._counters.malformed(key, exc)
            return self._reply(key_field_id or "", 0, error=f"malformed query: {exc}")
        field = self._fields.get(query.field_id)
        if key_field_id is not None and query.field_id != key_field_id:
            error = f"query for field {query.field_id!r} sent on the key of field {key_field_id!r}"
        elif field is None:
            error = f"unknown field {query.field_id!r} (served: {', '.join(self._fields)})"
        else:
            try:
                directions = field.directions(query.points_m)
            except InputError as exc:
                error = str(exc)
            else:
                self._counters.increment("queries")
                return self._reply(query.field_id, query.seq, directions=directions)
        self._counters.increment("query_errors")
        return self._reply(query.field_id, query.seq, error=error)

    def handle_info(self, field_id: str) -> bytes:
        """FieldInfo bytes of a served field."""
        field = self._fields.get(field_id)
        if field is None:
            raise InputError("field_id", field_id, f"not served (served: {', '.join(self._fields)})")
        self._counters.increment("info_queries")
        return encode(FieldInfo(stamp_ns=wall_clock_ns(), seq=next(self._seq), field_id=field_id,
                                method=field.method, origin_m=field.origin, resolution_m=field.h,
                                shape=tuple(field.shape), meta_json=json.dumps(field.info())))

    def _reply(self, field_id: str, query_seq: int, *, directions: np.ndarray | None = None,
               error: str = "") -> bytes:
        return encode(DirectionReply(stamp_ns=wall_clock_ns(), seq=next(self._seq), field_id=field_id,
                                     query_seq=query_seq,
                                     directions=np.zeros((0, 3)) if directions is None else directions,
                                     error=error[:2000]))
