"""The node runtime: its pure schedule, sd_notify, profiles, and a real node in a child process.

The child-process tests run `python -m robot.runtime idle` against a router on a random loopback port,
with `NOTIFY_SOCKET` pointing at an AF_UNIX datagram socket this test opens, as systemd would.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest
import zenoh

from robot.messages import Heartbeat
from robot.runtime import (
    PROFILE_NAMES,
    Node,
    NodeContext,
    Profile,
    ProfileError,
    RateSchedule,
    SystemdNotifier,
    load_profile,
    notify_address,
    resolve_node,
    run_node,
)
from robot.session import router_in_process, subscribe
from robot.topics import HEARTBEAT, liveliness_key

REPO = Path(__file__).resolve().parents[1]
ROBOT = "runtimetest"


# --- pure parts ----------------------------------------------------------------------------------------------


def test_schedule_keeps_deadlines_without_drift() -> None:
    schedule = RateSchedule(0.1, start_s=10.0)
    now = 10.0
    for _ in range(1000):
        now += schedule.wait_s(now) + 0.003  # each tick starts a little late
        schedule.tick(now)
    assert schedule.overruns == 0 and schedule.skipped == 0
    assert schedule.next_due_s == pytest.approx(10.0 + 1000 * 0.1)


def test_schedule_counts_overruns_and_skips_missed_ticks() -> None:
    schedule = RateSchedule(0.1, start_s=0.0)
    schedule.tick(0.0)
    schedule.tick(0.35)  # tick 1 was due at 0.1; 0.2 and 0.3 have passed too
    assert schedule.overruns == 1 and schedule.skipped == 2
    assert schedule.next_due_s == pytest.approx(0.4)
    assert schedule.wait_s(0.35) == pytest.approx(0.05)
    schedule.tick(0.4)
    assert schedule.overruns == 1
    with pytest.raises(ValueError):
        RateSchedule(0.0, 0.0)


def test_abstract_notify_socket_address() -> None:
    assert notify_address("@systemd/notify") == "\0systemd/notify"
    assert notify_address("/run/systemd/notify") == "/run/systemd/notify"


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_notifier_over_an_abstract_socket() -> None:
    name = f"sanav-test-{os.getpid()}-{time.monotonic_ns()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind("\0" + name)
        server.settimeout(1.0)
        clock = FakeClock()
        notifier = SystemdNotifier({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000"}, monotonic=clock)
        assert notifier.enabled and notifier.watchdog_period_s == 1.0
        assert notifier.ready("up") and not notifier.ready()
        assert server.recv(256) == b"READY=1\nSTATUS=up"
        assert notifier.watchdog()  # first ping at once
        clock.now = 0.4
        assert not notifier.watchdog()  # less than half the period since the last
        clock.now = 0.5
        assert notifier.watchdog()
        assert notifier.stopping()
        assert [server.recv(256) for _ in range(3)] == [b"WATCHDOG=1", b"WATCHDOG=1", b"STOPPING=1"]
        notifier.close()


def test_notifier_without_systemd_and_for_another_pid() -> None:
    quiet = SystemdNotifier({})
    assert not quiet.enabled and not quiet.ready() and not quiet.watchdog() and not quiet.stopping()
    other = SystemdNotifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "100000", "WATCHDOG_PID": str(os.getpid() + 1)})
    assert other.watchdog_period_s is None
    other.close()


def test_shipped_profiles_load() -> None:
    profiles = {name: load_profile(name) for name in PROFILE_NAMES}
    assert profiles["real"].robot == "burger" and not profiles["real"].zenoh.start_router
    for profile in profiles.values():
        assert profile.zenoh.router == "tcp/127.0.0.1:7447"
        assert profile.rates.policy_hz == 10.0 and profile.rates.camera_hz == 30.0
        assert profile.timeouts.base_deadman_s == 0.2


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('name = "x"\nrobot = "r"\n[rates]\ncamrea_hz = 30.0\n', "camrea_hz"),
        ('name = "x"\nrobot = "r"\n[zenoh]\nrouter = "tcp/10.0.0.2:7447"\n', "127.0.0.1"),
        ('name = "x"\nrobot = "a/b"\n', "robot name"),
        ('name = "x"\nrobot = "r"\n[timeouts]\ncamera_s = -1.0\n', "camera_s"),
        ('name = "x"\nrobot = "r"\n[realtime]\npolicy = 80\n', "realtime"),
    ],
)
def test_bad_profiles_are_refused(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ProfileError, match=needle):
        load_profile(path)
    with pytest.raises(ProfileError, match="no profile"):
        load_profile(tmp_path / "missing.toml")


def test_node_registry() -> None:
    assert resolve_node("idle")[0] == "idle"
    assert resolve_node("robot.runtime:IdleNode")[0] == "idle"
    with pytest.raises(LookupError, match="unknown node"):
        resolve_node("nope")
    with pytest.raises(TypeError):
        resolve_node("robot.runtime:RateSchedule")


# --- a real node in a child process --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    with router_in_process() as endpoint:
        yield endpoint


@pytest.fixture(scope="module")
def watcher(router: str) -> Iterator[zenoh.Session]:
    from robot.session import open_client

    session = open_client(router, connect_timeout_s=5.0)
    yield session
    session.close()


class NotifySocket:
    """The systemd side of sd_notify: records every datagram with its arrival time."""

    def __init__(self) -> None:
        self.directory = tempfile.mkdtemp(prefix="sanav-", dir="/tmp")  # AF_UNIX paths must stay short
        self.path = os.path.join(self.directory, "notify")
        self.socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.socket.bind(self.path)
        self.socket.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.socket.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            for line in data.decode().splitlines():
                self.messages.append((time.monotonic(), line))

    def times(self, state: str) -> list[float]:
        return [at for at, line in list(self.messages) if line == state]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.socket.close()
        os.unlink(self.path)
        os.rmdir(self.directory)


@pytest.fixture
def notify_socket() -> Iterator[NotifySocket]:
    server = NotifySocket()
    yield server
    server.close()


def start_node(tmp_path: Path, router: str, notify: NotifySocket, *, rate_hz: float, options: str = "",
               watchdog_usec: int | None = None) -> subprocess.Popen[bytes]:
    profile = tmp_path / "profile.toml"
    profile.write_text(
        f'name = "test"\nrobot = "{ROBOT}"\n[zenoh]\nrouter = "{router}"\n'
        f"[rates]\nidle_hz = {rate_hz}\nheartbeat_hz = {rate_hz}\n[timeouts]\nconnect_s = 5.0\n"
        f"[nodes.idle]\n{options}\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("WATCHDOG_USEC", "WATCHDOG_PID")}
    env["NOTIFY_SOCKET"] = notify.path
    env["PYTHONPATH"] = str(REPO)
    if watchdog_usec is not None:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
    return subprocess.Popen([sys.executable, "-m", "robot.runtime", "idle", "--profile", str(profile)],
                            cwd=REPO, env=env, stderr=subprocess.PIPE)


def wait_until(condition, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def test_node_heartbeats_notifies_and_stops_on_sigterm(
    tmp_path: Path, router: str, watcher: zenoh.Session, notify_socket: NotifySocket
) -> None:
    beats: list[Heartbeat] = []
    subscriber = subscribe(watcher, HEARTBEAT, ROBOT, beats.append)  # every node's heartbeat key
    alive: list[zenoh.SampleKind] = []
    token_key = liveliness_key(ROBOT, "idle")
    listener = watcher.liveliness().declare_subscriber(token_key, lambda sample: alive.append(sample.kind),
                                                       history=True)
    node = start_node(tmp_path, router, notify_socket, rate_hz=50.0)
    try:
        assert wait_until(lambda: len(beats) >= 10 or node.poll() is not None)
        assert node.poll() is None, node.stderr.read().decode()
        assert zenoh.SampleKind.PUT in alive
        sequences = [beat.seq for beat in beats]
        loops = [beat.loop_seq for beat in beats]
        assert all(b > a for a, b in zip(sequences, sequences[1:], strict=False)), sequences
        assert all(b > a for a, b in zip(loops, loops[1:], strict=False)), loops
        assert beats[0].node == "idle" and beats[0].pid == node.pid and beats[0].period_s == pytest.approx(0.02)
        assert notify_socket.times("READY=1"), notify_socket.messages
        assert not notify_socket.times("WATCHDOG=1"), "no WATCHDOG_USEC, no watchdog pings"

        sent = time.monotonic()
        node.send_signal(signal.SIGTERM)
        assert node.wait(5.0) == 0
        assert time.monotonic() - sent < 1.5, "SIGTERM must stop the node quickly"
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()
    states = [line for _, line in notify_socket.messages]
    assert states.count("READY=1") == 1 and states[-1] == "STOPPING=1", states
    assert wait_until(lambda: zenoh.SampleKind.DELETE in alive, 5.0), "the liveliness token goes with the node"
    subscriber.undeclare()
    listener.undeclare()


def test_ctrl_c_stops_the_node_cleanly(tmp_path: Path, router: str, notify_socket: NotifySocket) -> None:
    node = start_node(tmp_path, router, notify_socket, rate_hz=20.0)
    try:
        assert wait_until(lambda: bool(notify_socket.times("READY=1")))
        node.send_signal(signal.SIGINT)
        assert node.wait(5.0) == 0
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()
    assert notify_socket.times("STOPPING=1")


def test_watchdog_pings_at_half_the_period_and_stop_when_the_loop_hangs(
    tmp_path: Path, router: str, watcher: zenoh.Session, notify_socket: NotifySocket
) -> None:
    beats: list[Heartbeat] = []
    subscriber = subscribe(watcher, HEARTBEAT, ROBOT, beats.append, node="idle")
    # 50 Hz loop, WatchdogSec=0.4 s -> WATCHDOG=1 every 0.2 s; the loop hangs after 75 ticks (1.5 s).
    node = start_node(tmp_path, router, notify_socket, rate_hz=50.0, options="hang_after_ticks = 75",
                      watchdog_usec=400_000)
    try:
        assert wait_until(lambda: bool(beats) and beats[-1].loop_seq >= 75, 15.0), f"{len(beats)} heartbeats"
        assert wait_until(lambda: time.monotonic() - max(notify_socket.times("WATCHDOG=1"), default=0.0) > 1.0)
        assert node.poll() is None, "the node is hung, not gone"
        pings = notify_socket.times("WATCHDOG=1")
        last_beats = len(beats)
        time.sleep(0.3)
        assert len(beats) == last_beats, "a hung loop sends no heartbeats"
        assert notify_socket.times("WATCHDOG=1") == pings, "a hung loop sends no watchdog pings"
    finally:
        node.kill()
        node.wait()
        subscriber.undeclare()
    assert len(pings) >= 5, pings
    intervals = [b - a for a, b in zip(pings, pings[1:], strict=False)]
    assert min(intervals) >= 0.15, intervals  # never faster than half the period (less receive jitter)
    assert 0.18 <= sorted(intervals)[len(intervals) // 2] <= 0.3, intervals
    assert max(beat.loop_seq for beat in beats) == 75
    assert [line for _, line in notify_socket.messages].count("READY=1") == 1


# --- run_node in this process --------------------------------------------------------------------------------


class CountingNode(Node):
    """Stops itself after a few ticks; records the hooks it saw."""

    name = "counting"

    def __init__(self, options=None) -> None:
        super().__init__(options)
        self.calls: list[str] = []
        self.fail = bool(self.options.get("fail"))

    def setup(self, ctx: NodeContext) -> None:
        self.calls.append("setup")

    def step(self, ctx: NodeContext) -> None:
        self.calls.append("step")
        if self.fail:
            raise RuntimeError("broken step")
        if self.calls.count("step") == int(self.options.get("stop_after", 5)):
            ctx.request_stop()

    def teardown(self, ctx: NodeContext) -> None:
        self.calls.append("teardown")


def in_process_profile(router: str) -> Profile:
    sim = load_profile("sim")
    return msgspec.structs.replace(sim, rates=msgspec.structs.replace(sim.rates, heartbeat_hz=100.0)).with_router(router)


def test_run_node_in_process_stops_on_request(router: str, watcher: zenoh.Session) -> None:
    beats: list[Heartbeat] = []
    subscriber = subscribe(watcher, HEARTBEAT, "sim", beats.append, node="counting")
    node = CountingNode({"stop_after": 30})
    assert run_node(node, in_process_profile(router), rate_hz=100.0, notifier=SystemdNotifier({})) == 0
    assert node.calls == ["setup", *["step"] * 30, "teardown"]
    assert wait_until(lambda: bool(beats) and beats[-1].loop_seq == 30, 2.0), [beat.loop_seq for beat in beats]
    assert all(beat.node == "counting" and beat.period_s == pytest.approx(0.01) for beat in beats)
    subscriber.undeclare()


def test_run_node_exits_1_after_repeated_step_errors(router: str) -> None:
    node = CountingNode({"fail": True})
    code = run_node(node, in_process_profile(router), rate_hz=200.0, notifier=SystemdNotifier({}),
                    max_consecutive_errors=5)
    assert code == 1 and node.calls == ["setup", *["step"] * 5, "teardown"]


def test_run_node_without_router_exits_1() -> None:
    from robot.session import free_endpoint

    profile = msgspec.structs.replace(load_profile("sim").with_router(free_endpoint()),
                                      timeouts=msgspec.structs.replace(load_profile("sim").timeouts, connect_s=0.0))
    assert run_node(CountingNode(), profile, notifier=SystemdNotifier({})) == 1
