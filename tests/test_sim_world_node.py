"""The sim world node: its pure parts, then the real node in a child process on a random loopback port.

The child runs `python -m robot.runtime sim_world` with a profile written here: a fixed-layout scenario (robot
at (-1.5, 0) facing +x, nothing in the way of the east wall) so ranges and motion have known values, and a
second one with the target just ahead for a success. Each test starts its own episode by a request, so the
tests do not depend on each other's order.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from robot.messages import (
    CameraInfo,
    Episode,
    Heartbeat,
    Image,
    Message,
    Odometry,
    Range,
    SimTruth,
    VelocityCommand,
    encode,
)
from robot.platform import FOOTPRINT_RADIUS_M
from robot.session import TypedPublisher, open_client, router_in_process, subscribe
from robot.topics import (
    CAMERA_COLOR,
    CAMERA_DEPTH,
    CAMERA_INFO,
    CMD_POLICY,
    CMD_SAFE,
    DEBUG_SIM_WORLD,
    EPISODE,
    EPISODE_REQUEST,
    HEARTBEAT,
    ODOM,
    RANGE_FRONT,
    SIM_TRUTH,
)
from sim.d435 import D435Config
from sim.world_node import (
    NoisyOdometry,
    SimWorldNode,
    StepPacer,
    camera_info,
    depth_to_z16,
    range_message,
)

REPO = Path(__file__).resolve().parents[1]
ROBOT = "simtest"
START_X = -1.5
WALL_GAP_M = 2.5 - START_X - FOOTPRINT_RADIUS_M  # east wall's inner face at x = 2.5 m, ranger on the front edge


# --- pure parts ----------------------------------------------------------------------------------------------


def test_pacer_runs_due_steps_and_drops_a_backlog() -> None:
    pacer = StepPacer(0.1, max_catch_up=2, tolerance_s=0.005)
    pacer.restart(10.0)
    assert pacer.due(10.05) == (0, 0)
    assert pacer.due(10.097) == (1, 0), "a tick a hair early still runs its step"
    assert pacer.due(10.15) == (0, 0)
    assert pacer.due(10.21) == (1, 0)
    assert pacer.due(10.75) == (2, 3), "five steps were due: run two, drop three"
    assert pacer.dropped == 3 and pacer.next_due_s == pytest.approx(10.8)
    with pytest.raises(ValueError):
        StepPacer(0.1, tolerance_s=0.2)


def test_noise_free_odometry_integrates_the_true_motion() -> None:
    odometry = NoisyOdometry(0.0, None)
    pose = np.array([0.3, -0.2, 0.4])
    for _ in range(20):  # an arc: 0.2 m/s, 0.5 rad/s, 0.1 s steps
        yaw_mid = pose[2] + 0.025
        after = pose + np.array([0.02 * math.cos(yaw_mid), 0.02 * math.sin(yaw_mid), 0.05])
        odometry.update(pose, after, 0.1)
        pose = after
    # The odom frame is the start pose: rotate the true displacement into it.
    dx, dy = pose[0] - 0.3, pose[1] + 0.2
    c, s = math.cos(0.4), math.sin(0.4)
    assert odometry.x == pytest.approx(c * dx + s * dy, abs=1e-9)
    assert odometry.y == pytest.approx(-s * dx + c * dy, abs=1e-9)
    assert odometry.yaw == pytest.approx(1.0) and odometry.v == pytest.approx(0.2) and odometry.w == pytest.approx(0.5)
    noisy = NoisyOdometry(0.02, np.random.default_rng(0))
    noisy.update(np.zeros(3), np.array([0.05, 0.0, 0.0]), 0.1)
    assert noisy.v != pytest.approx(0.5, abs=1e-6) and noisy.v == pytest.approx(0.5, rel=0.1)


def test_sensor_messages() -> None:
    no_echo = range_message(None, 5)
    assert no_echo.no_echo and no_echo.range_m == 0.0 and no_echo.problem() is None
    near = range_message(0.01, 5)  # inside the blind zone: still "close", never negative
    assert not near.no_echo and near.range_m == pytest.approx(0.01) and near.problem() is None
    z16 = depth_to_z16(np.array([[0.0, 0.1734, 7.9996, np.inf]], np.float32))
    assert z16.dtype == np.uint16 and z16.tolist() == [[0, 173, 8000, 65535]]
    info = camera_info(D435Config(width=640, height=480))
    assert (info.width, info.height, info.cx, info.cy) == (640, 480, 320.0, 240.0)
    assert info.fx == pytest.approx(320.0 / math.tan(math.radians(69.4 / 2))) and info.problem() is None


def test_options(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match="camrea_hz"):
        SimWorldNode({"camrea_hz": 10.0})
    with pytest.raises(ValueError, match="camera size"):
        SimWorldNode({"width": 4000})
    monkeypatch.setenv("SANAV_SIM_SCENARIO", "room_static")
    assert SimWorldNode({"scenario": "static4"}).config.scenario == "room_static", "how `sanav sim` passes it"
    monkeypatch.setenv("SANAV_SIM_CAMERA", "212x120")  # how `sanav bench stack --camera` passes it
    node = SimWorldNode({"width": 424, "height": 240})
    assert (node.config.width, node.config.height) == (212, 120) == (node.camera.width, node.camera.height)
    monkeypatch.setenv("SANAV_SIM_CAMERA", "wide")
    with pytest.raises(ValueError, match="SANAV_SIM_CAMERA"):
        SimWorldNode({})


# --- the node in a child process -----------------------------------------------------------------------------


class Recorder:
    """Every message of some topics with its arrival time (monotonic), for rates and contents."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.messages: dict[str, list[tuple[float, Message]]] = defaultdict(list)
        self.subscribers = [
            subscribe(session, topic, ROBOT, self._keeper(topic.suffix))
            for topic in (CAMERA_COLOR, CAMERA_DEPTH, CAMERA_INFO, RANGE_FRONT, ODOM, SIM_TRUTH, EPISODE, HEARTBEAT,
                          DEBUG_SIM_WORLD)
        ]

    def _keeper(self, suffix: str) -> Callable[[Message], None]:
        def keep(message: Message) -> None:
            with self.lock:
                self.messages[suffix].append((time.monotonic(), message))

        return keep

    def since(self, suffix: str, start: float) -> list[Message]:
        with self.lock:
            return [message for at, message in self.messages[suffix] if at >= start]

    def last(self, suffix: str) -> Message | None:
        with self.lock:
            entries = self.messages[suffix]
            return entries[-1][1] if entries else None


