"""The sim profile's fake drivers: one process owns the MuJoCo world and serves camera, base and ranger.

`SimWorldNode` runs a `CrowdNavEnv` (so episode N with seed S has the same layout and obstacle motion as
`sanav eval` with that seed, for the same commands) and publishes what the real drivers publish - camera/color
(rgb8), camera/depth (z16, aligned to colour), camera/info, range/front, odom - plus the world's ground truth
(`sim/truth`) and episode boundaries (`episode`, outcome by `safety.rules.episode_outcome`). It obeys
`cmd/safe` only, with the base's deadman: no fresh command within `timeouts.base_deadman_s` -> zero.

Real time, not a simulated clock: the world takes one 0.1 s step per 0.1 s of the host's monotonic clock,
paced by the node's loop, and every message is stamped with the world's clock mapped onto the host's (episode
start + simulated time), as a real sensor's hardware time is. Every other node then runs unchanged: their
freshness checks, deadman, heartbeats and rate limits use their own monotonic clocks, exactly as on the robot,
and a stalled node trips the very timeouts the sim profile exists to exercise instead of stalling the world.
A simulated clock would need every node to follow a clock topic and the world to wait for the slowest - a
different program from the one that drives the robot. The price is that a run depends on the machine's load:
when the loop falls behind, the world catches up at most `MAX_CATCH_UP_STEPS` steps per tick and drops the
rest (`SimTruth.slipped_steps`; the world's clock then lags the host's). Reproducible numbers come from
`sanav eval` (in-process, lockstep); the sim profile tests the stack.

Episodes: the node's options start one (`scenario`, or `$SANAV_SIM_SCENARIO` when set; `seed`, `episode`,
`autostart`); an `Episode` on `episode/request` with event "start" starts episode N with seed S in a scenario
(empty: the current one; a repeat of the running episode is ignored, so requests may be resent), "end" aborts
the running one. After an end the world holds still until the next start; its sensors keep streaming.

MuJoCo's renderer costs 20-80 ms a frame here, so colour and depth are rendered on a worker thread from a
snapshot of the world taken on the loop thread (a second `World` of the same scenario, placed at the snapshot):
range, odometry and stepping stay on time however long a frame takes.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Iterator, Mapping
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import cv2
import msgspec
import numpy as np

from drivers.sim_devices import wheel_travel
from robot.messages import (
    D435_DEPTH_SCALE_M,
    CameraInfo,
    Episode,
    Image,
    Odometry,
    PolicyDebug,
    Range,
    SimTruth,
    VelocityCommand,
)
from robot.platform import CONTROL_PERIOD_S, WHEEL_RADIUS_M, WHEEL_SEPARATION_M
from robot.runtime import Node, NodeContext
from robot.session import TypedPublisher, TypedSubscriber
from robot.topics import (
    CAMERA_COLOR,
    CAMERA_DEPTH,
    CAMERA_INFO,
    CMD_SAFE,
    DEBUG_SIM_WORLD,
    EPISODE,
    EPISODE_REQUEST,
    ODOM,
    RANGE_FRONT,
    SIM_TRUTH,
)
from safety.rules import DEFAULT_LIMITS
from sim.d435 import D435Config, apply_depth_model, check_frame_size, parse_frame_size
from sim.env import CrowdNavEnv
from sim.layout import Layout
from sim.scenarios import Scenario, ScenarioError, load_scenario
from sim.world import ULTRASONIC_HALF_ANGLE_DEG, ULTRASONIC_MAX_M, ULTRASONIC_MIN_M, World

log = logging.getLogger("sanav.sim_world")

WORLD_PERIOD_S = CONTROL_PERIOD_S
MAX_CATCH_UP_STEPS = 2
"""A late tick runs at most this many due world steps; further ones are dropped (the world slips)."""
ULTRASONIC_FOV_RAD = 2.0 * math.radians(ULTRASONIC_HALF_ANGLE_DEG)
CAMERA_FRAME = "camera_color_optical"
"""Both streams: depth is aligned to colour, so it is in the colour camera's frame."""
ODOM_FRAME = "odom"
RANGE_FRAME = "ultrasonic_front"
WORLD_FRAME = "world"
SCENARIO_ENV = "SANAV_SIM_SCENARIO"
"""When set, overrides the `scenario` option: how `sanav sim --scenario` reaches the world without a profile."""
SUPERVISOR_DECIDES_ENV = "SANAV_SIM_SUPERVISOR_DECIDES_SUCCESS"
CAMERA_SIZE_ENV = "SANAV_SIM_CAMERA"
"""WxH overriding the profile's camera size (`sanav bench stack --camera`)."""
_SENSOR_STREAM = 0x5E75
"""Mixed into the sensor noise seed so it never shares a stream with the env's own generator."""


