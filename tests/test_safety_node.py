"""The safety node as a real child process (`python -m robot.runtime safety`) on a random loopback port.

This process plays every other node: it feeds the ranger, depth frames and the policy's command from a
thread, plays the operator on `episode` and `estop`, and listens to `cmd/safe`, `safety/state` and
`debug/safety` like the base and the dashboard would.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from robot.messages import (
    Episode,
    EStop,
    Image,
    Odometry,
    PolicyDebug,
    Range,
    SafetyState,
    Target,
    VelocityCommand,
)
from robot.session import TypedPublisher, open_client, router_in_process, subscribe
from robot.topics import (
    CAMERA_DEPTH,
    CMD_POLICY,
    CMD_SAFE,
    DEBUG_SAFETY,
    EPISODE,
    ESTOP,
    ODOM,
    RANGE_FRONT,
    SAFETY_STATE,
    TARGET,
)
from safety.bench import start_role, write_profile
from safety.node import Inbox, SafetyNode, parse_options

REPO = Path(__file__).resolve().parents[1]
ROBOT = "safetytest"
TICK_S = 0.02
POLICY_TIMEOUT_S = 0.5
SLACK_S = 0.03
"""Scheduling and transport on a loaded 2-core machine."""
POLICY = (0.3, 0.2)


def wait_until(condition: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


class Feeder:
    """The sensors and the policy: range at 20 Hz, an 8x8 depth frame at 30 Hz, the policy's command at 10 Hz."""

    def __init__(self, session: zenoh.Session) -> None:
        self.range_m = 2.0
        self.policy_on = True
        self._ranger = TypedPublisher(session, RANGE_FRONT, ROBOT)
        self._camera = TypedPublisher(session, CAMERA_DEPTH, ROBOT)
        self._policy = TypedPublisher(session, CMD_POLICY, ROBOT)
        self._frame = np.full((8, 8), 1500, dtype=np.uint16)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        start = time.monotonic()
        k = 0
        while not self._stop.is_set():
            if k % 5 == 0:  # 100 Hz base clock: range every 50 ms, policy every 100 ms, frames ~every 30 ms
                self._ranger.put(Range(range_m=self.range_m, min_range_m=0.02, max_range_m=4.0, fov_rad=0.26))
            if k % 3 == 0:
                self._camera.put(Image.from_array(self._frame, "z16"))
            if k % 10 == 0 and self.policy_on:
                self._policy.put(VelocityCommand(v_mps=POLICY[0], w_radps=POLICY[1], source="test"))
            k += 1
            self._stop.wait(max(0.0, start + k * 0.01 - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


class Watcher:
    """What the base and the dashboard see: every cmd/safe and safety/state with its receipt time."""

    def __init__(self, session: zenoh.Session) -> None:
        self.commands: list[tuple[float, float, float]] = []
        self.states: list[tuple[float, SafetyState]] = []
        self.debug: list[PolicyDebug] = []
        self.policy_rx: list[float] = []
        self._subscribers = [
            subscribe(session, CMD_SAFE, ROBOT,
                      lambda m: self.commands.append((time.monotonic(), m.v_mps, m.w_radps))),
            subscribe(session, SAFETY_STATE, ROBOT, lambda m: self.states.append((time.monotonic(), m))),
            subscribe(session, DEBUG_SAFETY, ROBOT, self.debug.append),
            subscribe(session, CMD_POLICY, ROBOT, lambda _m: self.policy_rx.append(time.monotonic())),
        ]

    def commands_since(self, t: float) -> list[tuple[float, float, float]]:
        return [c for c in list(self.commands) if c[0] >= t]

    def first_zero_after(self, t: float) -> float | None:
        return next((at for at, v, w in self.commands_since(t) if v == 0.0 and w == 0.0), None)

    def state_since(self, t: float, state: str) -> SafetyState | None:
        return next((m for at, m in list(self.states) if at >= t and m.state == state), None)

    def moving(self, since: float) -> bool:
        return any(v != 0.0 for _, v, _ in self.commands_since(since))

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


class Rig:
    """Router, safety node child process, feeder and watcher; one for the module (node start-up costs ~1 s)."""

    def __init__(self, endpoint: str, node: subprocess.Popen[bytes], session: zenoh.Session) -> None:
        self.endpoint = endpoint
        self.node = node
        self.session = session
        self.feeder = Feeder(session)
        self.watcher = Watcher(session)
        self.episodes = TypedPublisher(session, EPISODE, ROBOT)
        self.estop = TypedPublisher(session, ESTOP, ROBOT)
        self.episode = 0

    def alive(self) -> bool:
        return self.node.poll() is None

    def reset(self, *, policy_on: bool = True) -> None:
        """Back to IDLE with valid inputs flowing (an `episode` end of the current episode)."""
        self.feeder.range_m, self.feeder.policy_on = 2.0, policy_on
        self.episodes.put(Episode(event="end", episode=self.episode, seed=0, scenario="test", outcome="aborted"))
        mark = time.monotonic()
        assert wait_until(lambda: self.watcher.state_since(mark, "idle") is not None), self.last_state()

    def start(self, *, policy_on: bool = True) -> float:
        """A new episode; returns once the gate passes a moving command."""
        self.reset(policy_on=policy_on)
        self.episode += 1
        mark = time.monotonic()
        self.episodes.put(Episode(event="start", episode=self.episode, seed=0, scenario="test"))
        assert wait_until(lambda: self.watcher.moving(mark), 3.0), self.last_state()
        return mark

    def last_state(self) -> str:
        states = list(self.watcher.states)
        return f"{states[-1][1].state}: {states[-1][1].reason}" if states else "no state yet"

    def counts(self, after: float) -> dict[str, float]:
        """Debug counters from a `debug/safety` message received after `after`."""
        start = len(self.watcher.debug)
        assert wait_until(lambda: len(self.watcher.debug) > start, 2.0)
        time.sleep(max(0.0, after - time.monotonic()))
        mark = len(self.watcher.debug)
        assert wait_until(lambda: len(self.watcher.debug) > mark, 2.0)
        return self.watcher.debug[-1].values


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    with router_in_process() as endpoint:
        profile = write_profile(tmp_path_factory.mktemp("safety") / "profile.toml", endpoint, robot=ROBOT)
        env = dict(os.environ, PYTHONPATH=str(REPO))
        node = subprocess.Popen([sys.executable, "-m", "robot.runtime", "safety", "--profile", str(profile)],
                                cwd=REPO, env=env, stderr=subprocess.PIPE)
        session = open_client(endpoint, connect_timeout_s=5.0)
        rig = Rig(endpoint, node, session)
        try:
            assert wait_until(lambda: bool(rig.watcher.states) or node.poll() is not None, 20.0)
            assert node.poll() is None, node.stderr.read().decode() if node.stderr else ""
            yield rig
        finally:
            rig.feeder.close()
            rig.watcher.close()
            node.terminate()
            try:
                node.wait(5.0)
            except subprocess.TimeoutExpired:
                node.kill()
                node.wait()
            session.close()


# --- the node in its process ---------------------------------------------------------------------------------


def test_publishes_zero_at_50_hz_until_started(rig: Rig) -> None:
    rig.reset()
    mark = time.monotonic()
    time.sleep(0.6)
    commands = rig.watcher.commands_since(mark)
    assert commands and all(v == 0.0 and w == 0.0 for _, v, w in commands), "moving before any start"
    assert 0.6 / TICK_S * 0.8 <= len(commands) <= 0.6 / TICK_S * 1.2, f"{len(commands)} commands in 0.6 s"
    gaps = np.diff([at for at, _, _ in commands])
    assert float(np.median(gaps)) == pytest.approx(TICK_S, abs=0.004), "fixed 50 Hz, not the policy's 10 Hz"
    assert rig.watcher.states[-1][1].state == "idle"


def test_passes_the_policy_command_after_start(rig: Rig) -> None:
    mark = rig.start()
    assert wait_until(lambda: any(v == pytest.approx(POLICY[0]) and w == pytest.approx(POLICY[1])
                                  for _, v, w in rig.watcher.commands_since(mark)), 2.0)
    running = rig.watcher.state_since(mark, "running")
    assert running is not None and running.reason == "start requested"
    assert [(t.from_state, t.to_state) for t in running.transitions][-1] == ("idle", "running")
    time.sleep(0.2)
    v_values = [v for _, v, _ in rig.watcher.commands_since(time.monotonic() - 0.15)]
    assert v_values and all(v == pytest.approx(POLICY[0]) for v in v_values), "fresh inputs: the command passes"


def test_a_policy_command_is_gated_on_arrival_while_running(rig: Rig) -> None:
    """tick_on_command: each 10 Hz proposal gets its own tick, between the 50 Hz ones (urgent_ticks counts them)."""
    rig.start()
    before = rig.counts(time.monotonic())
    after = rig.counts(time.monotonic() + 1.0)
    extra = after["urgent_ticks"] - before["urgent_ticks"]
    assert extra >= 5, f"{extra} extra ticks in about a second of 10 Hz policy commands"


def test_range_inside_the_stop_distance_stops_and_latches_failed_collision(rig: Rig) -> None:
    rig.start()
    assert wait_until(lambda: rig.watcher.commands[-1][1] == pytest.approx(POLICY[0]), 2.0)
    crossed = time.monotonic()
    rig.feeder.range_m = 0.05  # inside 0.06 m plus the margin: next reading within 50 ms
    assert wait_until(lambda: rig.watcher.first_zero_after(crossed) is not None, 1.0)
    # The feeder's next reading goes out up to 50 ms after `crossed`; the gate answers at once (urgent tick).
    assert rig.watcher.first_zero_after(crossed) - crossed < 0.05 + TICK_S + SLACK_S
    assert wait_until(lambda: rig.watcher.state_since(crossed, "failed_collision") is not None, 1.0)
    failed = rig.watcher.state_since(crossed, "failed_collision")
    assert failed is not None and failed.reason.startswith("ultrasonic range 0.0500 m <= stop distance")
    assert (failed.transitions[-1].from_state, failed.transitions[-1].to_state) == ("running", "failed_collision")
    rig.feeder.range_m = 2.0  # clear again: FAILED_COLLISION latches until a reset
    later = time.monotonic() + 0.1
    time.sleep(0.4)
    assert all(v == 0.0 and w == 0.0 for _, v, w in rig.watcher.commands_since(later))
    assert rig.watcher.states[-1][1].state == "failed_collision"


def test_killing_the_policy_process_zeroes_within_its_timeout_plus_one_tick(rig: Rig) -> None:
    rig.feeder.policy_on = False
    policy = start_role("policy", rig.endpoint, ROBOT)  # a real process, as the policy service would be
    try:
        rig.start(policy_on=False)
        time.sleep(0.25)
        killed = time.monotonic()
        policy.process.kill()
        policy.process.wait()
    finally:
        policy.stop()
    assert wait_until(lambda: rig.watcher.first_zero_after(killed) is not None, 2.0)
    zero = rig.watcher.first_zero_after(killed)
    last_command = max(t for t in rig.watcher.policy_rx if t <= killed)
    assert POLICY_TIMEOUT_S - 0.01 <= zero - last_command <= POLICY_TIMEOUT_S + TICK_S + SLACK_S
    assert rig.watcher.states[-1][1].state == "running", "stale is a hold first..."
    assert wait_until(lambda: rig.watcher.state_since(killed, "fault") is not None, 2.0), "...then FAULT"
    assert "policy silent" in rig.watcher.state_since(killed, "fault").reason
    assert all(v == 0.0 for _, v, _ in rig.watcher.commands_since(zero))


def _garbage(topic_message: type, good: msgspec.Struct) -> list[bytes]:
    """Random bytes, another topic's message, NaN (bypassing the encoder's check), a future version."""
    raw = msgspec.msgpack.encode
    nan_fields = {name: math.nan for name in good.__struct_fields__
                  if isinstance(getattr(good, name), float) and name not in ("range_m",)}
    payloads = [b"\x00\xffnot msgpack\x13", raw([1, 2, 3]), raw(EStop(engaged=True) if topic_message is not EStop
                                                               else VelocityCommand(v_mps=0.1, w_radps=0.0))]
    if nan_fields:
        payloads.append(raw(msgspec.structs.replace(good, **nan_fields)))
    payloads.append(raw(msgspec.structs.replace(good, version=99)))
    return payloads


GOOD = {
    RANGE_FRONT: Range(range_m=float("nan"), min_range_m=0.02, max_range_m=4.0, fov_rad=0.26),
    CAMERA_DEPTH: Image(encoding="z16", shape=(8, 8), dtype="<u2", data=memoryview(bytes(100)), depth_scale=0.001),
    TARGET: Target(visible=True, u=0.0, box_xyxy=(10.0, 10.0, 5.0, 5.0), image_width=64, image_height=48),
    ODOM: Odometry(x_m=0.0, y_m=0.0, yaw_rad=0.0, v_mps=0.0, w_radps=0.0, wheel_left_radps=0.0,
                   wheel_right_radps=0.0),
    CMD_POLICY: VelocityCommand(v_mps=0.3, w_radps=0.0),
    ESTOP: EStop(engaged=True),
    EPISODE: Episode(event="start", episode=999, seed=0, scenario="garbage"),
}
"""One message per subscribed topic, each made invalid by `_garbage` (some already are: NaN range, a depth
buffer of the wrong size, an unordered box)."""


def test_garbage_on_every_topic_is_counted_and_never_moves_the_robot(rig: Rig) -> None:
    rig.start()
    before = rig.counts(time.monotonic())
    rig.feeder.policy_on = False
    keys = {topic.suffix: topic.key(ROBOT) for topic in GOOD}
    payloads = {suffix: _garbage(topic.message, GOOD[topic]) for topic in GOOD for suffix in [topic.suffix]}
    payloads[RANGE_FRONT.suffix].append(msgspec.msgpack.encode(GOOD[RANGE_FRONT]))
    payloads[CAMERA_DEPTH.suffix].append(msgspec.msgpack.encode(GOOD[CAMERA_DEPTH]))
    payloads[TARGET.suffix].append(msgspec.msgpack.encode(GOOD[TARGET]))
    payloads[ODOM.suffix].append(msgspec.msgpack.encode(msgspec.structs.replace(GOOD[ODOM], v_mps=99.0)))
    sent = dict.fromkeys(keys, 0)
    started = time.monotonic()
    for _ in range(10):  # 10 rounds in 0.3 s, every kind on every topic
        for suffix, key in keys.items():
            for payload in payloads[suffix]:
                rig.session.put(key, payload)
                sent[suffix] += 1
        time.sleep(0.03)
    done = time.monotonic()
    assert rig.alive()
    during = [c for c in rig.watcher.commands_since(started + TICK_S + SLACK_S) if c[0] <= done]
    assert during and all(v == 0.0 and w == 0.0 for _, v, w in during), "a rejected command holds zero"
    after = rig.counts(done + 0.05)
    for suffix, count in sent.items():
        rejected = after[f"rejected.{suffix}"] - before.get(f"rejected.{suffix}", 0.0)
        assert rejected == count, f"{suffix}: {rejected} of {count} rejected"
    assert after["rejected_total"] - before["rejected_total"] == sum(sent.values())
    assert rig.watcher.states[-1][1].state == "running", "garbage on estop/episode engaged or started nothing"
    rig.feeder.policy_on = True  # and the node still works
    resumed = time.monotonic()
    assert wait_until(lambda: any(v == pytest.approx(POLICY[0]) for _, v, _ in rig.watcher.commands_since(resumed)))


def test_estop_latches_and_blocks_start_until_released(rig: Rig) -> None:
    rig.start()
    engaged = time.monotonic()
    rig.estop.put(EStop(engaged=True, source="test"))
    assert wait_until(lambda: rig.watcher.state_since(engaged, "estop") is not None, 1.0)
    assert rig.watcher.first_zero_after(engaged) - engaged < TICK_S + SLACK_S
    rig.episodes.put(Episode(event="start", episode=rig.episode + 1, seed=0, scenario="test"))
    time.sleep(0.2)
    assert rig.watcher.states[-1][1].state == "estop", "no start while the e-stop is engaged"
    rig.estop.put(EStop(engaged=False, source="test"))
    time.sleep(0.05)
    rig.start()
    assert rig.alive()


def test_bench_runs_through_real_processes() -> None:
    from safety.bench import bench_safety_latency

    result = bench_safety_latency(trials=6, kill_trials=1)
    assert result["anomalies"] == []
    # The one-tick target is measured by `sanav bench safety`; here only a bound no working gate misses.
    assert result["collision_to_zero"]["n"] == 6 and result["collision_to_zero"]["p99_ms"] < 10 * TICK_S * 1e3
    last = result["last_policy_command_to_zero"]
    assert POLICY_TIMEOUT_S * 1e3 - 10 <= last["p50_ms"] <= (POLICY_TIMEOUT_S + TICK_S + SLACK_S) * 1e3


# --- pure parts ----------------------------------------------------------------------------------------------


def test_inbox_keeps_time_order_and_never_loses_an_estop() -> None:
    clock = iter(float(i) for i in range(100))
    inbox = Inbox(maxlen=16, clock=lambda: next(clock))
    inbox.put("estop", (True,))
    for _ in range(20):
        inbox.put("range", (1.0,))
    items, now = inbox.drain()
    assert inbox.dropped == 5 and items[0][1:] == ("estop", (True,))
    times = [at for at, _, _ in items]
    assert times == sorted(times) and now > times[-1]
    assert inbox.drain()[0] == []


def test_options_are_checked() -> None:
    assert parse_options({}).urgent_ticks
    with pytest.raises(ValueError, match="urgnet"):
        parse_options({"urgnet_ticks": True})
    with pytest.raises(ValueError):
        SafetyNode({"history": 0})
