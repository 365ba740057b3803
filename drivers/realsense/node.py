"""`realsense` node: D435 colour and aligned depth on camera/color, camera/depth; intrinsics on camera/info.

Frames are published from the driver's capture thread the moment a frameset arrives (waiting for the
node's next tick would add up to a period of latency); each image's `stamp_ns` is the camera's hardware
timestamp on the host clock. The node's loop checks that the capture thread lives (a dead one makes every
tick raise, so the runtime exits and systemd restarts the unit), republishes `camera/info` every
`info_period_s` and right after each (re)connect, and logs the counters when the connection changes.

Options under `[nodes.realsense]`: `serial` (empty: the first camera), `width`, `height`, `fps`, the
driver's timeouts (see `CameraSettings`), `info_period_s`, and `source`: "usb" (default, the robot) or
"software" (a software_device looking at the MuJoCo world `scenario` / `seed`: the hil profile's camera).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from typing import Any

import msgspec

from drivers.realsense.core import CameraSettings, CapturedFrames
from drivers.realsense.driver import DeviceSource, RealSenseDriver
from robot.runtime import Node, NodeContext
from robot.session import TypedPublisher
from robot.topics import CAMERA_COLOR, CAMERA_DEPTH, CAMERA_INFO

log = logging.getLogger("sanav.realsense")

NODE_OPTIONS = ("source", "scenario", "seed", "info_period_s", "rate_hz")
"""Options the node itself reads; every other key is a `CameraSettings` field."""


class RealSenseNode(Node):
    name = "realsense"
    rate_key = "camera_hz"

    def __init__(self, options: Mapping[str, Any] | None = None, *, source: DeviceSource | None = None):
        super().__init__(options)
        self.settings = CameraSettings.from_options(
            {key: value for key, value in self.options.items() if key not in NODE_OPTIONS}
        )
        self.source_kind = str(self.options.get("source", "usb"))
        if self.source_kind not in ("usb", "software"):
            raise ValueError(f"realsense source must be 'usb' or 'software', got {self.source_kind!r}")
        self.info_period_s = float(self.options.get("info_period_s", 1.0))
        self._source = source
        self._simulated: Any = None
        self.driver: RealSenseDriver | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._color: TypedPublisher | None = None
        self._depth: TypedPublisher | None = None
        self._info: TypedPublisher | None = None
        self._info_due_s = 0.0
        self._seen_connects = 0
        self._was_connected = False

    def setup(self, ctx: NodeContext) -> None:
        source = self._source
        if source is None and self.source_kind == "software":
            from drivers.realsense.software import SimulatedD435

            self._simulated = SimulatedD435(
                self.settings, str(self.options.get("scenario", "static4")), int(self.options.get("seed", 0))
            ).start()
            source = self._simulated.source
        self.driver = RealSenseDriver(self.settings, source)
        self._color = ctx.publisher(CAMERA_COLOR)
        self._depth = ctx.publisher(CAMERA_DEPTH)
        self._info = ctx.publisher(CAMERA_INFO)
        self._thread = threading.Thread(
            target=self.driver.run, args=(self._stop, self._publish_frames), name="realsense-capture", daemon=True
        )
        self._thread.start()

    def _publish_frames(self, captured: CapturedFrames) -> None:
        """On the capture thread: the only user of the two image publishers."""
        if captured.color is not None and self._color is not None:
            self._color.put(captured.color)
        if captured.depth is not None and self._depth is not None:
            self._depth.put(captured.depth)

    def step(self, ctx: NodeContext) -> None:
        if self._thread is None or self.driver is None or self._info is None:
            return
        if not self._thread.is_alive() and not self._stop.is_set():
            raise RuntimeError("realsense capture thread died")
        status = self.driver.status()
        now = time.monotonic()
        reconnected = status.counters.connects != self._seen_connects
        if status.connected != self._was_connected or reconnected:
            c = status.counters
            log.info("realsense: %s %s; frames %d/%d, dropped %d/%d (colour/depth), timeouts %d, errors %d",
                     "connected to" if status.connected else "lost", status.serial or "camera", c.color.frames,
                     c.depth.frames, c.color.dropped, c.depth.dropped, c.timeouts, c.errors)
            self._was_connected = status.connected
            self._seen_connects = status.counters.connects
        info = self.driver.info
        if info is not None and status.connected and (reconnected or now >= self._info_due_s):
            self._info.put(msgspec.structs.replace(info, seq=0, stamp_ns=0))  # stamped now, by the publisher
            self._info_due_s = now + self.info_period_s

    def teardown(self, ctx: NodeContext) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self.driver is not None:
            c = self.driver.status().counters
            log.info("realsense: stopped; framesets %d, frames %d/%d, dropped %d/%d (colour/depth), connects %d, "
                     "timeouts %d, errors %d", c.framesets, c.color.frames, c.depth.frames, c.color.dropped,
                     c.depth.dropped, c.connects, c.timeouts, c.errors)
        if self._simulated is not None:
            self._simulated.stop()
