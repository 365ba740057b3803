"""The policy service node: camera frames in, the policy's command proposal out, at the training control rate.

Data flow per control step (10 Hz, `robot.platform.CONTROL_PERIOD_S`, the period the policy was trained at):

1. take the newest complete colour+depth pair (matched by capture stamp; the subscriber callbacks only
   store the latest few frames, nothing is queued, so a slow step never works through a backlog). By
   default a step starts as soon as a new pair is complete once (most of) a period has passed
   (`trigger = "frame"`; the loop polls at 100 Hz, so runtime "overruns" there are skipped polls, not late
   steps). On a fixed 10 Hz tick (`trigger = "rate"`) a 10 Hz camera out of phase with the loop makes every
   frame wait for the tick. Measured against the sim world node (static4, 10 Hz camera, 2 loaded cores),
   frame stamp -> command p50 136-148 ms on the fixed tick (62-94 ms of it waiting, by the phase), 41-46 ms
   frame-triggered (6 ms waiting; most of the rest is the world's render and transport, ~30 ms);
2. detect the target in the colour frame (`policy.detection`), read its depth from the depth frame aligned
   to colour (`target_depth_from_box`, the box mapped into the depth frame's pixels). A colour frame that
   will start a step is detected in as soon as it is in, while its depth frame is still on the way (the sim
   camera sends colour before it runs the depth model), so the detector is off the frame's critical path;
   `early_detect` on the debug topic says when it was;
3. build the observation as the simulator does (`policy.observation_builder`): depth pooled to the
   policy's 48 x 80, the target row, the SAN's 20-step histories;
4. act, and publish `cmd/policy` (the proposal: only the safety supervisor's `cmd/safe` reaches the base),
   `target` (the detection, stamped with the frame's capture time, which the supervisor's success estimator
   uses) and `debug/policy` (detection, target depth, SAN attention, timings, counters).

Missing, stale (older than `timeouts.camera_s` at this node's clock) or unusable frames -> no command and
no target this step, only a debug message saying why; the supervisor's stale-policy timeout then stops the
robot. Every such step is counted. An `episode` start resets the histories, as `env.reset()` does.

The policy is the shipped learned one (`policy/shipped/san_td3.pt`) when present, else the scripted
baseline; `[nodes.policy] policy = "scripted" | "auto" | "PATH.pt"` chooses, `$SANAV_POLICY` overrides it.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import msgspec
import numpy as np

from policy.detection.base import Detection, Detector, select_target
from policy.detection.target_depth import target_depth_from_box
from policy.observation_builder import Observation, ObservationBuilder, TargetReading, policy_depth
from robot.messages import DEPTH_ENCODINGS, Episode, Image, PolicyDebug, Target, VelocityCommand
from robot.platform import CONTROL_PERIOD_S
from robot.runtime import Node, NodeContext
from robot.session import TypedPublisher, TypedSubscriber
from robot.topics import CAMERA_COLOR, CAMERA_DEPTH, CMD_POLICY, DEBUG_POLICY, EPISODE, TARGET
from sim.d435 import D435Config
from sim.detection_emulation import DETECTOR_CAMERA, convert_box
from sim.observation import ObservationSpec

log = logging.getLogger("sanav.policy")

SHIPPED_POLICY = Path(__file__).resolve().parent / "shipped" / "san_td3.pt"
POLICY_ENV = "SANAV_POLICY"
"""When set, overrides the `policy` option: how `sanav sim --policy` reaches the node without a profile."""
TRAINING_CAMERA = D435Config()
"""The simulated D435 the policy was trained with: its MinZ and range define valid depth."""


class PolicyServiceOptions(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """`[nodes.policy]` in a profile; an unknown key is an error, not silently ignored."""

    rate_hz: float | None = None
    """The control rate, overriding `rates.policy_hz`; anything but 10 Hz differs from training."""
    trigger: str = "frame"
    """'frame': act on the first new frame pair once a control period has passed (the loop polls at
    `poll_hz`), so a frame waits for the policy only as long as the poll; 'rate': act on a fixed 10 Hz tick
    with whatever pair is newest (a 10 Hz camera out of phase with the loop then ages every frame by up
    to a period before it is used)."""
    poll_hz: float = 100.0
    policy: str = "auto"
    """'auto' (the shipped policy if present, else scripted), 'scripted', or a checkpoint path."""
    detector: str = "cone"
    """'cone' (weight-free colour/shape detector) or 'yolo' (`yolo_model`, an Ultralytics ONNX export)."""
    yolo_model: str = ""
    target_classes: tuple[str, ...] = ("cone",)
    min_score: float = 0.0
    camera_timeout_s: float | None = None
    """A frame older than this (at arrival, on this node's clock) is stale; default `timeouts.camera_s`."""
    pair_tolerance_s: float = 0.05
    """Colour and depth frames further apart in capture time than this are not one observation."""
    publish_target: bool = True
    """Publish the detection on `target` (the supervisor's success estimator reads it)."""
    torch_threads: int = 1
    """Threads for a learned policy's forward pass, either backend (small networks: more only add overhead)."""
    inference: str = "onnxruntime"
    """How a learned policy runs: 'onnxruntime' (the actor exported at start-up; 0.4 of torch's time per
    decision here) or 'torch' (`TD3Agent.act`, as `sanav eval` runs it)."""
    latency_window: int = 1000
    """Ticks over which debug reports latency percentiles."""

    def __post_init__(self) -> None:
        if self.rate_hz is not None and not self.rate_hz > 0.0:
            raise ValueError("[nodes.policy] rate_hz must be > 0")
        if self.trigger not in ("frame", "rate"):
            raise ValueError(f"[nodes.policy] trigger {self.trigger!r}: expected 'frame' or 'rate'")
        if not self.poll_hz > 0.0:
            raise ValueError("[nodes.policy] poll_hz must be > 0")
        if self.camera_timeout_s is not None and not self.camera_timeout_s > 0.0:
            raise ValueError("[nodes.policy] camera_timeout_s must be > 0")
        if not self.pair_tolerance_s >= 0.0:
            raise ValueError("[nodes.policy] pair_tolerance_s must be >= 0")
        if self.inference not in INFERENCE_BACKENDS:
            raise ValueError(f"[nodes.policy] inference {self.inference!r}: expected 'onnxruntime' or 'torch'")
        if self.detector not in ("cone", "yolo"):
            raise ValueError(f"[nodes.policy] detector {self.detector!r}: expected 'cone' or 'yolo'")
        if self.detector == "yolo" and not self.yolo_model:
            raise ValueError("[nodes.policy] detector 'yolo' needs yolo_model = PATH.onnx")
        if self.torch_threads < 1 or self.latency_window < 1:
            raise ValueError("[nodes.policy] torch_threads and latency_window must be >= 1")


def parse_options(options: Mapping[str, Any]) -> PolicyServiceOptions:
    try:
        return msgspec.convert(dict(options), PolicyServiceOptions)
    except msgspec.ValidationError as exc:
        raise ValueError(f"[nodes.policy]: {exc}") from None


# --- policies ------------------------------------------------------------------------------------------------


class PolicyRunner(Protocol):
    """A policy as the service drives it: one observation in, (raw action, SAN attention or None) out."""

    name: str
    spec: ObservationSpec

    def reset(self) -> None: ...

    def act(self, obs: Observation) -> tuple[np.ndarray, np.ndarray | None]: ...


class ScriptedRunner:
    """The scripted baseline (`policy.scripted`): no attention, no weights."""

    def __init__(self) -> None:
        from policy.scripted import ScriptedController

        self.controller = ScriptedController()
        self.name = "scripted"
        self.spec = ObservationSpec()

    def reset(self) -> None:
        self.controller.reset()

    def act(self, obs: Observation) -> tuple[np.ndarray, np.ndarray | None]:
        return self.controller.act(obs), None


class AgentRunner:
    """A learned checkpoint (`policy.checkpoint.load_agent`), deterministic, with the SAN's attention."""

    def __init__(self, path: str | Path, torch_threads: int = 1) -> None:
        import torch

        from policy.checkpoint import load_agent

        torch.set_num_threads(torch_threads)
        self.algo, self.agent = load_agent(path)
        self.name = f"{self.algo}:{Path(path).name}"
        network = self.agent.config.network
        self.spec = ObservationSpec(depth_height=network.depth_hw[0], depth_width=network.depth_hw[1],
                                    depth_max_m=network.depth_max_m, history_len=network.history_len)

    def reset(self) -> None:
        """The policy is a function of the observation (its histories included): nothing to reset."""

    def act(self, obs: Observation) -> tuple[np.ndarray, np.ndarray | None]:
        action, attention = self.agent.act(obs, return_attention=True)
        return np.asarray(action), None if attention is None else np.asarray(attention)


class OnnxAgentRunner(AgentRunner):
    """A learned checkpoint run by onnxruntime: the same actor (exported at start-up, attention included) in
    0.4 of torch's time per decision, which is frame-to-base latency (`sanav bench policy`: 1.7 against 4.4 ms
    paced at 10 Hz on one thread). The torch agent is kept only to build the graph."""

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        import io

        import onnxruntime as ort

        from policy.export import ATTENTION_NAME, OUTPUT_NAME, actor_onnx, input_names

        super().__init__(path, threads)
        graph = io.BytesIO()
        actor_onnx(self.algo, self.agent, graph, with_attention=True)
        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = threads
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.session = ort.InferenceSession(graph.getvalue(), options, providers=["CPUExecutionProvider"])
        self._outputs = [out.name for out in self.session.get_outputs()]
        self._inputs = input_names(self.agent)
        assert self._outputs[0] == OUTPUT_NAME and self._outputs[1:] in ([], [ATTENTION_NAME])
        self.name = f"{self.name} (onnxruntime)"

    def act(self, obs: Observation) -> tuple[np.ndarray, np.ndarray | None]:
        from policy.td3 import ACTION_HIGH, ACTION_LOW

        feed = {key: np.asarray(obs[key], np.float32)[None] for key in self._inputs}
        results = self.session.run(self._outputs, feed)
        action = np.clip(results[0][0], ACTION_LOW, ACTION_HIGH)
        return action, results[1][0] if len(results) > 1 else None


INFERENCE_BACKENDS = ("onnxruntime", "torch")


def load_runner(choice: str, torch_threads: int = 1, shipped: Path = SHIPPED_POLICY,
                inference: str = "onnxruntime") -> PolicyRunner:
    """'scripted', 'auto' (shipped checkpoint if it exists, else scripted) or a checkpoint path; a checkpoint
    runs on `inference` ('onnxruntime' or 'torch', the same actor to float precision)."""
    if inference not in INFERENCE_BACKENDS:
        raise ValueError(f"inference {inference!r}: expected one of {', '.join(INFERENCE_BACKENDS)}")
    if choice == "scripted":
        return ScriptedRunner()
    if choice == "auto":
        if not shipped.is_file():
            log.warning("policy: no shipped policy at %s, using the scripted controller", shipped)
            return ScriptedRunner()
        choice = str(shipped)
    runner = OnnxAgentRunner if inference == "onnxruntime" else AgentRunner
    return runner(choice, torch_threads)


def make_detector(options: PolicyServiceOptions) -> Detector:
    if options.detector == "yolo":
        from policy.detection.yolo import YoloOnnxDetector

        return YoloOnnxDetector(options.yolo_model, target_classes=options.target_classes)
    from policy.detection.cone import ConeDetector

    return ConeDetector()


# --- one tick, without I/O -----------------------------------------------------------------------------------


class FrameError(ValueError):
    """A decoded frame the policy cannot use (wrong encoding or size)."""


def colour_pixels(image: Image) -> np.ndarray:
    """RGB uint8 (H, W, 3) of a colour frame; BGR is flipped, anything else refused."""
    if image.encoding == "rgb8":
        return image.array()
    if image.encoding == "bgr8":
        return np.ascontiguousarray(image.array()[..., ::-1])
    raise FrameError(f"colour frame is {image.encoding}, expected rgb8 or bgr8")


def depth_metres(image: Image) -> np.ndarray:
    if image.encoding not in DEPTH_ENCODINGS:
        raise FrameError(f"depth frame is {image.encoding}, expected one of {sorted(DEPTH_ENCODINGS)}")
    return image.depth_m()


def _camera(width: int, height: int) -> D435Config:
    return D435Config(width=width, height=height)


def _clip_box(box: tuple[float, ...], width: int, height: int) -> tuple[float, float, float, float]:
    x0, y0, x1, y1 = box
    x0, x1 = min(max(x0, 0.0), width), min(max(x1, 0.0), width)
    y0, y1 = min(max(y0, 0.0), height), min(max(y1, 0.0), height)
    return x0, y0, max(x0, x1), max(y0, y1)


def target_reading(
    detection: Detection | None, colour_wh: tuple[int, int], depth_m: np.ndarray,
    min_z_m: float = TRAINING_CAMERA.min_z_m, max_z_m: float = TRAINING_CAMERA.max_z_m,
) -> tuple[TargetReading, float | None]:
    """(the policy's target reading, target depth) for a detection in a colour frame of `colour_wh` pixels.

    u, v, w, h are expressed in the detector camera's 640 x 480 image (the training convention; a colour
    stream of another size but the same HFOV is mapped onto it). The depth is read from `depth_m`, a depth
    frame aligned to colour, with the box mapped into its pixels.
    """
    if detection is None:
        return TargetReading.missing(), None
    width, height = colour_wh
    colour_camera = _camera(width, height)
    box = detection.box_xyxy
    if (width, height) != (DETECTOR_CAMERA.width, DETECTOR_CAMERA.height):
        box = _clip_box(convert_box(box, colour_camera, DETECTOR_CAMERA), DETECTOR_CAMERA.width,
                        DETECTOR_CAMERA.height)
    normalised = Detection.from_box(box, DETECTOR_CAMERA.width, DETECTOR_CAMERA.height)
    depth_h, depth_w = depth_m.shape
    depth_box = detection.box_xyxy
    if (depth_w, depth_h) != (width, height):
        depth_box = convert_box(depth_box, colour_camera, _camera(depth_w, depth_h))
    depth = target_depth_from_box(depth_m, depth_box, min_z_m, max_z_m)
    reading = TargetReading(True, normalised.u, normalised.v, normalised.w, normalised.h, depth)
    return reading, depth


@dataclass(frozen=True)
class ColourDetection:
    """The detector's result for one colour frame, made before its depth frame is in (`PolicyCore.detect`)."""

    key: tuple[int, int]
    """(seq, stamp_ns) of the colour frame it belongs to."""
    detections: list[Detection]
    target: Detection | None
    detect_ms: float


@dataclass
class TickOutput:
    """What one control tick decided, for the node to publish."""

    action: np.ndarray
    attention: np.ndarray | None
    detection: Detection | None
    reading: TargetReading
    target_depth_m: float | None
    n_detections: int
    timings_ms: dict[str, float] = field(default_factory=dict)


class PolicyCore:
    """Detector + observation builder + policy: one (colour, depth) pair in, one action out. No I/O."""

    def __init__(self, runner: PolicyRunner, detector: Detector, target_classes: tuple[str, ...] = ("cone",),
                 min_score: float = 0.0, clock: Callable[[], float] = time.perf_counter) -> None:
        self.runner = runner
        self.detector = detector
        self.target_classes = target_classes
        self.min_score = min_score
        self.builder = ObservationBuilder(runner.spec.history_len)
        self._clock = clock

    def reset(self) -> None:
        self.builder.reset()
        self.runner.reset()

    def detect(self, colour: Image) -> ColourDetection:
        """The target in one colour frame; raises `FrameError` for a frame it cannot read.

        The node calls it as soon as a colour frame is in, so the detector runs while the camera (in the sim:
        the world's depth model) is still making the depth frame; `tick` then uses it."""
        started = self._clock()
        detections = self.detector.detect(colour_pixels(colour))
        target = select_target(detections, self.target_classes, self.min_score)
        return ColourDetection((colour.seq, colour.stamp_ns), detections, target, (self._clock() - started) * 1e3)

    def tick(self, colour: Image, depth: Image, early: ColourDetection | None = None) -> TickOutput:
        """Raises `FrameError` for frames it cannot use (the histories are then left untouched).

        `early`: `detect`'s result for this colour frame, if it ran already (one for another frame is ignored);
        its time is reported as `detect_ms`, and `early_detect` says so."""
        clock = self._clock
        depth_m = depth_metres(depth)
        if early is None or early.key != (colour.seq, colour.stamp_ns):
            early, was_early = self.detect(colour), False
        else:
            was_early = True
        detections, detection = early.detections, early.target
        started = detected = clock()
        reading, target_depth = target_reading(detection, (colour.width, colour.height), depth_m)
        spec = self.runner.spec
        try:
            pooled = policy_depth(depth_m, spec, TRAINING_CAMERA.min_z_m, spec.depth_max_m)
        except ValueError as exc:  # e.g. a frame smaller than the policy's depth image
            raise FrameError(f"depth frame {depth_m.shape}: {exc}") from None
        obs = self.builder.observe(pooled, reading)
        prepared = clock()
        raw, attention = self.runner.act(obs)
        action = self.builder.record_action(raw)
        acted = clock()
        return TickOutput(
            action=action,
            attention=attention,
            detection=detection,
            reading=reading,
            target_depth_m=target_depth,
            n_detections=len(detections),
            timings_ms={
                "detect_ms": early.detect_ms,
                "observe_ms": (prepared - detected) * 1e3,
                "act_ms": (acted - prepared) * 1e3,
                "compute_ms": (acted - started) * 1e3 + (0.0 if was_early else early.detect_ms),
                "early_detect": float(was_early),
            },
        )


# --- the newest frames, shared with zenoh's threads ----------------------------------------------------------


class FrameBuffer:
    """The newest few colour and depth frames with their arrival times on this node's monotonic clock."""

    def __init__(self, keep: int = 4, monotonic: Callable[[], float] = time.monotonic) -> None:
        self._colour: deque[tuple[Image, float]] = deque(maxlen=keep)
        self._depth: deque[tuple[Image, float]] = deque(maxlen=keep)
        self._lock = threading.Lock()
        self._arrived = threading.Event()
        self._monotonic = monotonic

    def put_colour(self, image: Image) -> None:
        with self._lock:
            self._colour.append((image, self._monotonic()))
        self._arrived.set()

    def put_depth(self, image: Image) -> None:
        with self._lock:
            self._depth.append((image, self._monotonic()))
        self._arrived.set()

    def wait_for_frame(self, timeout_s: float) -> bool:
        """Block until a frame arrives (True) or `timeout_s` passes (False); for the control loop's thread."""
        arrived = self._arrived.wait(timeout_s)
        self._arrived.clear()
        return arrived

    def _newest_complete(self, tolerance_s: float) -> tuple[Image, float, Image, float] | None:
        """The newest colour frame that has a depth frame within `tolerance_s` of it in capture time.

        Colour and depth of one capture arrive one after the other: until the second is in, the newest
        complete pair is the previous capture's, not the new colour with the old depth.
        """
        with self._lock:
            colours, depths = list(self._colour), list(self._depth)
        tolerance_ns = tolerance_s * 1e9
        for colour, colour_at in reversed(colours):
            if not depths:
                break
            depth, depth_at = min(depths, key=lambda item: abs(item[0].stamp_ns - colour.stamp_ns))
            if abs(depth.stamp_ns - colour.stamp_ns) <= tolerance_ns:
                return colour, colour_at, depth, depth_at
        return None

    def newest_colour(self) -> Image | None:
        with self._lock:
            return self._colour[-1][0] if self._colour else None

    def newest_pair_arrival(self, tolerance_s: float) -> float | None:
        """When the newest complete pair became complete (the later arrival; monotonic), or None."""
        pair = self._newest_complete(tolerance_s)
        return None if pair is None else max(pair[1], pair[3])

    def newest_pair_capture_s(self, tolerance_s: float) -> float | None:
        """Capture time (the colour frame's stamp, seconds) of the newest complete pair, or None."""
        pair = self._newest_complete(tolerance_s)
        return None if pair is None else pair[0].stamp_ns * 1e-9

    def newest_pair(self, now_s: float, max_age_s: float, tolerance_s: float) -> tuple[Image, Image] | str:
        """The newest complete (colour, depth) pair, or why there is none: missing, stale or unpaired."""
        with self._lock:
            newest_colour = self._colour[-1][1] if self._colour else None
            newest_depth = self._depth[-1][1] if self._depth else None
        if newest_colour is None or newest_depth is None:
            return "missing"
        if now_s - newest_colour > max_age_s or now_s - newest_depth > max_age_s:
            return "stale"
        pair = self._newest_complete(tolerance_s)
        if pair is None:
            return "unpaired"
        colour, colour_at, depth, depth_at = pair
        if now_s - colour_at > max_age_s or now_s - depth_at > max_age_s:
            return "stale"
        return colour, depth


# --- the node ------------------------------------------------------------------------------------------------


SKIP_REASONS = ("missing", "stale", "unpaired", "bad_frame", "policy_error")
EARLY_FRACTION = 0.8
"""A frame that arrived at least this fraction of a period after the last step's frame starts a step: a
30 Hz camera then steps on every third frame, a 20 Hz one on every other, a 10 Hz one on each despite jitter."""
LATE_FRACTION = 1.5
"""Without such a frame, a step runs anyway this many periods after the last (reusing a fresh-enough frame,
or reporting the camera missing or stale)."""


def control_due(now_s: float, last_step_s: float, last_frame_at_s: float, newest_frame_at_s: float | None,
                period_s: float) -> bool:
    """Frame-triggered control: step on a new enough frame, or late without one.

    `now_s` and `last_step_s` are on the node's monotonic clock; the frame times are capture times (stamps),
    compared only with each other. Measuring from the previous step's *frame*, not the step itself, keeps
    the poll's delay from adding up into the phase.
    """
    if now_s - last_step_s >= LATE_FRACTION * period_s:
        return True
    return newest_frame_at_s is not None and newest_frame_at_s - last_frame_at_s >= EARLY_FRACTION * period_s


class PolicyServiceNode(Node):
    """Runs the detector and the policy at the control rate and publishes the command proposal."""

    name = "policy"
    rate_key = "policy_hz"

    def __init__(self, options: Mapping[str, Any] | None = None) -> None:
        super().__init__(options)
        if os.environ.get(POLICY_ENV):
            self.options["policy"] = os.environ[POLICY_ENV]
        self.settings = parse_options(self.options)
        if self.settings.trigger == "frame":
            self.options["rate_hz"] = self.settings.poll_hz  # the runtime's loop polls; control runs at rate_hz
        self.control_period_s = CONTROL_PERIOD_S
        self._last_step_s = -math.inf
        self._last_frame_at_s = -math.inf
        self.frames = FrameBuffer()
        self.core: PolicyCore | None = None
        self.counts: dict[str, int] = {"steps": 0, "published": 0, "reused_frames": 0, "episode_resets": 0,
                                       **{f"skipped_{reason}": 0 for reason in SKIP_REASONS}}
        self.latencies_ms: deque[float] = deque(maxlen=self.settings.latency_window)
        self._episode_lock = threading.Lock()
        self._reset_pending = False
        self._episode: int | None = None
        self._last_colour_key: tuple[int, int] | None = None
        self._camera_timeout_s = 0.3
        self._subscribers: dict[str, TypedSubscriber] = {}
        self._cmd: TypedPublisher | None = None
        self._target: TypedPublisher | None = None
        self._debug: TypedPublisher | None = None
        self._logged_errors: set[str] = set()
        self._early: ColourDetection | None = None

    def setup(self, ctx: NodeContext) -> None:
        settings = self.settings
        # One OpenCV thread: a frame's few-ms work split over both cores only makes the other nodes wait.
        cv2.setNumThreads(1)
        self._camera_timeout_s = settings.camera_timeout_s or ctx.profile.timeouts.camera_s
        control_hz = ctx.rate_hz if settings.trigger == "rate" else settings.rate_hz or ctx.profile.rates.policy_hz
        self.control_period_s = 1.0 / control_hz
        if not math.isclose(self.control_period_s, CONTROL_PERIOD_S, rel_tol=1e-6):
            log.warning("policy: control at %.3g Hz, but the policy was trained at %.3g Hz", control_hz,
                        1.0 / CONTROL_PERIOD_S)
        runner = load_runner(settings.policy, settings.torch_threads, inference=settings.inference)
        log.info("policy: using %s, detector %s, %g Hz control (%s-triggered), camera timeout %.2f s", runner.name,
                 settings.detector, 1.0 / self.control_period_s, settings.trigger, self._camera_timeout_s)
        self.core = PolicyCore(runner, make_detector(settings), settings.target_classes, settings.min_score)
        self._cmd = ctx.publisher(CMD_POLICY)
        self._target = ctx.publisher(TARGET) if settings.publish_target else None
        self._debug = ctx.publisher(DEBUG_POLICY)
        self._subscribers = {
            "color": ctx.subscribe(CAMERA_COLOR, self.frames.put_colour),
            "depth": ctx.subscribe(CAMERA_DEPTH, self.frames.put_depth),
            "episode": ctx.subscribe(EPISODE, self._on_episode),
        }

    # -- callbacks (zenoh threads) -------------------------------------------------------------------------
    def _on_episode(self, message: Episode) -> None:
        if message.event != "start":
            return
        with self._episode_lock:
            if message.episode == self._episode:
                return  # a repeated start of the running episode must not wipe its histories
            self._episode = message.episode
            self._reset_pending = True

    # -- the tick (loop thread) ----------------------------------------------------------------------------
    def step(self, ctx: NodeContext) -> None:
        core = self.core
        assert core is not None, "setup() first"
        now_s = time.monotonic()
        # Frames are told apart by capture time, which has no transport jitter: with arrival times, a late
        # frame followed by a prompt one looked too close together and the second waited a whole period.
        newest_at = self.frames.newest_pair_capture_s(self.settings.pair_tolerance_s)
        if self.settings.trigger == "frame":
            while not control_due(now_s, self._last_step_s, self._last_frame_at_s, newest_at, self.control_period_s):
                self._detect_early(core)
                # Wait for the next frame within this poll rather than until the next poll: the frame's
                # wait for the policy drops from up to a poll period to the wake-up time.
                budget = ctx.schedule.next_due_s - now_s - 0.001 if ctx.schedule is not None else 0.0
                if budget <= 0.0 or not self.frames.wait_for_frame(budget):
                    return
                now_s = time.monotonic()
                newest_at = self.frames.newest_pair_capture_s(self.settings.pair_tolerance_s)
        self._last_step_s = now_s
        if newest_at is not None:
            self._last_frame_at_s = newest_at  # capture time; used or not (stale), it must not trigger again
        self.counts["steps"] += 1
        with self._episode_lock:
            reset, self._reset_pending = self._reset_pending, False
        if reset:
            core.reset()
            self.counts["episode_resets"] += 1
        tick_ns = time.time_ns()
        pair = self.frames.newest_pair(now_s, self._camera_timeout_s, self.settings.pair_tolerance_s)
        if isinstance(pair, str):
            self._skip(pair, f"no command: camera frames {pair}")
            return
        colour, depth = pair
        colour_key = (colour.seq, colour.stamp_ns)
        if colour_key == self._last_colour_key:
            self.counts["reused_frames"] += 1
        self._last_colour_key = colour_key
        try:
            out = core.tick(colour, depth, self._early)
        except FrameError as exc:
            self._skip("bad_frame", f"no command: {exc}")
            return
        except Exception as exc:  # a policy or detector bug: no command rather than a dead node
            self._skip("policy_error", f"no command: {type(exc).__name__}: {exc}", exc)
            return
        v, w = (float(x) for x in out.action)
        assert self._cmd is not None and self._debug is not None
        # stamp_ns is the colour frame's capture time: the command's provenance, which the safety node
        # carries on to cmd/safe so the base can tell how old the picture behind its command is.
        self._cmd.put(VelocityCommand(v_mps=v, w_radps=w, source=f"policy:{core.runner.name}"[:64],
                                      stamp_ns=colour.stamp_ns))
        published_ns = time.time_ns()
        self.counts["published"] += 1
        latency_ms = (published_ns - colour.stamp_ns) / 1e6
        self.latencies_ms.append(latency_ms)
        if self._target is not None:
            self._target.put(self._target_message(colour, out))
        values = self._debug_values(out, colour, depth, tick_ns, latency_ms, v, w)
        attention = () if out.attention is None else tuple(float(a) for a in out.attention)
        # Stamped with the frame like the command, so a listener can pair the two (bench stack's safety hop).
        self._debug.put(PolicyDebug(frame_id="policy", values=values, attention=attention, stamp_ns=colour.stamp_ns,
                                    text=f"{core.runner.name}: {'target' if out.detection else 'no target'}"))

    def _detect_early(self, core: PolicyCore) -> None:
        """Detect in a new colour frame that will start the next step, while its depth frame is on the way.

        Only a frame due for a step (a period after the last step's) is worth it; one that fails here is left
        to `tick`, which counts it."""
        colour = self.frames.newest_colour()
        if colour is None or colour.stamp_ns * 1e-9 - self._last_frame_at_s < EARLY_FRACTION * self.control_period_s:
            return
        if self._early is not None and self._early.key == (colour.seq, colour.stamp_ns):
            return
        try:
            self._early = core.detect(colour)
        except Exception:  # tick meets the same frame and reports it
            self._early = None

    def _skip(self, reason: str, text: str, exc: Exception | None = None) -> None:
        self.counts[f"skipped_{reason}"] += 1
        if reason not in self._logged_errors:
            self._logged_errors.add(reason)
            if exc is not None:
                log.error("policy: %s", text, exc_info=exc)
            else:
                log.warning("policy: %s (further steps like this are only counted)", text)
        if self._debug is not None:
            self._debug.put(PolicyDebug(frame_id="policy", values=self._counter_values(), text=text[:1000]))

    def _target_message(self, colour: Image, out: TickOutput) -> Target:
        detection = out.detection
        width, height = colour.width, colour.height
        if detection is None:
            return Target(stamp_ns=colour.stamp_ns, frame_id=colour.frame_id, visible=False,
                          image_width=width, image_height=height)
        box = _clip_box(detection.box_xyxy, width, height)
        return Target(
            stamp_ns=colour.stamp_ns,
            frame_id=colour.frame_id,
            visible=True,
            box_xyxy=box,
            u=detection.u,
            v=detection.v,
            score=min(max(detection.score, 0.0), 1.0),
            depth_m=out.target_depth_m,
            image_width=width,
            image_height=height,
            label=detection.class_name[:64],
        )

    def subscriber_rejections(self) -> dict[str, int]:
        return {name: sub.decoder.rejected_total for name, sub in self._subscribers.items()}

    def _counter_values(self) -> dict[str, float]:
        values = {key: float(count) for key, count in self.counts.items()}
        for name, rejected in self.subscriber_rejections().items():
            values[f"rejected_{name}"] = float(rejected)
        if self.latencies_ms:
            p50, p99 = np.percentile(np.fromiter(self.latencies_ms, float), (50, 99))
            values["latency_p50_ms"], values["latency_p99_ms"] = float(p50), float(p99)
        return values

    def _debug_values(self, out: TickOutput, colour: Image, depth: Image, tick_ns: int, latency_ms: float,
                      v: float, w: float) -> dict[str, float]:
        reading = out.reading
        values = self._counter_values()
        values.update(out.timings_ms)
        values.update({
            "v_mps": v,
            "w_radps": w,
            "visible": float(reading.visible),
            "u": reading.u,
            "v": reading.v,
            "w": reading.w,
            "h": reading.h,
            "depth_valid": float(out.target_depth_m is not None),
            "n_detections": float(out.n_detections),
            "history_steps": float(self.core.builder.steps if self.core else 0),
            "frame_age_ms": (tick_ns - colour.stamp_ns) / 1e6,
            "transport_ms": (colour.recv_ns - colour.stamp_ns) / 1e6,
            "pair_skew_ms": (depth.stamp_ns - colour.stamp_ns) / 1e6,
            "latency_ms": latency_ms,
        })
        if out.target_depth_m is not None:
            values["target_depth_m"] = out.target_depth_m
        if out.detection is not None:
            values["score"] = out.detection.score
            for name, coordinate in zip(("box_x0", "box_y0", "box_x1", "box_y1"), out.detection.box_xyxy,
                                        strict=True):
                values[name] = float(coordinate)
        if self._episode is not None:
            values["episode"] = float(self._episode)
        return {key: value for key, value in values.items() if math.isfinite(value)}


__all__ = [
    "AgentRunner",
    "FrameBuffer",
    "FrameError",
    "PolicyCore",
    "PolicyServiceNode",
    "PolicyServiceOptions",
    "ScriptedRunner",
    "TickOutput",
    "load_runner",
    "OnnxAgentRunner",
    "parse_options",
    "target_reading",
]