class SimWorldOptions(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """`[nodes.sim_world]` of a profile; an unknown key is an error at start-up, not ignored."""

    scenario: str = "dynamic12"
    """A built-in scenario name or a scenario TOML path."""
    seed: int = 0
    episode: int = 0
    autostart: bool = True
    """Start `episode` with `seed` at once; otherwise wait for a request on episode/request."""
    end_on_true_success: bool = True
    """False: the world never ends an episode on its own 15 cm ground truth, so the robot drives on until
    the safety supervisor's sensors decide, as on the robot (`sanav sim` sets this; collisions and the
    timeout still end it, they are physical)."""
    width: int = 640
    height: int = 480
    camera_hz: float = 10.0
    """Colour + depth frames per second."""
    colour_backend: str = "prism"
    """"prism": colour painted from the analytic renderer (sim/prism_colour.py, ~5 ms for colour and depth at
    640x480); "mujoco": MuJoCo's renderer (20-80 ms a frame here, all of it between the frame's stamp and
    the policy)."""
    colour_thread: bool = False
    """Paint the analytic colour on a second thread while the loop's applies the depth model. Off: since the
    obstacle painting works on its pixels only, the two threads mostly wait for each other's GIL, and the
    stack's render stage was slower with the thread (`sanav bench stack`, three runs each way)."""
    info_period_s: float = 1.0
    rate_hz: float | None = None
    """The loop rate (default: `rates.ultrasonic_hz`, the fastest stream the world fakes)."""

    def __post_init__(self) -> None:
        check_frame_size(self.width, self.height)
        if not 0.0 < self.camera_hz <= 60.0:
            raise ValueError(f"camera_hz {self.camera_hz}: expected (0, 60]")
        if self.seed < 0 or self.episode < 0:
            raise ValueError("seed and episode must be >= 0")
        if self.colour_backend not in ("prism", "mujoco"):
            raise ValueError(f"colour_backend {self.colour_backend!r}: expected 'prism' or 'mujoco'")


# --- pure parts ----------------------------------------------------------------------------------------------


class StepPacer:
    """Real-time pacing of a fixed-step world: step k is due at `start + k * period` (monotonic seconds).

    `due(now)` says how many steps to run now, at most `max_catch_up`, and how many to drop: a world that
    raced through a backlog would jump its obstacles and the robot at once, which no sensor ever sees.
    """

    def __init__(self, period_s: float, max_catch_up: int = MAX_CATCH_UP_STEPS, tolerance_s: float = 0.005) -> None:
        if not period_s > 0.0 or max_catch_up < 1 or not 0.0 <= tolerance_s < period_s:
            raise ValueError("period must be > 0, max_catch_up >= 1 and 0 <= tolerance < period")
        self.period_s = period_s
        self.max_catch_up = max_catch_up
        self.tolerance_s = tolerance_s
        """A step due this little after `now` runs now: a loop tick that wakes a hair early must not slip a
        whole tick behind."""
        self.next_due_s = math.inf
        self.dropped = 0

    def restart(self, now_s: float) -> None:
        """World time 0 is `now_s`: the first step is due one period later."""
        self.next_due_s = now_s + self.period_s

    def due(self, now_s: float) -> tuple[int, int]:
        """(steps to run now, steps dropped now); the schedule moves past both."""
        now_s += self.tolerance_s
        if now_s < self.next_due_s:
            return 0, 0
        pending = math.floor((now_s - self.next_due_s) / self.period_s) + 1
        run = min(pending, self.max_catch_up)
        dropped = pending - run
        self.next_due_s += pending * self.period_s
        self.dropped += dropped
        return run, dropped


class NoisyOdometry:
    """Wheel odometry as the base reports it, from each step's true wheel rotation x (1 + N(0, noise)) per wheel.

    The rotation comes from the true pose change (`drivers.sim_devices.wheel_travel`), not from
    `World.wheel_speeds`: those are end-of-step speeds, and integrating them overstates every start and
    understates every stop. The odom frame is the robot's pose at the episode start.
    """

    def __init__(self, noise: float, rng: np.random.Generator | None) -> None:
        self.noise = noise
        self.rng = rng
        self.reset()

    def reset(self) -> None:
        self.x = self.y = self.yaw = 0.0
        self.v = self.w = 0.0
        self.wheels = (0.0, 0.0)

    def stop(self) -> None:
        """The robot stands (the world holds still): zero twist, the pose stays."""
        self.v = self.w = 0.0
        self.wheels = (0.0, 0.0)

    def update(self, before: np.ndarray, after: np.ndarray, dt: float) -> None:
        travel = wheel_travel(after[0] - before[0], after[1] - before[1], before[2], after[2])
        if self.rng is not None and self.noise > 0.0:
            travel = travel * (1.0 + self.rng.normal(0.0, self.noise, 2))
        left, right = (float(t) * WHEEL_RADIUS_M for t in travel)
        ds, d_yaw = (left + right) / 2.0, (right - left) / WHEEL_SEPARATION_M
        heading = self.yaw + d_yaw / 2.0
        self.x += ds * math.cos(heading)
        self.y += ds * math.sin(heading)
        self.yaw = math.remainder(self.yaw + d_yaw, 2.0 * math.pi)
        self.v, self.w = ds / dt, d_yaw / dt
        self.wheels = (float(travel[0]) / dt, float(travel[1]) / dt)

    def message(self, stamp_ns: int) -> Odometry:
        return Odometry(
            stamp_ns=stamp_ns, frame_id=ODOM_FRAME, x_m=self.x, y_m=self.y, yaw_rad=self.yaw, v_mps=self.v,
            w_radps=self.w, wheel_left_radps=self.wheels[0], wheel_right_radps=self.wheels[1],
        )


def range_message(reading_m: float | None, stamp_ns: int) -> Range:
    """A ranger reading as the driver publishes it; None ("no echo within range") is said explicitly."""
    if reading_m is None:
        return Range(stamp_ns=stamp_ns, frame_id=RANGE_FRAME, range_m=0.0, no_echo=True,
                     min_range_m=ULTRASONIC_MIN_M, max_range_m=ULTRASONIC_MAX_M, fov_rad=ULTRASONIC_FOV_RAD)
    return Range(stamp_ns=stamp_ns, frame_id=RANGE_FRAME, range_m=min(max(reading_m, 0.0), ULTRASONIC_MAX_M),
                 min_range_m=ULTRASONIC_MIN_M, max_range_m=ULTRASONIC_MAX_M, fov_rad=ULTRASONIC_FOV_RAD)


def camera_stream(world: World, camera: D435Config, rng: np.random.Generator, stamp_ns: int,
                  colour_backend: str = "prism", executor: Executor | None = None) -> Iterator[Image]:
    """The fake camera's colour, then its aligned z16 depth, of `world` as it stands, as the drivers publish them.

    A generator, so the caller can send the colour on before the depth model runs: the policy detects the
    target in it meanwhile, on the other core. With an `executor` (analytic colour only) the colour is
    instead painted on its thread while this one applies the depth model (both numpy passes that release the
    GIL), and both come when both are done. The random stream is the same either way."""
    if colour_backend == "prism":
        frame = world.camera_geometry(camera)
        if executor is not None:
            painting = executor.submit(world.paint_colour, camera, frame)
            depth = depth_to_z16(apply_depth_model(frame.depth, camera, rng))
            yield Image.from_array(painting.result(), "rgb8", stamp_ns=stamp_ns, frame_id=CAMERA_FRAME)
        else:
            rgb = world.paint_colour(camera, frame)
            yield Image.from_array(rgb, "rgb8", stamp_ns=stamp_ns, frame_id=CAMERA_FRAME)
            depth = depth_to_z16(apply_depth_model(frame.depth, camera, rng))
    else:
        yield Image.from_array(world.render_rgb(camera.width, camera.height), "rgb8", stamp_ns=stamp_ns,
                               frame_id=CAMERA_FRAME)
        clean, _label, _visible = world.depth_frame(camera, "prism")
        depth = depth_to_z16(apply_depth_model(clean, camera, rng))
    yield Image.from_array(depth, "z16", stamp_ns=stamp_ns, frame_id=CAMERA_FRAME)


def camera_images(world: World, camera: D435Config, rng: np.random.Generator, stamp_ns: int,
                  colour_backend: str = "prism", executor: Executor | None = None) -> tuple[Image, Image]:
    """(colour, depth) of `camera_stream`, for callers that want the frame whole."""
    colour, depth = camera_stream(world, camera, rng, stamp_ns, colour_backend, executor)
    return colour, depth


def camera_info(camera: D435Config, stamp_ns: int = 0) -> CameraInfo:
    """Intrinsics of the colour stream (and of the depth aligned to it): a pinhole with square pixels."""
    return CameraInfo(
        stamp_ns=stamp_ns, frame_id=CAMERA_FRAME, width=camera.width, height=camera.height, fx=camera.fx,
        fy=camera.fy, cx=camera.cx, cy=camera.cy, model="pinhole", min_z_m=camera.min_z_m, max_z_m=camera.max_z_m,
    )


def depth_to_z16(depth_m: np.ndarray) -> np.ndarray:
    """Metres (0 = no data) to the D435's z16 counts of 1 mm."""
    counts = np.rint(depth_m / D435_DEPTH_SCALE_M)
    return np.clip(counts, 0, np.iinfo(np.uint16).max).astype(np.uint16)


# --- the camera, off the loop thread -------------------------------------------------------------------------


@dataclass(frozen=True)
class WorldSnapshot:
    """What the camera needs of one world state; taken on the loop thread, rendered on the camera's."""

    scenario: Scenario
    max_obstacles: int
    robot_pose: np.ndarray
    target_xy: np.ndarray
    obstacle_xy: np.ndarray
    stamp_ns: int


class CameraWorker:
    """Renders colour (MuJoCo, EGL) and depth (prism renderer + D435 model) for the newest snapshot.

    It owns a second `World` of the snapshot's scenario, placed at each snapshot with `World.reset`, so it
    never touches the world the loop thread steps. A snapshot offered while a frame renders replaces the
    waiting one (counted in `replaced`): the camera always shows the newest state. Errors are counted and
    logged once; the thread goes on, and a camera that never renders shows as silent streams downstream.

    With the analytic colour path (a few ms a frame) it renders in the caller's thread instead
    (`synchronous`): a second thread would only add the wait for the GIL to the frame's latency.
    """

    def __init__(
        self,
        color: TypedPublisher,
        depth: TypedPublisher,
        info: TypedPublisher,
        camera: D435Config,
        info_period_s: float,
        rng: np.random.Generator,
        colour_backend: str = "prism",
        synchronous: bool | None = None,
        debug: TypedPublisher | None = None,
        colour_thread: bool = False,
    ) -> None:
        self.color, self.depth, self.info = color, depth, info
        self.debug = debug
        self._colour_pool = (ThreadPoolExecutor(1, thread_name_prefix="sim-colour")
                             if colour_thread and colour_backend == "prism" else None)
        self.camera = camera
        self.colour_backend = colour_backend
        self.synchronous = colour_backend == "prism" if synchronous is None else synchronous
        self._world: World | None = None
        self.info_period_s = info_period_s
        self.rng = rng
        self.frames = 0
        self.errors = 0
        self.replaced = 0
        self.render_s: deque[float] = deque(maxlen=100)
        self._slot: WorldSnapshot | None = None
        self._stop = False
        self._wake = threading.Condition()
        self._last_info_s = -math.inf
        self._thread = threading.Thread(target=self._run, name="sim-camera", daemon=True)

    def start(self) -> None:
        if not self.synchronous:
            self._thread.start()

    def offer(self, snapshot: WorldSnapshot) -> None:
        if self.synchronous:
            self._render_guarded(snapshot)
            return
        with self._wake:
            if self._slot is not None:
                self.replaced += 1
            self._slot = snapshot
            self._wake.notify()

    def stop(self, timeout_s: float = 3.0) -> None:
        with self._wake:
            self._stop = True
            self._wake.notify()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        if self.synchronous:
            self._close_world()
        if self._colour_pool is not None:
            self._colour_pool.shutdown(wait=True)

    def _next(self) -> WorldSnapshot | None:
        with self._wake:
            while self._slot is None and not self._stop:
                self._wake.wait()
            if self._stop:
                return None
            snapshot, self._slot = self._slot, None
            return snapshot

    def _run(self) -> None:
        try:
            while (snapshot := self._next()) is not None:
                self._render_guarded(snapshot)
        finally:
            self._close_world()

    def _render_guarded(self, snapshot: WorldSnapshot) -> None:
        try:
            world = self._world
            if world is None or world.scenario != snapshot.scenario or world.max_obstacles != snapshot.max_obstacles:
                self._close_world()
                world = self._world = World(snapshot.scenario, max_obstacles=snapshot.max_obstacles)
            self._render(world, snapshot)
        except Exception:
            self.errors += 1
            if self.errors == 1:
                log.exception("sim_world: camera frame failed (further failures are only counted)")

    def _close_world(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None

    def _render(self, world: World, snapshot: WorldSnapshot) -> None:
        started = time.monotonic()
        started_ns = time.time_ns()
        pose = snapshot.robot_pose
        layout = Layout(pose[:2].copy(), float(pose[2]), snapshot.target_xy, snapshot.obstacle_xy)
        if self.colour_backend == "prism":
            world.place(layout)  # analytic colour and depth read only the positions
        else:
            world.reset(layout)
        stamp = snapshot.stamp_ns
        put_s = 0.0
        sent_ns = []
        images = camera_stream(world, self.camera, self.rng, stamp, self.colour_backend, self._colour_pool)
        for image, publisher in zip(images, (self.color, self.depth), strict=True):
            made = time.monotonic()
            publisher.put(image)  # colour first: the policy's detector runs on it while the depth model does
            put_s += time.monotonic() - made
            sent_ns.append(time.time_ns())
        if started - self._last_info_s >= self.info_period_s:
            self.info.put(camera_info(self.camera, stamp))
            self._last_info_s = started
        self.frames += 1
        render_s = time.monotonic() - started
        self.render_s.append(render_s)
        if self.debug is not None:
            # The frame's age as it leaves the world (loop wake-up, physics, render, serialising): the part of
            # the stack's frame-to-base latency that the sim adds and a real camera's driver would replace.
            self.debug.put(PolicyDebug(stamp_ns=stamp, frame_id="sim_world", values={
                "render_ms": render_s * 1e3, "put_ms": put_s * 1e3, "start_lag_ms": (started_ns - stamp) / 1e6,
                "colour_lag_ms": (sent_ns[0] - stamp) / 1e6, "publish_lag_ms": (sent_ns[1] - stamp) / 1e6}))


# --- the node ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeKey:
    episode: int
    seed: int
    scenario: str


class SimWorldNode(Node):
    """The MuJoCo world as the robot's three drivers (camera, base, ranger), in real time."""

    name = "sim_world"
    rate_key = "ultrasonic_hz"

    def __init__(self, options: Mapping[str, Any] | None = None) -> None:
        super().__init__(options)
        if scenario := os.environ.get(SCENARIO_ENV):
            self.options["scenario"] = scenario
        if os.environ.get(SUPERVISOR_DECIDES_ENV) == "1":
            self.options["end_on_true_success"] = False
        if size := os.environ.get(CAMERA_SIZE_ENV):
            try:
                self.options["width"], self.options["height"] = parse_frame_size(size)
            except ValueError as exc:
                raise ValueError(f"${CAMERA_SIZE_ENV}: {exc}") from None
        try:
            self.config = msgspec.convert(self.options, SimWorldOptions)
        except msgspec.ValidationError as exc:
            raise ValueError(f"[nodes.sim_world]: {exc}") from None
        self.camera = D435Config(width=self.config.width, height=self.config.height)
        self.env: CrowdNavEnv | None = None
        self.episode: EpisodeKey | None = None
        self.running = False
        self.outcome: str | None = None
        self.pacer = StepPacer(WORLD_PERIOD_S)
        self.odometry = NoisyOdometry(0.0, None)
        self.requests_rejected = 0
        self._sensor_rng = np.random.default_rng([self.config.seed, _SENSOR_STREAM])
        self._command: tuple[float, float, float] | None = None
        """(v, w, monotonic arrival) of the latest decoded cmd/safe."""
        self._command_lock = threading.Lock()
        self._requests: deque[Episode] = deque(maxlen=32)
        self._epoch_ns = time.time_ns()
        self._camera_period_s = 1.0 / self.config.camera_hz
        self._next_camera_s = -math.inf
        self._deadman_s = 0.2
        self._camera: CameraWorker | None = None
        self._commands: TypedSubscriber | None = None
        self._autostart: Scenario | None = None
        self._tick_s = time.monotonic()
        self._slip_logged_s = -math.inf
        self._deferred: list[tuple[TypedPublisher, Any]] | None = None

    # -- lifecycle -----------------------------------------------------------------------------------------
    def setup(self, ctx: NodeContext) -> None:
        self._deadman_s = ctx.profile.timeouts.base_deadman_s
        # One OpenCV thread: a frame's few-ms work split over both cores only makes the other nodes wait.
        cv2.setNumThreads(1)
        self._odom = ctx.publisher(ODOM)
        self._range = ctx.publisher(RANGE_FRONT)
        self._truth = ctx.publisher(SIM_TRUTH)
        self._episodes = ctx.publisher(EPISODE)
        self._commands = ctx.subscribe(CMD_SAFE, self._on_command)
        ctx.subscribe(EPISODE_REQUEST, self._requests.append)
        self._camera = CameraWorker(
            ctx.publisher(CAMERA_COLOR), ctx.publisher(CAMERA_DEPTH), ctx.publisher(CAMERA_INFO), self.camera,
            self.config.info_period_s, np.random.default_rng([self.config.seed, _SENSOR_STREAM, 1]),
            self.config.colour_backend, debug=ctx.publisher(DEBUG_SIM_WORLD), colour_thread=self.config.colour_thread,
        )
        self._camera.start()
        if self.config.autostart:
            # A wrong scenario in the profile is a start-up error (exit 1), not a silent idle world. The
            # episode itself starts on the first tick, so world time 0 is when the loop runs.
            self._autostart = load_scenario(self.config.scenario)

    def step(self, ctx: NodeContext) -> None:
        now = time.monotonic()
        # World time 0 of an episode is this tick's slot on the loop's grid, so world steps fall on ticks.
        schedule = ctx.schedule
        self._tick_s = schedule.next_due_s - schedule.period_s if schedule is not None else now
        if self._autostart is not None:
            scenario, self._autostart = self._autostart, None
            self._start(EpisodeKey(self.config.episode, self.config.seed, self.config.scenario), scenario)
        while self._requests:
            self._handle_request(self._requests.popleft())
        if self.env is None:
            return
        steps, dropped = self.pacer.due(now)
        camera_due = now + self.pacer.tolerance_s >= self._next_camera_s and self._camera is not None
        # On a camera tick odometry and truth wait until the frame is out: they are not the frame's business,
        # and sent first they sit between its stamp and its render. The range goes first all the same.
        self._deferred = [] if camera_due else None
        if self.running:
            if dropped:
                self._epoch_ns += round(dropped * WORLD_PERIOD_S * 1e9)
                if now - self._slip_logged_s >= 5.0:
                    log.warning("sim_world: the loop fell behind real time: %d world step(s) dropped so far",
                                self.pacer.dropped)
                    self._slip_logged_s = now
            for _ in range(steps):
                self._step_world(now)
                if not self.running:
                    break
        elif steps:
            # The world holds still after an end; the base still reports a standing robot, truth still flows.
            self.odometry.stop()
            self._put(self._odom, self.odometry.message(self._state_stamp_ns()))
            self._publish_truth()
        self._range.put(range_message(self.env.world.ultrasonic_range(self._sensor_rng), self._state_stamp_ns()))
        if camera_due:
            self._camera.offer(self._snapshot())
            self._next_camera_s += self._camera_period_s
            if self._next_camera_s <= now:
                self._next_camera_s = now + self._camera_period_s
            deferred, self._deferred = self._deferred, None
            for publisher, message in deferred:
                publisher.put(message)
        if self.running and self.env.step_pending:
            # The env's own sensing (its policy observation, which nothing here reads) after the frame, so it
            # is not between the frame's stamp and its render; it keeps the env's random stream that of `step`.
            self.env.complete_step()

    def teardown(self, ctx: NodeContext) -> None:
        if self.running:
            self._end("aborted")
        if self._camera is not None:
            self._camera.stop()
        if self.env is not None:
            self.env.close()

    # -- inputs (zenoh threads) ----------------------------------------------------------------------------
    def _on_command(self, command: VelocityCommand) -> None:
        with self._command_lock:
            self._command = (command.v_mps, command.w_radps, time.monotonic())

    def fresh_command(self, now_s: float) -> tuple[float, float]:
        """The command the base would drive now: the latest cmd/safe, or zero past the deadman."""
        with self._command_lock:
            command = self._command
        if command is None or now_s - command[2] > self._deadman_s:
            return 0.0, 0.0
        return command[0], command[1]

    @property
    def commands_accepted(self) -> int:
        return 0 if self._commands is None else self._commands.decoder.accepted

    @property
    def commands_rejected(self) -> int:
        """cmd/safe payloads that failed to decode (wrong type, out of range, garbage): ignored."""
        return 0 if self._commands is None else self._commands.decoder.rejected_total

    # -- episodes ------------------------------------------------------------------------------------------
    def _handle_request(self, request: Episode) -> None:
        if request.event == "end":
            if self.running:
                self._end("aborted")
            return
        current = self.episode.scenario if self.episode is not None else self.config.scenario
        key = EpisodeKey(request.episode, request.seed, request.scenario or current)
        if self.running and key == self.episode:
            return  # a resent request for the episode that runs
        try:
            scenario = load_scenario(key.scenario)
        except ScenarioError as exc:
            self.requests_rejected += 1
            log.warning("sim_world: episode request refused: %s", exc)
            return
        if self.running:
            self._end("aborted")
        try:
            self._start(key, scenario)
        except Exception:  # e.g. a scenario whose obstacles cannot be placed: refuse it, keep the node
            self.requests_rejected += 1
            log.exception("sim_world: episode %d of %s could not start", key.episode, key.scenario)

    def _start(self, key: EpisodeKey, scenario: Scenario) -> None:
        if self.env is None or self.env.scenario != scenario:
            limits = DEFAULT_LIMITS if self.config.end_on_true_success else replace(DEFAULT_LIMITS, success_gap_m=-1.0)
            env = CrowdNavEnv(scenario=scenario, limits=limits)
            if self.env is not None:
                self.env.close()
            self.env = env
        self.env.reset(seed=key.seed)
        world = self.env.world
        self.odometry = NoisyOdometry(world.config.odometry_noise, np.random.default_rng([key.seed, _SENSOR_STREAM, 2]))
        self.episode, self.running, self.outcome = key, True, None
        start = min(self._tick_s, time.monotonic())
        self._epoch_ns = time.time_ns() - round((time.monotonic() - start) * 1e9)
        self.pacer.restart(start)
        self._next_camera_s = start  # a first frame at once, then in step with the world
        self._episodes.put(Episode(stamp_ns=self._epoch_ns, frame_id=WORLD_FRAME, event="start",
                                   episode=key.episode, seed=key.seed, scenario=key.scenario, elapsed_s=0.0))
        log.info("sim_world: episode %d (seed %d) of %s started", key.episode, key.seed, key.scenario)

    def _end(self, outcome: str) -> None:
        assert self.env is not None and self.episode is not None
        self.running, self.outcome = False, outcome
        key = self.episode
        # Through the deferral: the end keeps its place after the odometry and truth of the step that ended.
        self._put(self._episodes, Episode(
            stamp_ns=self._state_stamp_ns(), frame_id=WORLD_FRAME, event="end", episode=key.episode, seed=key.seed,
            scenario=key.scenario, outcome=outcome, elapsed_s=self.env.world.time_s))
        log.info("sim_world: episode %d ended: %s after %.1f s", key.episode, outcome, self.env.world.time_s)

    # -- the world -----------------------------------------------------------------------------------------
    def _state_stamp_ns(self) -> int:
        """Host time of the world's current state: the world's clock while it runs, now while it holds."""
        if self.running and self.env is not None:
            return self._epoch_ns + round(self.env.world.time_s * 1e9)
        return time.time_ns()

    def _step_world(self, now_s: float) -> None:
        assert self.env is not None
        world = self.env.world
        v, w = self.fresh_command(now_s)
        before = world.robot_pose
        if self.env.step_pending:
            self.env.complete_step()  # two steps in one tick (the loop fell behind): the first completes here
        outcome = self.env.advance(np.array([v, w], np.float32))
        self.odometry.update(before, world.robot_pose, WORLD_PERIOD_S)
        self._put(self._odom, self.odometry.message(self._state_stamp_ns()))
        if outcome is not None:
            self._end(outcome.value)
        self._publish_truth()

    def _put(self, publisher: TypedPublisher, message: Any) -> None:
        """Publish now, or after the camera frame on a camera tick (in the order the messages were made)."""
        if self._deferred is None:
            publisher.put(message)
        else:
            self._deferred.append((publisher, message))

    def _publish_truth(self) -> None:
        assert self.env is not None and self.episode is not None
        world = self.env.world
        gaps = world.gaps()
        x, y, yaw = (float(value) for value in world.robot_pose)
        v, _lateral, w = (float(value) for value in world.robot_twist)
        self._put(self._truth, SimTruth(
            stamp_ns=self._state_stamp_ns(), frame_id=WORLD_FRAME, episode=self.episode.episode,
            elapsed_s=world.time_s, robot_pose=(x, y, yaw), robot_twist=(v, w),
            target_xy=(float(world.target_xy[0]), float(world.target_xy[1])),
            obstacle_xy=tuple((float(ox), float(oy)) for ox, oy in world.obstacle_xy),
            obstacle_radius_m=float(world.obstacle_radius), target_gap_m=gaps.target,
            obstacle_gap_m=gaps.obstacle if math.isfinite(gaps.obstacle) else None, wall_gap_m=gaps.wall,
            outcome=self.outcome, commands_accepted=self.commands_accepted,
            commands_rejected=self.commands_rejected, slipped_steps=self.pacer.dropped,
        ))

    def _snapshot(self) -> WorldSnapshot:
        assert self.env is not None
        world = self.env.world
        return WorldSnapshot(
            scenario=world.scenario, max_obstacles=world.max_obstacles, robot_pose=world.robot_pose,
            target_xy=world.target_xy.copy(), obstacle_xy=world.obstacle_xy.copy(), stamp_ns=self._state_stamp_ns(),
        )
