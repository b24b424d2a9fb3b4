"""Field-build benchmark (docs/architecture.md): the fast and reference harmonic solvers, a tight solve, Dijkstra, and memory.

    .venv/bin/python bench/field_build.py [--cases structured3d:0.08,structured3d:0.04,maze:0.3] [--repeat 3]
        [--reference-cap-sweeps 200] [--full-reference-below 1000000] [--out FILE]

JSON on stdout (and in --out). Per case: grid cells, Ω and free cells; for each solver its sweeps, wall seconds,
final relative residual; their speed ratio; max |Δu| between them and against a tight (tol 1e-12) solve on free
voxels; the Dijkstra build; peak memory of the fast solve measured in a fresh child process. Numba compile time is
excluded: every kernel runs once on a small grid before anything is timed. The reference solver runs to its
tolerance on grids below --full-reference-below cells and is capped at --reference-cap-sweeps sweeps above (the
JSON says which; a capped run gives a lower bound of the speed ratio). The machine is shared: the JSON records the
load average and CPU seconds next to wall seconds.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np


from hfmpc.common.grid import build_domain  # noqa: E402
from hfmpc.common.scene import load_scene  # noqa: E402
from hfmpc.common.dijkstra import solve_dijkstra  # noqa: E402
from hfmpc.services.field.harmonic import HarmonicSolution, solve_harmonic  # noqa: E402
from hfmpc.common.resources import shipped_scene
from report_output import emit

DEFAULT_CASES = "structured3d:0.08,structured3d:0.04,maze:0.3"
TIGHT_TOL = 1e-12
TARGETS = {   # docs/architecture.md: (scene, h) -> limits
    ("structured3d", 0.08): {"fast_seconds_max": 1.0, "speed_ratio_min": 50.0, "max_du_vs_tight_max": 1e-5},
    ("structured3d", 0.04): {"fast_seconds_max": 10.0, "peak_rss_mb_max": 2048.0},
    ("maze", 0.3): {"fast_seconds_max": 0.5},
}


def warm_up() -> None:
    """Compile (or load from cache) every kernel before anything is timed: a room large enough for the fast solver
    to use its geometric coarse problems and several aggregation levels, on both solvers and Dijkstra."""
    omega = np.zeros((40, 28, 20), dtype=np.bool_)
    omega[1:-1, 1:-1, 1:-1] = True
    omega[20:22, :, :] = False
    omega[20:22, 10:16, 12:18] = True                   # a window in the partition wall
    goal = np.zeros_like(omega)
    goal[34:37, 12:15, 8:11] = True
    for solver in ("fast", "reference"):
        solve_harmonic(omega, goal, solver=solver)
    solve_dijkstra(omega, goal, 0.1)


def domain_of(scene_name: str, h: float):
    return build_domain(load_scene(shipped_scene(scene_name)), h)


def status_mb(key: str) -> float:
    """A memory line of /proc/self/status (Linux), in MiB: VmRSS = resident now, VmHWM = peak resident."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    raise KeyError(key)


def reset_peak_rss() -> None:
    """Reset VmHWM to the current RSS (Linux clear_refs 5), so the next peak belongs to what follows."""
    Path("/proc/self/clear_refs").write_text("5")


def solution_record(sol: HarmonicSolution, cpu_seconds: float) -> dict:
    return {"sweeps": sol.sweeps, "cycles_or_checks": int(sol.history.size), "seconds": sol.seconds,
            "cpu_seconds": cpu_seconds, "residual": sol.residual, "max_du_last_sweep": sol.max_du,
            "converged": sol.converged}


def timed_solve(omega: np.ndarray, goal: np.ndarray, **options) -> tuple[HarmonicSolution, float]:
    cpu = time.process_time()
    sol = solve_harmonic(omega, goal, **options)
    return sol, time.process_time() - cpu


