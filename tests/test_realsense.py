"""The D435 driver against a pyrealsense2 software_device fed with MuJoCo frames (no camera needed).

The device is librealsense's own software_device, streamed through the same `rs.pipeline` + `rs.align`
code the robot runs; only the `DeviceSource` differs. Frames come from the simulator: colour from MuJoCo's
renderer at the D435's colour HFOV (69.4 deg), depth from the analytic renderer at the wider depth HFOV
(87 deg), so `rs.align` really reprojects. Tolerances:
- aligned depth against depth rendered directly at the colour intrinsics: at least 95 % of the pixels valid
  in both within 2 cm + 2 % (nearest-pixel reprojection of a coarser depth grid; misses sit on edges);
- timestamps: exact to the microsecond librealsense keeps;
- unplug: noticed within the frame timeout (0.3 s) plus 0.5 s for a loaded two-core CI machine.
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
import pyrealsense2 as rs
import pytest

from drivers.realsense.core import (
    CameraCore,
    CameraSettings,
    CapturedFrames,
    DeviceDescription,
    FrameNumberTracker,
    HostClockMapper,
    Intrinsics,
    RawFrame,
    Verdict,
    choose_device,
    metres_to_z16,
    ms_to_ns,
)
from drivers.realsense.driver import RealSenseDriver, UsbDeviceSource
from drivers.realsense.node import NODE_OPTIONS
from drivers.realsense.software import (
    FrameFeeder,
    SoftwareD435,
    SoftwareDeviceSource,
    mujoco_renderer,
    open_sim_world,
)
from robot.messages import CameraInfo, Image, decode, encode
from robot.runtime import load_profile
from robot.session import open_client, router_in_process, subscribe
from robot.topics import CAMERA_COLOR, CAMERA_DEPTH, CAMERA_INFO
from sim.d435 import D435Config

pytestmark = pytest.mark.hil

REPO = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT, FPS = 424, 240, 30
"""A real D435 mode for both streams, smaller than the robot's 848x480 so rendering stays cheap."""
FRAME_TIMEOUT_S = 0.3
NOTICE_SLACK_S = 0.5


