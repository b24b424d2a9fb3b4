"""Build a guidance field for a scene: the domain (docs/methods.md), then the harmonic (§4.2) or Dijkstra (§4.4) solve."""
from __future__ import annotations

import time
from typing import Callable

from hfmpc.common.errors import InputError
from hfmpc.common.grid import build_domain
from hfmpc.common.scene import Scene
from hfmpc.common.dijkstra import solve_dijkstra
from hfmpc.services.field.fieldfile import Field
from hfmpc.services.field.harmonic import solve_harmonic

METHODS = ("harmonic", "dijkstra")
PROGRESS_INTERVAL_S = 0.5


def build_field(scene: Scene, method: str, *, resolution: float | None = None, tol: float | None = None,
                solver: str | None = None, progress: Callable[[str], None] | None = None) -> Field:
    """Field of `method` over the scene's Ω at `resolution` (default: the scene's h).

    `tol` and `solver` configure the harmonic solve (its defaults when None) and are rejected for Dijkstra, which
    has neither. `progress` receives one-line status messages, the harmonic solver's at most every
    PROGRESS_INTERVAL_S.
    """
    if method not in METHODS:
        raise InputError("method", method, f"must be one of {list(METHODS)}")
    if method == "dijkstra":
        for name, value in (("tol", tol), ("solver", solver)):
            if value is not None:
                raise InputError(name, value, "applies to the harmonic method only")
    report = progress or (lambda message: None)
    start = time.perf_counter()
    domain = build_domain(scene, resolution)
    grid = domain.grid
    report(f"domain: {grid.shape[0]}x{grid.shape[1]}x{grid.shape[2]} voxels at h={grid.h:g} m, "
           f"{int(domain.omega.sum())} in omega, {int(domain.goal.sum())} goal "
           f"({time.perf_counter() - start:.2f} s)")
    meta = {"scene_name": scene.name, "scene_hash": scene.content_hash,
            "goal_center": [float(x) for x in scene.goal.center], "goal_radius": float(scene.goal.radius),
            "inflation": float(domain.inflation), "omega_voxels": int(domain.omega.sum()),
            "goal_voxels": int(domain.goal.sum())}
    if method == "harmonic":
        options = {k: v for k, v in (("tol", tol), ("solver", solver)) if v is not None}
        solution = solve_harmonic(domain.omega, domain.goal, progress=_sweep_reporter(progress), **options)
        meta.update(solver=str(solution.solver), tol=float(solution.tol), sweeps=int(solution.sweeps),
                    residual=float(solution.residual), max_du=float(solution.max_du),
                    solve_seconds=float(solution.seconds))
        arrays = {"u": solution.u}
    else:
        solution = solve_dijkstra(domain.omega, domain.goal, grid.h)
        meta.update(solver="dijkstra", tol=None, sweeps=None, residual=None, solve_seconds=solution.seconds)
        arrays = {"direction": solution.direction, "cost": solution.cost}
    meta["build_seconds"] = time.perf_counter() - start
    solved = "" if method == "dijkstra" else f" ({meta['sweeps']} sweeps, relative residual {meta['residual']:.2e})"
    report(f"{method}: solved in {meta['solve_seconds']:.2f} s{solved}, build {meta['build_seconds']:.2f} s")
    return Field(method=method, meta=meta, origin=grid.origin, h=grid.h, shape=tuple(grid.shape), **arrays)


def _sweep_reporter(progress: Callable[[str], None] | None) -> Callable[[int, float], None] | None:
    """The harmonic solver's callable(sweep, residual), forwarding to `progress` at most every interval."""
    if progress is None:
        return None
    last = time.monotonic()

    def report(sweep: int, residual: float) -> None:
        nonlocal last
        now = time.monotonic()
        if now - last >= PROGRESS_INTERVAL_S:
            last = now
            progress(f"harmonic sweep {sweep}: relative residual {residual:.3e}")

    return report