def max_abs_du(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """max |a − b| over mask where both are finite; inf if exactly one of them is −inf somewhere on mask."""
    fa, fb = np.isfinite(a[mask]), np.isfinite(b[mask])
    if not np.array_equal(fa, fb):
        return math.inf
    both = fa & fb
    return float(np.abs(a[mask][both] - b[mask][both]).max()) if both.any() else 0.0


def child_memory(scene_name: str, h: float) -> dict:
    """Run in a fresh process: warm up, build the domain, then one fast solve; peak RSS during that solve (whole
    process), the RSS before it, and the tracemalloc peak of numpy allocations during it."""
    warm_up()
    domain = domain_of(scene_name, h)
    before = status_mb("VmRSS")
    reset_peak_rss()
    tracemalloc.start()
    sol = solve_harmonic(domain.omega, domain.goal)
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"peak_rss_mb": status_mb("VmHWM"), "rss_before_solve_mb": before,
            "numpy_peak_mb": traced_peak / 2 ** 20, "seconds_under_tracemalloc": sol.seconds}


def run_case(scene_name: str, h: float, repeat: int, cap_sweeps: int, full_below: int) -> dict:
    domain = domain_of(scene_name, h)
    omega, goal = domain.omega, domain.goal
    free = omega & ~goal
    case: dict = {"scene": scene_name, "h": h, "shape": list(omega.shape), "cells": int(omega.size),
                  "omega_cells": int(omega.sum()), "free_cells": int(free.sum()),
                  "loadavg_1min_start": os.getloadavg()[0]}
    print(f"{scene_name} h={h}: {omega.shape}, {case['free_cells']} free voxels", file=sys.stderr)

    runs = [timed_solve(omega, goal) for _ in range(repeat)]
    fast, fast_cpu = min(runs, key=lambda run: run[0].seconds)
    case["fast"] = {**solution_record(fast, fast_cpu), "seconds_all_runs": [run[0].seconds for run in runs]}
    print(f"  fast: {fast.seconds:.3f} s, {fast.sweeps} sweeps, residual {fast.residual:.2e}", file=sys.stderr)

    tight, tight_cpu = timed_solve(omega, goal, tol=TIGHT_TOL)
    case["tight"] = {"tol": TIGHT_TOL, **solution_record(tight, tight_cpu)}

    capped = omega.size >= full_below
    ref, ref_cpu = timed_solve(omega, goal, solver="reference", max_sweeps=cap_sweeps if capped else None)
    case["reference"] = {**solution_record(ref, ref_cpu), "capped": capped,
                         "cap_sweeps": cap_sweeps if capped else None,
                         "seconds_per_sweep": ref.seconds / ref.sweeps}
    ratio = ref.seconds / fast.seconds
    case["speed_ratio" + ("_lower_bound" if capped else "")] = ratio
    print(f"  reference: {ref.seconds:.1f} s, {ref.sweeps} sweeps{' (capped)' if capped else ''}, "
          f"ratio {ratio:.0f}{'+' if capped else ''}", file=sys.stderr)

    case["max_du"] = {"fast_vs_tight": max_abs_du(fast.u, tight.u, free),
                      "reference_vs_tight": None if capped else max_abs_du(ref.u, tight.u, free),
                      "fast_vs_reference": None if capped else max_abs_du(fast.u, ref.u, free)}

    dijkstra = [solve_dijkstra(omega, goal, domain.grid.h).seconds for _ in range(repeat)]
    case["dijkstra"] = {"seconds": min(dijkstra), "seconds_all_runs": dijkstra}

    child = subprocess.run([sys.executable, __file__, "--child", f"{scene_name}:{h}"], capture_output=True,
                           text=True, check=True)
    case["memory_fast_child"] = json.loads(child.stdout)
    case["loadavg_1min_end"] = os.getloadavg()[0]
    case["targets"] = check_targets(scene_name, h, case)
    return case


