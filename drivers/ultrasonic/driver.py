"""python-can shell around `RangeCore`: RANGE_FRONT frames in, range readings out.

The ranger shares the base's bus (`can0` on the robot); each driver opens its own python-can bus on it and
ignores the other's frames. The node shell publishes what `spin_once` returns, and `reading()` on its own
timer so that a silent ranger still produces readings, flagged stale.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import can

from drivers.can.codec import RANGE_FRONT, BusErrorFrame, DecodedFrame, RejectedFrame, decode_message
from drivers.ultrasonic.core import PERIOD_S, RangeCore, RangeReading, RangeReport, range_report_from_mm

Clock = Callable[[], float]
MAX_FRAMES_PER_SPIN = 512


def decode_range_message(msg: can.Message) -> RangeReport | BusErrorFrame | RejectedFrame | None:
    """A received frame as the ranger driver sees it; None for frames that are not RANGE_FRONT."""
    result = decode_message(msg, (RANGE_FRONT,))
    if not isinstance(result, DecodedFrame):
        return result
    report = range_report_from_mm(int(result.signals["RangeMm"]), int(result.signals["Counter"]))
    return report if report is not None else RejectedFrame(RANGE_FRONT, "range out of sensor limits")


class UltrasonicDriver:
    def __init__(self, bus: can.BusABC, clock: Clock = time.monotonic, period_s: float = PERIOD_S):
        self.bus = bus
        self.clock = clock
        self.period_s = period_s
        self.core = RangeCore(clock(), period_s)
        self.io_errors = 0

    def handle_message(self, msg: can.Message, now: float) -> RangeReading | None:
        report = decode_range_message(msg)
        if isinstance(report, RangeReport):
            return self.core.on_report(report, now)
        if isinstance(report, BusErrorFrame):
            self.core.on_bus_error()
        elif isinstance(report, RejectedFrame):
            self.core.on_rejected(report.reason)
        return None

    def spin_once(self, wait_s: float = 0.0) -> RangeReading | None:
        """Read what is waiting (the first read may wait up to `wait_s`); the newest fresh reading, if any."""
        latest = None
        timeout = max(wait_s, 0.0)
        for _ in range(MAX_FRAMES_PER_SPIN):
            try:
                msg = self.bus.recv(timeout=timeout)
            except (can.CanError, OSError):
                self.io_errors += 1  # the reading goes stale by itself; that is the safety signal
                break
            if msg is None:
                break
            timeout = 0.0
            reading = self.handle_message(msg, self.clock())
            if reading is not None:
                latest = reading
        return latest

    def reading(self) -> RangeReading:
        """The current reading with its staleness judged now."""
        return self.core.reading(self.clock())

    def run(self, stop: threading.Event, on_reading: Callable[[RangeReading], None]) -> None:
        """Real-time loop: a fresh reading as it arrives, and a (stale) reading each period without one."""
        while not stop.is_set():
            fresh = self.spin_once(wait_s=self.period_s)
            if fresh is not None:
                on_reading(fresh)
            elif self.reading().stale:
                on_reading(self.reading())
