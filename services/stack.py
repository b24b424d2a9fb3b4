"""The distributed stack on one machine, run: its child processes, their fault hooks and spares.

Used by `deploy/run_all.sh` (through hfmpc.services.launch) and by the process-level fault-injection tests, which kill,
stall and restart single processes of a running stack. Imports no Zenoh: it only runs the command lines
`hfmpc.services.stack_config` builds and supervises child processes.

A cold start of a service costs more than a second (interpreter, imports, numba cache loads, Zenoh's scouting
delay at open), longer than the 0.5 s the vehicle's firmware waits for setpoints before it levels out. A *spare*
(`Stack.prepare_spare`) is a standby process that has done the imports and warm-up already and waits for the word
to run the service (`Stack.swap_in_spare`); it opens its Zenoh session without the scouting delay (its endpoints
are explicit, the peers it connects to are already up). That standby process is
`python -m hfmpc.services.stack spare NAME READY-FILE SERVICE-ARGS...`.
"""
from __future__ import annotations

import importlib
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from hfmpc.services.stack_config import (ROUTER_PREFIX, STACK_SERVICES, STANDBY_SERVICES, StackConfig, log_segment_path,
                                         router_command, router_ready_path, service_command, spare_command,
                                         spare_ready_path)

# Zenoh settings of a spare: no scouting delay at open (the default waits 0.5 s for peers to appear).
SPARE_ZENOH_JSON5 = "{ scouting: { delay: 0 } }\n"
SPARE_START_TIMEOUT_S = 30.0


