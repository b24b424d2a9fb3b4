"""`python -m hfmpc.services.field --field ID=PATH [--field ID=PATH ...] [shared flags]`: the field service process.

Serves `hfmpc/field/<ID>/query` (DirectionQuery → DirectionReply) and `hfmpc/field/<ID>/info` (→ FieldInfo) for
every loaded field, holds the liveliness token `hfmpc/<v>/field/alive`, publishes Status at 1 Hz, and exits 0
on SIGINT/SIGTERM. Bad flags or field files: one line on stderr, exit 2.
"""
from __future__ import annotations

import argparse
import contextlib
import sys

from hfmpc.common.runtime import RateLoop, ServiceContext, add_realtime_flag, service_flags
from hfmpc.common.service_kit import STATUS_PERIOD_S, QueryWorker, run_service
from hfmpc.common.topics import field_info_key, field_query_key
from hfmpc.services.field.fieldfile import Field
from hfmpc.services.field.service import FieldServer, load_fields, warm_up


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.field", parents=[service_flags()],
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--field", action="append", required=True, metavar="ID=PATH",
                        help="serve the field file PATH as field ID (repeatable)")
    add_realtime_flag(parser, "field")
    return parser


def serve(ctx: ServiceContext, fields: dict[str, Field]) -> None:
    server = FieldServer(fields, ctx.counters)
    # Queries are answered on the worker's thread, not inside the Zenoh callback. The work itself is small (K ≤
    # ~100 points, microseconds of numba), but a callback runs on a Zenoh thread: it must never block or call back
    # into Zenoh (deadlock risk), and a bounded queue turns a flood of queries into counted drops instead of a
    # stalled transport (which would also starve the lease keep-alives).
    worker = QueryWorker(ctx.counters, ctx.log)
    queryables = []
    try:
        for field_id in server.field_ids:
            query_key, info_key = field_query_key(field_id), field_info_key(field_id)
            queryables.append(ctx.session.declare_queryable(query_key, worker.callback(
                query_key, lambda payload, fid=field_id: server.handle_query(payload, key_field_id=fid))))
            queryables.append(ctx.session.declare_queryable(info_key, worker.callback(
                info_key, lambda _payload, fid=field_id: server.handle_info(fid))))
        ctx.declare_alive()     # only now: alive means the queryables are declared
        ctx.log.info("serving %s", ", ".join(f"{fid} ({fields[fid].method})" for fid in server.field_ids))
        ctx.publish_status("ok")
        loop = RateLoop(STATUS_PERIOD_S, stop=ctx.stop)
        while loop.wait():
            ctx.publish_status("ok")
        ctx.publish_status("stopping")
    finally:
        for queryable in queryables:
            queryable.undeclare()
        worker.close()


def _loaded(args: argparse.Namespace, _closing: contextlib.ExitStack) -> dict[str, Field]:
    fields = load_fields(args.field)
    warm_up(fields)     # before going alive: the first query must not wait for kernel compilation
    return fields


def main(argv: list[str] | None = None) -> int:
    return run_service("field", build_parser(), argv, lambda ctx, _args, fields: serve(ctx, fields),
                       prepare=_loaded, alive=False)


if __name__ == "__main__":
    sys.exit(main())
