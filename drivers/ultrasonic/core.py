"""The front ranger's readings, without I/O: range in metres, an explicit "no echo", staleness, lost frames.

"No echo" (nothing within 4 m) and "no reading" are different facts: the first is a valid measurement of
open space, the second (stale: no frame within `stale_periods` periods) means the ranger cannot be trusted
and the safety supervisor must stop. A reading keeps its last value when it goes stale, flagged, so a
consumer that ignores `stale` still sees the flag set in every reading it gets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

RANGE_MIN_MM = 20
RANGE_MAX_MM = 4000
NO_ECHO_MM = 0xFFFF
PERIOD_S = 0.05
"""RANGE_FRONT cycle (DBC GenMsgCycleTime)."""
STALE_PERIODS = 3
COUNTER_MODULUS = 256


@dataclass(frozen=True)
class RangeReport:
    """One decoded RANGE_FRONT: millimetres, or None for no echo."""

    range_mm: int | None
    counter: int


@dataclass(frozen=True)
class RangeReading:
    range_m: float | None
    """Metres from the footprint's front edge to the echo; None when there is no echo (or never a frame)."""
    no_echo: bool
    stale: bool
    age_s: float
    """Since the last fresh frame; inf if none yet."""
    stamp: float | None
    """When the last fresh frame arrived."""
    counter: int | None

    @property
    def usable(self) -> bool:
        return not self.stale


@dataclass
class RangeCounters:
    frames: int = 0
    lost: int = 0
    """Frames missing according to the rolling counter."""
    repeated: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    bus_errors: int = 0


def range_report_from_mm(range_mm: int, counter: int) -> RangeReport | None:
    """The wire value as a report; None if it is neither a range the ranger can measure nor NO_ECHO."""
    if range_mm == NO_ECHO_MM:
        return RangeReport(None, counter)
    if RANGE_MIN_MM <= range_mm <= RANGE_MAX_MM:
        return RangeReport(range_mm, counter)
    return None


class RangeCore:
    def __init__(self, now: float, period_s: float = PERIOD_S, stale_periods: int = STALE_PERIODS):
        self.stale_after_s = period_s * stale_periods
        self.counters = RangeCounters()
        self._last: RangeReport | None = None
        self._stamp: float | None = None

    def on_report(self, report: RangeReport, now: float) -> RangeReading | None:
        """A decoded frame; returns the new reading, or None if the frame was a repeat or out of range."""
        self.counters.frames += 1
        if report.range_mm is not None and not RANGE_MIN_MM <= report.range_mm <= RANGE_MAX_MM:
            self.on_rejected(f"range {report.range_mm} mm")
            return None
        if self._last is not None:
            if report.counter == self._last.counter:
                self.counters.repeated += 1
                return None
            self.counters.lost += (report.counter - self._last.counter - 1) % COUNTER_MODULUS
        self._last = report
        self._stamp = now
        return self.reading(now)

    def on_rejected(self, reason: str) -> None:
        self.counters.rejected[reason] = self.counters.rejected.get(reason, 0) + 1

    def on_bus_error(self) -> None:
        """Error frames are counted; the ranger's safety signal is staleness, which a broken bus causes."""
        self.counters.bus_errors += 1

    def reading(self, now: float) -> RangeReading:
        if self._last is None or self._stamp is None:
            return RangeReading(None, False, True, math.inf, None, None)
        age = now - self._stamp
        mm = self._last.range_mm
        return RangeReading(
            range_m=None if mm is None else mm / 1000.0,
            no_echo=mm is None,
            stale=age > self.stale_after_s,
            age_s=age,
            stamp=self._stamp,
            counter=self._last.counter,
        )