class Stack:
    """Child processes of one stack; each writes its stdout/stderr to `<log_dir>/<name>.log`.

    Faults: `kill` (SIGKILL), `signal` (e.g. SIGSTOP / SIGCONT), `restart` (a fresh process), `swap_in_spare`.
    A process killed on purpose is recorded in `killed` until it is restarted, so that supervisors can tell its
    exit from a crash (`unexpected_exits`).
    """

    def __init__(self, config: StackConfig):
        self.config = config
        self.procs: dict[str, subprocess.Popen] = {}
        self.killed: set[str] = set()
        self.spares: dict[str, subprocess.Popen] = {}
        self.segments = 0           # recorder log segments begun (log_segment_path)
        self._generations: dict[str, int] = {}     # spares prepared per service (the recorder counts segments)
        self._pidfds: dict[int, int] = {}           # pid → pidfd (sleep_until_an_exit)
        config.log_dir.mkdir(parents=True, exist_ok=True)

    def _spawn(self, name: str, command: list[str], stdin: int) -> subprocess.Popen:
        log = open(self.config.log_dir / f"{name}.log", "ab")
        env = dict(os.environ, NUMBA_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        try:
            return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=stdin, env=env)
        finally:
            log.close()

    def start(self, name: str) -> subprocess.Popen:
        """Start service `name`, or the router `router@<host>` of a routed stack."""
        if name in self.procs and self.procs[name].poll() is None:
            raise RuntimeError(f"{name} is already running")
        routers = {h.router_name: h for h in self.config.routing.hosts} if self.config.routing else {}
        if name in routers:
            router_ready_path(self.config.log_dir, routers[name]).unlink(missing_ok=True)
            command = router_command(self.config, routers[name])
        else:
            command = service_command(self.config, name, self._next_segment() if name == "recorder" else 0)
        proc = self._spawn(name, command, subprocess.DEVNULL)
        self.procs[name] = proc
        self.killed.discard(name)
        return proc

    def alive(self, name: str) -> bool:
        return name in self.procs and self.procs[name].poll() is None

    def exited(self) -> dict[str, int]:
        """Processes that have ended, with their exit codes."""
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def unexpected_exits(self) -> dict[str, int]:
        """Processes that have ended without being killed on purpose."""
        return {n: code for n, code in self.exited().items() if n not in self.killed}

    def signal(self, name: str, signum: int) -> None:
        self.procs[name].send_signal(signum)

    def kill(self, name: str) -> int:
        """kill -9 of `name` (on purpose: see `killed`); returns once it is gone, with its exit code."""
        self.killed.add(name)
        proc = self.procs[name]
        proc.kill()
        return proc.wait()

    def restart(self, name: str) -> subprocess.Popen:
        """A fresh process for `name`, which must have ended (killed or exited)."""
        if self.alive(name):
            raise RuntimeError(f"{name} is still running")
        return self.start(name)

    def log_segments(self) -> list[Path]:
        """The recorder log segments begun so far, in order (each exists once its recorder has started)."""
        return [log_segment_path(self.config.log_dir, k) for k in range(self.segments)]

    def _next_generation(self, name: str) -> int:
        """1, 2, …: the how-manyth spare of `name` this is (a standby's port alternates with it)."""
        self._generations[name] = self._generations.get(name, 0) + 1
        return self._generations[name]

    def _next_segment(self) -> int:
        self.segments += 1
        return self.segments - 1

    def prepare_spare(self, name: str, timeout_s: float = SPARE_START_TIMEOUT_S) -> None:
        """Start a standby process for `name` and wait until it has imported and warmed up everything."""
        self.prepare_spares([name], timeout_s)

    def prepare_spares(self, names: list[str], timeout_s: float = SPARE_START_TIMEOUT_S) -> None:
        """Start standby processes for `names` at once and wait until every one is ready (they warm up in
        parallel). A spare recorder is given the next log segment."""
        for name in names:
            if name in self.spares:
                raise RuntimeError(f"a spare {name} is already prepared")
        self._write_spare_zenoh_config()
        started = []
        for name in names:
            ready = spare_ready_path(self.config.log_dir, name)
            ready.unlink(missing_ok=True)
            generation = self._next_segment() if name == "recorder" else self._next_generation(name)
            proc = self._spawn(name, spare_command(self.config, name, generation), subprocess.PIPE)
            self.spares[name] = proc
            started.append((name, ready, proc))
        for name, ready, proc in started:
            if not wait_until(lambda: ready.exists() or proc.poll() is not None, timeout_s):
                raise RuntimeError(f"the spare {name} did not get ready within {timeout_s:.0f} s")
            if proc.poll() is not None:
                self.spares.pop(name, None)
                raise RuntimeError(f"the spare {name} exited with code {proc.returncode} while getting ready")

    def _write_spare_zenoh_config(self) -> None:
        """Once, and whole (written beside, then renamed): a spare reads it when it opens its session, which may
        be while another spare is being prepared; rewriting it in place showed that one an empty file."""
        path = self.config.log_dir / "spare-zenoh.json5"
        if path.exists():
            return
        partial = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.partial")
        partial.write_text(SPARE_ZENOH_JSON5)
        os.replace(partial, path)

    def swap_in_spare(self, name: str) -> subprocess.Popen:
        """The prepared spare becomes `name` and starts serving (`name` itself must have ended)."""
        if self.alive(name):
            raise RuntimeError(f"{name} is still running")
        proc = self.spares.pop(name)
        try:
            proc.stdin.write(b"go\n")
            proc.stdin.close()
        except OSError:     # the spare itself has died meanwhile: nothing took over
            proc.wait()
            raise RuntimeError(f"the spare {name} had exited with code {proc.returncode}") from None
        self.procs[name] = proc
        self.killed.discard(name)
        return proc

    def sleep_until_an_exit(self, timeout_s: float) -> None:
        """Sleep up to `timeout_s`, waking at once when one of the stack's processes exits (pidfds): a supervisor
        that sleeps in this sees a death when it happens, not at its next poll."""
        fds = []
        for proc in self.procs.values():
            if proc.poll() is not None:     # reaped: its pidfd would read ready forever
                fd = self._pidfds.pop(proc.pid, None)
                if fd is not None:
                    os.close(fd)
                continue
            fd = self._pidfds.get(proc.pid)
            if fd is None:
                try:
                    fd = self._pidfds[proc.pid] = os.pidfd_open(proc.pid)
                except OSError:         # exited and reaped meanwhile, or no pidfds here: the poll still sees it
                    continue
            fds.append(fd)
        if fds:
            select.select(fds, [], [], timeout_s)
        else:
            time.sleep(timeout_s)

    def _close_pidfds(self) -> None:
        for fd in self._pidfds.values():
            os.close(fd)
        self._pidfds.clear()

    def stop(self, name: str, timeout_s: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL after `timeout_s`; returns the exit code."""
        proc = self.procs.get(name)
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)     # a stalled process must be able to handle SIGTERM
            proc.terminate()
            _wait_or_kill(proc, timeout_s)
        return proc.returncode

    def stop_all(self, timeout_s: float = 10.0) -> dict[str, int | None]:
        """Stop every process: the services together (each closing its session takes most of a second), then the
        recorder, which records their last words, then the routers that carried them."""
        names = list(reversed(list(self.procs)))
        last = [n for n in names if n == "recorder" or n.startswith(ROUTER_PREFIX)]
        together = [self.procs[n] for n in names if n not in last and self.procs[n].poll() is None]
        deadline = time.monotonic() + timeout_s
        for proc in together:
            proc.send_signal(signal.SIGCONT)
            proc.terminate()        # once: a second SIGTERM after its handlers are restored would kill it
        self._discard_spares()
        for proc in together:
            _wait_or_kill(proc, max(0.0, deadline - time.monotonic()))
        codes = {name: self.stop(name, timeout_s) if name in last else self.procs[name].returncode for name in names}
        self._close_pidfds()
        return codes

    def kill_all(self) -> None:
        self._discard_spares()
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
        for proc in self.procs.values():
            proc.wait()

    def _discard_spares(self) -> None:
        """Spares never used: closing their stdin without the word ends them (exit 0)."""
        for proc in self.spares.values():
            proc.stdin.close()
        for proc in self.spares.values():
            try:
                proc.wait(SPARE_START_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.spares.clear()


def _wait_or_kill(proc: subprocess.Popen, timeout_s: float) -> None:
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def wait_until(predicate, timeout_s: float, poll_s: float = 0.05,
               sleep: Callable[[float], object] = time.sleep) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        sleep(poll_s)
    return bool(predicate())


# What a spare runs ahead of time beyond importing the service (module, function without arguments).
SPARE_WARM_UPS = {"crazyflie": ("hfmpc.services.crazyflie.buffer", "warm_up"),
                  "recorder": ("hfmpc.services.recorder.recorder", "warm_up")}


def _run_spare(name: str, ready_path: Path, service_argv: list[str]) -> int:
    """The standby process: import the service (and run its argument-free warm-up), say ready (touch
    `ready_path`), wait for the word on stdin, then run the service's main with `service_argv`. Stdin closed
    without the word: exit 0."""
    if name not in STACK_SERVICES:
        print(f"stack: error: unknown service {name!r}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"hfmpc.services.{name}.__main__")
    if name in SPARE_WARM_UPS:
        warm_module, function = SPARE_WARM_UPS[name]
        getattr(importlib.import_module(warm_module), function)()
    if name in STANDBY_SERVICES:        # a service that does part of its work before the word
        return module.standby(service_argv, ready_path.touch, lambda: sys.stdin.readline().strip() == "go")
    ready_path.touch()
    if sys.stdin.readline().strip() != "go":
        return 0
    return module.main(service_argv)


if __name__ == "__main__":
    if len(sys.argv) < 4 or sys.argv[1] != "spare":
        print("usage: python -m hfmpc.services.stack spare NAME READY-FILE SERVICE-ARGS...", file=sys.stderr)
        sys.exit(2)
    sys.exit(_run_spare(sys.argv[2], Path(sys.argv[3]), sys.argv[4:]))