def check_targets(scene_name: str, h: float, case: dict) -> dict:
    limits = TARGETS.get((scene_name, h), {})
    checks = {}
    if "fast_seconds_max" in limits:
        checks["fast_seconds"] = {"limit": limits["fast_seconds_max"], "value": case["fast"]["seconds"],
                                  "ok": case["fast"]["seconds"] <= limits["fast_seconds_max"]}
    if "speed_ratio_min" in limits:
        value = case.get("speed_ratio", case.get("speed_ratio_lower_bound"))
        checks["speed_ratio"] = {"limit": limits["speed_ratio_min"], "value": value,
                                 "ok": value >= limits["speed_ratio_min"]}
    if "max_du_vs_tight_max" in limits:
        value = case["max_du"]["fast_vs_tight"]
        checks["fast_max_du_vs_tight"] = {"limit": limits["max_du_vs_tight_max"], "value": value,
                                          "ok": value <= limits["max_du_vs_tight_max"]}
    if "peak_rss_mb_max" in limits:
        value = case["memory_fast_child"]["peak_rss_mb"]
        checks["peak_rss_mb"] = {"limit": limits["peak_rss_mb_max"], "value": value,
                                 "ok": value <= limits["peak_rss_mb_max"]}
    return checks


def scaling(cases: list[dict]) -> dict:
    """How fast-solver time grows with cell count, per scene with more than one h: t ∝ cells^exponent."""
    out = {}
    for name in sorted({c["scene"] for c in cases}):
        runs = sorted((c for c in cases if c["scene"] == name), key=lambda c: c["cells"])
        if len(runs) < 2:
            continue
        small, large = runs[0], runs[-1]
        cells = large["cells"] / small["cells"]
        seconds = large["fast"]["seconds"] / small["fast"]["seconds"]
        out[name] = {"h": [small["h"], large["h"]], "cells_ratio": cells, "fast_seconds_ratio": seconds,
                     "fast_cpu_seconds_ratio": large["fast"]["cpu_seconds"] / small["fast"]["cpu_seconds"],
                     "sweeps": [small["fast"]["sweeps"], large["fast"]["sweeps"]],
                     "exponent": math.log(seconds) / math.log(cells)}
    return out


def parse_cases(text: str) -> list[tuple[str, float]]:
    cases = []
    for item in text.split(","):
        name, _, h = item.partition(":")
        cases.append((name.strip(), float(h)))
    return cases


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default=DEFAULT_CASES, help="comma-separated scene:h pairs")
    parser.add_argument("--repeat", type=int, default=3, help="fast and Dijkstra runs per case (min reported)")
    parser.add_argument("--reference-cap-sweeps", type=int, default=200)
    parser.add_argument("--full-reference-below", type=int, default=1_000_000,
                        help="run the reference to tolerance on grids with fewer cells than this")
    parser.add_argument("--out", help="also write the JSON here")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        name, h = parse_cases(args.child)[0]
        print(json.dumps(child_memory(name, h)))
        return 0
    warm_up()
    result = {"benchmark": "field_build", "compile_time_excluded": True,
              "warm_up": "both solvers and Dijkstra ran once on a 40x28x20 room before timing (all kernels)",
              "timing": "wall seconds (perf_counter); fast and Dijkstra: min over --repeat runs; reference: 1 run",
              "memory": "a fresh process warms up and builds the domain; peak_rss_mb is its peak resident set "
                        "(Linux VmHWM, reset just before) during one fast solve, numpy_peak_mb the tracemalloc "
                        "peak of numpy allocations in that solve",
              "machine": platform.machine(), "python": platform.python_version(), "cpu_count": os.cpu_count(),
              "cases": []}
    for name, h in parse_cases(args.cases):
        result["cases"].append(run_case(name, h, args.repeat, args.reference_cap_sweeps, args.full_reference_below))
    result["scaling"] = scaling(result["cases"])
    result["all_targets_ok"] = all(check["ok"] for case in result["cases"] for check in case["targets"].values())
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
