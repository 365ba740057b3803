"""Real-time scheduling for the processes on the frame-to-wheel path (Linux SCHED_FIFO).

On 2 cores a frame waits behind whatever else is runnable: a training job, the dashboard, a shell. A process
under SCHED_FIFO runs as soon as it is ready and keeps the core until it sleeps, so the camera, the router,
the policy and the safety supervisor no longer queue behind ordinary work; that is what ROS 2's real-time
guidance sets for its control threads. Our nodes block between frames (none spins), and the kernel's RT
throttling (`sched_rt_runtime_us`, 95 % by default) keeps a core for everything else even if one did.

The profile's `[realtime]` table gives a priority per process (`Profile.realtime`). Setting it needs root,
CAP_SYS_NICE or an RLIMIT_RTPRIO at least that high (systemd: `LimitRTPRIO=`); without them the process
runs as it was and says so once. `SANAV_REALTIME=0` in the environment turns it off (benchmarks compare).
Applied at start-up, before the zenoh session opens, so every thread the process starts inherits it.

A priority decides who runs when a core is free; how fast an idle core wakes is the other half. The profile's
`[cpu] wakeup_latency_us` asks the kernel's PM QoS (`/dev/cpu_dma_latency`, as tuned's latency-performance
profile and cyclictest do) to keep every core in idle states that wake within that time; 0 means polling.
On a VM an idle vCPU otherwise halts and the host may run it elsewhere when it wakes, with cold caches.
The request holds while the process keeps the file open, so each node holds its own (the kernel takes the
smallest) and a node that exits lets the cores sleep again. It costs power: the cores no longer sleep deeply.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
from collections.abc import Mapping

log = logging.getLogger("sanav.realtime")

PRIORITY_MIN = 1
PRIORITY_MAX = 49
"""Below the kernel's own threaded interrupts (50) and its watchdogs (99)."""
ENV_SWITCH = "SANAV_REALTIME"
PM_QOS_DEVICE = "/dev/cpu_dma_latency"


def realtime_wanted(env: Mapping[str, str] = os.environ) -> bool:
    """False where `SANAV_REALTIME` is 0/false/off/no."""
    return env.get(ENV_SWITCH, "1").strip().lower() not in ("0", "false", "off", "no")


def apply_realtime(priority: int | None, who: str, reset_on_fork: bool = False) -> int:
    """Put the calling thread (a node's main thread: the process) under SCHED_FIFO at `priority`; returns the
    priority it runs at (0: ordinary). `reset_on_fork`: processes it starts begin at ordinary priority.

    Never raises for want of privilege or of Linux: the node still runs, only without the priority.
    """
    if not priority or not realtime_wanted():
        return 0
    if not PRIORITY_MIN <= priority <= PRIORITY_MAX:
        raise ValueError(f"{who}: real-time priority must be {PRIORITY_MIN}..{PRIORITY_MAX}, got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        log.warning("%s: no SCHED_FIFO on this platform; running at ordinary priority", who)
        return 0
    try:
        policy = os.SCHED_FIFO | (os.SCHED_RESET_ON_FORK if reset_on_fork else 0)
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except PermissionError:
        log.warning("%s: may not take real-time priority %d (needs CAP_SYS_NICE or LimitRTPRIO=%d); running at "
                    "ordinary priority, so its latency depends on what else runs", who, priority, priority)
        return 0
    except OSError as exc:  # e.g. RT throttling leaves no budget in a container's cgroup
        log.warning("%s: real-time priority %d refused (%s); running at ordinary priority", who, priority, exc)
        return 0
    log.info("%s: SCHED_FIFO priority %d", who, priority)
    return priority


def hold_cpu_wakeup_latency(latency_us: int | None, who: str, device: str = PM_QOS_DEVICE) -> int | None:
    """Ask the kernel to keep cores within `latency_us` of waking, for as long as this process lives.

    Returns the open descriptor that holds the request (None: not asked, switched off, or refused; a refusal
    is logged once). Close it to drop the request; the kernel drops it when the process exits.
    """
    if latency_us is None or not realtime_wanted():
        return None
    if latency_us < 0:
        raise ValueError(f"{who}: CPU wake-up latency must be >= 0 us, got {latency_us}")
    try:
        fd = os.open(device, os.O_WRONLY)
    except OSError as exc:
        log.warning("%s: may not hold the CPU wake-up latency at %d us (%s: %s); cores sleep as they like",
                    who, latency_us, device, exc.strerror)
        return None
    try:
        os.write(fd, struct.pack("i", latency_us))
    except OSError as exc:
        os.close(fd)
        log.warning("%s: CPU wake-up latency %d us refused (%s)", who, latency_us, exc.strerror)
        return None
    log.info("%s: holding CPU wake-up latency <= %d us", who, latency_us)
    return fd


def current_cpu_wakeup_latency_us(device: str = PM_QOS_DEVICE) -> int | None:
    """The kernel's effective PM QoS CPU latency bound (the smallest request held), None where unreadable."""
    try:
        with open(device, "rb") as fh:
            return struct.unpack("i", fh.read(4))[0]
    except (OSError, struct.error):
        return None


def drop_realtime() -> None:
    """Back to ordinary scheduling for the calling thread (after a measurement that wanted it)."""
    if hasattr(os, "sched_setscheduler"):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def current_priority(pid: int) -> int:
    """The SCHED_FIFO/RR priority of `pid`'s main thread, 0 for an ordinary one (or one that is gone)."""
    try:
        if os.sched_getscheduler(pid) in (os.SCHED_FIFO, os.SCHED_RR):
            return os.sched_getparam(pid).sched_priority
    except (ProcessLookupError, PermissionError, AttributeError):
        pass
    return 0


def may_take_realtime(priority: int = PRIORITY_MAX) -> bool:
    """Whether this process may take SCHED_FIFO at `priority`, tried on a throw-away thread.

    Linux schedules threads, so the probe changes only its own; root in a container without CAP_SYS_NICE
    may not, which a uid check would get wrong.
    """
    if not hasattr(os, "sched_setscheduler"):
        return False
    allowed: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            allowed.append(True)
        except OSError:
            allowed.append(False)

    thread = threading.Thread(target=probe, name="rt-probe")
    thread.start()
    thread.join()
    return allowed == [True]
