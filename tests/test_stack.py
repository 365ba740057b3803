"""`sanav sim`: the whole stack as real processes; it reports outcomes and leaves no process behind."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from robot.realtime import PM_QOS_DEVICE, may_take_realtime
from robot.runtime import load_profile


def _processes_using(endpoint: str) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if endpoint in cmdline:
            found.append(int(entry.name))
    return found


def _start(tmp_path, *args):
    return subprocess.Popen(
        [sys.executable, "-m", "robot.cli", "sim", "--scenario", "easy_ahead", "--policy", "scripted",
         "--log-dir", str(tmp_path / "logs"), *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def _router_of(proc) -> str:
    line = proc.stdout.readline()
    match = re.search(r"router (tcp/127\.0\.0\.1:\d+)", line)
    assert match, line
    return match.group(1)


@pytest.mark.slow
def test_episodes_run_and_nothing_is_left_behind(tmp_path):
    proc = _start(tmp_path, "--episodes", "2", "--json", str(tmp_path / "r.json"))
    router = _router_of(proc)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert out.count("episode ") >= 2 and "summary: success" in out
    assert (tmp_path / "r.json").is_file()
    assert _processes_using(router) == []


@pytest.mark.slow
def test_a_dead_node_is_named_and_the_run_fails(tmp_path):
    proc = _start(tmp_path, "--episodes", "50")
    router = _router_of(proc)
    deadline = time.monotonic() + 120
    policy_pid = None
    while time.monotonic() < deadline and policy_pid is None:
        for pid in _processes_using(router):
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            if " node policy " in cmdline:
                policy_pid = pid
        time.sleep(0.5)
    assert policy_pid is not None
    time.sleep(5.0)  # let the first episode start
    os.kill(policy_pid, signal.SIGKILL)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode != 0
    assert "node 'policy' exited" in err
    assert _processes_using(router) == []


@pytest.mark.slow
@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_stops_every_node(tmp_path, stop_signal):
    proc = _start(tmp_path, "--episodes", "50")
    router = _router_of(proc)
    time.sleep(15.0)
    proc.send_signal(stop_signal)
    proc.communicate(timeout=120)
    assert proc.returncode != 0
    assert _processes_using(router) == []


@pytest.mark.slow
def test_commands_carry_the_frame_stamp_through_policy_and_safety():
    from robot.bench_stack import bench_stack_latency

    result = bench_stack_latency("easy_ahead", episodes=1, policy="scripted", camera="212x120")
    safe, proposals = result["frame_to_safe_ms"], result["frame_to_policy_ms"]
    assert safe["n"] > 5 and proposals["n"] > 5
    # Both ages are positive and bounded; per frame, the base sees a command after the policy sent it (the
    # safety stage pairs the two by stamp: the p50s of the two sets differ in which frames they hold).
    assert 0.0 < proposals["p50"] < 1000.0 and 0.0 < safe["p50"] < 1000.0
    assert 0.0 <= result["policy_deadline_met_share"] <= 1.0
    stages = result["stages_ms"]
    assert set(stages) == {"world", "colour_out", "start", "render", "put", "camera", "policy", "wait", "detect",
                           "observe", "act", "safety"}
    # Every stage was measured on this run. How the stages' medians compare with each other is a timing, and
    # timings are the benchmark's to report, not the suite's to assert (they differ on a loaded CI machine).
    for name, stage in stages.items():
        assert stage["n"] > 5, name
        assert 0.0 < stage["p50"] <= stage["p99"] < 1000.0, name
    assert result["camera"] == "212x120"
    # Whether the detector runs on the colour frame before the depth frame is in is a race (a 212x120 depth
    # model can win it every time); the share is reported, and the policy service's tests check the logic.
    assert 0.0 <= result["early_detect_share"] <= 1.0
    # The profile's real-time priorities, as the kernel reports them, where this user may take them.
    wanted = {name: load_profile("sim").realtime.get(name, 0) for name in ("router", "sim_world", "policy", "safety")}
    assert set(wanted.values()) != {0}
    wanted["listener"] = wanted["sim_world"]
    assert result["realtime_priority"] == (wanted if may_take_realtime(max(wanted.values()))
                                           else dict.fromkeys(wanted, 0))
    # The nodes held the profile's CPU wake-up bound while they ran, where this user may write the device.
    if os.access(PM_QOS_DEVICE, os.W_OK):
        assert result["cpu_wakeup_latency_us"] == load_profile("sim").cpu.wakeup_latency_us
    assert os.sched_getscheduler(0) == os.SCHED_OTHER, "the listener's priority ends with the benchmark"
