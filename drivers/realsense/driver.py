"""pyrealsense2 shell around `CameraCore`: find the D435, stream depth and colour, align, survive unplugging.

One connection is one `rs.pipeline` with the chosen device set on it (`pipeline.set_device`), depth z16 and
colour rgb8 at the configured resolution and rate, and `rs.align` mapping depth into the colour view. The
device comes from an injectable `DeviceSource`: `UsbDeviceSource` on the robot, a software_device in tests
and the hil profile (`drivers.realsense.software`). The same pipeline code runs in both.

Reconnecting: when no frameset arrives within the core's wait budget (or librealsense raises), the pipeline
is stopped and dropped, and the source is asked for the device again every `reconnect_period_s` until it is
back. librealsense's own in-pipeline restart is not relied on: it only triggers for a device it knows was
invalidated, and cannot bring back a device that re-enumerated as a new handle.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
import pyrealsense2 as rs

from drivers.realsense.core import (
    CameraCore,
    CameraSettings,
    CameraStatus,
    CapturedFrames,
    DeviceDescription,
    Intrinsics,
    RawFrame,
    choose_device,
    distortion_model,
)
from robot.messages import CameraInfo

log = logging.getLogger("sanav.realsense")

Clock = Callable[[], float]
WallClockNs = Callable[[], int]


class DeviceSource(Protocol):
    """Where the driver gets its device: `find` returns it, or None while it is not there."""

    def find(self, serial: str) -> rs.device | None: ...


def describe(device: rs.device) -> DeviceDescription:
    def info(key: rs.camera_info) -> str:
        return device.get_info(key) if device.supports(key) else ""

    return DeviceDescription(serial=info(rs.camera_info.serial_number), name=info(rs.camera_info.name))


class UsbDeviceSource:
    """Cameras librealsense sees on USB, through one long-lived context (it tracks plug events)."""

    def __init__(self, context: rs.context | None = None):
        self.context = context or rs.context()

    def find(self, serial: str) -> rs.device | None:
        devices = list(self.context.query_devices())
        try:
            descriptions = [describe(device) for device in devices]
        except RuntimeError as exc:  # a device unplugged between the query and the question
            log.debug("device query failed: %s", exc)
            return None
        index = choose_device(descriptions, serial)
        return None if index is None else devices[index]


def intrinsics_of(profile: rs.video_stream_profile) -> Intrinsics:
    raw = profile.get_intrinsics()
    return Intrinsics(
        width=raw.width,
        height=raw.height,
        fx=raw.fx,
        fy=raw.fy,
        cx=raw.ppx,
        cy=raw.ppy,
        model=distortion_model(raw.model.name),
        coeffs=tuple(float(c) for c in raw.coeffs),
    )


def raw_frame(frame: rs.video_frame, arrival_ns: int) -> RawFrame:
    """Copy the pixels out: librealsense recycles a frame's memory once the frame is released."""
    return RawFrame(
        pixels=np.array(frame.get_data(), copy=True),
        frame_number=int(frame.get_frame_number()),
        timestamp_ms=float(frame.get_timestamp()),
        domain=frame.get_frame_timestamp_domain().name,
        arrival_ns=arrival_ns,
    )


