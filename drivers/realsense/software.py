"""A D435 made of a pyrealsense2 software_device, so the real driver runs without a camera (tests, hil).

`SoftwareD435` is the device: a "Stereo Module" with a z16 depth stream and an "RGB Camera" with an rgb8
stream, their intrinsics, depth units and the depth-to-colour extrinsics `rs.align` needs, and `feed` to
push one frame pair in with its frame number and timestamp. `SoftwareDeviceSource` is the `DeviceSource`
the driver asks for it; `unplug` / `plug` make it vanish and come back. `FrameFeeder` pushes frames at the
camera's rate from any `render(frame_number)`, and `mujoco_renderer` renders them from the simulator: colour
with MuJoCo's renderer, depth from the analytic renderer with the D435's wider depth field of view, so the
driver's alignment has real work to do.

Found out while building it (pyrealsense2 2.59): `software_device.add_to(context)` leaves the context only a
weak reference to a device-info nobody else holds, so the device never shows up in `query_devices()` and a
pipeline resolving by serial reports "No device connected". `pipeline.set_device(device)` works, which is
why the driver hands the pipeline its device rather than a serial.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pyrealsense2 as rs

from drivers.realsense.core import CameraSettings, Intrinsics, metres_to_z16

log = logging.getLogger("sanav.realsense.software")

D435_COLOR_HFOV_DEG = 69.4
D435_DEPTH_HFOV_DEG = 87.0
SOFTWARE_SERIAL = "SIM-D435"

FramePair = tuple[np.ndarray, np.ndarray]
"""(rgb8 pixels (h, w, 3), z16 pixels (h, w)) at the camera's resolution."""


def pinhole(width: int, height: int, hfov_deg: float) -> Intrinsics:
    """Square pixels, principal point at the image centre, in librealsense's pixel convention."""
    fx = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
    return Intrinsics(width, height, float(fx), float(fx), width / 2.0 - 0.5, height / 2.0 - 0.5)


def _rs_intrinsics(intrinsics: Intrinsics) -> rs.intrinsics:
    raw = rs.intrinsics()
    raw.width, raw.height = intrinsics.width, intrinsics.height
    raw.fx, raw.fy, raw.ppx, raw.ppy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    raw.model = rs.distortion.none
    raw.coeffs = [0.0] * 5
    return raw


class SoftwareD435:
    """A software_device shaped like a D435: depth and colour streams of one resolution and rate."""

    def __init__(
        self,
        width: int,
        height: int,
        fps: int,
        *,
        serial: str = SOFTWARE_SERIAL,
        color: Intrinsics | None = None,
        depth: Intrinsics | None = None,
        depth_units: float = 0.001,
        depth_to_color_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        domain: rs.timestamp_domain = rs.timestamp_domain.global_time,
    ):
        self.width, self.height, self.fps = width, height, fps
        self.serial = serial
        self.color_intrinsics = color or pinhole(width, height, D435_COLOR_HFOV_DEG)
        self.depth_intrinsics = depth or pinhole(width, height, D435_DEPTH_HFOV_DEG)
        self.depth_units = depth_units
        self.domain = domain
        self.frames_fed = 0
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.name, "Intel RealSense D435 (software device)")
        self.device.register_info(rs.camera_info.serial_number, serial)
        self.device.register_info(rs.camera_info.product_line, "D400")
        self._depth_sensor = self.device.add_sensor("Stereo Module")
        self._color_sensor = self.device.add_sensor("RGB Camera")
        self._depth_profile = self._add_stream(self._depth_sensor, rs.stream.depth, rs.format.z16, 2, 0,
                                               self.depth_intrinsics)
        self._color_profile = self._add_stream(self._color_sensor, rs.stream.color, rs.format.rgb8, 3, 1,
                                               self.color_intrinsics)
        self._depth_sensor.add_read_only_option(rs.option.depth_units, depth_units)
        extrinsics = rs.extrinsics()
        extrinsics.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        extrinsics.translation = list(depth_to_color_m)
        self._depth_profile.register_extrinsics_to(self._color_profile, extrinsics)
        # Pair frames by timestamp, as the D435's own depth/colour matcher does.
        self.device.create_matcher(rs.matchers.dlr_c)
        self._lock = threading.Lock()
        self.plugged = True
        """False once unplugged (`SoftwareDeviceSource.unplug`): a camera off the bus delivers nothing more."""

    def _add_stream(self, sensor: rs.software_sensor, kind: rs.stream, fmt: rs.format, bpp: int, uid: int,
                    intrinsics: Intrinsics) -> rs.video_stream_profile:
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid = kind, 0, uid
        stream.width, stream.height, stream.fps = self.width, self.height, self.fps
        stream.bpp, stream.fmt = bpp, fmt
        stream.intrinsics = _rs_intrinsics(intrinsics)
        return sensor.add_video_stream(stream).as_video_stream_profile()

    def feed(self, rgb: np.ndarray, z16: np.ndarray, frame_number: int, timestamp_ms: float | None = None,
             *, color: bool = True, depth: bool = True) -> None:
        """Push one frame of each stream (dropped silently, as by a camera, while nobody streams or unplugged)."""
        if rgb.shape != (self.height, self.width, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"colour must be uint8 {(self.height, self.width, 3)}, got {rgb.dtype} {rgb.shape}")
        if z16.shape != (self.height, self.width) or z16.dtype != np.uint16:
            raise ValueError(f"depth must be uint16 {(self.height, self.width)}, got {z16.dtype} {z16.shape}")
        stamp = time.time() * 1000.0 if timestamp_ms is None else timestamp_ms
        with self._lock:
            if not self.plugged:
                return
            if depth:
                self._push(self._depth_sensor, self._depth_profile, z16, 2, frame_number, stamp)
            if color:
                self._push(self._color_sensor, self._color_profile, rgb, 3, frame_number, stamp)
            self.frames_fed += 1

    def _push(self, sensor: rs.software_sensor, profile: rs.video_stream_profile, pixels: np.ndarray, bpp: int,
              frame_number: int, timestamp_ms: float) -> None:
        frame = rs.software_video_frame()
        frame.pixels = np.ascontiguousarray(pixels)
        frame.stride = self.width * bpp
        frame.bpp = bpp
        frame.frame_number = frame_number
        frame.timestamp = timestamp_ms
        frame.domain = self.domain
        frame.profile = profile
        if profile is self._depth_profile:
            frame.depth_units = self.depth_units
        sensor.on_video_frame(frame)


