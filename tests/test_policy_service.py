"""The policy service: its pure parts in this process, then a real node process fed with rendered frames.

Frames are the simulator's own: `static4` after reset, rendered at the D435 colour stream's 640x480 (RGB by
MuJoCo's renderer, depth by the prism renderer turned into z16 millimetres as the camera sends it). The
node runs as `python -m robot.runtime policy` against a router on a random loopback port.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from policy.detection.base import Detection
from policy.detection.cone import ConeDetector
from policy.service import (
    AgentRunner,
    FrameBuffer,
    FrameError,
    OnnxAgentRunner,
    PolicyCore,
    PolicyServiceNode,
    ScriptedRunner,
    control_due,
    load_runner,
    parse_options,
    target_reading,
)
from robot.messages import Episode, Heartbeat, Image, PolicyDebug, Target, VelocityCommand
from robot.platform import V_MAX_MPS, V_MIN_MPS, W_MAX_RADPS
from robot.session import TypedPublisher, open_client, router_in_process, subscribe
from robot.topics import CAMERA_COLOR, CAMERA_DEPTH, CMD_POLICY, DEBUG_POLICY, EPISODE, HEARTBEAT, TARGET
from sim.d435 import D435Config
from sim.env import CrowdNavEnv

REPO = Path(__file__).resolve().parents[1]


def node_env() -> dict[str, str]:
    """This environment without the overrides `sanav sim` sets, so the profile written here decides."""
    env = {k: v for k, v in os.environ.items() if k not in ("SANAV_POLICY", "SANAV_VIEWER", "SANAV_RECORD")}
    return {**env, "PYTHONPATH": str(REPO)}
ROBOT = "policytest"
SEED_CONE_AHEAD = 4
"""static4 with this seed starts with the cone in view, about 3.6 m ahead."""


def wait_until(condition: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


class Frames:
    """One rendered view: RGB, z16 depth (mm, 0 = no data) and the true camera-to-cone distance."""

    def __init__(self, seed: int) -> None:
        env = CrowdNavEnv(scenario="static4")
        env.reset(seed=seed)
        self.rgb = env.world.render_rgb(640, 480)
        depth, _, _ = env.world.depth_frame(D435Config(width=640, height=480), "prism")
        self.z16 = np.where(np.isfinite(depth), np.round(depth * 1000.0), 0.0).clip(0, 65535).astype(np.uint16)
        cam_xyz, _ = env.world.camera_pose()
        self.cone_distance_m = float(np.hypot(*(env.world.target_xy - cam_xyz[:2])))
        env.close()

    def images(self, stamp_ns: int) -> tuple[Image, Image]:
        return (Image.from_array(self.rgb, "rgb8", stamp_ns=stamp_ns, frame_id="d435_color"),
                Image.from_array(self.z16, "z16", stamp_ns=stamp_ns, frame_id="d435_color"))


@pytest.fixture(scope="module")
def frames() -> Frames:
    return Frames(SEED_CONE_AHEAD)


# --- pure parts ----------------------------------------------------------------------------------------------


def test_core_detects_the_cone_and_reads_its_depth(frames: Frames) -> None:
    core = PolicyCore(ScriptedRunner(), ConeDetector())
    out = core.tick(*frames.images(1))
    assert out.detection is not None and out.reading.visible
    # The depth is z-depth at the cone's centre region, a little short of the distance to its axis.
    assert out.target_depth_m == pytest.approx(frames.cone_distance_m, abs=0.15)
    assert abs(out.reading.u) < 0.3 and 0.0 < out.reading.w < 0.2
    assert V_MIN_MPS <= out.action[0] <= V_MAX_MPS and out.action[0] > 0.2, "cone ahead, nothing close: drive"
    assert core.builder.steps == 1
    for key in ("detect_ms", "observe_ms", "act_ms", "compute_ms"):
        assert 0.0 <= out.timings_ms[key] < 1000.0
    blind = core.tick(Image.from_array(np.zeros_like(frames.rgb), "rgb8"), frames.images(1)[1])
    assert blind.detection is None and not blind.reading.visible and blind.target_depth_m is None
    assert core.builder.steps == 2
    core.reset()
    assert core.builder.steps == 0
    with pytest.raises(FrameError):
        core.tick(Image.from_array(frames.z16, "z16"), frames.images(1)[1])
    with pytest.raises(FrameError):
        core.tick(frames.images(1)[0], Image.from_array(frames.rgb[..., 0], "mono8"))
    with pytest.raises(FrameError):
        core.tick(frames.images(1)[0], Image.from_array(np.zeros((4, 4), np.uint16), "z16"))
    assert core.builder.steps == 0, "an unusable frame leaves the histories alone"


def test_a_detection_made_on_the_colour_frame_alone_is_the_ticks_own(frames: Frames) -> None:
    colour, depth = frames.images(1)
    plain = PolicyCore(ScriptedRunner(), ConeDetector()).tick(colour, depth)
    core = PolicyCore(ScriptedRunner(), ConeDetector())
    early = core.detect(colour)
    assert early.key == (colour.seq, colour.stamp_ns) and early.target is not None
    out = core.tick(colour, depth, early)
    assert out.timings_ms["early_detect"] == 1.0 and out.timings_ms["detect_ms"] == early.detect_ms
    np.testing.assert_array_equal(out.action, plain.action)
    assert out.detection == plain.detection and out.target_depth_m == plain.target_depth_m
    # One made for another frame is not used: the tick detects in its own.
    other = PolicyCore(ScriptedRunner(), ConeDetector())
    blank = Image.from_array(np.zeros_like(frames.rgb), "rgb8", stamp_ns=colour.stamp_ns + 1)
    stale = other.tick(colour, depth, other.detect(blank))
    assert stale.timings_ms["early_detect"] == 0.0 and stale.detection == plain.detection
    with pytest.raises(FrameError):
        core.detect(Image.from_array(frames.z16, "z16"))


def test_target_reading_maps_boxes_between_stream_sizes() -> None:
    # A box in an 848x480 colour frame, same HFOV as the detector's 640x480 image.
    wide, detector = D435Config(width=848, height=480), D435Config(width=640, height=480)
    box_640 = (300.0, 200.0, 340.0, 280.0)
    scale = wide.fx / detector.fx
    box_848 = tuple((c - detector.cx) * scale + wide.cx if i % 2 == 0 else (c - detector.cy) * scale + wide.cy
                    for i, c in enumerate(box_640))
    depth = np.full((480, 848), 2.5, np.float32)
    reading, depth_m = target_reading(Detection.from_box(box_848, 848, 480), (848, 480), depth)
    expected = Detection.from_box(box_640, 640, 480)
    assert reading.u == pytest.approx(expected.u) and reading.v == pytest.approx(expected.v)
    assert reading.w == pytest.approx(expected.w) and reading.h == pytest.approx(expected.h)
    assert depth_m == pytest.approx(2.5)
    # Depth at another resolution than colour: the box is mapped into the depth frame's pixels.
    half = np.zeros((240, 320), np.float32)
    half[90:150, 140:180] = 1.25  # where the 640x480 box's centre region falls at 320x240
    _, depth_m = target_reading(Detection.from_box(box_640, 640, 480), (640, 480), half)
    assert depth_m == pytest.approx(1.25)
    assert target_reading(None, (640, 480), half) == (target_reading(None, (640, 480), half)[0], None)


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_frame_buffer_pairs_by_stamp_and_judges_freshness() -> None:
    clock = FakeClock()
    buffer = FrameBuffer(keep=3, monotonic=clock)
    pixels = np.zeros((2, 2, 3), np.uint8)
    depth = np.zeros((2, 2), np.uint16)
    ms = 1_000_000
    assert buffer.newest_pair(clock.now, 0.3, 0.02) == "missing" and buffer.newest_pair_arrival(0.02) is None
    for k in range(3):
        buffer.put_depth(Image.from_array(depth, "z16", stamp_ns=10**9 + k * 33 * ms, seq=k))
    buffer.put_colour(Image.from_array(pixels, "rgb8", stamp_ns=10**9 + 34 * ms, seq=9))
    colour, paired = buffer.newest_pair(clock.now, 0.3, 0.02)
    assert colour.seq == 9 and paired.seq == 1, "the depth frame nearest the colour frame in capture time"
    assert buffer.newest_pair_arrival(0.02) == clock.now
    assert buffer.newest_pair(clock.now, 0.3, 0.0005) == "unpaired"
    # A new colour frame whose depth is still on its way: the newest *complete* pair is the previous one.
    clock.now += 0.05
    buffer.put_colour(Image.from_array(pixels, "rgb8", stamp_ns=10**9 + 100 * ms, seq=10))
    colour, paired = buffer.newest_pair(clock.now, 0.3, 0.02)
    assert colour.seq == 9 and paired.seq == 1 and buffer.newest_pair_arrival(0.02) == clock.now - 0.05
    clock.now += 0.01
    buffer.put_depth(Image.from_array(depth, "z16", stamp_ns=10**9 + 100 * ms, seq=3))
    colour, paired = buffer.newest_pair(clock.now, 0.3, 0.02)
    assert colour.seq == 10 and paired.seq == 3 and buffer.newest_pair_arrival(0.02) == clock.now
    clock.now += 0.31
    assert buffer.newest_pair(clock.now, 0.3, 0.02) == "stale"
    buffer.put_colour(Image.from_array(pixels, "rgb8", stamp_ns=10**9 + 133 * ms, seq=11))
    assert buffer.newest_pair(clock.now, 0.3, 0.02) == "stale", "fresh colour, stale depth"


def frame_steps(frame_times: list[float], period: float = 0.1, poll: float = 0.01) -> list[int]:
    """Which frames start a control step when the loop polls every `poll` seconds."""
    last_step, last_frame_at, steps, arrived = -math.inf, -math.inf, [], -1
    for tick in range(round(frame_times[-1] / poll) + 2):  # ends before a late step could fire
        now = tick * poll
        while arrived + 1 < len(frame_times) and frame_times[arrived + 1] <= now:
            arrived += 1
        newest = frame_times[arrived] if arrived >= 0 else None
        if control_due(now, last_step, last_frame_at, newest, period):
            last_step, last_frame_at = now, -math.inf if newest is None else newest
            steps.append(arrived)
    return steps


def test_frame_triggered_control_steps() -> None:
    assert frame_steps([k / 30 for k in range(31)]) == list(range(0, 31, 3)), "30 Hz: every third frame"
    assert frame_steps([k / 20 for k in range(21)]) == list(range(0, 21, 2)), "20 Hz: every other"
    jitter = np.random.default_rng(1).uniform(0.0, 0.016, 21)
    jitter[0] = 0.0
    assert frame_steps(list(np.arange(21) / 10 + jitter)) == list(range(21)), "10 Hz with 16 ms jitter: each"
    # The node passes capture stamps, not arrivals: a 10 Hz camera's stamps are exact however late frames
    # arrive, so a late frame followed by a prompt one (arrivals 60 ms apart) still both step.
    arrivals = np.arange(21) / 10 + np.where(np.arange(21) % 2, 0.0, 0.04)
    assert frame_steps(list(arrivals)) != list(range(21)), "arrival times would drop frames"
    assert frame_steps(list(np.arange(21) / 10)) == list(range(21))
    # No new frame: a step anyway after 1.5 periods (it reuses the frame, or reports it stale).
    assert not control_due(0.14, 0.0, 0.0, 0.0, 0.1) and control_due(0.151, 0.0, 0.0, 0.0, 0.1)
    assert control_due(0.0, -math.inf, -math.inf, None, 0.1), "the first step at once"


def test_options_and_policy_choice(tmp_path: Path) -> None:
    assert parse_options({}).policy == "auto"
    for bad in ({"detector": "magic"}, {"detector": "yolo"}, {"camera_timeout_s": 0.0}, {"polcy": "x"},
                {"trigger": "sometimes"}, {"poll_hz": 0.0}):
        with pytest.raises(ValueError):
            parse_options(bad)
    assert load_runner("auto", shipped=tmp_path / "absent.pt").name == "scripted"
    assert load_runner("scripted").name == "scripted"


def test_policy_option_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SANAV_POLICY", "scripted")
    assert PolicyServiceNode({"policy": "auto"}).settings.policy == "scripted"
    monkeypatch.delenv("SANAV_POLICY")
    assert PolicyServiceNode({"policy": "auto"}).settings.policy == "auto"


@pytest.mark.parametrize(("depth_memory", "ego_sectors", "target_memory"),
                         [(False, 0, False), (True, 0, False), (True, 36, False), (True, 36, True)])
def test_learned_policy_gives_attention(tmp_path: Path, frames: Frames, depth_memory: bool, ego_sectors: int,
                                        target_memory: bool) -> None:
    import torch

    from policy.checkpoint import save_policy
    from policy.distill import grow_depth_memory
    from policy.trainer import TrainConfig, make_agent
    from sim.observation import ObservationSpec

    path = tmp_path / "random_san_td3.pt"
    agent = make_agent(TrainConfig(depth_memory=depth_memory, ego_sectors=ego_sectors), ObservationSpec())
    if target_memory:  # with a branch that matters, so both backends must feed the builder's memory alike
        agent = grow_depth_memory(agent, ego_sectors, target_memory=True)
        with torch.no_grad():
            agent.encoder.san.memory_out.weight.normal_(0.0, 0.3)
    save_policy(path, "san-td3", agent)
    outputs = {}
    for inference in ("onnxruntime", "torch"):
        runner = load_runner(str(path), inference=inference)
        assert isinstance(runner, AgentRunner) and runner.spec.depth_height == 48
        assert isinstance(runner, OnnxAgentRunner) == (inference == "onnxruntime")
        core = PolicyCore(runner, ConeDetector())
        for k in range(3):
            out = core.tick(*frames.images(k + 1))
        assert out.attention is not None and out.attention.shape == (20,)
        assert np.all(out.attention[:-3] == 0.0) and np.all(out.attention[-3:] > 0.0), "padding rows get none"
        assert V_MIN_MPS <= out.action[0] <= V_MAX_MPS and abs(out.action[1]) <= W_MAX_RADPS
        outputs[inference] = out
    # The two backends run one actor: the same command and attention to float precision.
    np.testing.assert_allclose(outputs["onnxruntime"].action, outputs["torch"].action, atol=1e-5)
    np.testing.assert_allclose(outputs["onnxruntime"].attention, outputs["torch"].attention, atol=1e-5)
    with pytest.raises(ValueError, match="inference"):
        load_runner(str(path), inference="tensorrt")


def test_onnx_runner_matches_torch_on_the_shipped_policy_over_an_episode() -> None:
    from policy.service import SHIPPED_POLICY

    onnx_runner, torch_runner = (load_runner(str(SHIPPED_POLICY), inference=name) for name in ("onnxruntime", "torch"))
    env = CrowdNavEnv(scenario="dynamic4")
    obs, _ = env.reset(seed=3)
    for _ in range(40):
        (got, got_attention), (want, want_attention) = onnx_runner.act(obs), torch_runner.act(obs)
        np.testing.assert_allclose(got, want, atol=1e-4)
        np.testing.assert_allclose(got_attention, want_attention, atol=1e-5)
        obs, _reward, terminated, truncated, _ = env.step(want)
        if terminated or truncated:
            break


# --- a real node process -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    with router_in_process() as endpoint:
        yield endpoint


@pytest.fixture
def session(router: str) -> Iterator[zenoh.Session]:
    client = open_client(router, connect_timeout_s=5.0)
    yield client
    client.close()


def start_node(tmp_path: Path, router: str) -> subprocess.Popen[bytes]:
    profile = tmp_path / "profile.toml"
    profile.write_text(
        f'name = "test"\nrobot = "{ROBOT}"\n[zenoh]\nrouter = "{router}"\n'
        "[rates]\npolicy_hz = 10.0\nheartbeat_hz = 5.0\n[timeouts]\nconnect_s = 5.0\ncamera_s = 0.3\n"
        '[nodes.policy]\npolicy = "scripted"\n'
    )
    env = node_env()
    log = (tmp_path / "node.log").open("wb")  # a file, not a pipe: a full pipe would block the node
    return subprocess.Popen([sys.executable, "-m", "robot.runtime", "policy", "--profile", str(profile)],
                            cwd=REPO, env=env, stderr=log)


def node_log(tmp_path: Path) -> str:
    return (tmp_path / "node.log").read_text(errors="replace")[-4000:]


class Camera:
    """Publishes colour+depth pairs with fresh stamps from a thread, as the camera driver would."""

    def __init__(self, session: zenoh.Session, frames: Frames, rate_hz: float = 20.0, depth_lag_s: float = 0.0) -> None:
        self.depth_lag_s = depth_lag_s
        """Send each depth frame this long after its colour frame, as the sim camera's depth model makes it later."""
        self.colour = TypedPublisher(session, CAMERA_COLOR, ROBOT)
        self.depth = TypedPublisher(session, CAMERA_DEPTH, ROBOT)
        self.frames = frames
        self.period_s = 1.0 / rate_hz
        self.sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> Camera:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        next_s = time.monotonic()
        while not self._stop.is_set():
            colour, depth = self.frames.images(time.time_ns())
            self.colour.put(colour)
            if self.depth_lag_s:
                self._stop.wait(self.depth_lag_s)
            self.depth.put(depth)
            self.sent += 1
            next_s += self.period_s
            self._stop.wait(max(0.0, next_s - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)


class Received:
    """Everything the node publishes, with arrival times."""

    def __init__(self, session: zenoh.Session) -> None:
        self.commands: list[tuple[float, VelocityCommand]] = []
        self.debug: list[PolicyDebug] = []
        self.targets: list[Target] = []
        self.beats: list[Heartbeat] = []
        self._subscribers = [
            subscribe(session, CMD_POLICY, ROBOT, lambda m: self.commands.append((time.monotonic(), m))),
            subscribe(session, DEBUG_POLICY, ROBOT, self.debug.append),
            subscribe(session, TARGET, ROBOT, self.targets.append),
            subscribe(session, HEARTBEAT, ROBOT, self.beats.append, node="policy"),
        ]

    def last_debug(self) -> dict[str, float]:
        return self.debug[-1].values if self.debug else {}

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


def stop_node(node: subprocess.Popen[bytes]) -> int:
    if node.poll() is None:
        node.send_signal(signal.SIGTERM)
        try:
            return node.wait(10.0)
        except subprocess.TimeoutExpired:
            node.kill()
            node.wait()
    return node.returncode


def test_node_publishes_commands_at_the_control_rate(
    tmp_path: Path, router: str, session: zenoh.Session, frames: Frames
) -> None:
    received = Received(session)
    camera = Camera(session, frames)
    episode = TypedPublisher(session, EPISODE, ROBOT)
    node = start_node(tmp_path, router)
    try:
        assert wait_until(lambda: bool(received.beats) or node.poll() is not None, 20.0)
        assert node.poll() is None, node_log(tmp_path)
        camera.start()
        assert wait_until(lambda: len(received.commands) >= 5, 10.0), f"{len(received.commands)} commands"
        first = len(received.commands)
        time.sleep(3.0)
        window = [at for at, _ in received.commands[first:]]
        rate = (len(window) - 1) / (window[-1] - window[0])
        assert 8.5 <= rate <= 11.0, f"{rate:.2f} Hz"
        for _, command in received.commands:
            assert V_MIN_MPS <= command.v_mps <= V_MAX_MPS and abs(command.w_radps) <= W_MAX_RADPS
            assert command.source == "policy:scripted"
        assert np.mean([command.v_mps for _, command in received.commands[first:]]) > 0.2, "cone ahead: drive"

        with_target = [d for d in received.debug if d.values.get("visible") == 1.0]
        assert len(with_target) >= 0.9 * len(received.commands), "the cone is in every frame"
        depth = with_target[-1].values["target_depth_m"]
        assert depth == pytest.approx(frames.cone_distance_m, abs=0.15)
        assert {"detect_ms", "act_ms", "latency_ms", "latency_p99_ms", "box_x0", "score"} <= set(with_target[-1].values)
        assert with_target[-1].attention == (), "the scripted controller has no attention"
        seen = [t for t in received.targets if t.visible]
        assert seen and seen[-1].image_width == 640 and seen[-1].depth_m == pytest.approx(depth)
        assert 0.0 <= seen[-1].box_xyxy[0] < seen[-1].box_xyxy[2] <= 640.0
        assert 0 < received.targets[-1].stamp_ns <= time.time_ns(), "stamped with the frame's capture time"
        latencies = np.array([d.values["latency_ms"] for d in with_target])
        p50, p99 = np.percentile(latencies, (50, 99))
        print(f"\nframe stamp -> cmd/policy publish: p50 {p50:.1f} ms, p99 {p99:.1f} ms over {len(latencies)} ticks;"
              f" of which transport {np.median([d.values['transport_ms'] for d in with_target]):.1f} ms,"
              f" waiting {np.median([d.values['frame_age_ms'] - d.values['transport_ms'] for d in with_target]):.1f} ms,"
              f" compute {np.median([d.values['compute_ms'] for d in with_target]):.1f} ms (medians)")
        # A sanity bound, not a timing target (bench stack reports those): the proposal pairs with a fresh frame.
        assert p50 < 500.0, latencies

        # An episode start resets the histories (the first row of the new episode pairs with no action).
        steps_before = received.last_debug()["history_steps"]
        assert steps_before >= 20
        episode.put(Episode(event="start", episode=7, seed=1, scenario="static4"))
        assert wait_until(lambda: received.last_debug().get("episode_resets") == 1.0, 3.0)
        assert received.last_debug()["history_steps"] < steps_before
        assert wait_until(lambda: received.last_debug().get("episode") == 7.0, 3.0)

        # Depth 30 ms behind its colour frame: the node detects in the colour frame while it waits.
        camera.stop()
        camera = Camera(session, frames, depth_lag_s=0.03).start()
        seen_debug = len(received.debug)
        assert wait_until(lambda: any(d.values.get("early_detect") == 1.0 for d in received.debug[seen_debug:]), 5.0)

        # No frames: no commands (the supervisor's stale-policy timeout stops the robot), but counted.
        camera.stop()
        time.sleep(0.5)  # past the 0.3 s camera timeout
        count = len(received.commands)
        time.sleep(0.6)
        assert len(received.commands) == count, "a stale camera must not produce commands"
        assert received.last_debug().get("skipped_stale", 0.0) >= 3
        assert node.poll() is None
    finally:
        camera.stop()
        code = stop_node(node)
        received.close()
    assert code == 0, node_log(tmp_path)


def test_node_survives_garbage_frames(tmp_path: Path, router: str, session: zenoh.Session, frames: Frames) -> None:
    received = Received(session)
    colour_key, depth_key = CAMERA_COLOR.key(ROBOT), CAMERA_DEPTH.key(ROBOT)
    colour_pub, depth_pub = TypedPublisher(session, CAMERA_COLOR, ROBOT), TypedPublisher(session, CAMERA_DEPTH, ROBOT)
    node = start_node(tmp_path, router)
    try:
        assert wait_until(lambda: bool(received.beats) or node.poll() is not None, 20.0)
        assert node.poll() is None, node_log(tmp_path)
        rng = np.random.default_rng(0)
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            # Not msgpack at all, then valid messages the policy cannot use.
            session.put(colour_key, rng.bytes(1000))
            session.put(depth_key, b"\x93\x01\x02")
            stamp = time.time_ns()
            colour_pub.put(Image.from_array(frames.rgb[..., 0], "mono8", stamp_ns=stamp))
            depth_pub.put(Image.from_array(frames.z16, "z16", stamp_ns=stamp))
            time.sleep(0.05)
        assert wait_until(lambda: received.last_debug().get("skipped_bad_frame", 0.0) >= 5, 3.0), received.last_debug()
        values = received.last_debug()
        assert values["rejected_color"] >= 10 and values["rejected_depth"] >= 10
        assert not received.commands, "nothing usable arrived: no command"
        beats = len(received.beats)
        assert wait_until(lambda: len(received.beats) > beats + 2, 3.0), "the loop still runs"
        # Colour and depth from different captures are not one observation.
        for _ in range(5):
            colour, depth = frames.images(time.time_ns())
            depth.stamp_ns -= 1_000_000_000  # older than any colour frame the node still holds
            colour_pub.put(colour)
            depth_pub.put(depth)
            time.sleep(0.1)
        assert wait_until(lambda: received.last_debug().get("skipped_unpaired", 0.0) >= 2, 3.0)
        assert not received.commands
        # Good frames again: commands resume.
        camera = Camera(session, frames).start()
        try:
            assert wait_until(lambda: len(received.commands) >= 3, 5.0)
        finally:
            camera.stop()
        assert node.poll() is None
    finally:
        code = stop_node(node)
        received.close()
    assert code == 0, node_log(tmp_path)


def test_bench_times_both_backends_paced_and_back_to_back() -> None:
    from policy.bench import service_decision_ms

    result = service_decision_ms(calls=3, period_s=0.01)
    assert set(result) == {f"{backend} {mode}" for backend in ("onnxruntime", "torch")
                           for mode in ("back_to_back", "paced")}
    assert all(value > 0.0 for value in result.values())
