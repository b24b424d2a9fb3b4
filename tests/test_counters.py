"""Event counters (hfmpc.common.counters.Counters): counting, rate-limited logging of malformed input, threads."""
from __future__ import annotations

import logging
import threading

from hfmpc.common.counters import Counters
from hfmpc.common.errors import InputError


def test_counters_count_and_rate_limit_logging(caplog):
    log = logging.getLogger("hfmpc.test-counters")
    counters = Counters(log)
    with caplog.at_level(logging.WARNING, logger=log.name):
        for i in range(2500):
            counters.malformed("hfmpc/cf1/mocap/pose", InputError("Pose.seq", i, "bad"))
    assert counters.get("malformed") == 2500
    logged = [r for r in caplog.records if "malformed" in r.getMessage()]
    assert len(logged) == Counters.LOG_FIRST + 2      # first five, then #1000 and #2000
    assert counters.increment("replies", 3) == 3 and counters.snapshot() == {"malformed": 2500, "replies": 3}


def test_counters_are_thread_safe():
    counters = Counters(logging.getLogger("hfmpc.test"))
    threads = [threading.Thread(target=lambda: [counters.increment("n") for _ in range(5000)]) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert counters.get("n") == 20000
