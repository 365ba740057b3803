"""The live dashboard: what the robot sees, thinks and is allowed to do, logged to rerun.

One node subscribes to the camera, the detection, both commands, the supervisor's state, odometry, every
node's heartbeat, the policy's debug topic and (in simulation) the world's ground truth, and logs them to a
rerun recording (application id "sanav"):

- `camera/color` (JPEG) with the detection box, `camera/depth` in a colour map;
- `map/...`: a top-down map (robot footprint and heading, the camera's FOV wedge, obstacles or pedestrians,
  target, walls, trajectory) from ground truth (`map/truth`) and from wheel odometry (`map/odom`);
  world y points up, so positions are logged as (x, -y) in the image-like 2D view;
- `commands/{v,w}/{policy,safe}`: the policy's proposal against what the supervisor let through;
- `policy/attention`: the SAN's attention over its 20-step history; `policy/target_depth_m`;
- `safety/state` (a state timeline) and `safety/events` (transitions, with reasons), `events/episode`;
- `latency/...`: frame-to-command and per-stage times from the policy, transport times per topic;
  `health/<node>/...`: loop durations and overruns from the heartbeats.

Where it goes: `viewer = "web"` serves the recording over gRPC and rerun's web viewer over HTTP, both
bound to 127.0.0.1 only (rerun's own `serve_web_viewer` binds every interface, so the web viewer is
rerun's CLI started with `--bind 127.0.0.1`); `record = PATH.rrd` writes a file. Memory stays bounded: the
gRPC server keeps at most `server_memory_limit` for late viewers (oldest dropped first), images are
throttled (`image_hz`, `depth_hz`), JPEG-compressed and the depth subsampled, the file is written without
the growing footer manifest by default (`rerun rrd optimize` adds one afterwards), every buffer in this
process is a bounded deque, and with neither sink the recording is disabled rather than buffered.

The `log_*` functions take a `rerun.RecordingStream` and a message and only log: tests call them directly.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from robot.messages import (
    Episode,
    Heartbeat,
    Image,
    Odometry,
    PolicyDebug,
    SafetyState,
    Target,
    VelocityCommand,
)
from robot.platform import FOOTPRINT_RADIUS_M
from robot.runtime import Node, NodeContext, load_profile, run_node
from robot.session import LOOPBACK_HOST, TypedSubscriber
from robot.topics import (
    BY_SUFFIX,
    CAMERA_COLOR,
    CAMERA_DEPTH,
    CMD_POLICY,
    CMD_SAFE,
    DEBUG_POLICY,
    EPISODE,
    HEARTBEAT,
    ODOM,
    SAFETY_STATE,
    TARGET,
    Topic,
)

log = logging.getLogger("sanav.dashboard")

APPLICATION_ID = "sanav"
VIEWER_ENV = "SANAV_VIEWER"
RECORD_ENV = "SANAV_RECORD"
"""When set, these override the `viewer` and `record` options: how `sanav sim --viewer/--record` reach the node."""
TIMELINE = "time"
"""Source time of each message (its stamp), so frames, commands and states line up by when they happened."""

CAMERA_HFOV_RAD = math.radians(69.4)
TARGET_RADIUS_M = 0.1
PEDESTRIAN_MIN_RADIUS_M = 0.15
"""Without a scenario to ask, obstacles at least this wide are drawn as pedestrians (cylinders are 0.05 m)."""

SAFETY_COLOURS = {
    "idle": (150, 150, 150), "running": (60, 180, 75), "succeeded": (0, 130, 200),
    "failed_collision": (230, 25, 75), "failed_timeout": (245, 130, 48), "estop": (200, 0, 0),
    "fault": (145, 30, 180),
}
WARN_STATES = frozenset({"failed_collision", "failed_timeout", "estop", "fault"})

# Entity paths (one place, so the blueprint, the node and the tests agree).
COLOR = "camera/color"
DETECTION = "camera/color/detection"
DEPTH = "camera/depth"
MAP = "map"
TRUTH = "map/truth"
ODOM_MAP = "map/odom"
COMMANDS = "commands"
ATTENTION = "policy/attention"
TARGET_DEPTH = "policy/target_depth_m"
SAFETY = "safety/state"
SAFETY_EVENTS = "safety/events"
EPISODE_EVENTS = "events/episode"
POLICY_EVENTS = "events/policy"
LATENCY = "latency"
HEALTH = "health"


class DashboardOptions(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """`[nodes.dashboard]` in a profile (or `python -m robot.dashboard` flags)."""

    rate_hz: float | None = None
    """Logging loop rate (read by the runtime; default `rates.idle_hz`): small messages queue between ticks."""
    viewer: str = "none"
    """'none' or 'web' (rerun's web viewer served on 127.0.0.1)."""
    record: str = ""
    """Path of an .rrd file to record to ('' = none)."""
    web_port: int = 9090
    grpc_port: int = 9876
    server_memory_limit: str = "256MiB"
    """What the gRPC server keeps for viewers that connect late; the oldest data goes first."""
    record_footer: bool = False
    """Write the .rrd footer (a manifest that grows with every chunk: memory grows with the run's length)."""
    image_hz: float = 10.0
    depth_hz: float = 5.0
    depth_stride: int = 2
    """Log every n-th depth pixel per axis."""
    jpeg_quality: int = 75
    depth_max_m: float = 8.0
    trajectory_points: int = 600
    trajectory_hz: float = 2.0
    fov_range_m: float = 3.0
    inbox_size: int = 4096

    def __post_init__(self) -> None:
        if self.viewer not in ("none", "web"):
            raise ValueError(f"[nodes.dashboard] viewer {self.viewer!r}: expected 'none' or 'web'")
        for name in ("image_hz", "depth_hz", "trajectory_hz", "depth_max_m", "fov_range_m"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"[nodes.dashboard] {name} must be > 0")
        if self.depth_stride < 1 or self.trajectory_points < 2 or self.inbox_size < 16:
            raise ValueError("[nodes.dashboard] depth_stride >= 1, trajectory_points >= 2, inbox_size >= 16")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError("[nodes.dashboard] jpeg_quality must be in [1, 100]")
        for name in ("web_port", "grpc_port"):
            if not 1 <= getattr(self, name) <= 65535:
                raise ValueError(f"[nodes.dashboard] {name} must be a port number")


def parse_options(options: Mapping[str, Any]) -> DashboardOptions:
    try:
        return msgspec.convert(dict(options), DashboardOptions)
    except msgspec.ValidationError as exc:
        raise ValueError(f"[nodes.dashboard]: {exc}") from None


# --- layout --------------------------------------------------------------------------------------------------


def make_blueprint() -> rrb.Blueprint:
    """Camera and depth on the left, the map and the attention in the middle, time series on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=COLOR, name="RGB + detection"),
                rrb.Spatial2DView(origin=DEPTH, name="Depth"),
                rrb.TextLogView(origin="/", contents=[SAFETY_EVENTS, EPISODE_EVENTS, POLICY_EVENTS], name="Events"),
            ),
            rrb.Vertical(
                rrb.Spatial2DView(origin=MAP, name="Top-down map (x right, y up)"),
                rrb.BarChartView(origin=ATTENTION, name="SAN attention over the 20-step history (oldest left)"),
                rrb.StateTimelineView(origin=SAFETY, name="Safety state"),
                row_shares=[3, 1, 0.6],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"{COMMANDS}/v", name="v (m/s): policy vs safe"),
                rrb.TimeSeriesView(origin=f"{COMMANDS}/w", name="w (rad/s): policy vs safe"),
                rrb.TimeSeriesView(origin=TARGET_DEPTH, name="Target depth (m)"),
                rrb.TimeSeriesView(origin=LATENCY, name="Latencies (ms)"),
                rrb.TimeSeriesView(origin=HEALTH, name="Node loops (ms, overruns)"),
            ),
            column_shares=[2, 2, 2],
        ),
        collapse_panels=True,
    )


def log_static_styles(rec: rr.RecordingStream) -> None:
    """Series names and colours, state colours: logged once, static."""
    for axis in ("v", "w"):
        rec.log(f"{COMMANDS}/{axis}/policy", rr.SeriesLines(colors=[(255, 160, 0)], names=["policy"]), static=True)
        rec.log(f"{COMMANDS}/{axis}/safe", rr.SeriesLines(colors=[(30, 120, 255)], names=["safe"], widths=[2.0]),
                static=True)
    rec.log(SAFETY, rr.StateConfiguration(values=list(SAFETY_COLOURS), labels=list(SAFETY_COLOURS),
                                          colors=list(SAFETY_COLOURS.values())), static=True)


# --- pure-ish logging functions ------------------------------------------------------------------------------


def stamp_of(message: Any) -> int:
    """The message's source time, or its receive time when the source did not stamp it."""
    return int(message.stamp_ns or message.recv_ns or time.time_ns())


def set_stamp(rec: rr.RecordingStream, stamp_ns: int) -> None:
    rec.set_time(TIMELINE, timestamp=np.datetime64(int(stamp_ns), "ns"))


def log_color(rec: rr.RecordingStream, image: Image, jpeg_quality: int = 75) -> bool:
    """A colour frame as JPEG (a 640x480 frame: ~900 kB raw, ~40 kB compressed). False if not colour."""
    if image.encoding not in ("rgb8", "bgr8"):
        return False
    pixels = image.array()
    if image.encoding == "bgr8":
        pixels = pixels[..., ::-1]
    set_stamp(rec, stamp_of(image))
    rec.log(COLOR, rr.Image(np.ascontiguousarray(pixels)).compress(jpeg_quality=jpeg_quality))
    return True


def log_depth(rec: rr.RecordingStream, image: Image, stride: int = 2, max_m: float = 8.0) -> bool:
    """A depth frame in a colour map (turbo over 0..max_m), every `stride`-th pixel. False if not depth."""
    if image.encoding != "z16" or not image.depth_scale > 0.0:
        return False
    set_stamp(rec, stamp_of(image))
    counts = np.ascontiguousarray(image.array()[::stride, ::stride])
    rec.log(DEPTH, rr.DepthImage(counts, meter=1.0 / image.depth_scale, colormap="turbo",
                                 depth_range=(0.0, max_m / image.depth_scale)))
    return True


def log_target(rec: rr.RecordingStream, target: Target) -> None:
    """The detection box on the colour image (cleared when nothing is detected) and the target depth."""
    set_stamp(rec, stamp_of(target))
    if not target.visible:
        rec.log(DETECTION, rr.Clear(recursive=False))
        return
    depth = "no depth" if target.depth_m is None else f"{target.depth_m:.2f} m"
    rec.log(DETECTION, rr.Boxes2D(array=list(target.box_xyxy), array_format=rr.Box2DFormat.XYXY,
                                  labels=[f"{target.label or 'target'} {target.score:.2f}, {depth}"],
                                  colors=[(255, 220, 0)]))
    if target.depth_m is not None:
        rec.log(TARGET_DEPTH, rr.Scalars(target.depth_m))


def log_command(rec: rr.RecordingStream, command: VelocityCommand, which: str) -> None:
    """`which`: 'policy' (the proposal) or 'safe' (what the supervisor let through)."""
    set_stamp(rec, stamp_of(command))
    rec.log(f"{COMMANDS}/v/{which}", rr.Scalars(command.v_mps))
    rec.log(f"{COMMANDS}/w/{which}", rr.Scalars(command.w_radps))


POLICY_LATENCIES = ("latency_ms", "frame_age_ms", "transport_ms", "detect_ms", "observe_ms", "act_ms", "compute_ms")


def log_policy_debug(rec: rr.RecordingStream, debug: PolicyDebug) -> None:
    """SAN attention (when the policy has one) and the policy's timings."""
    set_stamp(rec, stamp_of(debug))
    if debug.attention:
        rec.log(ATTENTION, rr.BarChart(np.asarray(debug.attention, np.float32)))
    for key in POLICY_LATENCIES:
        if key in debug.values:
            rec.log(f"{LATENCY}/policy/{key.removesuffix('_ms')}", rr.Scalars(debug.values[key]))


def log_safety_state(rec: rr.RecordingStream, state: SafetyState, last_event_s: float = -math.inf,
                     last_state: str | None = None) -> float:
    """The state (on change) and every transition newer than `last_event_s`; returns the newest transition time."""
    set_stamp(rec, stamp_of(state))
    if state.state != last_state:
        rec.log(SAFETY, rr.StateChange(state=state.state))
    newest = last_event_s
    for transition in state.transitions:
        if transition.at_s <= last_event_s:
            continue
        newest = max(newest, transition.at_s)
        level = "WARN" if transition.to_state in WARN_STATES else "INFO"
        rec.log(SAFETY_EVENTS, rr.TextLog(f"{transition.from_state} -> {transition.to_state}: {transition.reason}",
                                          level=level))
    return newest


def log_episode(rec: rr.RecordingStream, episode: Episode) -> None:
    set_stamp(rec, stamp_of(episode))
    text = f"episode {episode.episode} {episode.event} ({episode.scenario}, seed {episode.seed})"
    if episode.outcome is not None:
        text += f": {episode.outcome}" + (f" after {episode.elapsed_s:.1f} s" if episode.elapsed_s is not None else "")
    level = "WARN" if episode.outcome not in (None, "success") else "INFO"
    rec.log(EPISODE_EVENTS, rr.TextLog(text, level=level))


def log_heartbeat(rec: rr.RecordingStream, beat: Heartbeat) -> None:
    set_stamp(rec, stamp_of(beat))
    rec.log(f"{HEALTH}/{beat.node}/loop_ms", rr.Scalars(beat.loop_duration_s * 1e3))
    rec.log(f"{HEALTH}/{beat.node}/overruns", rr.Scalars(float(beat.overruns)))


def log_transport_latency(rec: rr.RecordingStream, name: str, message: Any) -> None:
    """Source stamp to receipt here, in ms (one host clock): how late a topic arrives."""
    if message.stamp_ns > 0 and message.recv_ns > 0:
        set_stamp(rec, message.stamp_ns)
        rec.log(f"{LATENCY}/transport/{name}", rr.Scalars((message.recv_ns - message.stamp_ns) / 1e6))


def _map_xy(points: np.ndarray) -> np.ndarray:
    """World (x, y) -> the 2D view's (x, -y): the view's y axis points down, the world's up."""
    out = np.array(points, dtype=np.float32).reshape(-1, 2)
    out[:, 1] *= -1.0
    return out


def fov_wedge(pose: Iterable[float], hfov_rad: float = CAMERA_HFOV_RAD, range_m: float = 3.0) -> np.ndarray:
    """The camera's horizontal field of view as a closed triangle (world frame) from the robot's pose."""
    x, y, yaw = pose
    left, right = yaw + hfov_rad / 2.0, yaw - hfov_rad / 2.0
    return np.array([[x, y], [x + range_m * math.cos(left), y + range_m * math.sin(left)],
                     [x + range_m * math.cos(right), y + range_m * math.sin(right)], [x, y]])


def log_robot(rec: rr.RecordingStream, prefix: str, pose: Iterable[float], colour: tuple[int, int, int],
              fov_range_m: float = 3.0) -> None:
    """Footprint circle, heading arrow and FOV wedge of the robot at `pose` (x, y, yaw) under `prefix`."""
    x, y, yaw = (float(p) for p in pose)
    rec.log(f"{prefix}/robot", rr.Ellipses2D(centers=_map_xy([x, y]), half_sizes=[[FOOTPRINT_RADIUS_M] * 2],
                                             colors=[colour], line_radii=[0.01]))
    heading = _map_xy([math.cos(yaw), math.sin(yaw)]) * 0.25
    rec.log(f"{prefix}/heading", rr.Arrows2D(origins=_map_xy([x, y]), vectors=heading, colors=[colour]))
    rec.log(f"{prefix}/fov", rr.LineStrips2D([_map_xy(fov_wedge((x, y, yaw), range_m=fov_range_m))],
                                             colors=[(*colour, 120)], radii=[0.005]))


def log_truth(rec: rr.RecordingStream, truth: Any, pedestrians: bool | None = None, fov_range_m: float = 3.0) -> None:
    """Ground truth (`robot.messages.SimTruth`): robot, FOV, obstacles or pedestrians, target, gaps.

    `pedestrians`: whether the obstacles are pedestrians (from the scenario); None guesses from their size.
    """
    set_stamp(rec, stamp_of(truth))
    log_robot(rec, TRUTH, truth.robot_pose, (40, 200, 40), fov_range_m)
    obstacles = np.asarray(truth.obstacle_xy, dtype=np.float32).reshape(-1, 2)
    radius = float(truth.obstacle_radius_m)
    if pedestrians is None:
        pedestrians = radius >= PEDESTRIAN_MIN_RADIUS_M
    kind, colour = ("pedestrian", (200, 80, 220)) if pedestrians else ("obstacle", (230, 60, 60))
    rec.log(f"{TRUTH}/obstacles", rr.Ellipses2D(centers=_map_xy(obstacles), half_sizes=[[radius, radius]] * len(obstacles),
                                                colors=[colour], labels=[kind] * len(obstacles), line_radii=[0.01]))
    rec.log(f"{TRUTH}/target", rr.Ellipses2D(centers=_map_xy(truth.target_xy), half_sizes=[[TARGET_RADIUS_M] * 2],
                                             colors=[(255, 140, 0)], labels=["target"], line_radii=[0.015]))
    rec.log(f"{TRUTH}/gaps/target_m", rr.Scalars(float(truth.target_gap_m)))
    if truth.obstacle_gap_m is not None:
        rec.log(f"{TRUTH}/gaps/obstacle_m", rr.Scalars(float(truth.obstacle_gap_m)))


def log_walls(rec: rr.RecordingStream, walls: Iterable[Iterable[float]]) -> None:
    """Wall boxes (x_min, y_min, x_max, y_max[, height]) of the arena, world frame."""
    boxes = np.array([list(w)[:4] for w in walls], dtype=np.float32).reshape(-1, 4)
    mins = _map_xy(np.stack([boxes[:, 0], boxes[:, 3]], axis=1))  # the top-left corner in the view
    sizes = np.stack([boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]], axis=1)
    rec.log(f"{MAP}/walls", rr.Boxes2D(mins=mins, sizes=sizes, colors=[(90, 90, 90)]))


