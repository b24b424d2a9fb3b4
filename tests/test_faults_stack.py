"""The fault-injection hooks of hfmpc.services.stack without a flight: the start order is checked, a process killed on
purpose is no unexpected exit and restarts (real services, alone), and a spare process gets ready and leaves
quietly when it is not used."""
from __future__ import annotations

import subprocess
import sys
import time

import pytest

from hfmpc.common.errors import InputError
from fault_rig import REPO, arena_config
from hfmpc.services.stack import Stack
from hfmpc.services.stack_config import SERVICE_ORDER, spare_command


def test_the_start_order_must_be_an_ordering_of_the_services(tmp_path):
    reordered = arena_config(tmp_path, order=tuple(reversed(SERVICE_ORDER)))
    assert reordered.order[0] == "planner"
    for bad in (SERVICE_ORDER[:-1], SERVICE_ORDER + ("viz",), ("planner",) * len(SERVICE_ORDER)):
        with pytest.raises(InputError, match="order"):
            arena_config(tmp_path, order=bad)


@pytest.mark.process
def test_a_process_killed_on_purpose_is_no_unexpected_exit_until_it_crashes_after_a_restart(tmp_path):
    stack = Stack(arena_config(tmp_path))     # two real services, alone (their peers' ports stay closed)
    try:
        stack.start("field")
        stack.start("validator")
        with pytest.raises(RuntimeError, match="still running"):
            stack.restart("field")
        assert stack.kill("field") == -9
        assert stack.exited() == {"field": -9} and stack.unexpected_exits() == {}
        assert stack.killed == {"field"}
        stack.restart("field")
        assert stack.alive("field") and stack.killed == set()
        stack.procs["validator"].kill()         # not through the stack: a crash
        stack.procs["validator"].wait()
        assert stack.unexpected_exits() == {"validator": -9}
    finally:
        stack.kill_all()


@pytest.mark.process
def test_an_unused_spare_gets_ready_and_exits_cleanly(tmp_path):
    stack = Stack(arena_config(tmp_path))
    started = time.monotonic()
    stack.prepare_spare("crazyflie")
    ready_s = time.monotonic() - started
    assert (tmp_path / "crazyflie.spare-ready").exists()
    spare = stack.spares["crazyflie"]
    assert spare.poll() is None, "the spare must wait for the word"
    assert spare.args == spare_command(stack.config, "crazyflie", generation=1)      # the first standby
    assert stack.stop_all() == {} and spare.returncode == 0 and stack.spares == {}
    print(f"spare crazyflie ready after {ready_s:.2f} s")


def test_a_spare_of_an_unknown_service_is_refused(tmp_path):
    result = subprocess.run([sys.executable, "-m", "hfmpc.services.stack", "spare", "nonsense", str(tmp_path / "r")],
                            cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "unknown service 'nonsense'" in result.stderr
    assert not (tmp_path / "r").exists()