def wait_until(condition: Callable[[], object], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return bool(condition())


class World:
    """The child process, a watcher session, and helpers to drive it."""

    def __init__(self, process: subprocess.Popen[bytes], session: zenoh.Session, scenarios: dict[str, Path]):
        self.process = process
        self.session = session
        self.scenarios = scenarios
        self.recorder = Recorder(session)
        self.cmd = TypedPublisher(session, CMD_SAFE, ROBOT)
        self.requests = TypedPublisher(session, EPISODE_REQUEST, ROBOT)
        self.next_episode = 100

    def start_episode(self, scenario: str = "bench", seed: int = 1) -> int:
        """Request a fresh episode and wait until the world announces it; returns its number."""
        self.next_episode += 1
        number = self.next_episode
        asked = time.monotonic()
        request = Episode(event="start", episode=number, seed=seed, scenario=str(self.scenarios[scenario]))
        self.requests.put(request)
        assert wait_until(lambda: any(e.event == "start" and e.episode == number
                                      for e in self.recorder.since("episode", asked)), 10.0), "no episode start"
        assert wait_until(lambda: any(t.episode == number for t in self.recorder.since("sim/truth", asked)))
        return number

    def truth(self) -> SimTruth:
        truth = self.recorder.last("sim/truth")
        assert isinstance(truth, SimTruth)
        return truth

    def drive(self, v: float, w: float, seconds: float, rate_hz: float = 20.0) -> float:
        """Publish cmd/safe at `rate_hz` for `seconds`; returns when the last one was sent."""
        end = time.monotonic() + seconds
        last = time.monotonic()
        while time.monotonic() < end:
            self.cmd.put(VelocityCommand(v_mps=v, w_radps=w, source="test"))
            last = time.monotonic()
            time.sleep(1.0 / rate_hz)
        return last

    def alive(self) -> bool:
        return self.process.poll() is None


def write_scenarios(directory: Path) -> dict[str, Path]:
    bench = directory / "bench.toml"
    bench.write_text(f'name = "bench"\nrobot_start = [{START_X}, 0.0, 0.0]\ntarget = [1.5, 1.8]\n'
                     "[obstacles]\ncount = 0\n")
    near = directory / "near.toml"  # the target 0.35 m ahead of the footprint's front edge
    near.write_text('name = "near"\nrobot_start = [0.0, 0.0, 0.0]\ntarget = [0.535, 0.0]\n[obstacles]\ncount = 0\n')
    return {"bench": bench, "near": near}


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[World]:
    directory = tmp_path_factory.mktemp("sim_world")
    scenarios = write_scenarios(directory)
    with router_in_process() as router:
        profile = directory / "profile.toml"
        profile.write_text(
            f'name = "test"\nrobot = "{ROBOT}"\n[zenoh]\nrouter = "{router}"\n'
            "[rates]\nultrasonic_hz = 20.0\nheartbeat_hz = 5.0\n[timeouts]\nconnect_s = 5.0\nbase_deadman_s = 0.2\n"
            f'[nodes.sim_world]\nscenario = "{scenarios["bench"]}"\nseed = 3\nepisode = 0\n'
            "width = 640\nheight = 480\ncamera_hz = 10.0\n"
        )
        env = {key: value for key, value in os.environ.items()
               if key not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "SANAV_SIM_SCENARIO")}
        env["PYTHONPATH"] = str(REPO)
        env.setdefault("MUJOCO_GL", "egl")
        log_path = directory / "node.log"
        with log_path.open("wb") as log_file:
            process = subprocess.Popen([sys.executable, "-m", "robot.runtime", "sim_world", "--profile", str(profile)],
                                       cwd=REPO, env=env, stdout=log_file, stderr=subprocess.STDOUT)
        session = open_client(router, connect_timeout_s=5.0)
        handle = World(process, session, scenarios)
        try:
            assert wait_until(lambda: handle.recorder.last("camera/color") is not None or not handle.alive(), 20.0)
            assert handle.alive(), log_path.read_text()
            yield handle
            process.send_signal(signal.SIGTERM)
            assert process.wait(10.0) == 0, log_path.read_text()
            ends = [e for e in handle.recorder.since("episode", 0.0) if e.event == "end"]
            assert ends and ends[-1].outcome == "aborted", "a running episode ends as aborted on shutdown"
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
            session.close()


