"""The D435 driver's decisions, without I/O: frames to messages, timestamps, drops, freshness, device choice.

The pyrealsense2 shell (`driver.py`) hands this core plain numpy frames with their frame number, timestamp
and timestamp domain; the core decides what is new, what was dropped, what the frame's time is on the host
clock, and builds the `Image` / `CameraInfo` messages. Everything here runs without a camera or librealsense.

Conventions:
- Depth is aligned to colour (librealsense's `rs.align`), so both streams share the colour intrinsics and
  one `CameraInfo`; z16 pixels are counts of `depth_scale` metres, 0 = no data.
- Intrinsics follow librealsense (and ROS): the centre of pixel (i, j) is at (i, j), so a simulated camera
  whose ray through pixel i is (i + 0.5 - width / 2) / fx has ppx = width / 2 - 0.5.
- Frame numbers come from the camera. A gap means frames the camera made and we never saw (USB, a busy host):
  counted as dropped. A repeat (the pipeline re-serving the last frame of a stream) is not new. A backwards
  jump is a restart (reconnect, firmware reset), counted as such and not as drops.
"""

from __future__ import annotations

import collections
import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from robot.messages import MAX_IMAGE_SIDE, CameraInfo, Image

FRAME_ID = "d435_color_optical"
"""Both streams are in the colour camera's optical frame (depth is aligned to colour)."""


class TimestampDomain(enum.StrEnum):
    """librealsense's `rs2_timestamp_domain` names."""

    HARDWARE_CLOCK = "hardware_clock"
    """The camera's own clock (ms): mapped onto the host clock here."""
    SYSTEM_TIME = "system_time"
    """The host's clock when the frame arrived (ms since the epoch): no hardware time available."""
    GLOBAL_TIME = "global_time"
    """The hardware clock already mapped onto the host clock by librealsense (the D435's default)."""


# --- settings ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraSettings:
    """What `[nodes.realsense]` configures about the camera; `from_options` refuses unknown keys."""

    serial: str = ""
    """Serial number of the camera to use; empty: the first one found."""
    width: int = 848
    height: int = 480
    fps: int = 30
    frame_timeout_s: float = 1.0
    """No new frameset this long while streaming: the device is treated as gone and reopened."""
    start_timeout_s: float = 5.0
    """The first frameset after a (re)start may take this long (a real D435 needs about a second)."""
    reconnect_period_s: float = 0.5
    """How often to look for the device again while it is missing."""
    min_z_m: float = 0.17
    """MinZ of the depth stream: about 0.17 m at 848x480, 0.28 m at 1280x720 (the camera reports 0 nearer)."""
    max_z_m: float = 8.0
    """The farthest depth consumers should trust (the simulator's D435 model uses the same)."""
    frame_id: str = FRAME_ID

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            if not 1 <= getattr(self, name) <= MAX_IMAGE_SIDE:
                raise ValueError(f"{name} must be in [1, {MAX_IMAGE_SIDE}], got {getattr(self, name)}")
        if not 1 <= self.fps <= 300:
            raise ValueError(f"fps must be in [1, 300], got {self.fps}")
        for name in ("frame_timeout_s", "start_timeout_s", "reconnect_period_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.min_z_m < self.max_z_m:
            raise ValueError(f"need 0 <= min_z_m < max_z_m, got {self.min_z_m}, {self.max_z_m}")

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> CameraSettings:
        """Settings from profile options, with each value converted to the field's type."""
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(options) - set(known))
        if unknown:
            raise ValueError(f"unknown realsense option(s) {unknown}; known: {sorted(known)}")
        converters = {"str": str, "int": int, "float": float}
        values = {name: converters[str(known[name].type)](value) for name, value in options.items()}
        return cls(**values)

    @property
    def period_s(self) -> float:
        return 1.0 / self.fps


# --- intrinsics ----------------------------------------------------------------------------------------------


def distortion_model(rs_name: str) -> str:
    """`CameraInfo.model` for a librealsense distortion name ('none' is a plain pinhole)."""
    return "pinhole" if rs_name == "none" else rs_name