def log_trajectory(rec: rr.RecordingStream, prefix: str, points: Iterable[tuple[float, float]],
                   colour: tuple[int, int, int]) -> None:
    xy = np.asarray(list(points), dtype=np.float32).reshape(-1, 2)
    if len(xy) >= 2:
        rec.log(f"{prefix}/trajectory", rr.LineStrips2D([_map_xy(xy)], colors=[colour], radii=[0.008]))


def scenario_facts(name: str) -> tuple[bool | None, list[tuple[float, ...]]]:
    """(obstacles are pedestrians, wall boxes) of a named scenario; (None, []) when it cannot be loaded."""
    try:
        from sim.scenarios import load_scenario
        from sim.world import arena_walls

        scenario = load_scenario(name)
        return bool(scenario.pedestrian), [tuple(w) for w in arena_walls(scenario)]
    except Exception as exc:  # a user's scenario file on another machine, or no sim package: draw without
        log.debug("dashboard: scenario %r unavailable (%s)", name, exc)
        return None, []


# --- the stateful part: trajectories, throttles, event de-duplication ----------------------------------------


class DashboardLogger:
    """Routes messages to the log functions, keeping the little state they need (all of it bounded)."""

    def __init__(self, rec: rr.RecordingStream, options: DashboardOptions | None = None) -> None:
        self.rec = rec
        self.options = options or DashboardOptions()
        points = self.options.trajectory_points
        self.truth_trajectory: deque[tuple[float, float]] = deque(maxlen=points)
        self.odom_trajectory: deque[tuple[float, float]] = deque(maxlen=points)
        self._last_trajectory_s = {"truth": -math.inf, "odom": -math.inf}
        self._last_image_s = {"color": -math.inf, "depth": -math.inf}
        self._last_event_s = -math.inf
        self._last_state: str | None = None
        self._policy_text: str | None = None
        self._pedestrians: bool | None = None
        self.logged: dict[str, int] = {}
        log_static_styles(rec)

    def _count(self, name: str) -> None:
        self.logged[name] = self.logged.get(name, 0) + 1

    def image_due(self, kind: str, now_s: float) -> bool:
        """Throttle: whether a `kind` ('color' or 'depth') frame may be logged at `now_s` (monotonic)."""
        hz = self.options.image_hz if kind == "color" else self.options.depth_hz
        # 5 % slack, so a 10 Hz limit on a 10 Hz loop does not drop every other frame on jitter.
        return now_s - self._last_image_s[kind] >= 0.95 / hz

    def color(self, image: Image, now_s: float) -> None:
        if self.image_due("color", now_s) and log_color(self.rec, image, self.options.jpeg_quality):
            self._last_image_s["color"] = now_s
            self._count("color")
            log_transport_latency(self.rec, "camera_color", image)

    def depth(self, image: Image, now_s: float) -> None:
        if self.image_due("depth", now_s) and log_depth(self.rec, image, self.options.depth_stride,
                                                        self.options.depth_max_m):
            self._last_image_s["depth"] = now_s
            self._count("depth")
            log_transport_latency(self.rec, "camera_depth", image)

    def handle(self, suffix: str, message: Any, now_s: float | None = None) -> None:
        """Log one non-image message that arrived on topic `suffix` (`robot.topics` suffixes)."""
        now_s = time.monotonic() if now_s is None else now_s
        rec = self.rec
        if suffix == TARGET.suffix:
            log_target(rec, message)
        elif suffix == CMD_POLICY.suffix:
            log_command(rec, message, "policy")
            log_transport_latency(rec, "cmd_policy", message)
        elif suffix == CMD_SAFE.suffix:
            log_command(rec, message, "safe")
        elif suffix == DEBUG_POLICY.suffix:
            log_policy_debug(rec, message)
            # The policy's status, on change only: "publishing", or why it publishes no command.
            skipping = message.text.startswith("no command")
            status = message.text if skipping else "publishing commands"
            if status != self._policy_text:
                self._policy_text = status
                rec.log(POLICY_EVENTS, rr.TextLog(status, level="WARN" if skipping else "INFO"))
        elif suffix == SAFETY_STATE.suffix:
            self._last_event_s = log_safety_state(rec, message, self._last_event_s, self._last_state)
            self._last_state = message.state
        elif suffix == EPISODE.suffix:
            self.episode(message)
        elif suffix == HEARTBEAT.suffix:
            log_heartbeat(rec, message)
        elif suffix == ODOM.suffix:
            self.odometry(message, now_s)
        elif suffix == "sim/truth":
            self.truth(message, now_s)
        else:
            return
        self._count(suffix)

    def episode(self, episode: Episode) -> None:
        log_episode(self.rec, episode)
        if episode.event == "start":
            self.truth_trajectory.clear()
            self.odom_trajectory.clear()
            self._pedestrians, walls = scenario_facts(episode.scenario)
            if walls:
                set_stamp(self.rec, stamp_of(episode))
                log_walls(self.rec, walls)

    def odometry(self, odom: Odometry, now_s: float) -> None:
        set_stamp(self.rec, stamp_of(odom))
        log_robot(self.rec, ODOM_MAP, (odom.x_m, odom.y_m, odom.yaw_rad), (30, 120, 255), self.options.fov_range_m)
        self.odom_trajectory.append((odom.x_m, odom.y_m))
        log_transport_latency(self.rec, "odom", odom)
        if now_s - self._last_trajectory_s["odom"] >= 1.0 / self.options.trajectory_hz:
            self._last_trajectory_s["odom"] = now_s
            log_trajectory(self.rec, ODOM_MAP, self.odom_trajectory, (30, 120, 255))

    def truth(self, truth: Any, now_s: float) -> None:
        log_truth(self.rec, truth, self._pedestrians, self.options.fov_range_m)
        self.truth_trajectory.append((float(truth.robot_pose[0]), float(truth.robot_pose[1])))
        if now_s - self._last_trajectory_s["truth"] >= 1.0 / self.options.trajectory_hz:
            self._last_trajectory_s["truth"] = now_s
            log_trajectory(self.rec, TRUTH, self.truth_trajectory, (40, 200, 40))