class RealSenseDriver:
    """One camera: `spin_once` connects when needed and returns what the next frameset brought.

    Not thread-safe: one thread calls `spin_once` (or `run`); `status()` may be read from others.
    """

    def __init__(
        self,
        settings: CameraSettings,
        source: DeviceSource | None = None,
        *,
        clock: Clock = time.monotonic,
        wall_ns: WallClockNs = time.time_ns,
    ):
        self.settings = settings
        self.source: DeviceSource = source or UsbDeviceSource()
        self.clock = clock
        self.wall_ns = wall_ns
        self.core = CameraCore(settings)
        self.info: CameraInfo | None = None
        """The colour (= aligned depth) intrinsics of the current or last connection."""
        self._pipeline: rs.pipeline | None = None
        self._align: rs.align | None = None
        self._next_attempt_s = 0.0
        self._last_failure = ""
        self.callback_errors = 0

    @property
    def connected(self) -> bool:
        return self._pipeline is not None

    def connect(self) -> bool:
        """Find the device and start streaming; False (logged once per kind of failure) if it cannot."""
        device = self.source.find(self.settings.serial)
        if device is None:
            self._note_failure(f"no camera{' ' + self.settings.serial if self.settings.serial else ''} found")
            return False
        s = self.settings
        pipeline = rs.pipeline()
        config = rs.config()
        config.enable_stream(rs.stream.depth, s.width, s.height, rs.format.z16, s.fps)
        config.enable_stream(rs.stream.color, s.width, s.height, rs.format.rgb8, s.fps)
        try:
            serial = describe(device).serial
            pipeline.set_device(device)
            profile = pipeline.start(config)
            color_profile = profile.get_stream(rs.stream.color).as_video_stream_profile()
            intrinsics = intrinsics_of(color_profile)
        except RuntimeError as exc:
            self._note_failure(f"cannot start {s.width}x{s.height}@{s.fps} depth+colour: {exc}")
            with contextlib.suppress(RuntimeError):  # "stop() cannot be called before start()"
                pipeline.stop()
            return False
        self._pipeline = pipeline
        self._align = rs.align(rs.stream.color)
        self.info = self.core.on_connected(serial, intrinsics, self.clock())
        self._last_failure = ""
        log.info("realsense: streaming %s at %dx%d@%d (fx %.1f, ppx %.1f)", serial, s.width, s.height, s.fps,
                 intrinsics.fx, intrinsics.cx)
        return True

    def disconnect(self) -> None:
        """Stop streaming; the counters are updated before `connected` turns False (others poll it)."""
        pipeline = self._pipeline
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError as exc:  # stopping a vanished device raises; it is stopped either way
                log.debug("pipeline stop: %s", exc)
        self.core.on_disconnected()
        self._pipeline = self._align = None

    def read(self) -> CapturedFrames | None:
        """Wait for the next frameset (within the core's budget); None on a timeout, which disconnects."""
        pipeline, align = self._pipeline, self._align
        if pipeline is None or align is None:
            return None
        budget_ms = max(1, round(self.core.wait_budget_s(self.clock()) * 1000))
        try:
            arrived, frames = pipeline.try_wait_for_frames(budget_ms)
            if not arrived:
                self.core.on_timeout()
                self._lose(f"no frames for {budget_ms} ms")
                return None
            arrival_ns = self.wall_ns()
            aligned = align.process(frames)
            color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
            if not color or not depth:
                return None
            captured = self.core.on_frames(
                raw_frame(color, arrival_ns), raw_frame(depth, arrival_ns), depth.get_units(), self.clock()
            )
        except RuntimeError as exc:
            self.core.on_error()
            self._lose(f"librealsense: {exc}")
            return None
        return captured

    def spin_once(self) -> CapturedFrames | None:
        """Connect if it is time to try, else read one frameset; never raises for a missing camera."""
        if not self.connected:
            now = self.clock()
            if now < self._next_attempt_s:
                return None
            self._next_attempt_s = now + self.settings.reconnect_period_s
            if not self.connect():
                return None
        return self.read()

    def run(self, stop: threading.Event, on_frames: Callable[[CapturedFrames], None]) -> None:
        """Stream until `stop`: each frameset with something new goes to `on_frames`, on this thread."""
        try:
            while not stop.is_set():
                captured = self.spin_once()
                if captured is not None and (captured.color is not None or captured.depth is not None):
                    self._deliver(on_frames, captured)
                elif not self.connected:
                    stop.wait(min(self.settings.reconnect_period_s, max(0.0, self._next_attempt_s - self.clock())))
        finally:
            self.disconnect()

    def _deliver(self, on_frames: Callable[[CapturedFrames], None], captured: CapturedFrames) -> None:
        """A failing consumer must not stop the camera: logged once with its traceback, then counted."""
        try:
            on_frames(captured)
        except Exception:
            self.callback_errors += 1
            if self.callback_errors == 1:
                log.exception("realsense: frame consumer raised (further errors are only counted)")

    def status(self) -> CameraStatus:
        return self.core.status(self.clock())

    def _lose(self, reason: str) -> None:
        log.warning("realsense: camera %s lost (%s); reconnecting", self.core.serial or "?", reason)
        self.disconnect()
        self._next_attempt_s = self.clock() + self.settings.reconnect_period_s

    def _note_failure(self, reason: str) -> None:
        if reason != self._last_failure:
            log.warning("realsense: %s; retrying every %g s", reason, self.settings.reconnect_period_s)
            self._last_failure = reason