@dataclass(frozen=True)
class Intrinsics:
    """One stream's pinhole model in librealsense's convention (pixel centres on integer coordinates)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "pinhole"
    coeffs: tuple[float, ...] = ()

    def camera_info(self, settings: CameraSettings) -> CameraInfo:
        """The `camera/info` message: these intrinsics and the depth band consumers may trust."""
        return CameraInfo(
            frame_id=settings.frame_id,
            width=self.width,
            height=self.height,
            fx=float(self.fx),
            fy=float(self.fy),
            cx=float(self.cx),
            cy=float(self.cy),
            model=self.model,
            coeffs=tuple(float(c) for c in self.coeffs),
            min_z_m=settings.min_z_m,
            max_z_m=settings.max_z_m,
        )


# --- device choice -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DeviceDescription:
    serial: str
    name: str = ""


def choose_device(devices: Sequence[DeviceDescription], serial: str) -> int | None:
    """Index of the device to open: the one with `serial`, or the first one when no serial is configured."""
    if not serial:
        return 0 if devices else None
    for index, device in enumerate(devices):
        if device.serial == serial:
            return index
    return None


# --- timestamps ----------------------------------------------------------------------------------------------


def ms_to_ns(timestamp_ms: float) -> int:
    """Milliseconds as integer nanoseconds, at the microsecond the D435 stamps with (float64 ms since the
    epoch holds about 0.2 us, so finer digits would be noise)."""
    return round(timestamp_ms * 1000.0) * 1000


class HostClockMapper:
    """Puts a frame's timestamp on the host's realtime clock without losing the hardware timing.

    Host-clock domains (global_time, system_time) pass through. For the camera's own clock the offset is
    the smallest (arrival - hardware time) over the last `window_s` of frames: transport delay only ever adds
    to that difference, so its minimum is the best estimate, and the window lets the offset follow the two
    clocks' drift. Stamps keep the hardware spacing between frames, whatever the arrival jitter. A hardware
    clock that runs backwards (camera reset, 32-bit microsecond wrap after 71 minutes) starts a new estimate.
    """

    def __init__(self, window_s: float = 10.0):
        self.window_ns = round(window_s * 1e9)
        self._offsets: collections.deque[tuple[int, int]] = collections.deque()
        """(hardware ns, arrival - hardware ns), offsets increasing from front to back: a monotonic queue."""
        self._last_hardware_ns: int | None = None
        self.resets = 0

    def reset(self) -> None:
        self._offsets.clear()
        self._last_hardware_ns = None

    def to_host_ns(self, timestamp_ms: float, domain: str, arrival_ns: int) -> int:
        stamp_ns = ms_to_ns(timestamp_ms)
        if domain != TimestampDomain.HARDWARE_CLOCK:
            return stamp_ns
        if self._last_hardware_ns is not None and stamp_ns < self._last_hardware_ns:
            self.resets += 1
            self.reset()
        self._last_hardware_ns = stamp_ns
        offset = arrival_ns - stamp_ns
        while self._offsets and self._offsets[-1][1] >= offset:
            self._offsets.pop()
        self._offsets.append((stamp_ns, offset))
        while self._offsets[0][0] < stamp_ns - self.window_ns:
            self._offsets.popleft()
        return stamp_ns + self._offsets[0][1]


# --- frame numbers -------------------------------------------------------------------------------------------


class Verdict(enum.Enum):
    NEW = "new"
    REPEAT = "repeat"
    RESTART = "restart"
    """A new frame whose number went backwards: the camera's numbering started over."""


@dataclass
class StreamCounters:
    frames: int = 0
    """New frames seen."""
    dropped: int = 0
    """Frame numbers skipped between new frames."""
    repeats: int = 0
    restarts: int = 0


class FrameNumberTracker:
    """Classifies one stream's frame numbers and counts drops by the gaps between them."""

    def __init__(self) -> None:
        self.counters = StreamCounters()
        self.last: int | None = None

    def forget(self) -> None:
        """After a reconnect numbering may start anywhere: the next frame is new, whatever its number."""
        self.last = None

    def observe(self, frame_number: int) -> Verdict:
        last = self.last
        if last is not None and frame_number == last:
            self.counters.repeats += 1
            return Verdict.REPEAT
        self.last = frame_number
        self.counters.frames += 1
        if last is None:
            return Verdict.NEW
        if frame_number < last:
            self.counters.restarts += 1
            return Verdict.RESTART
        self.counters.dropped += frame_number - last - 1
        return Verdict.NEW


# --- frames to messages --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RawFrame:
    """One frame as the shell read it: pixels it owns, and what librealsense said about them."""

    pixels: np.ndarray
    frame_number: int
    timestamp_ms: float
    domain: str
    arrival_ns: int
    """Host realtime clock (ns since the epoch) when the driver got the frameset."""


@dataclass(frozen=True)
class CapturedFrames:
    """What one frameset yields: the new colour and/or depth message (None where the stream repeated)."""

    color: Image | None
    depth: Image | None
    color_frame_number: int
    depth_frame_number: int


