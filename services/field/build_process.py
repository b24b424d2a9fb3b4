"""Field builds in a child process of the field service (docs/architecture.md, "Map changes").

A build takes about a second of CPU, more on a loaded machine. In the service's own process it would hold the GIL
from the direction queries of the flight for that long, run at the service's real-time priority unless every
build thread is lowered, and a build still under way when the service stops could not be cancelled. In a child
(spawned: a process holding a Zenoh session must not fork), at ordinary priority, it holds nothing of the
service's, and stopping the service terminates it.

The child builds with `hfmpc.services.field.build.build_field`; the field travels back as its constructor's values
and is checked again when it is made here.
"""
from __future__ import annotations

import dataclasses
import multiprocessing
import os
import time

from hfmpc.common.errors import InputError
from hfmpc.common.runtime import BACKGROUND_NICE
from hfmpc.common.scene import Scene
from hfmpc.services.field.build import build_field
from hfmpc.services.field.fieldfile import Field

_POLL_S = 0.1       # how often a waiting build looks whether the service stops
BUILD_TIMEOUT_S = 120.0     # a child that died mid-build leaves its task unanswered: the pool is made anew


def _lower_priority() -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.setpriority(os.PRIO_PROCESS, 0, BACKGROUND_NICE)
    except OSError:
        pass        # builds at the inherited priority: slower for the others, still correct


def _build_values(scene: Scene, method: str, resolution: float) -> dict:
    """The field's constructor values, or {"error": (field, value, reason)} (InputError does not pickle)."""
    try:
        field = build_field(scene, method, resolution=resolution)
    except InputError as exc:
        return {"error": (exc.field, exc.value, exc.reason)}
    values = {f.name: getattr(field, f.name) for f in dataclasses.fields(field)}
    values["meta"] = dict(field.meta)
    return values


class BuildProcess:
    """One child process that builds fields, one at a time (callers wait their turn)."""

    def __init__(self, timeout_s: float = BUILD_TIMEOUT_S):
        self._timeout_s = timeout_s
        self._pool = self._new_pool()
        self._closed = False

    @staticmethod
    def _new_pool():
        return multiprocessing.get_context("spawn").Pool(1, initializer=_lower_priority)

    def build(self, scene: Scene, method: str, resolution: float) -> Field:
        """The field `build_field(scene, method, resolution=resolution)` makes; InputError as it raises them, or
        when the service stops first."""
        try:
            pending = self._pool.apply_async(_build_values, (scene, method, resolution))
            deadline = time.monotonic() + self._timeout_s
            while True:
                try:
                    values = pending.get(timeout=_POLL_S)
                    break
                except multiprocessing.TimeoutError:
                    if self._closed:        # a terminated pool never completes what it held
                        raise InputError("field service", "build", "stopping: the build was abandoned") from None
                    if time.monotonic() > deadline:
                        self._pool.terminate()
                        self._pool = self._new_pool()
                        raise InputError("field service", "build", f"no answer from the build process within "
                                                                   f"{self._timeout_s:g} s: it was restarted") from None
        except InputError:
            raise
        except (ValueError, OSError, multiprocessing.ProcessError) as exc:    # the pool is closed or broken
            raise InputError("field service", "build", f"the build process failed: {exc}") from None
        if "error" in values:
            raise InputError(*values["error"])
        return Field(**values)

    def close(self) -> None:
        """Stop the child, a build under way included."""
        self._closed = True
        self._pool.terminate()
        self._pool.join()