def rate_hz(messages: list, seconds: float) -> float:
    return len(messages) / seconds


def test_streams_arrive_at_their_rates_with_valid_shapes(world: World) -> None:
    world.start_episode()
    start = time.monotonic()
    time.sleep(2.5)
    seconds = time.monotonic() - start
    rec = world.recorder
    colour, depth, info = rec.since("camera/color", start), rec.since("camera/depth", start), rec.since("camera/info", start)
    ranges, odometry, truth = rec.since("range/front", start), rec.since("odom", start), rec.since("sim/truth", start)
    rates = {name: rate_hz(messages, seconds) for name, messages in
             [("colour", colour), ("depth", depth), ("info", info), ("range", ranges), ("odom", odometry)]}
    print("rates (Hz):", {name: round(rate, 1) for name, rate in rates.items()})
    assert rates["colour"] >= 6.0 and rates["depth"] >= 6.0, rates  # nominal 10 Hz, 640x480
    assert 15.0 <= rates["range"] <= 22.0 and 8.0 <= rates["odom"] <= 11.0, rates  # nominal 20 and 10 Hz
    assert 0.5 <= rates["info"] <= 2.0 and len(truth) >= 16, rates

    image, z16, intrinsics = colour[-1], depth[-1], info[-1]
    assert isinstance(image, Image) and isinstance(z16, Image) and isinstance(intrinsics, CameraInfo)
    assert image.encoding == "rgb8" and image.array().shape == (480, 640, 3)
    assert z16.encoding == "z16" and z16.array().shape == (480, 640) and z16.depth_scale == 0.001
    assert (intrinsics.width, intrinsics.height) == (640, 480) and intrinsics.min_z_m == pytest.approx(0.17)
    assert image.frame_id == z16.frame_id == intrinsics.frame_id, "depth is aligned to colour"
    pixels = image.array()
    assert pixels.std() > 5.0, "a real picture, not a blank frame"
    metres = z16.depth_m()
    valid = metres[metres > 0]
    assert valid.size > 0.2 * metres.size and valid.min() >= 0.17 and valid.max() <= 8.0
    # Straight ahead at the camera's height: the east wall, 4.0 - 0.05 m from the camera (the lens is 5 cm
    # ahead of the base centre), to within the D435 model's noise.
    assert float(np.median(metres[238:242, 315:325])) == pytest.approx(2.5 - START_X - 0.05, abs=0.08)
    for colour_frame in colour[-3:]:
        latency_ms = (colour_frame.recv_ns - colour_frame.stamp_ns) / 1e6
        assert 0.0 <= latency_ms < 500.0, latency_ms
    # Each frame's timing on debug/sim_world carries the frame's stamp: the render is part of its age as it
    # leaves the world (a step may run up to the pacer's 5 ms tolerance early). Colour is sent before the
    # depth model runs, so it leaves first. (Which arrives first here is not the world's to promise: the two
    # topics' callbacks run on zenoh's threads, and a larger colour frame can finish decoding later.)
    timing = {message.stamp_ns: message.values for message in rec.since("debug/sim_world", start)}
    matched = [(frame, timing[frame.stamp_ns]) for frame in colour if frame.stamp_ns in timing]
    assert len(matched) >= 0.8 * len(colour), (len(matched), len(colour))
    for _frame, values in matched:
        assert 0.0 < values["put_ms"] < values["render_ms"] <= values["publish_lag_ms"] + 5.0 + 1e-3, values
        assert values["colour_lag_ms"] < values["publish_lag_ms"], values

    front = [r for r in ranges if isinstance(r, Range)]
    assert not any(r.no_echo for r in front)
    assert float(np.median([r.range_m for r in front])) == pytest.approx(WALL_GAP_M, abs=0.02)
    last_odom = odometry[-1]
    assert isinstance(last_odom, Odometry) and abs(last_odom.x_m) < 1e-9 and last_odom.v_mps == 0.0


