"""`sanav bench stack`: from the camera frame's timestamp to the safe command at the base, through every process.

Provenance timestamps make it exact: the policy service stamps each proposal with the capture time of the
colour frame it came from, and the safety node stamps a command it passes with the same time. A listener in
the base's place then reads, for the first `cmd/safe` carrying each frame's stamp, the age of that picture.
In the sim profile the frame's stamp is the world state it shows, so the world's render and depth model
are part of the figure; on the robot the stamp is the camera's exposure time. Deadline share: the policy proposals published within one control period (0.1 s) of their frame. `stages_ms` splits the
figure: camera (stamp to arrival at the policy), policy (arrival to proposal), safety (the proposal's publish,
as the policy timed it, to the safe command at the base); in
the sim, world (stamp to the frame leaving the world node; `colour_out`: its colour half, sent first) and
render (colour, depth model, serialising) say how much of the camera stage is the simulator's own.
`early_detect_share`: the steps whose detector ran on the colour frame before the depth frame was in.
`realtime_priority`: each process's SCHED_FIFO priority as the kernel reports it (0: ordinary; the profile's
`[realtime]` table, `robot.realtime`), and the listener's, which takes the sim base's (the world node's);
`cpu_wakeup_latency_us`: the kernel's PM QoS CPU latency bound during the run (the profile's `[cpu]`, held
by the nodes; the kernel's default of 2e9 means none). `realtime=False` runs them all at ordinary priority and
without the bound, for comparison.
"""

from __future__ import annotations

import threading

import numpy as np

from robot import topics
from robot.messages import VelocityCommand
from robot.platform import CONTROL_PERIOD_S
from robot.realtime import apply_realtime, current_cpu_wakeup_latency_us, drop_realtime
from robot.runtime import load_profile
from robot.session import subscribe
from robot.stack import ROBOT, Stack