# --- sinks ---------------------------------------------------------------------------------------------------


def rerun_cli() -> str:
    """The `rerun` executable installed with rerun-sdk (next to this Python), else whatever is on PATH."""
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.is_file() else "rerun"


class WebViewer:
    """rerun's web viewer (HTML + Wasm) in a child process, bound to 127.0.0.1, pointed at our gRPC server."""

    def __init__(self, grpc_url: str, web_port: int) -> None:
        self.url = f"http://{LOOPBACK_HOST}:{web_port}"
        self.process = subprocess.Popen(
            [rerun_cli(), "--serve-web", "--bind", LOOPBACK_HOST, "--web-viewer-port", str(web_port), grpc_url],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        self.grpc_url = grpc_url

    @property
    def browser_url(self) -> str:
        from urllib.parse import quote

        return f"{self.url}/?url={quote(self.grpc_url, safe='')}"

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the launcher and the viewer binary it started as its own child.

        The viewer stays in this node's process group (so killing the node's group, as `sanav sim` and
        systemd do, takes it too); stopping only the launcher would leave the binary running.
        """
        children = _descendants(self.process.pid)
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        for pid in children:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)


def _descendants(pid: int) -> list[int]:
    """Every process below `pid`, from /proc (no psutil needed)."""
    parents: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        parents.setdefault(ppid, []).append(int(entry.name))
    found, todo = [], [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def open_recording(options: DashboardOptions, recording_id: str | None = None,
                   blueprint: rrb.Blueprint | None = None) -> tuple[rr.RecordingStream, WebViewer | None]:
    """The recording with its sinks: gRPC server + web viewer on 127.0.0.1 and/or an .rrd file.

    With no sink the stream is disabled: an enabled stream without sinks buffers everything in memory.
    """
    sinks: list[Any] = []
    viewer = None
    if options.viewer == "web":
        server = rr.GrpcServerSink(bind_ip=LOOPBACK_HOST, port=options.grpc_port,
                                   server_memory_limit=options.server_memory_limit)
        sinks.append(server)
    if options.record:
        Path(options.record).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(options.record, write_footer=options.record_footer))
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or f"sanav-{uuid.uuid4().hex[:12]}",
                             default_enabled=bool(sinks))
    if not sinks:
        log.warning("dashboard: neither a viewer nor a recording was asked for; logging nothing")
        return rec, None
    rec.set_sinks(*sinks, default_blueprint=blueprint or make_blueprint())
    if options.viewer == "web":
        viewer = WebViewer(sinks[0].uri, options.web_port)
        log.info("dashboard: web viewer at %s", viewer.browser_url)
    if options.record:
        log.info("dashboard: recording to %s", options.record)
    return rec, viewer


# --- the node ------------------------------------------------------------------------------------------------


def truth_topic() -> Topic | None:
    """`sim/truth` when this build has it (the sim world publishes it; the real robot has no ground truth)."""
    return BY_SUFFIX.get("sim/truth")


class DashboardNode(Node):
    """Subscribes to everything the dashboard shows and logs it to rerun from its loop.

    Callbacks (zenoh's threads) only store: the newest colour and depth frame, and small messages in a
    bounded inbox (the oldest dropped, and counted, if the loop falls behind). The loop logs them.
    """

    name = "dashboard"
    rate_key = "idle_hz"

    def __init__(self, options: Mapping[str, Any] | None = None) -> None:
        super().__init__(options)
        for key, variable in (("viewer", VIEWER_ENV), ("record", RECORD_ENV)):
            if os.environ.get(variable):
                self.options[key] = os.environ[variable]
        self.settings = parse_options(self.options)
        self.inbox: deque[tuple[str, Any]] = deque(maxlen=self.settings.inbox_size)
        self.dropped = 0
        self._latest: dict[str, Image | None] = {"color": None, "depth": None}
        self._lock = threading.Lock()
        self.rec: rr.RecordingStream | None = None
        self.viewer: WebViewer | None = None
        self.logger: DashboardLogger | None = None
        self.subscribers: dict[str, TypedSubscriber] = {}

    def setup(self, ctx: NodeContext) -> None:
        self.rec, self.viewer = open_recording(self.settings, recording_id=f"{ctx.robot}-{uuid.uuid4().hex[:8]}")
        self.logger = DashboardLogger(self.rec, self.settings)
        self.subscribers["camera/color"] = ctx.subscribe(CAMERA_COLOR, lambda m: self._store("color", m))
        self.subscribers["camera/depth"] = ctx.subscribe(CAMERA_DEPTH, lambda m: self._store("depth", m))
        topics = [TARGET, CMD_POLICY, CMD_SAFE, DEBUG_POLICY, SAFETY_STATE, EPISODE, HEARTBEAT, ODOM]
        truth = truth_topic()
        if truth is not None:
            topics.append(truth)
        for topic in topics:
            self.subscribers[topic.suffix] = ctx.subscribe(topic, self._queue(topic.suffix))

    def _store(self, kind: str, image: Image) -> None:
        with self._lock:
            self._latest[kind] = image

    def _queue(self, suffix: str):
        def put(message: Any) -> None:
            with self._lock:
                if len(self.inbox) == self.inbox.maxlen:
                    self.dropped += 1
                self.inbox.append((suffix, message))
        return put

    def step(self, ctx: NodeContext) -> None:
        logger = self.logger
        assert logger is not None, "setup() first"
        with self._lock:
            items = list(self.inbox)
            self.inbox.clear()
            colour, depth = self._latest["color"], self._latest["depth"]
            self._latest = {"color": None, "depth": None}
        now = time.monotonic()
        for suffix, message in items:
            try:
                logger.handle(suffix, message, now)
            except Exception:  # one odd message must not stop the dashboard
                log.exception("dashboard: logging a %s message failed", suffix)
        if colour is not None:
            logger.color(colour, now)
        if depth is not None:
            logger.depth(depth, now)

    def teardown(self, ctx: NodeContext) -> None:
        if self.rec is not None:
            self.rec.flush(timeout_sec=5.0)
            self.rec.disconnect()
        if self.viewer is not None:
            self.viewer.stop()


def main(argv: list[str] | None = None) -> int:
    """`python -m robot.dashboard --profile sim [--viewer web] [--record FILE.rrd]`."""
    parser = argparse.ArgumentParser(description="sanav's rerun dashboard node")
    parser.add_argument("--profile", default="sim", help="sim, real, hil or a .toml path")
    parser.add_argument("--router", default=None, help="override the profile's router endpoint")
    parser.add_argument("--viewer", choices=("none", "web"), default=None)
    parser.add_argument("--record", default=None, help="record to this .rrd file")
    parser.add_argument("--web-port", type=int, default=None)
    parser.add_argument("--grpc-port", type=int, default=None)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    profile = load_profile(args.profile)
    if args.router is not None:
        profile = profile.with_router(args.router)
    options = profile.node_options("dashboard")
    for key, value in (("viewer", args.viewer), ("record", args.record), ("web_port", args.web_port),
                       ("grpc_port", args.grpc_port)):
        if value is not None:
            options[key] = value
    try:
        node = DashboardNode(options)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return run_node(node, profile)


if __name__ == "__main__":
    sys.exit(main())