def test_no_command_leaves_the_robot_where_it_is(world: World) -> None:
    world.start_episode()
    before = world.truth()
    # Commands on cmd/policy never reach the base: only cmd/safe moves it.
    policy = TypedPublisher(world.session, CMD_POLICY, ROBOT)
    for _ in range(10):
        policy.put(VelocityCommand(v_mps=0.5, w_radps=0.0))
        time.sleep(0.1)
    after = world.truth()
    assert after.elapsed_s >= before.elapsed_s + 0.8, "the world kept stepping"
    assert after.robot_pose == pytest.approx(before.robot_pose, abs=1e-6)
    odom = world.recorder.last("odom")
    assert isinstance(odom, Odometry) and odom.v_mps == 0.0 and odom.x_m == 0.0
    policy.undeclare()


def test_garbage_on_cmd_safe_is_counted_and_the_robot_stays(world: World) -> None:
    world.start_episode()
    before = world.truth()
    key = CMD_SAFE.key(ROBOT)
    beats_before = len(world.recorder.since("heartbeat/{node}", 0.0))
    payloads = [
        b"\xff\x00 not msgpack",
        encode(Heartbeat(node="x", loop_seq=1, period_s=0.1)),  # a valid message of the wrong type
        msgspec.msgpack.encode(VelocityCommand(v_mps=9.0, w_radps=0.0)),  # beyond twice the action limit
        msgspec.msgpack.encode({"type": "VelocityCommand", "v_mps": float("nan"), "w_radps": 0.0}),
        b"",
    ]
    for _ in range(5):
        for payload in payloads:
            world.session.put(key, payload)
        time.sleep(0.1)
    assert wait_until(lambda: world.truth().commands_rejected >= before.commands_rejected + 25, 3.0), world.truth()
    time.sleep(0.3)
    after = world.truth()
    assert world.alive() and len(world.recorder.since("heartbeat/{node}", 0.0)) > beats_before
    assert after.robot_pose == pytest.approx(before.robot_pose, abs=1e-6)
    assert after.commands_accepted == before.commands_accepted


