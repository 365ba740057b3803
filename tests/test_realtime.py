"""Real-time priority for the frame-to-wheel path: taken where allowed, refused cleanly where not."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from robot.realtime import apply_realtime, current_priority, may_take_realtime

# Runs in a child process: a priority taken here would stay with the test runner's thread.
CHILD = """
import json, logging, os, sys, threading
from robot.realtime import apply_realtime, current_priority
logging.basicConfig(level=logging.INFO, stream=sys.stderr)
taken = apply_realtime(int(sys.argv[1]), "probe")
later = []
thread = threading.Thread(target=lambda: later.append(os.sched_getscheduler(0) == os.SCHED_FIFO))
thread.start(); thread.join()
print(json.dumps({"taken": taken, "kernel": current_priority(os.getpid()), "thread_inherits": later[0]}))
"""


def _child(priority: int, **env: str) -> tuple[dict, str]:
    proc = subprocess.run([sys.executable, "-c", CHILD, str(priority)], capture_output=True, text=True, timeout=60,
                          env={**os.environ, **env}, check=True)
    return json.loads(proc.stdout), proc.stderr


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling")
def test_a_process_takes_its_priority_and_the_threads_it_starts_inherit_it_or_says_why_not() -> None:
    result, log = _child(7)
    if may_take_realtime(7):
        assert result == {"taken": 7, "kernel": 7, "thread_inherits": True}
    else:
        assert result == {"taken": 0, "kernel": 0, "thread_inherits": False}
        assert "may not take real-time priority 7" in log


def test_it_can_be_switched_off_and_refuses_a_priority_out_of_range() -> None:
    result, log = _child(7, SANAV_REALTIME="0")
    assert result["taken"] == 0 and result["kernel"] == 0 and "SCHED_FIFO" not in log
    assert apply_realtime(None, "x") == 0 and apply_realtime(0, "x") == 0
    with pytest.raises(ValueError, match="1..49"):
        apply_realtime(90, "x")


def test_a_process_that_is_gone_reads_as_ordinary() -> None:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    assert current_priority(proc.pid) == 0
    assert current_priority(os.getpid()) == 0, "the test runner itself stays ordinary"


HOLDER = """
import sys, time
from robot.realtime import current_cpu_wakeup_latency_us, hold_cpu_wakeup_latency
fd = hold_cpu_wakeup_latency(int(sys.argv[1]), "probe")
print(fd is not None, current_cpu_wakeup_latency_us(), flush=True)
"""


def test_a_node_holds_the_cpu_wakeup_latency_while_it_lives() -> None:
    from robot.realtime import PM_QOS_DEVICE, current_cpu_wakeup_latency_us

    before = current_cpu_wakeup_latency_us()
    proc = subprocess.run([sys.executable, "-c", HOLDER, "7"], capture_output=True, text=True, timeout=60, check=True)
    held, during = proc.stdout.split()
    if os.access(PM_QOS_DEVICE, os.W_OK):
        assert held == "True" and int(during) <= 7
        assert current_cpu_wakeup_latency_us() == before, "the request ends with the process"
    else:
        assert held == "False" and "may not hold the CPU wake-up latency" in proc.stderr
    off = subprocess.run([sys.executable, "-c", HOLDER, "7"], capture_output=True, text=True, timeout=60, check=True,
                         env={**os.environ, "SANAV_REALTIME": "0"})
    assert off.stdout.split()[0] == "False"