class SoftwareDeviceSource:
    """The driver's `DeviceSource` over at most one software camera, which tests unplug and plug back."""

    def __init__(self, camera: SoftwareD435 | None = None):
        self._camera = camera
        self._lock = threading.Lock()
        self.finds = 0

    @property
    def camera(self) -> SoftwareD435 | None:
        return self._camera

    def find(self, serial: str) -> rs.device | None:
        with self._lock:
            self.finds += 1
            camera = self._camera
        if camera is None or (serial and serial != camera.serial):
            return None
        return camera.device

    def plug(self, camera: SoftwareD435) -> None:
        with camera._lock:
            camera.plugged = True
        with self._lock:
            self._camera = camera

    def unplug(self) -> SoftwareD435 | None:
        """The camera vanishes: `find` no longer returns it, and from the moment this returns it delivers no
        frame, not even one a feeder was rendering for it (which on a loaded host can take longer than the
        driver's frame timeout, and would make the unplug look noticed late)."""
        with self._lock:
            camera, self._camera = self._camera, None
        if camera is not None:
            with camera._lock:  # a push in progress finishes first
                camera.plugged = False
        return camera


class FrameFeeder:
    """Feeds whatever camera is plugged into `source` at its frame rate, as its sensor would.

    Frame numbers follow the camera's schedule, not the renderer: a frame the renderer was too slow for is
    skipped, and shows up as a drop at the driver, like a real camera on a host that falls behind.
    """

    def __init__(self, source: SoftwareDeviceSource, render: Callable[[int], FramePair],
                 on_exit: Callable[[], None] | None = None):
        self.source = source
        self.render = render
        self.on_exit = on_exit
        """Runs on the feeder's thread when it ends: a renderer's GL context must be closed where it was made."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.errors = 0

    def start(self) -> FrameFeeder:
        self._thread = threading.Thread(target=self._run, name="realsense-feeder", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def _run(self) -> None:
        try:
            self._feed_until_stopped()
        finally:
            if self.on_exit is not None:
                self.on_exit()

    def _feed_until_stopped(self) -> None:
        current: SoftwareD435 | None = None
        started = 0.0
        try:
            self.render(0)  # a renderer's first frame sets it up (~0.4 s): not a frame the camera missed
        except Exception:
            log.exception("software camera: warm-up render failed")
        while not self._stop.is_set():
            camera = self.source.camera
            if camera is None:
                current = None
                self._stop.wait(0.01)
                continue
            if camera is not current:  # a newly plugged camera numbers its frames from 1
                current, started = camera, time.monotonic()
            period = 1.0 / camera.fps
            frame_number = int((time.monotonic() - started) / period) + 1
            try:
                exposure_ms = time.time() * 1000.0  # the frame's hardware time: when it was "taken"
                rgb, z16 = self.render(frame_number)
                camera.feed(rgb, z16, frame_number, exposure_ms)
            except Exception:
                self.errors += 1
                if self.errors == 1:
                    log.exception("software camera: rendering or feeding failed (further errors counted)")
            next_due = started + frame_number * period
            self._stop.wait(max(0.0, next_due - time.monotonic()))


def open_sim_world(scenario: str = "static4", seed: int = 0) -> Any:
    """The simulator's world after a reset: what the software camera looks at."""
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario=scenario)
    env.reset(seed=seed)
    return env.world


def mujoco_renderer(world: Any, camera: SoftwareD435) -> Callable[[int], FramePair]:
    """Frames of `world` for `camera`: MuJoCo colour at the colour HFOV, clean z-depth at the depth HFOV."""
    from sim.d435 import D435Config

    depth_hfov = 2.0 * np.degrees(np.arctan((camera.width / 2.0) / camera.depth_intrinsics.fx))
    depth_config = D435Config(width=camera.width, height=camera.height, hfov_deg=float(depth_hfov))

    def render(_frame_number: int) -> FramePair:
        rgb = world.render_rgb(camera.width, camera.height)
        depth_m, _labels, _visible = world.depth_frame(depth_config, "prism")
        return rgb, metres_to_z16(depth_m, camera.depth_units)

    return render


class SimulatedD435:
    """The hil profile's camera: a software D435 looking at a MuJoCo world, fed at its frame rate."""

    def __init__(self, settings: CameraSettings, scenario: str = "static4", seed: int = 0):
        self.world = open_sim_world(scenario, seed)
        self.camera = SoftwareD435(settings.width, settings.height, settings.fps,
                                   serial=settings.serial or SOFTWARE_SERIAL)
        self.source = SoftwareDeviceSource(self.camera)
        self.feeder = FrameFeeder(self.source, mujoco_renderer(self.world, self.camera), on_exit=self.world.close)

    def start(self) -> SimulatedD435:
        self.feeder.start()
        return self

    def stop(self) -> None:
        self.feeder.stop()