def metres_to_z16(depth_m: np.ndarray, depth_scale: float = 0.001) -> np.ndarray:
    """Depth in metres as the D435's z16: counts of `depth_scale` m; 0 for no data (inf, NaN, <= 0, too far)."""
    counts = np.asarray(depth_m, dtype=np.float64) / depth_scale
    valid = np.isfinite(counts) & (counts >= 0.5) & (counts < 65535.5)
    out = np.zeros(counts.shape, dtype=np.uint16)
    out[valid] = np.rint(counts[valid]).astype(np.uint16)
    return out


def clean_depth_scale(units: float) -> float:
    """librealsense reports depth units as float32 (0.001 reads 0.0010000000475): keep its 6 digits."""
    return float(f"{units:.6g}")


@dataclass
class CameraCounters:
    framesets: int = 0
    color: StreamCounters = field(default_factory=StreamCounters)
    depth: StreamCounters = field(default_factory=StreamCounters)
    connects: int = 0
    disconnects: int = 0
    timeouts: int = 0
    errors: int = 0
    """librealsense calls that raised while streaming."""


@dataclass(frozen=True)
class CameraStatus:
    connected: bool
    serial: str
    age_s: float
    """Since the last new frame (host monotonic clock); inf if none since start."""
    fresh: bool
    counters: CameraCounters


class CameraCore:
    """State of one camera across connections: numbering, clock mapping, freshness and counters.

    `now_s` arguments are a monotonic clock (freshness); frame arrival times are realtime ns (stamps).
    """

    def __init__(self, settings: CameraSettings):
        self.settings = settings
        self._color = FrameNumberTracker()
        self._depth = FrameNumberTracker()
        self.counters = CameraCounters(color=self._color.counters, depth=self._depth.counters)
        self._color_clock = HostClockMapper()
        self._depth_clock = HostClockMapper()
        self.connected = False
        self.serial = ""
        self.intrinsics: Intrinsics | None = None
        self._last_new_s: float | None = None
        self._connected_s: float | None = None

    def on_connected(self, serial: str, intrinsics: Intrinsics, now_s: float) -> CameraInfo:
        """A stream started: numbering and clock offsets start over; returns the info to publish."""
        self.connected = True
        self.serial = serial
        self.intrinsics = intrinsics
        self.counters.connects += 1
        self._connected_s = now_s
        for tracker in (self._color, self._depth):
            tracker.forget()
        for mapper in (self._color_clock, self._depth_clock):
            mapper.reset()
        return self.camera_info()

    def on_disconnected(self) -> None:
        if self.connected:
            self.counters.disconnects += 1
        self.connected = False
        self._connected_s = None

    def camera_info(self) -> CameraInfo:
        if self.intrinsics is None:
            raise RuntimeError("no intrinsics before the first connection")
        return self.intrinsics.camera_info(self.settings)

    def wait_budget_s(self, now_s: float) -> float:
        """How long the shell may wait for the next frameset before the device counts as gone."""
        waiting_for_first = self._last_new_s is None or (
            self._connected_s is not None and self._last_new_s < self._connected_s
        )
        return self.settings.start_timeout_s if waiting_for_first else self.settings.frame_timeout_s

    def on_timeout(self) -> None:
        self.counters.timeouts += 1

    def on_error(self) -> None:
        self.counters.errors += 1

    def on_frames(self, color: RawFrame, depth: RawFrame, depth_scale: float, now_s: float) -> CapturedFrames:
        """One aligned frameset: the messages for the streams that have a new frame in it."""
        self.counters.framesets += 1
        color_message = depth_message = None
        if self._color.observe(color.frame_number) is not Verdict.REPEAT:
            stamp = self._color_clock.to_host_ns(color.timestamp_ms, color.domain, color.arrival_ns)
            color_message = Image.from_array(color.pixels, "rgb8", stamp_ns=stamp, frame_id=self.settings.frame_id)
        if self._depth.observe(depth.frame_number) is not Verdict.REPEAT:
            stamp = self._depth_clock.to_host_ns(depth.timestamp_ms, depth.domain, depth.arrival_ns)
            depth_message = Image.from_array(
                depth.pixels, "z16", stamp_ns=stamp, frame_id=self.settings.frame_id,
                depth_scale=clean_depth_scale(depth_scale),
            )
        if color_message is not None or depth_message is not None:
            self._last_new_s = now_s
        return CapturedFrames(color_message, depth_message, color.frame_number, depth.frame_number)

    def age_s(self, now_s: float) -> float:
        return math.inf if self._last_new_s is None else now_s - self._last_new_s

    def status(self, now_s: float) -> CameraStatus:
        age = self.age_s(now_s)
        return CameraStatus(
            connected=self.connected,
            serial=self.serial,
            age_s=age,
            fresh=self.connected and age <= self.settings.frame_timeout_s,
            counters=self.counters,
        )
