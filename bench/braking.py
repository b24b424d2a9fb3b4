"""Braking-tail benchmark: the numba search (`braking_tail`) against the numpy reference (`braking_tail_reference`).

    .venv/bin/python bench/braking.py [--states 300] [--repeat 3] [--seed 7] [--out FILE]

JSON on stdout (and in --out): median / p90 / max µs per call of each path, warm (both run once before timing, so
numba's cache load is excluded and reported apart), over seeded realistic candidate end states — speeds 0–1.5 m/s,
accelerations 0–3 m/s², independent random directions — overall and split by whether a grid T within the limits
exists; per state the fastest of --repeat calls. Agreement: states whose chosen T or within_limits differ (must be
0), and states whose ratio / tail states are not bit-identical. The machine is shared: the load average is recorded.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np


from hfmpc.common.braking import BrakingConfig, braking_tail, braking_tail_reference  # noqa: E402
from report_output import emit

SPEED_MAX_MPS = 1.5
ACCEL_MAX_MPS2 = 3.0


def end_states(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)

    def directions() -> np.ndarray:
        d = rng.normal(size=(count, 3))
        return d / np.linalg.norm(d, axis=1)[:, None]

    v = directions() * rng.uniform(0.0, SPEED_MAX_MPS, count)[:, None]
    a = directions() * rng.uniform(0.0, ACCEL_MAX_MPS2, count)[:, None]
    return np.concatenate([rng.uniform(-3.0, 3.0, (count, 3)), v, a], axis=1)


def fastest_call_us(fn, x: np.ndarray, config: BrakingConfig, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        start = time.perf_counter()
        fn(x, config)
        best = min(best, time.perf_counter() - start)
    return best * 1e6


def summary_us(times: np.ndarray) -> dict[str, float | int]:
    if len(times) == 0:
        return {"states": 0}
    return {"states": int(len(times)), "median_us": float(np.median(times)),
            "p90_us": float(np.percentile(times, 90)), "max_us": float(times.max())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=300)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    if args.states < 1 or args.repeat < 1:
        parser.error("--states and --repeat must be >= 1")
    config = BrakingConfig()
    states = end_states(args.states, args.seed)

    start = time.perf_counter()
    braking_tail(states[0], config)                 # numba: load the cached kernel (or compile it)
    first_call_s = time.perf_counter() - start
    braking_tail_reference(states[0], config)

    fast_us, slow_us, within = [], [], []
    t_differs = ratio_not_bitwise = states_not_bitwise = 0
    for x in states:
        fast, slow = braking_tail(x, config), braking_tail_reference(x, config)
        t_differs += fast.stage_s != slow.stage_s or fast.within_limits != slow.within_limits
        ratio_not_bitwise += fast.limit_ratio != slow.limit_ratio
        states_not_bitwise += not np.array_equal(fast.states, slow.states)
        within.append(slow.within_limits)
        fast_us.append(fastest_call_us(braking_tail, x, config, args.repeat))
        slow_us.append(fastest_call_us(braking_tail_reference, x, config, args.repeat))
    fast_t, slow_t, within_a = np.array(fast_us), np.array(slow_us), np.array(within)

    report = {
        "benchmark": "braking_tail",
        "states": args.states, "seed": args.seed, "repeat": args.repeat,
        "speed_range_mps": [0.0, SPEED_MAX_MPS], "accel_range_mps2": [0.0, ACCEL_MAX_MPS2],
        "config": {"grid_step_s": config.grid_step_s, "max_stage_s": config.max_stage_s,
                   "v_max_mps": config.limits.v_max_mps, "a_max_mps2": config.limits.a_max_mps2,
                   "j_max_mps3": config.limits.j_max_mps3},
        "numba_first_call_s": first_call_s,
        "kernel": {"all": summary_us(fast_t), "within_limits": summary_us(fast_t[within_a]),
                   "no_feasible_T": summary_us(fast_t[~within_a])},
        "numpy_reference": {"all": summary_us(slow_t), "within_limits": summary_us(slow_t[within_a]),
                            "no_feasible_T": summary_us(slow_t[~within_a])},
        "median_speedup": float(np.median(slow_t / fast_t)),
        "chosen_T_differs": int(t_differs),
        "ratio_not_bit_identical": int(ratio_not_bitwise),
        "tail_states_not_bit_identical": int(states_not_bitwise),
        "loadavg_1min": os.getloadavg()[0], "python": platform.python_version(),
    }
    emit(report, args.out)
    return 0 if t_differs == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