def wait_until(condition: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


def settings(**overrides: object) -> CameraSettings:
    values: dict[str, object] = {"width": WIDTH, "height": HEIGHT, "fps": FPS, "frame_timeout_s": FRAME_TIMEOUT_S,
                                 "start_timeout_s": 1.0, "reconnect_period_s": 0.05}
    values.update(overrides)
    return CameraSettings(**values)  # type: ignore[arg-type]


# --- the pure core -------------------------------------------------------------------------------------------


def test_frame_numbers_gaps_are_drops_repeats_are_not_new_and_backwards_is_a_restart() -> None:
    tracker = FrameNumberTracker()
    verdicts = [tracker.observe(n) for n in (10, 11, 13, 13, 17, 2, 3)]
    assert verdicts == [Verdict.NEW, Verdict.NEW, Verdict.NEW, Verdict.REPEAT, Verdict.NEW, Verdict.RESTART,
                        Verdict.NEW]
    c = tracker.counters
    assert (c.frames, c.dropped, c.repeats, c.restarts) == (6, 1 + 3, 1, 1)
    tracker.forget()  # a reconnect: numbering may start anywhere, and that is neither a drop nor a restart
    assert tracker.observe(500) is Verdict.NEW and tracker.counters.dropped == 4


def test_hardware_clock_keeps_the_camera_spacing_and_takes_the_smallest_delay() -> None:
    mapper = HostClockMapper(window_s=1.0)
    host0 = 1_700_000_000_000_000_000
    delays_ms = [9.0, 4.0, 12.0, 5.0, 30.0, 4.5]  # transport delay of each frame: only ever adds
    stamps = []
    for k, delay in enumerate(delays_ms):
        hardware_ms = 5000.0 + k * 33.333
        arrival = host0 + ms_to_ns(k * 33.333 + delay)
        stamps.append(mapper.to_host_ns(hardware_ms, "hardware_clock", arrival))
    # From the second frame on the offset is the 4 ms frame's: stamps are hardware time + a constant.
    spacing = [b - a for a, b in zip(stamps[1:], stamps[2:], strict=False)]
    assert spacing == [ms_to_ns(5000.0 + (k + 1) * 33.333) - ms_to_ns(5000.0 + k * 33.333) for k in range(1, 5)]
    assert stamps[-1] == host0 + ms_to_ns(5 * 33.333 + 4.0)
    # Host-clock domains pass through untouched; a hardware clock going backwards starts over.
    assert mapper.to_host_ns(1_700_000_000_123.456, "global_time", 0) == 1_700_000_000_123_456_000
    assert mapper.to_host_ns(10.0, "hardware_clock", host0 + ms_to_ns(500.0)) == host0 + ms_to_ns(500.0)
    assert mapper.resets == 1


def test_metres_to_z16_uses_zero_for_no_data() -> None:
    depth = np.array([[np.inf, np.nan, -1.0, 0.0], [0.0004, 1.2346, 65.5, 70.0]])
    assert metres_to_z16(depth).tolist() == [[0, 0, 0, 0], [0, 1235, 65500, 0]]
    assert metres_to_z16(np.array([1.0]), 0.0001).tolist() == [10000]


def test_settings_are_strict_and_typed() -> None:
    parsed = CameraSettings.from_options({"serial": 123, "width": "424", "height": 240, "fps": 15})
    assert (parsed.serial, parsed.width, parsed.fps) == ("123", 424, 15)
    assert CameraSettings().width == 848 and CameraSettings().height == 480 and CameraSettings().fps == 30
    with pytest.raises(ValueError, match="unknown realsense option"):
        CameraSettings.from_options({"widht": 424})
    for bad in ({"fps": 0}, {"width": 0}, {"frame_timeout_s": 0.0}, {"min_z_m": 9.0}):
        with pytest.raises(ValueError):
            CameraSettings(**bad)  # type: ignore[arg-type]


def test_device_choice_by_serial() -> None:
    devices = [DeviceDescription("111", "D435"), DeviceDescription("222", "D435")]
    assert choose_device(devices, "222") == 1
    assert choose_device(devices, "") == 0
    assert choose_device(devices, "333") is None
    assert choose_device([], "") is None


def test_core_builds_valid_messages_and_judges_freshness() -> None:
    core = CameraCore(settings())
    info = core.on_connected("111", Intrinsics(WIDTH, HEIGHT, 300.0, 300.0, 211.5, 119.5), now_s=0.0)
    assert decode(encode(info), CameraInfo).fx == 300.0, "a valid message"
    assert core.wait_budget_s(0.0) == 1.0, "the first frameset may take the start timeout"
    rgb = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    z16 = np.full((HEIGHT, WIDTH), 1500, np.uint16)
    captured = core.on_frames(RawFrame(rgb, 7, 1000.0, "global_time", 0), RawFrame(z16, 7, 1000.0, "global_time", 0),
                              0.0010000000474974513, now_s=1.0)
    assert captured.color is not None and captured.depth is not None
    assert captured.depth.depth_scale == 0.001 and captured.depth.stamp_ns == 1_000_000_000
    assert float(captured.depth.depth_m()[0, 0]) == pytest.approx(1.5)
    assert core.wait_budget_s(1.0) == FRAME_TIMEOUT_S
    assert core.status(0.99 + FRAME_TIMEOUT_S).fresh and not core.status(1.01 + FRAME_TIMEOUT_S).fresh
    again = core.on_frames(RawFrame(rgb, 7, 1000.0, "global_time", 0), RawFrame(z16, 8, 1033.0, "global_time", 0),
                           0.001, now_s=1.1)
    assert again.color is None and again.depth is not None, "a repeated colour frame is not published again"


# --- the driver on a software_device -------------------------------------------------------------------------


class Scene:
    """The MuJoCo world once, its frames rendered once (on this thread: EGL contexts are per thread)."""

    def __init__(self) -> None:
        self.world = open_sim_world("static4", seed=0)
        probe = SoftwareD435(WIDTH, HEIGHT, FPS)
        self.rgb, self.z16 = mujoco_renderer(self.world, probe)(1)
        # What an ideal camera would measure in the colour view: the reference for aligned depth.
        depth_m, _, _ = self.world.depth_frame(D435Config(width=WIDTH, height=HEIGHT), "prism")
        self.depth_in_color_view_m = depth_m

    def frames(self, _frame_number: int) -> tuple[np.ndarray, np.ndarray]:
        return self.rgb, self.z16


@pytest.fixture(scope="module")
def scene() -> Iterator[Scene]:
    made = Scene()
    yield made
    made.world.close()


def lockstep_read(driver: RealSenseDriver, camera: SoftwareD435, scene: Scene, frame_number: int,
                  timestamp_ms: float) -> CapturedFrames:
    camera.feed(scene.rgb, scene.z16, frame_number, timestamp_ms)
    captured = driver.read()
    assert captured is not None, f"no frameset for frame {frame_number}"
    return captured


def test_frames_arrive_aligned_with_the_fed_intrinsics_and_hardware_timestamps(scene: Scene) -> None:
    camera = SoftwareD435(WIDTH, HEIGHT, FPS, serial="D435-A")
    driver = RealSenseDriver(settings(serial="D435-A"), SoftwareDeviceSource(camera))
    assert driver.connect()
    try:
        info = driver.info
        assert info is not None and (info.width, info.height) == (WIDTH, HEIGHT)
        fed = camera.color_intrinsics
        assert (info.fx, info.fy, info.cx, info.cy) == pytest.approx((fed.fx, fed.fy, fed.cx, fed.cy), rel=1e-6)
        assert info.model == "pinhole" and decode(encode(info), CameraInfo) is not None
        # Exposure 25 ms before now on the host clock (global_time, the D435's default domain).
        exposures_ms = [time.time() * 1000.0 - 25.0 + k * 1000.0 / FPS for k in range(3)]
        captures = [lockstep_read(driver, camera, scene, k + 1, t) for k, t in enumerate(exposures_ms)]
    finally:
        driver.disconnect()
    for capture, exposure_ms in zip(captures, exposures_ms, strict=True):
        color, depth = capture.color, capture.depth
        assert color is not None and depth is not None
        assert (color.encoding, color.shape) == ("rgb8", (HEIGHT, WIDTH, 3))
        assert (depth.encoding, depth.shape, depth.depth_scale) == ("z16", (HEIGHT, WIDTH), 0.001)
        assert color.stamp_ns == depth.stamp_ns == ms_to_ns(exposure_ms), "the hardware time, not the arrival"
        assert decode(encode(depth), Image).array().tolist() == depth.array().tolist()
    color_pixels, aligned = captures[-1].color.array(), captures[-1].depth.depth_m()  # type: ignore[union-attr]
    assert np.array_equal(color_pixels, scene.rgb)
    reference = scene.depth_in_color_view_m
    both = (aligned > 0) & np.isfinite(reference)
    assert both.mean() > 0.5, "most of the view has depth"
    error = np.abs(aligned[both] - reference[both])
    assert np.mean(error <= 0.02 + 0.02 * reference[both]) >= 0.95, np.percentile(error, [50, 90, 99])
    fed_m = scene.z16.astype(np.float32) / 1000.0
    assert np.mean(np.abs(fed_m[both] - reference[both]) <= 0.02 + 0.02 * reference[both]) < 0.8, (
        "the fed depth has the wider depth FOV: only alignment makes it match the colour view"
    )


def test_hardware_clock_timestamps_keep_the_camera_spacing_when_delivery_is_late(scene: Scene) -> None:
    camera = SoftwareD435(WIDTH, HEIGHT, FPS, domain=rs.timestamp_domain.hardware_clock)
    driver = RealSenseDriver(settings(), SoftwareDeviceSource(camera))
    assert driver.connect()
    period_s = 1.0 / FPS
    late_s = [0.0, 0.0, 0.06, 0.0]  # frame 3 reaches the host 60 ms late (USB, a busy host)
    stamps, arrivals = [], []
    try:
        start = time.monotonic()
        for k, late in enumerate(late_s):
            time.sleep(max(0.0, start + k * period_s + late - time.monotonic()))
            capture = lockstep_read(driver, camera, scene, k + 1, 123_456.0 + k * 1000.0 * period_s)
            assert capture.color is not None
            stamps.append(capture.color.stamp_ns)
            arrivals.append(time.time_ns())
    finally:
        driver.disconnect()
    assert all(0 < arrival - stamp < 200_000_000 for stamp, arrival in zip(stamps, arrivals, strict=True)), (
        "on the host clock, never after the frame arrived"
    )
    # The offset is the smallest delay seen, so a late frame cannot pull its stamp late; the stamps can only
    # be off the camera's spacing by how much smaller a later frame's delay is (a few ms of host jitter).
    period_ns = round(period_s * 1e9)
    assert arrivals[2] - arrivals[1] >= period_ns + 30_000_000
    for k in (1, 2, 3):
        # 30 ms of allowance for host jitter on a loaded machine; stamping on arrival would be 60 ms off.
        assert abs((stamps[k] - stamps[k - 1]) - period_ns) < 30_000_000, (k, stamps)


def test_a_skipped_frame_number_is_counted_as_dropped(scene: Scene) -> None:
    camera = SoftwareD435(WIDTH, HEIGHT, FPS)
    driver = RealSenseDriver(settings(), SoftwareDeviceSource(camera))
    assert driver.connect()
    base_ms = time.time() * 1000.0
    try:
        seen = [lockstep_read(driver, camera, scene, n, base_ms + n * 1000.0 / FPS).color_frame_number
                for n in (1, 2, 3, 5, 6)]  # the camera never delivered frame 4
    finally:
        driver.disconnect()
    assert seen == [1, 2, 3, 5, 6]
    counters = driver.core.counters
    assert (counters.color.frames, counters.color.dropped) == (5, 1)
    assert (counters.depth.frames, counters.depth.dropped) == (5, 1)


def test_only_the_configured_serial_is_opened(scene: Scene) -> None:
    source = SoftwareDeviceSource(SoftwareD435(WIDTH, HEIGHT, FPS, serial="OTHER"))
    driver = RealSenseDriver(settings(serial="WANTED"), source)
    assert driver.spin_once() is None and not driver.connected and source.finds == 1


def test_without_any_camera_the_usb_driver_keeps_looking() -> None:
    source = UsbDeviceSource()
    if len(source.context.query_devices()) > 0:
        pytest.skip("a RealSense camera is plugged into this machine")
    clock = [0.0]
    driver = RealSenseDriver(settings(), source, clock=lambda: clock[0])
    assert driver.spin_once() is None and not driver.connected
    assert driver.spin_once() is None, "no second query before the reconnect period"
    clock[0] = 0.06
    assert driver.spin_once() is None and not driver.status().fresh


def test_unplug_is_noticed_within_the_timeout_and_the_camera_reconnects(scene: Scene) -> None:
    source = SoftwareDeviceSource(SoftwareD435(WIDTH, HEIGHT, FPS))
    feeder = FrameFeeder(source, scene.frames).start()
    driver = RealSenseDriver(settings(), source)
    received: list[CapturedFrames] = []
    stop = threading.Event()
    capture = threading.Thread(target=driver.run, args=(stop, received.append), daemon=True)
    capture.start()
    try:
        assert wait_until(lambda: len(received) >= 5), driver.status()
        unplugged_at = time.monotonic()
        source.unplug()
        assert wait_until(lambda: not driver.connected, FRAME_TIMEOUT_S + NOTICE_SLACK_S + 1.0)
        noticed_s = time.monotonic() - unplugged_at
        assert noticed_s <= FRAME_TIMEOUT_S + NOTICE_SLACK_S, f"noticed after {noticed_s:.2f} s"
        assert driver.core.counters.timeouts == 1 and driver.core.counters.disconnects == 1
        finds = source.finds
        assert wait_until(lambda: source.finds >= finds + 3), "keeps looking while the camera is gone"
        assert not driver.connected and not driver.status().fresh

        frames_before = len(received)
        source.plug(SoftwareD435(WIDTH, HEIGHT, FPS))  # the camera is back (a new handle, numbering from 1)
        assert wait_until(lambda: len(received) >= frames_before + 5), driver.status()
        status = driver.status()
        assert status.connected and status.fresh and status.counters.connects == 2
        assert status.counters.color.restarts == 0, "a reconnect's new numbering is not a restart"
        assert all(c.color is not None and c.color.shape == (HEIGHT, WIDTH, 3) for c in received[frames_before:])
    finally:
        stop.set()
        capture.join(5.0)
        feeder.stop()
    assert not capture.is_alive() and not driver.connected and feeder.errors == 0


# --- the node, publishing through zenoh ----------------------------------------------------------------------


def test_node_publishes_colour_depth_and_info_over_zenoh(tmp_path: Path) -> None:
    robot = "realsensetest"
    with router_in_process() as router:
        profile = tmp_path / "profile.toml"
        profile.write_text(
            f'name = "test"\nrobot = "{robot}"\n[zenoh]\nrouter = "{router}"\n'
            "[rates]\ncamera_hz = 30.0\n[timeouts]\nconnect_s = 5.0\n"
            f'[nodes.realsense]\nsource = "software"\nscenario = "static4"\nwidth = {WIDTH}\nheight = {HEIGHT}\n'
            "fps = 15\ninfo_period_s = 0.5\n"
        )
        session = open_client(router, connect_timeout_s=5.0)
        colors: list[Image] = []
        depths: list[Image] = []
        infos: list[CameraInfo] = []
        subscribers = [subscribe(session, CAMERA_COLOR, robot, colors.append),
                       subscribe(session, CAMERA_DEPTH, robot, depths.append),
                       subscribe(session, CAMERA_INFO, robot, infos.append)]
        env = dict(os.environ, PYTHONPATH=str(REPO))
        node = subprocess.Popen([sys.executable, "-m", "robot.runtime", "realsense", "--profile", str(profile)],
                                cwd=REPO, env=env, stderr=subprocess.PIPE)
        try:
            def paired() -> bool:
                return bool({c.stamp_ns for c in list(colors)} & {d.stamp_ns for d in list(depths)})

            assert wait_until(lambda: (paired() and bool(infos)) or node.poll() is not None, 30.0)
            assert node.poll() is None, node.stderr.read().decode() if node.stderr else ""
            node.send_signal(signal.SIGTERM)
            assert node.wait(10.0) == 0
        finally:
            if node.poll() is None:
                node.kill()
                node.wait()
            for subscriber in subscribers:
                subscriber.undeclare()
            session.close()
    color, depth, info = colors[-1], depths[-1], infos[-1]
    assert color.array().shape == (HEIGHT, WIDTH, 3) and depth.array().shape == (HEIGHT, WIDTH)
    assert depth.depth_scale == 0.001 and np.count_nonzero(depth.array()) > 0
    assert color.recv_ns >= color.stamp_ns > 0 and math.isfinite(info.fx)
    assert (info.width, info.height, info.cx, info.cy) == (WIDTH, HEIGHT, WIDTH / 2 - 0.5, HEIGHT / 2 - 0.5)
    assert [c.seq for c in colors] == list(range(colors[0].seq, colors[0].seq + len(colors)))


def test_shipped_profiles_configure_the_camera() -> None:
    for name in ("real", "hil"):
        options = load_profile(name).node_options("realsense")
        parsed = CameraSettings.from_options({k: v for k, v in options.items() if k not in NODE_OPTIONS})
        assert (parsed.width, parsed.height, parsed.fps) == (848, 480, 30)
    assert load_profile("hil").node_options("realsense")["source"] == "software"
