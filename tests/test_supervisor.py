"""hfmpc.services.supervisor on a stand-in for the Stack (no processes): restart order, backoff, budget, spares, and
what it refuses to restart."""
from __future__ import annotations

from types import SimpleNamespace

import pytest

from hfmpc.common.errors import InputError
from hfmpc.common.runtime import EXIT_LANDED
from hfmpc.services.supervisor import RestartPolicy, Supervisor


class FakeProc:
    def __init__(self, pid: int):
        self.pid = pid


class FakeStack:
    """What the supervisor uses of hfmpc.services.stack.Stack: exits, restart, spares."""

    def __init__(self, names):
        self.config = SimpleNamespace(services=tuple(names))
        self.procs = {name: FakeProc(i) for i, name in enumerate(names)}
        self.dead: dict[str, int] = {}
        self.spares: dict[str, FakeProc] = {}
        self.started: list[tuple[str, str]] = []
        self._pid = 100

    def die(self, name: str, code: int = -9) -> None:
        self.dead[name] = code

    def unexpected_exits(self) -> dict[str, int]:
        return dict(self.dead)

    def _new(self, name: str, how: str) -> None:
        self._pid += 1
        self.procs[name] = FakeProc(self._pid)
        self.dead.pop(name)
        self.started.append((name, how))

    def restart(self, name: str) -> None:
        self._new(name, "cold")

    def swap_in_spare(self, name: str) -> None:
        if self.spares.pop(name).pid < 0:
            raise RuntimeError(f"the spare {name} had exited with code 1")
        self._new(name, "spare")

    def prepare_spares(self, names) -> None:
        for name in names:
            self.spares[name] = FakeProc(0)

    def prepare_spare(self, name: str) -> None:
        self.prepare_spares([name])


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def make(policy: RestartPolicy, names=("planner", "validator", "field", "recorder", "crazyflie", "mocap_sim")):
    stack, clock = FakeStack(names), Clock()
    return stack, clock, Supervisor(stack, policy, clock=clock)


def test_a_dead_service_is_restarted_after_its_backoff_which_grows():
    stack, clock, sup = make(RestartPolicy(backoff_s=(0.0, 1.0, 3.0), spares=()))
    stack.die("planner")
    assert sup.poll() == "" and stack.started == [("planner", "cold")]
    stack.die("planner")
    clock.t = 10.0
    assert sup.poll() == "" and len(stack.started) == 1      # waits 1 s
    clock.t = 10.99
    assert sup.poll() == "" and len(stack.started) == 1
    clock.t = 11.0
    assert sup.poll() == "" and len(stack.started) == 2
    stack.die("planner")
    clock.t = 20.0
    sup.poll()
    clock.t = 22.9
    sup.poll()
    assert len(stack.started) == 2
    clock.t = 23.0
    sup.poll()
    assert len(stack.started) == 3 and sup.count("planner") == 3


def test_the_budget_ends_the_flight_with_a_reason():
    stack, clock, sup = make(RestartPolicy(backoff_s=(0.0,), budget=2, spares=()))
    for _ in range(2):
        stack.die("validator")
        assert sup.poll() == ""
    stack.die("validator", 1)
    reason = sup.poll()
    assert "validator" in reason and "budget 2" in reason and "code 1" in reason


def test_a_spare_takes_over_and_is_prepared_again():
    stack, clock, sup = make(RestartPolicy())
    sup.prepare_spares()
    assert set(stack.spares) == {"planner", "validator", "field", "recorder", "crazyflie"}
    stack.die("crazyflie")
    assert sup.poll() == ""
    sup.close()
    assert stack.started == [("crazyflie", "spare")]
    assert "crazyflie" in stack.spares, "the spare used was not prepared again"
    assert sup.summary(0.0)["restarts"] == {"crazyflie": 1}
    assert sup.summary(0.0)["restart_log"][0]["spare"] is True


def test_a_spare_that_died_waiting_gives_way_to_a_cold_start_and_a_new_spare():
    stack, clock, sup = make(RestartPolicy())
    sup.prepare_spares()
    stack.spares["validator"] = FakeProc(-1)       # exited while it waited
    stack.die("validator")
    assert sup.poll() == ""
    sup.close()
    assert stack.started == [("validator", "cold")]
    assert sup.summary(0.0)["restart_log"][0]["spare"] is False
    assert stack.spares["validator"].pid == 0, "no new spare was prepared"


def test_a_failure_is_said_again_at_every_poll():
    stack, clock, sup = make(RestartPolicy())
    stack.die("mocap_sim", 1)
    first = sup.poll()
    stack.dead.clear()
    assert first and sup.poll() == first


def test_the_simulated_vehicle_is_not_restarted():
    stack, clock, sup = make(RestartPolicy())
    stack.die("mocap_sim", 1)
    assert "mocap_sim exited with code 1 (not restartable)" == sup.poll()
    assert stack.started == []


def test_a_streamer_that_landed_after_losing_mocap_is_not_restarted():
    stack, clock, sup = make(RestartPolicy())
    stack.die("crazyflie", EXIT_LANDED)
    assert "landed the vehicle after losing motion capture" in sup.poll()
    clock.t += 10.0
    sup.poll()
    assert stack.started == []
    stack2, _clock2, sup2 = make(RestartPolicy())
    stack2.die("crazyflie", -9)                 # a streamer killed is restarted
    sup2.poll()
    assert stack2.started == [("crazyflie", "cold")]


@pytest.mark.parametrize("changes, field", [({"services": ("planner", "mocap_sim")}, "services"),
                                            ({"spares": ("router",)}, "spares"),
                                            ({"backoff_s": ()}, "backoff_s"),
                                            ({"backoff_s": (-1.0,)}, "backoff_s"),
                                            ({"budget": -1}, "budget"), ({"budget": True}, "budget")])
def test_policy_refuses_bad_values(changes, field):
    with pytest.raises(InputError) as info:
        RestartPolicy(**changes)
    assert info.value.field == field
