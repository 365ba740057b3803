"""`sanav sim`: the whole stack as separate processes over zenoh, with fake drivers, for N episodes.

Processes: a zenoh router on a free loopback port, the sim world (fake camera, base and ranger), the safety
supervisor, the policy service, and (with --viewer or --record) the dashboard. This process asks the world
for each episode on `episode/request`, takes the outcome from the safety supervisor's `safety/state` (the
robot's authority), keeps the world's ground truth beside it, and ends the episode. It leaves no process
behind: on success, when a node dies (it says which, with the tail of its log, and exits non-zero), and on
Ctrl-C.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robot import topics
from robot.messages import Episode, SafetyState, SimTruth
from robot.realtime import ENV_SWITCH, current_priority
from robot.runtime import load_profile
from robot.session import TypedPublisher, free_endpoint, open_client, subscribe, wait_for_port

SUPERVISOR_OUTCOMES = {
    "succeeded": "success",
    "failed_collision": "collision",
    "failed_timeout": "timeout",
    "estop": "estop",
    "fault": "fault",
}
ROBOT = "sim"
WORLD_OUTCOMES = {"success": "success", "collision_obstacle": "collision", "collision_wall": "collision",
                  "timeout": "timeout"}
WORLD_GRACE_S = 1.5
"""How long after the world's ground-truth outcome the supervisor may still decide the episode."""


class NodeDied(RuntimeError):
    """A node of the stack exited while the run needed it."""


@dataclass
class StackProcess:
    name: str
    popen: subprocess.Popen
    log_path: Path

    def tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


@dataclass
class EpisodeRecord:
    index: int
    seed: int
    outcome: str
    world_outcome: str | None
    time_s: float
    min_clearance_m: float
    supervisor_reason: str = ""
    true_target_gap_m: float = math.inf
    """The world's ground-truth gap to the target when the episode was decided."""


