"""One service (`python -m hfmpc.services.<name>`) as a child process of a process-level test, started the way the
stack starts its services (hfmpc.services.stack: the same interpreter, one numba thread, unbuffered output into a
log file of its own), with waits on what the test watches for instead of fixed sleeps.

    with ServiceProcess("field", ["--field", spec, "--connect", at], log=tmp_path / "field.log") as field:
        field.wait_for(lambda: "SampleKind.PUT" in alive, "the field's liveliness token")
        ...
        assert field.stop() == 0, field.output()
"""
from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Callable, Sequence
from pathlib import Path

from hfmpc.services import stack_config
from hfmpc.services.stack import wait_until
from hfmpc.services.stack_config import STACK_SERVICES

REPO = Path(__file__).resolve().parents[1]
SERVICES = (*STACK_SERVICES, "router", "viz")
START_TIMEOUT_S = 30.0          # a cold start (interpreter, imports, numba cache) on a loaded 2-core machine
STOP_TIMEOUT_S = 10.0           # a hang guard for a clean exit, not a performance bound


def module_command(name: str, args: Sequence[str], prefix: Sequence[str] = ()) -> list[str]:
    """The stack's command line of service `name` (see stack_config.module_command); a name outside SERVICES is a
    ValueError here rather than a child that exits on an unknown module."""
    if name not in SERVICES:
        raise ValueError(f"no service {name!r}: one of {', '.join(SERVICES)}")
    return stack_config.module_command(name, args, prefix)


def wait_for(predicate: Callable[[], bool], what: str, processes: Sequence[ServiceProcess],
             timeout_s: float = START_TIMEOUT_S) -> None:
    """Until `predicate()` holds; fails at once if one of `processes` exits meanwhile, or after `timeout_s`."""
    wait_until(lambda: predicate() or not all(p.alive() for p in processes), timeout_s, poll_s=0.02)
    for p in processes:
        assert p.alive(), f"{p.name} exited with {p.returncode} while waiting for {what}:\n{p.output()}"
    assert predicate(), f"no {what} within {timeout_s:.0f} s:\n" + "\n".join(
        f"--- {p.name}:\n{p.output()}" for p in processes)


class ServiceProcess:
    """A running service; its stdout and stderr go to `log`. Ends on `stop` (SIGTERM, the clean exit), a signal the
    test sends, or `close` when the `with` block is left (killed if it is still running)."""

    def __init__(self, name: str, args: Sequence[str], log: Path, prefix: Sequence[str] = ()):
        self.name = name
        self.log = log
        self.command = module_command(name, args, prefix)
        env = dict(os.environ, NUMBA_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab") as out:
            self.proc = subprocess.Popen(self.command, stdout=out, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, cwd=REPO, env=env)

    def __enter__(self) -> ServiceProcess:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        """What the process wrote so far (for assertion messages)."""
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def wait_for(self, predicate: Callable[[], bool], what: str, timeout_s: float = START_TIMEOUT_S) -> None:
        """Until `predicate()` holds; fails at once if the process exits meanwhile, or after `timeout_s`."""
        wait_for(predicate, what, [self], timeout_s)

    def send_signal(self, signum: int) -> None:
        self.proc.send_signal(signum)

    def wait(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        return self.proc.wait(timeout_s)

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """SIGTERM (after SIGCONT, so that a stalled process can handle it) and its exit code; SIGKILL and a
        failed assertion if it has not exited within `timeout_s`."""
        if self.alive():
            self.proc.send_signal(signal.SIGCONT)
            self.proc.terminate()
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"{self.name} did not exit within {timeout_s:.0f} s of SIGTERM") from None

    def close(self) -> None:
        if self.alive():
            self.proc.send_signal(signal.SIGCONT)
            self.proc.kill()
        self.proc.wait()