def test_forward_command_moves_the_odometry_and_the_deadman_stops_it(world: World) -> None:
    world.start_episode()
    start_pose = world.truth().robot_pose
    last_sent = world.drive(0.3, 0.0, 1.5)
    odom = world.recorder.last("odom")
    assert isinstance(odom, Odometry)
    moved = world.truth().robot_pose[0] - start_pose[0]
    assert 0.3 < moved < 0.5, moved  # 0.3 m/s for 1.5 s, less the acceleration ramp and the odd late step
    assert odom.x_m == pytest.approx(moved, abs=0.05) and abs(odom.y_m) < 0.02
    assert 0.2 < odom.v_mps < 0.4, odom
    ranges = [r.range_m for r in world.recorder.since("range/front", time.monotonic() - 0.3)]
    assert float(np.median(ranges)) == pytest.approx(WALL_GAP_M - moved, abs=0.05)

    # No more commands: zero 200 ms after the last one, then the base brakes (1.5 m/s^2 -> 0.2 s).
    assert wait_until(lambda: abs(world.truth().robot_twist[0]) < 1e-3, 2.0)
    stopped = [t for t, message in world.recorder.messages["sim/truth"]
               if t > last_sent and abs(message.robot_twist[0]) < 1e-3]
    assert stopped[0] - last_sent < 0.2 + 0.1 + 0.2 + 0.15, stopped[0] - last_sent
    resting = world.truth().robot_pose
    time.sleep(0.5)
    assert world.truth().robot_pose == pytest.approx(resting, abs=1e-6)
    assert world.recorder.last("odom").v_mps == pytest.approx(0.0, abs=1e-9)


def test_episode_requests_success_hold_and_abort(world: World) -> None:
    number = world.start_episode("near", seed=5)
    # The first odometry of the new episode: odom and sim/truth travel at different priorities, so the last
    # odom to arrive when the episode's first truth does may still be the held world's.
    started = next(e for e in world.recorder.since("episode", 0.0) if e.event == "start" and e.episode == number)
    assert wait_until(lambda: any(o.stamp_ns >= started.stamp_ns for o in world.recorder.since("odom", 0.0)), 2.0)
    odom = next(o for o in world.recorder.since("odom", 0.0) if o.stamp_ns >= started.stamp_ns)
    assert isinstance(odom, Odometry) and odom.x_m == 0.0, "odometry restarts with the episode"
    asked = time.monotonic()
    world.drive(0.3, 0.0, 2.0)
    ends = [e for e in world.recorder.since("episode", asked) if e.event == "end"]
    assert len(ends) == 1 and ends[0].episode == number and ends[0].outcome == "success", ends
    assert 0.5 < ends[0].elapsed_s < 2.0 and ends[0].seed == 5
    truth = world.truth()
    assert truth.outcome == "success" and truth.target_gap_m <= 0.15
    held = truth.robot_pose
    world.drive(0.3, 0.0, 0.5)
    assert world.truth().robot_pose == held, "after an end the world holds still"
    assert isinstance(world.recorder.last("range/front"), Range), "and its sensors keep streaming"

    # A resent start of the running episode is ignored; "end" aborts; an unknown scenario is refused.
    number = world.start_episode("bench", seed=2)
    asked = time.monotonic()
    world.requests.put(Episode(event="start", episode=number, seed=2, scenario=str(world.scenarios["bench"])))
    world.requests.put(Episode(event="start", episode=999, seed=1, scenario="no_such_scenario"))
    time.sleep(0.5)
    assert not [e for e in world.recorder.since("episode", asked) if e.event == "start"]
    assert world.truth().episode == number and world.alive()
    world.requests.put(Episode(event="end", episode=number, seed=2, scenario="", outcome="aborted"))
    assert wait_until(lambda: any(e.event == "end" and e.outcome == "aborted" and e.episode == number
                                  for e in world.recorder.since("episode", asked)), 3.0)
    world.start_episode()  # leave a running episode for the shutdown check