@dataclass
class _Watch:
    """What the subscriptions saw, guarded by one lock (zenoh calls back on its own threads)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    started: int | None = None
    world_end: Episode | None = None
    state: SafetyState | None = None
    min_clearance: float = math.inf
    elapsed_s: float = 0.0
    target_gap_m: float = math.inf
    truth_episode: int | None = None


class Stack:
    """Starts and stops the processes; `run_episodes` drives the episodes."""

    def __init__(self, scenario: str, policy: str | None, viewer: str = "none", record: Path | None = None,
                 log_dir: Path | None = None, camera: str | None = None, realtime: bool = True) -> None:
        self.scenario = scenario
        self.realtime = realtime
        """False: every process at ordinary priority, whatever the profile's [realtime] says (A/B benchmarks)."""
        self.camera = camera
        """WxH for the sim camera instead of the profile's (benchmarks of what resolution costs)."""
        self.policy = policy
        self.viewer = viewer
        self.record = record
        self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix="sanav-sim-"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.router = free_endpoint()
        self.processes: list[StackProcess] = []
        self.session = None
        self.records: list[EpisodeRecord] = []
        """Episodes finished so far (kept when a run is interrupted)."""

    # -- processes ----------------------------------------------------------------------------------------
    def _spawn(self, name: str, args: list[str], env: dict[str, str] | None = None) -> None:
        log_path = self.log_dir / f"{name}.log"
        log = log_path.open("wb")
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        if not self.realtime:
            full_env[ENV_SWITCH] = "0"
        popen = subprocess.Popen(
            [sys.executable, *args], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=full_env, start_new_session=True,
        )
        self.processes.append(StackProcess(name, popen, log_path))

    def _node(self, name: str, extra_env: dict[str, str] | None = None) -> None:
        self._spawn(name, ["-m", "robot.cli", "node", name, "--profile", "sim", "--router", self.router], extra_env)

    def start(self) -> None:
        router_priority = load_profile("sim").realtime.get("router", 0)
        self._spawn("router", ["-m", "robot.session", "--listen", self.router,
                               "--realtime-priority", str(router_priority)])
        wait_for_port(self.router, timeout_s=15.0)
        # The supervisor, not the world's ground truth, decides success, as on the robot.
        env = {"SANAV_SIM_SCENARIO": self.scenario, "SANAV_SIM_SUPERVISOR_DECIDES_SUCCESS": "1"}
        if self.policy:
            env["SANAV_POLICY"] = self.policy
        if self.camera:
            env["SANAV_SIM_CAMERA"] = self.camera
        self._node("sim_world", env)
        self._node("safety", env)
        self._node("policy", env)
        if self.viewer != "none" or self.record:
            dash_env = dict(env)
            if self.record:
                dash_env["SANAV_RECORD"] = str(self.record)
            if self.viewer == "web":
                dash_env["SANAV_VIEWER"] = "web"
            self._node("dashboard", dash_env)
        self.session = open_client(self.router, connect_timeout_s=15.0)

    def realtime_priorities(self) -> dict[str, int]:
        """Each process's SCHED_FIFO priority as it runs (0: ordinary), from the kernel, not the profile."""
        return {proc.name: current_priority(proc.popen.pid) for proc in self.processes}

    def check_alive(self) -> None:
        for proc in self.processes:
            code = proc.popen.poll()
            if code is not None:
                raise NodeDied(f"node '{proc.name}' exited with code {code}; last lines of {proc.log_path}:\n{proc.tail()}")

    def stop(self) -> None:
        """SIGTERM every process group, then SIGKILL what is left after a grace period."""
        if self.session is not None:
            with contextlib.suppress(Exception):  # closing a session whose router already died
                self.session.close()
            self.session = None
        for proc in reversed(self.processes):
            if proc.popen.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.popen.pid, signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for proc in self.processes:
            remaining = max(0.0, deadline - time.monotonic())
            try:
                proc.popen.wait(timeout=remaining)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.popen.pid, signal.SIGKILL)
                proc.popen.wait(timeout=5.0)

    # -- episodes -----------------------------------------------------------------------------------------
    def run_episodes(self, episodes: int, seed: int, on_episode: Callable[[EpisodeRecord], None] | None = None,
                     episode_timeout_s: float = 45.0) -> list[EpisodeRecord]:
        watch = _Watch()

        def on_episode_event(msg: Episode) -> None:
            with watch.lock:
                if msg.event == "start":
                    watch.started = msg.episode
                    watch.world_end = None
                elif msg.event == "end" and msg.episode == watch.started:
                    watch.world_end = msg

        def on_state(msg: SafetyState) -> None:
            with watch.lock:
                watch.state = msg

        def on_truth(msg: SimTruth) -> None:
            with watch.lock:
                if msg.episode != watch.started or msg.outcome is not None:
                    return
                gaps = [g for g in (msg.obstacle_gap_m, msg.wall_gap_m) if g is not None]
                if gaps:
                    watch.min_clearance = min(watch.min_clearance, min(gaps))
                watch.elapsed_s = msg.elapsed_s
                watch.target_gap_m = msg.target_gap_m

        subs = [
            subscribe(self.session, topics.EPISODE, ROBOT, on_episode_event),
            subscribe(self.session, topics.SAFETY_STATE, ROBOT, on_state),
            subscribe(self.session, topics.SIM_TRUTH, ROBOT, on_truth),
        ]
        proposals: list[float] = []
        subs.append(subscribe(self.session, topics.CMD_POLICY, ROBOT, lambda _msg: proposals.append(time.monotonic())))
        requests = TypedPublisher(self.session, topics.EPISODE_REQUEST, ROBOT)
        records = self.records
        try:
            # Start only once the policy is proposing commands: until then the supervisor would rightly fault.
            ready_by = time.monotonic() + 90.0
            while not proposals:
                self.check_alive()
                if time.monotonic() > ready_by:
                    raise NodeDied(f"the policy service published no command within 90 s (logs in {self.log_dir})")
                time.sleep(0.1)
            for index in range(episodes):
                episode_number = index + 1
                episode_seed = seed + index
                with watch.lock:
                    watch.world_end, watch.min_clearance, watch.elapsed_s = None, math.inf, 0.0
                start = Episode(event="start", episode=episode_number, seed=episode_seed, scenario=self.scenario)
                began = time.monotonic()
                # Requests may be resent: the world ignores a repeat of the running episode.
                while True:
                    self.check_alive()
                    with watch.lock:
                        running = watch.started == episode_number and watch.state is not None and watch.state.state == "running"
                    if running:
                        break
                    if time.monotonic() - began > 60.0:
                        raise NodeDied("the stack did not start an episode within 60 s (see the node logs in "
                                       f"{self.log_dir})")
                    requests.put(start)
                    time.sleep(0.25)
                began = time.monotonic()
                world_seen: float | None = None
                while True:
                    self.check_alive()
                    with watch.lock:
                        state = watch.state
                        world_end = watch.world_end if watch.started == episode_number else None
                    terminal = state is not None and state.state in SUPERVISOR_OUTCOMES
                    if world_end is not None and world_seen is None:
                        world_seen = time.monotonic()
                    # The world stops the robot at its ground-truth outcome; the supervisor gets a grace
                    # period to reach its own verdict from the sensors (a side hit it cannot see, it never will).
                    grace_over = world_seen is not None and time.monotonic() - world_seen > WORLD_GRACE_S
                    if terminal or grace_over or time.monotonic() - began > episode_timeout_s:
                        break
                    time.sleep(0.02)
                time.sleep(0.1)
                with watch.lock:
                    world_end = watch.world_end if watch.started == episode_number else None
                    clearance, elapsed, true_gap = watch.min_clearance, watch.elapsed_s, watch.target_gap_m
                requests.put(Episode(event="end", episode=episode_number, seed=episode_seed, scenario=self.scenario,
                                     outcome="aborted"))
                if state is not None and state.state in SUPERVISOR_OUTCOMES:
                    outcome = SUPERVISOR_OUTCOMES[state.state]
                elif world_end is not None and world_end.outcome:
                    outcome = WORLD_OUTCOMES.get(world_end.outcome, world_end.outcome) + " (world)"
                else:
                    outcome = "timeout"
                record = EpisodeRecord(
                    index=index, seed=episode_seed, outcome=outcome,
                    world_outcome=world_end.outcome if world_end else None, time_s=elapsed,
                    min_clearance_m=clearance, supervisor_reason=state.reason if state else "",
                    true_target_gap_m=true_gap,
                )
                records.append(record)
                if on_episode:
                    on_episode(record)
                # Wait for the supervisor to leave the terminal state before the next start.
                settle = time.monotonic()
                while time.monotonic() - settle < 5.0:
                    with watch.lock:
                        if watch.state is None or watch.state.state not in SUPERVISOR_OUTCOMES:
                            break
                    time.sleep(0.05)
        finally:
            for sub in subs:
                with contextlib.suppress(Exception):  # the session may be gone already
                    sub.undeclare()
        return records


def summarise_stack(records: list[EpisodeRecord], scenario: str, policy: str, seed: int) -> dict[str, Any]:
    """The JSON fields of design.md section 7, from the supervisor's outcomes."""
    from policy.evaluation import wilson_interval

    n = len(records)
    succ = sum(r.outcome.startswith("success") for r in records)
    coll = sum(r.outcome.startswith("collision") for r in records)
    other = n - succ - coll
    times = [r.time_s for r in records if r.outcome.startswith("success")]
    gaps = [r.true_target_gap_m for r in records if r.outcome == "success"]
    return {
        "scenario": scenario, "policy": policy, "seed": seed, "episodes": n,
        "success_rate": succ / n if n else 0.0, "success_ci95": wilson_interval(succ, n),
        "collision_rate": coll / n if n else 0.0, "collision_ci95": wilson_interval(coll, n),
        "timeout_rate": other / n if n else 0.0, "timeout_ci95": wilson_interval(other, n),
        "mean_time_s": sum(times) / len(times) if times else None,
        "true_target_gap_at_success_m": {"min": min(gaps), "max": max(gaps)} if gaps else None,
        "episodes_detail": [r.__dict__ for r in records],
    }
