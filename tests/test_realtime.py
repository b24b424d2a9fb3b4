"""Real-time scheduling of a service process (hfmpc.common.runtime.apply_realtime and --realtime): applied in a
fresh process, falling back with one log line where not permitted, refusing bad input."""
from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

import pytest

from hfmpc.common import runtime as rt
from hfmpc.common.errors import InputError

REALTIME_PROBE = """
import logging, os, sys
logging.basicConfig(stream=sys.stderr, format="%(message)s")
from hfmpc.common.runtime import apply_realtime
applied = apply_realtime(sys.argv[1], int(sys.argv[2]), logging.getLogger("probe"))
print(applied, os.sched_getscheduler(0) == os.SCHED_FIFO, os.sched_getparam(0).sched_priority,
      os.getpriority(os.PRIO_PROCESS, 0))
"""


def realtime_probe(mode: str, priority: int, *wrapper: str) -> tuple[list[str], str]:
    """apply_realtime in a fresh process (never in the test runner: it would keep the scheduling)."""
    import subprocess
    import sys
    done = subprocess.run([*wrapper, sys.executable, "-c", REALTIME_PROBE, mode, str(priority)],
                          cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return done.stdout.split(), done.stderr


def test_realtime_fifo_nice_and_off_where_permitted():
    if os.sched_getscheduler(0) != os.SCHED_OTHER or os.getpriority(os.PRIO_PROCESS, 0) != 0:
        pytest.skip("the test runner itself is not an ordinary process (its children inherit that)")
    fifo = realtime_probe("fifo", 20)
    if fifo[0][0] != "fifo":
        pytest.skip(f"SCHED_FIFO is not permitted here: {fifo[1].strip()}")
    assert fifo == (["fifo", "True", "20", "0"], "")
    assert realtime_probe("nice", 20) == (["nice", "False", "0", str(rt.NICE_LEVEL)], "")
    assert realtime_probe("off", 20) == (["off", "False", "0", "0"], "")


def test_realtime_falls_back_with_one_log_line_when_not_permitted():
    import shutil
    if shutil.which("setpriv") is None or os.geteuid() != 0:
        pytest.skip("needs root and setpriv to take CAP_SYS_NICE away")
    out, err = realtime_probe("fifo", 20, "setpriv", "--bounding-set", "-sys_nice")
    if out[0] == "fifo":
        pytest.skip("SCHED_FIFO permitted without CAP_SYS_NICE (RLIMIT_RTPRIO)")
    assert out[:3] == ["off", "False", "0"]
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "SCHED_FIFO 20" in lines[0] and "normal priority" in lines[0]


@pytest.mark.parametrize("mode, priority, field", [("rt", 20, "--realtime"), ("fifo", 0, "fifo_priority"),
                                                   ("fifo", 100, "fifo_priority"), ("fifo", True, "fifo_priority")])
def test_realtime_refuses_bad_input(mode, priority, field):
    with pytest.raises(InputError) as info:
        rt.apply_realtime(mode, priority, logging.getLogger("hfmpc.test-runtime"))
    assert info.value.field == field


def test_realtime_flag_defaults_per_service():
    for service, default in (("crazyflie", "fifo"), ("planner", "fifo"), ("recorder", "fifo"), ("viz", "off")):
        parser = argparse.ArgumentParser()
        rt.add_realtime_flag(parser, service)
        assert parser.parse_args([]).realtime == default
        assert parser.parse_args(["--realtime", "nice"]).realtime == "nice"
    assert rt.FIFO_PRIORITIES["crazyflie"] > rt.FIFO_PRIORITIES["mocap_sim"] > rt.FIFO_PRIORITIES["planner"] \
        > rt.FIFO_PRIORITIES["recorder"]
