"""How fast the safety supervisor stops the robot, measured through real processes on zenoh.

Six processes on 127.0.0.1: a router, the safety node (`python -m robot.runtime safety`), a fake sensor
process (front ultrasonic at 20 Hz, tiny depth frames at 30 Hz so the camera is fresh), a "base" that
only listens to `cmd/safe`, a fake policy (a steady forward command at 10 Hz) and this process, which plays
the operator (`episode` start/end) and drives the trials over the helpers' stdin/stdout.

Two latencies, both ending when the base receives the first zero command:

- collision: from the `put` of the first ultrasonic reading inside the stop distance (taken just before
  the put, in the sensor process) - the supervisor must answer within one 20 ms tick at p99;
- policy kill: from SIGKILL of the policy process, and from this process's receipt of the policy's last
  command - the gate holds the last command until the policy timeout, then zero within one tick.

Times are CLOCK_MONOTONIC nanoseconds, one clock for every process on the machine.

    .venv/bin/python -m safety.bench --trials 200 --kill-trials 10          # JSON on stdout
    .venv/bin/python -m safety.bench --no-urgent                            # ticks only on the 50 Hz schedule
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
ROBOT = "bench"

FAR_RANGE_M = 2.0
NEAR_RANGE_M = 0.03
"""Inside the stop distance at any speed (0.06 m at rest): a collision, not a slow-down."""
POLICY_V_MPS = 0.3


# --- helper processes (`python -m safety.bench role NAME --router R`) ----------------------------------------


def _say(*words: object) -> None:
    print(*words, flush=True)


def _role_sensors(router: str, robot: str = ROBOT) -> None:
    """Ranger at 20 Hz, depth frames at 30 Hz; stdin 'near'/'far' switches the range and publishes at once."""
    from robot.messages import Image, Range
    from robot.session import TypedPublisher, open_client
    from robot.topics import CAMERA_DEPTH, RANGE_FRONT

    session = open_client(router, connect_timeout_s=10.0)
    ranger = TypedPublisher(session, RANGE_FRONT, robot)
    camera = TypedPublisher(session, CAMERA_DEPTH, robot)
    frame = np.full((8, 8), 1500, dtype=np.uint16)
    commands: queue.Queue[str] = queue.Queue()

    def read_stdin() -> None:
        for line in sys.stdin:
            commands.put(line.strip())
        commands.put("quit")

    threading.Thread(target=read_stdin, daemon=True).start()
    range_m = FAR_RANGE_M

    def put_range() -> int:
        sent = time.monotonic_ns()
        ranger.put(Range(frame_id="ultrasonic", range_m=range_m, min_range_m=0.02, max_range_m=4.0, fov_rad=0.26))
        return sent

    next_range = next_frame = time.monotonic()
    _say("ready")
    while True:
        timeout = max(0.0, min(next_range, next_frame) - time.monotonic())
        try:
            command = commands.get(timeout=timeout)
        except queue.Empty:
            command = ""
        if command == "quit":
            break
        if command in ("near", "far"):
            range_m = NEAR_RANGE_M if command == "near" else FAR_RANGE_M
            _say(command, put_range())
            next_range = time.monotonic() + 0.05
        now = time.monotonic()
        if now >= next_range:
            put_range()
            next_range += 0.05
        if now >= next_frame:
            camera.put(Image.from_array(frame, "z16", frame_id="depth"))
            next_frame += 1.0 / 30.0
    session.close()


def _role_base(router: str, robot: str = ROBOT) -> None:
    """Prints 'moving T v' and 'zero T' when cmd/safe changes between moving and zero (T: receipt, ns)."""
    from robot.messages import VelocityCommand
    from robot.session import open_client, subscribe
    from robot.topics import CMD_SAFE

    session = open_client(router, connect_timeout_s=10.0)
    moving: list[bool | None] = [None]

    def on_command(command: VelocityCommand) -> None:
        received = time.monotonic_ns()
        now_moving = command.v_mps != 0.0 or command.w_radps != 0.0
        if now_moving != moving[0]:
            moving[0] = now_moving
            _say(f"moving {received} {command.v_mps:.4f}" if now_moving else f"zero {received}")

    subscriber = subscribe(session, CMD_SAFE, robot, on_command)
    _say("ready")
    sys.stdin.read()  # until the bench closes our stdin
    subscriber.undeclare()
    session.close()


def _role_policy(router: str, robot: str = ROBOT) -> None:
    """A steady forward command at 10 Hz until killed."""
    from robot.messages import VelocityCommand
    from robot.session import TypedPublisher, open_client
    from robot.topics import CMD_POLICY

    session = open_client(router, connect_timeout_s=10.0)
    policy = TypedPublisher(session, CMD_POLICY, robot)
    _say("ready")
    next_due = time.monotonic()
    while True:
        policy.put(VelocityCommand(v_mps=POLICY_V_MPS, w_radps=0.0, source="bench-policy"))
        next_due += 0.1
        time.sleep(max(0.0, next_due - time.monotonic()))


ROLES: dict[str, Callable[[str, str], None]] = {"sensors": _role_sensors, "base": _role_base, "policy": _role_policy}


# --- the orchestrator ----------------------------------------------------------------------------------------


def _environment() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        env.pop(name, None)
    return env


class Helper:
    """A child process whose stdout lines are collected, with their words, on a reader thread."""

    def __init__(self, argv: list[str], *, stdin: bool = True, quiet: bool = True) -> None:
        self.process = subprocess.Popen(
            argv, cwd=REPO, env=_environment(), text=True, bufsize=1,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL if quiet else None,
        )
        self.lines: list[list[str]] = []
        self._changed = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            with self._changed:
                self.lines.append(line.split())
                self._changed.notify_all()

    def wait_line(self, predicate: Callable[[list[str]], bool], timeout_s: float, start: int = 0) -> list[str]:
        """The first line from index `start` on that satisfies `predicate` (TimeoutError otherwise)."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                for words in self.lines[start:]:
                    if predicate(words):
                        return words
                remaining = deadline - time.monotonic()
                if remaining <= 0.0 or self.process.poll() is not None and not self._reader.is_alive():
                    raise TimeoutError(f"{self.process.args!r}: no such line after {timeout_s:g} s")
                self._changed.wait(min(remaining, 0.1))

    def send(self, text: str) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(text + "\n")
        self.process.stdin.flush()

    def stop(self) -> None:
        if self.process.poll() is None:
            try:
                if self.process.stdin is not None:
                    self.process.stdin.close()
            except OSError:
                pass
            self.process.terminate()
            try:
                self.process.wait(5.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def start_role(name: str, router: str, robot: str = ROBOT) -> Helper:
    """One helper process (`sensors`, `base`, `policy`), once it says it is ready."""
    helper = Helper([sys.executable, "-m", "safety.bench", "role", name, "--router", router, "--robot", robot])
    helper.wait_line(lambda words: words == ["ready"], 30.0)
    return helper


def write_profile(path: Path, router: str, *, urgent_ticks: bool = True, robot: str = ROBOT) -> Path:
    """A profile for the bench and the tests: the shipped defaults on a router of our own."""
    path.write_text(
        f'name = "bench"\nrobot = "{robot}"\n[zenoh]\nrouter = "{router}"\n'
        "[rates]\nsafety_hz = 50.0\nultrasonic_hz = 20.0\nheartbeat_hz = 5.0\n"
        "[timeouts]\nconnect_s = 10.0\n"
        f"[nodes.safety]\nurgent_ticks = {'true' if urgent_ticks else 'false'}\n"
    )
    return path


def _summary(samples_s: list[float]) -> dict[str, Any]:
    if not samples_s:
        return {"n": 0}
    values = np.asarray(samples_s) * 1e3
    return {
        "n": len(samples_s),
        "p50_ms": round(float(np.percentile(values, 50)), 3),
        "p99_ms": round(float(np.percentile(values, 99)), 3),
        "max_ms": round(float(values.max()), 3),
        "mean_ms": round(float(values.mean()), 3),
    }


def bench_safety_latency(
    trials: int = 200, kill_trials: int = 10, *, urgent_ticks: bool = True, quiet: bool = True
) -> dict[str, Any]:
    """Run both measurements; p50/p99 (ms) of each, plus anomalies (trials that did not end as expected)."""
    from robot.messages import Episode
    from robot.session import RouterProcess, TypedPublisher, open_client, subscribe
    from robot.topics import CMD_POLICY, EPISODE, SAFETY_STATE

    helpers: list[Helper] = []
    with RouterProcess() as router, tempfile.TemporaryDirectory(prefix="sanav-bench-") as tmp:
        profile = write_profile(Path(tmp) / "bench.toml", router.endpoint, urgent_ticks=urgent_ticks)
        session = open_client(router.endpoint, connect_timeout_s=10.0)
        states: list[tuple[int, str, str]] = []
        policy_rx: list[int] = []
        state_sub = subscribe(
            session, SAFETY_STATE, ROBOT,
            lambda m: states.append((time.monotonic_ns(), m.state, m.reason)),
        )
        policy_sub = subscribe(session, CMD_POLICY, ROBOT, lambda _m: policy_rx.append(time.monotonic_ns()))
        episodes = TypedPublisher(session, EPISODE, ROBOT)
        try:
            safety = Helper([sys.executable, "-m", "robot.runtime", "safety", "--profile", str(profile)],
                            stdin=False, quiet=quiet)
            helpers.append(safety)
            base, sensors = start_role("base", router.endpoint), start_role("sensors", router.endpoint)
            helpers += [base, sensors]
            policy = start_role("policy", router.endpoint)
            helpers.append(policy)
            deadline = time.monotonic() + 30.0
            while not states and time.monotonic() < deadline:
                time.sleep(0.01)
            if not states:
                raise RuntimeError("the safety node published no state")
            episodes.wait_for_subscribers(5.0)
            number = 0

            def start_episode() -> int:
                nonlocal number
                number += 1
                mark = len(base.lines)
                episodes.put(Episode(event="start", episode=number, seed=0, scenario="bench"))
                base.wait_line(lambda words: words[0] == "moving", 5.0, start=mark)
                return number

            def end_episode() -> None:
                episodes.put(Episode(event="end", episode=number, seed=0, scenario="bench", outcome="aborted"))

            def state_after(t_ns: int, timeout_s: float = 2.0) -> str:
                end = time.monotonic() + timeout_s
                while time.monotonic() < end:
                    for at, state, _reason in list(states):
                        if at >= t_ns and state not in ("running", "idle"):
                            return state
                    time.sleep(0.005)
                return "none"

            collision: list[float] = []
            anomalies: list[str] = []
            for trial in range(trials):
                start_episode()
                time.sleep(float(np.random.default_rng(trial).uniform(0.0, 0.02)))  # any phase of the tick
                mark, mark_sensors = len(base.lines), len(sensors.lines)
                sensors.send("near")
                crossed = int(sensors.wait_line(lambda words: words[0] == "near", 5.0, start=mark_sensors)[1])
                zero = int(base.wait_line(lambda words: words[0] == "zero", 5.0, start=mark)[1])
                collision.append((zero - crossed) / 1e9)
                if (state := state_after(crossed)) != "failed_collision":
                    anomalies.append(f"collision trial {trial}: state {state}")
                mark_sensors = len(sensors.lines)
                sensors.send("far")
                sensors.wait_line(lambda words: words[0] == "far", 5.0, start=mark_sensors)
                end_episode()
                time.sleep(0.05)  # the far reading reaches the supervisor before the next start

            from_kill: list[float] = []
            from_last: list[float] = []
            for trial in range(kill_trials):
                if policy is None:
                    policy = start_role("policy", router.endpoint)
                    helpers.append(policy)
                mark_rx, give_up = len(policy_rx), time.monotonic() + 10.0
                while len(policy_rx) < mark_rx + 2 and time.monotonic() < give_up:
                    time.sleep(0.005)
                start_episode()
                time.sleep(0.3 + float(np.random.default_rng(1000 + trial).uniform(0.0, 0.1)))
                mark = len(base.lines)
                killed = time.monotonic_ns()
                policy.process.kill()
                policy.process.wait()
                policy = None
                zero = int(base.wait_line(lambda words: words[0] == "zero", 5.0, start=mark)[1])
                last_rx = max(t for t in policy_rx if t <= killed + 5_000_000)
                from_kill.append((zero - killed) / 1e9)
                from_last.append((zero - last_rx) / 1e9)
                end_episode()
                time.sleep(0.05)
        finally:
            for helper in reversed(helpers):
                helper.stop()
            state_sub.undeclare()
            policy_sub.undeclare()
            session.close()
    return {
        "urgent_ticks": urgent_ticks,
        "tick_ms": 20.0,
        "policy_timeout_ms": 500.0,
        "collision_to_zero": _summary(collision),
        "policy_kill_to_zero": _summary(from_kill),
        "last_policy_command_to_zero": _summary(from_last),
        "anomalies": anomalies,
        "cpu_count": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="safety supervisor latency through real processes on zenoh")
    sub = parser.add_subparsers(dest="command")
    role = sub.add_parser("role", help="run one helper process (used by the bench itself)")
    role.add_argument("name", choices=sorted(ROLES))
    role.add_argument("--router", required=True)
    role.add_argument("--robot", default=ROBOT)
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--kill-trials", type=int, default=10)
    parser.add_argument("--no-urgent", action="store_true", help="no extra ticks: the 50 Hz schedule only")
    parser.add_argument("--verbose", action="store_true", help="show the safety node's log")
    args = parser.parse_args(argv)
    if args.command == "role":
        with contextlib.suppress(KeyboardInterrupt, BrokenPipeError):
            ROLES[args.name](args.router, args.robot)
        return 0
    result = bench_safety_latency(args.trials, args.kill_trials, urgent_ticks=not args.no_urgent,
                                  quiet=not args.verbose)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
