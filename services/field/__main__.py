"""`python -m hfmpc.services.field --field ID=PATH [--field ID=PATH ...] [--scene SCENE] [shared flags]`: the field
service process.

Serves `hfmpc/field/<ID>/query` (DirectionQuery → DirectionReply) and `hfmpc/field/<ID>/info` (→ FieldInfo) for
every loaded field and, with `--scene`, `hfmpc/field/<ID>/build` (FieldBuild → FieldBuilt: the field of ID's kind
and grid for a new goal or map version, then served as `<ID>-g<k>[-m<v>]`) and `hfmpc/map/current` (→ the newest
MapUpdate adopted from `hfmpc/map/update`); holds the liveliness token `hfmpc/<v>/field/alive`,
publishes Status at 1 Hz, and exits 0 on SIGINT/SIGTERM. Bad flags or field files: one line on stderr, exit 2.
"""
from __future__ import annotations

import argparse
import contextlib
import sys
import threading

from hfmpc.common.map_client import fetch_map_in_background
from hfmpc.common.messages import MapUpdate, encode
from hfmpc.common.runtime import RateLoop, ServiceContext, add_realtime_flag, service_flags
from hfmpc.common.service_kit import STATUS_PERIOD_S, Inbox, QueryWorker, run_service
from hfmpc.common.resources import scene_flag
from hfmpc.common.scene import Scene, load_scene
from hfmpc.common.topics import MAP_CURRENT_KEY, MAP_UPDATE_KEY, field_build_key, field_info_key, field_query_key
from hfmpc.services.field.fieldfile import Field
from hfmpc.services.field.build import build_field
from hfmpc.services.field.build_process import BuildProcess
from hfmpc.services.field.goal_builds import GoalFieldBuilder
from hfmpc.services.field.service import FieldServer, load_fields, warm_up


BUILD_QUEUE = 4                 # build requests waiting beyond these are dropped (counted): each takes ~1 s
BUILD_CLOSE_TIMEOUT_S = 5.0     # the worker answers a build the stop abandoned, then ends


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.field", parents=[service_flags()],
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--field", action="append", required=True, metavar="ID=PATH",
                        help="serve the field file PATH as field ID (repeatable)")
    parser.add_argument("--scene", type=scene_flag, metavar="SCENE",
                        help="the scene of the fields (file or shipped name): fields for new goals are built on it")
    add_realtime_flag(parser, "field")
    return parser


def serve(ctx: ServiceContext, fields: dict[str, Field], scene: Scene | None) -> None:
    server = FieldServer(fields, ctx.counters)
    # Queries are answered on the worker's thread, not inside the Zenoh callback. The work itself is small (K ≤
    # ~100 points, microseconds of numba), but a callback runs on a Zenoh thread: it must never block or call back
    # into Zenoh (deadlock risk), and a bounded queue turns a flood of queries into counted drops instead of a
    # stalled transport (which would also starve the lease keep-alives). Builds take up to seconds: they have a
    # worker of their own, so that direction queries never wait behind one.
    worker = QueryWorker(ctx.counters, ctx.log)
    build_worker = QueryWorker(ctx.counters, ctx.log, capacity=BUILD_QUEUE, name="field-builds")
    queryables = []

    def declare(field_id: str) -> None:
        query_key, info_key = field_query_key(field_id), field_info_key(field_id)
        queryables.append(ctx.session.declare_queryable(query_key, worker.callback(
            query_key, lambda payload: server.handle_query(payload, key_field_id=field_id))))
        queryables.append(ctx.session.declare_queryable(info_key, worker.callback(
            info_key, lambda _payload: server.handle_info(field_id))))

    def serve_built(field_id: str, field: Field) -> None:
        server.add(field_id, field)
        declare(field_id)
        ctx.log.info("serving %s (%s) for the goal %s", field_id, field.method, field.meta["goal_center"])

    builds = BuildProcess() if scene is not None else None
    builder = GoalFieldBuilder(scene, server.fields, serve_built, ctx.counters,
                               build=builds.build if builds is not None else build_field)
    maps = Inbox(ctx, "maps", 8)
    adopting = threading.Lock()     # one taker at a time: a build never judges a version another thread holds

    def adopt_maps() -> None:
        with adopting:
            for update in maps.take_all():
                if builder.map is not None and builder.map.apply(update):
                    ctx.counters.increment("map_updates")
                    ctx.log.info("map version %d: %d boxes added to the scene's", update.map_version,
                                 len(update.names))

    def current_map(_payload: bytes) -> bytes:
        adopt_maps()
        return encode(builder.map.latest_update)

    def build(payload: bytes, base_id: str) -> bytes:
        adopt_maps()
        return builder.handle(payload, base_id)

    try:
        for field_id in server.field_ids:
            declare(field_id)
            build_key = field_build_key(field_id)
            queryables.append(ctx.session.declare_queryable(build_key, build_worker.callback(
                build_key, lambda payload, fid=field_id: build(payload, fid))))
        if builder.map is not None:
            queryables.append(ctx.session.declare_subscriber(MAP_UPDATE_KEY, maps.callback(MapUpdate)))
            queryables.append(ctx.session.declare_queryable(MAP_CURRENT_KEY, worker.callback(
                MAP_CURRENT_KEY, current_map)))
            fetch_map_in_background(ctx.session, maps.put, ctx.log)    # restarted: the map the others hold
        ctx.declare_alive()     # only now: alive means the queryables are declared
        if scene is not None:
            threading.Thread(target=_warm_builds, args=(ctx, builder), name="field-build-warm-up",
                             daemon=True).start()
        ctx.log.info("serving %s", ", ".join(f"{fid} ({fields[fid].method})" for fid in server.field_ids))
        ctx.publish_status("ok")
        loop = RateLoop(STATUS_PERIOD_S, stop=ctx.stop)
        while loop.wait():
            adopt_maps()
            ctx.publish_status("ok")
        ctx.publish_status("stopping")
    finally:
        if builds is not None:
            builds.close()      # a build under way ends here: its request gets no answer
        build_worker.close(timeout_s=BUILD_CLOSE_TIMEOUT_S)     # no field is added once the queryables go
        for queryable in queryables:
            queryable.undeclare()
        worker.close()


def _warm_builds(ctx: ServiceContext, builder: GoalFieldBuilder) -> None:
    try:
        builder.warm_up()
    except Exception:       # a scene too small for the coarse grid, or stopped: the first build compiles instead
        ctx.log.warning("warming up the field builds failed: %s", sys.exc_info()[1])


def _loaded(args: argparse.Namespace, _closing: contextlib.ExitStack) -> tuple[dict[str, Field], Scene | None]:
    fields = load_fields(args.field)
    warm_up(fields)     # before going alive: the first query must not wait for kernel compilation
    return fields, load_scene(args.scene) if args.scene else None


def main(argv: list[str] | None = None) -> int:
    return run_service("field", build_parser(), argv, lambda ctx, _args, loaded: serve(ctx, *loaded),
                       prepare=_loaded, alive=False)


if __name__ == "__main__":
    sys.exit(main())