def bench_stack_latency(scenario: str = "static4", episodes: int = 5, seed: int = 0, policy: str | None = None,
                        camera: str | None = None, realtime: bool = True) -> dict:
    """p50/p99 of frame -> cmd/policy and frame -> cmd/safe (ms), and the share of on-time proposals."""
    lock = threading.Lock()
    safe_ms: list[float] = []
    policy_ms: list[float] = []

    seen: set[int] = set()
    stages: dict[str, list[float]] = {"world": [], "colour_out": [], "start": [], "render": [], "put": [], "camera": [],
                                      "policy": [], "wait": [], "detect": [], "observe": [], "act": [], "safety": [],
                                      "early_detect": []}
    # The safety hop: the proposal's publish time, as the policy timed it (its debug message, stamped with the
    # same frame), to the safe command's first arrival here. Not the two topics' arrivals at this listener: those
    # come within its own dispatch jitter of each other, in either order. Either message may come first.
    published_ns: dict[int, int] = {}
    safe_recv_ns: dict[int, int] = {}

    def _bound(pending: dict[int, int]) -> None:
        if len(pending) > 1000:
            pending.pop(next(iter(pending)))

    def on_safe(msg: VelocityCommand) -> None:
        # The safety node repeats the newest passed command every 20 ms tick with the same frame stamp;
        # the latency is that of its first appearance at the base.
        if (msg.v_mps or msg.w_radps) and msg.stamp_ns not in seen:
            with lock:
                seen.add(msg.stamp_ns)
                safe_ms.append((msg.recv_ns - msg.stamp_ns) / 1e6)
                published = published_ns.pop(msg.stamp_ns, None)
                if published is not None:
                    stages["safety"].append((msg.recv_ns - published) / 1e6)
                else:
                    safe_recv_ns[msg.stamp_ns] = msg.recv_ns
                    _bound(safe_recv_ns)

    def on_policy(msg: VelocityCommand) -> None:
        with lock:
            policy_ms.append((msg.recv_ns - msg.stamp_ns) / 1e6)

    def on_debug(msg) -> None:
        values = msg.values
        if "transport_ms" in values and "latency_ms" in values:
            with lock:
                stages["camera"].append(values["transport_ms"])
                stages["policy"].append(values["latency_ms"] - values["transport_ms"])
                # The policy stage's parts: colour arrival to the tick (the depth frame, the tick's wake-up),
                # less the detector's time when it ran on the colour frame in that wait (`early_detect`), then the
                # core's three steps; what is left of it is publishing.
                early_ms = values["detect_ms"] if values.get("early_detect") else 0.0
                stages["wait"].append(values["frame_age_ms"] - values["transport_ms"] - early_ms)
                stages["early_detect"].append(values.get("early_detect", 0.0))
                for part in ("detect", "observe", "act"):
                    stages[part].append(values[f"{part}_ms"])
                if msg.stamp_ns:
                    published = msg.stamp_ns + int(values["latency_ms"] * 1e6)
                    passed = safe_recv_ns.pop(msg.stamp_ns, None)
                    if passed is not None:
                        stages["safety"].append((passed - published) / 1e6)
                    else:
                        published_ns[msg.stamp_ns] = published
                        _bound(published_ns)

    def on_world(msg) -> None:
        values = msg.values
        with lock:
            for stage, key in (("world", "publish_lag_ms"), ("colour_out", "colour_lag_ms"), ("render", "render_ms"),
                               ("put", "put_ms"), ("start", "start_lag_ms")):
                if key in values:
                    stages[stage].append(values[key])

    stack = Stack(scenario, policy, camera=camera, realtime=realtime)
    # The listener stands in for the base driver, which takes real-time priority as the sim world's base
    # does: an ordinary listener would add its own wait for a core to every figure. Its session's threads,
    # started in `stack.start`, inherit it; the nodes it spawns do not (reset on fork).
    listener = apply_realtime(load_profile("sim").realtime.get("sim_world"), "bench listener",
                              reset_on_fork=True) if realtime else 0
    try:
        stack.start()
        subs = [subscribe(stack.session, topics.CMD_SAFE, ROBOT, on_safe),
                subscribe(stack.session, topics.CMD_POLICY, ROBOT, on_policy),
                subscribe(stack.session, topics.DEBUG_POLICY, ROBOT, on_debug),
                subscribe(stack.session, topics.DEBUG_SIM_WORLD, ROBOT, on_world)]
        records = stack.run_episodes(episodes, seed)
        priorities = {**stack.realtime_priorities(), "listener": listener}  # now every node has set itself up
        wakeup_us = current_cpu_wakeup_latency_us()
        for sub in subs:
            sub.undeclare()
    finally:
        if listener:  # before waiting for the nodes to exit: a real-time waiter can starve their last threads
            drop_realtime()
        stack.stop()

    def pct(values: list[float], q: float) -> float | None:
        return float(np.percentile(values, q)) if values else None

    with lock:
        on_time = sum(v <= CONTROL_PERIOD_S * 1e3 for v in policy_ms)
        return {
            "scenario": scenario,
            "camera": camera or "profile",
            "realtime_priority": priorities,
            "cpu_wakeup_latency_us": wakeup_us,
            "episodes": len(records),
            "frame_to_safe_ms": {"p50": pct(safe_ms, 50), "p99": pct(safe_ms, 99), "n": len(safe_ms)},
            "frame_to_policy_ms": {"p50": pct(policy_ms, 50), "p99": pct(policy_ms, 99), "n": len(policy_ms)},
            "policy_deadline_met_share": on_time / len(policy_ms) if policy_ms else None,
            # Where the time goes: the frame's stamp to its arrival at the policy (in the sim: the world's
            # render and depth model, then transport), arrival to the published proposal (wait, detector,
            # observation, actor), proposal to the safe command at the base (the safety hop); world and render
            # are the sim camera's share of the camera stage (debug/sim_world).
            "stages_ms": {name: {"p50": pct(v, 50), "p99": pct(v, 99), "n": len(v)} for name, v in stages.items()
                          if name != "early_detect"},
            "early_detect_share": float(np.mean(stages["early_detect"])) if stages["early_detect"] else None,
        }
