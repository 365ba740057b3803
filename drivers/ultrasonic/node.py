"""The front ranger as a node: RANGE_FRONT frames in, `range/front` out.

Only fresh readings are published. A ranger that goes silent produces silence on range/front, never its
last value again: consumers judge freshness by arrival, and a repeated old range would hide the fault the
safety supervisor must stop for. "No echo" (open space, nothing within 4 m) is a fresh reading and goes out
with `no_echo=True`.

The bus comes from `[nodes.ultrasonic]` like the base's (see `drivers.base.node`); standalone, each tick reads
until just before the next tick, so a frame is published as soon as it arrives.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from typing import Any

import can

from drivers.base.node import frame_deadline_s, monotonic_to_epoch_ns, open_can_bus, parse_bus_options
from drivers.ultrasonic.core import RANGE_MAX_MM, RANGE_MIN_MM, RangeReading
from drivers.ultrasonic.driver import UltrasonicDriver
from robot.messages import Range
from robot.runtime import Node, NodeContext
from robot.topics import RANGE_FRONT

log = logging.getLogger("sanav.ultrasonic")

RANGE_FRAME = "ultrasonic_front"
FOV_RAD = math.radians(30.0)
"""Full cone angle of the ranger (the simulator models 15 degrees either side of the axis)."""
MIN_RANGE_M = RANGE_MIN_MM / 1000.0
MAX_RANGE_M = RANGE_MAX_MM / 1000.0
MAX_FRAME_WAIT_S = 0.01


def range_message(reading: RangeReading, stamp_ns: int) -> Range:
    """A fresh reading as a `Range`: the gap ahead in metres, or an explicit no echo."""
    if reading.no_echo or reading.range_m is None:
        return Range(stamp_ns=stamp_ns, frame_id=RANGE_FRAME, range_m=0.0, no_echo=True,
                     min_range_m=MIN_RANGE_M, max_range_m=MAX_RANGE_M, fov_rad=FOV_RAD)
    return Range(stamp_ns=stamp_ns, frame_id=RANGE_FRAME, range_m=reading.range_m, min_range_m=MIN_RANGE_M,
                 max_range_m=MAX_RANGE_M, fov_rad=FOV_RAD)


class UltrasonicNode(Node):
    """The front ultrasonic ranger on CAN."""

    name = "ultrasonic"
    rate_key = "ultrasonic_hz"

    def __init__(self, options: Mapping[str, Any] | None = None, *, bus: can.BusABC | None = None) -> None:
        super().__init__(options)
        self.config = parse_bus_options(self.options, "ultrasonic")
        self.bus = bus
        """Given: used as is and left open (hil, tests). None: opened from the options in setup, closed after."""
        self._owns_bus = bus is None
        self.driver: UltrasonicDriver | None = None
        self.published = 0
        self.warn_virtual = True
        self._stale_logged = False

    def setup(self, ctx: NodeContext) -> None:
        if self.bus is None:
            self.bus = open_can_bus(self.config, ctx.name, warn_virtual=self.warn_virtual)
        self.driver = UltrasonicDriver(self.bus, time.monotonic)
        self._range = ctx.publisher(RANGE_FRONT)

    def step(self, ctx: NodeContext) -> None:
        deadline = frame_deadline_s(ctx)
        while True:
            self.spin(ctx, min(max(deadline - time.monotonic(), 0.0), MAX_FRAME_WAIT_S))
            if time.monotonic() >= deadline:
                return

    def teardown(self, ctx: NodeContext) -> None:
        if self._owns_bus and self.bus is not None:
            self.bus.shutdown()

    def spin(self, ctx: NodeContext, wait_s: float = 0.0) -> RangeReading | None:
        """Read what is waiting (the first read may wait up to `wait_s`); publish a fresh reading."""
        assert self.driver is not None, "setup() first"
        fresh = self.driver.spin_once(wait_s)
        if fresh is not None and not fresh.stale and fresh.stamp is not None:
            self._range.put(range_message(fresh, monotonic_to_epoch_ns(fresh.stamp)))
            self.published += 1
            if self._stale_logged:
                log.info("ultrasonic: readings again")
                self._stale_logged = False
        elif not self._stale_logged and self.published and self.driver.reading().stale:
            log.warning("ultrasonic: no fresh RANGE_FRONT for %.2f s: range/front goes silent",
                        self.driver.core.stale_after_s)
            self._stale_logged = True
        return fresh
