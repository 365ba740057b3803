"""python-can shell around `BaseCore`: read frames, decode them with the DBC, send WHEEL_CMD every 20 ms.

The bus is the caller's: `can.Bus(interface="socketcan", channel="can0")` on the robot (python-can enables
SocketCAN error frames by default, so bus-off arrives as an error frame with the bus_off class), or
`can.Bus(interface="virtual", channel=...)` against `drivers.sim_devices`. The clock is injectable so the
hil tests run in simulated time, in lockstep with the devices.

A node shell calls `command(v, w)` for each safe command it receives, `spin_once()` in its loop (or `run`),
and publishes what `spin_once` returns: the new odometry and the faults that became active.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from drivers.base.core import (
    BaseConfig,
    BaseCore,
    BaseStatus,
    BusCondition,
    EncoderReport,
    FaultEvent,
    HeartbeatReport,
    HeartbeatState,
    OdometryState,
    WheelOutput,
)
from drivers.can.codec import (
    ENCODER_STATUS,
    MC_HEARTBEAT,
    BusErrorFrame,
    DecodedFrame,
    RejectedFrame,
    decode_message,
    encode_message,
)

Clock = Callable[[], float]
BaseReport = EncoderReport | HeartbeatReport | BusErrorFrame | RejectedFrame | None

MAX_FRAMES_PER_SPIN = 512
"""Bounds one spin's reading so a flooded bus cannot starve the WHEEL_CMD cycle."""
_SCHEDULE_EPS_S = 1e-6


def decode_base_message(msg: can.Message) -> BaseReport:
    """A received frame as the base driver sees it: report, error frame, rejection, or None (not ours)."""
    result = decode_message(msg, (ENCODER_STATUS, MC_HEARTBEAT))
    if not isinstance(result, DecodedFrame):
        return result
    s = result.signals
    if result.name == ENCODER_STATUS:
        return EncoderReport(
            left_ticks=int(s["LeftTicks"]),
            right_ticks=int(s["RightTicks"]),
            over_current=bool(s["OverCurrent"]),
            over_temperature=bool(s["OverTemperature"]),
            under_voltage=bool(s["UnderVoltage"]),
            comms_timeout=bool(s["CommsTimeout"]),
            counter=int(s["Counter"]),
        )
    return HeartbeatReport(
        state=HeartbeatState(int(s["State"])),  # the DBC range [0, 3] is checked by decode_message
        supply_v=s["SupplyVoltage"],
        temperature_c=s["Temperature"],
        counter=int(s["Counter"]),
    )


def encode_wheel_command(output: WheelOutput, counter: int) -> can.Message:
    return encode_message(
        "WHEEL_CMD",
        {
            "LeftWheelSpeed": output.wheels.left_radps,
            "RightWheelSpeed": output.wheels.right_radps,
            "ClearFaults": int(output.clear_faults),
            "Counter": counter % 16,
        },
    )


def bus_condition(bus: can.BusABC) -> BusCondition:
    """python-can's BusState as our condition; interfaces without a state report ACTIVE."""
    state = bus.state
    if state is can.BusState.ERROR:
        return BusCondition.BUS_OFF
    if state is can.BusState.PASSIVE:
        return BusCondition.PASSIVE
    return BusCondition.ACTIVE


MAX_RECEIVE_AGE_S = 0.5
"""A bus stamp older than this (or in the future) is not trusted: a wall-clock step, or a stamp from elsewhere."""


@dataclass
class SpinResult:
    odometry: OdometryState | None = None
    """The latest odometry if an ENCODER_STATUS arrived in this spin."""
    faults: list[FaultEvent] = field(default_factory=list)
    sent: WheelOutput | None = None
    """The WHEEL_CMD sent in this spin, if one was due."""


class BaseDriver:
    """The differential-drive base on CAN: commands in, odometry and faults out."""

    def __init__(self, bus: can.BusABC, clock: Clock = time.monotonic, config: BaseConfig | None = None):
        self.bus = bus
        self.clock = clock
        self.core = BaseCore(clock(), config)
        self._period = self.core.config.command_period_s
        self._next_send = clock()
        self._counter = 0

    def command(self, v: float, w: float) -> bool:
        return self.core.command(v, w, self.clock())

    def clear_faults(self) -> bool:
        return self.core.clear_faults(self.clock())

    def status(self) -> BaseStatus:
        return self.core.status(self.clock())

    def handle_message(self, msg: can.Message, now: float) -> OdometryState | None:
        """Feed one received frame to the core; returns odometry when it was a fresh ENCODER_STATUS."""
        report = decode_base_message(msg)
        if isinstance(report, EncoderReport):
            return self.core.on_encoder(report, now)
        if isinstance(report, HeartbeatReport):
            self.core.on_heartbeat(report, now)
        elif isinstance(report, BusErrorFrame):
            self.core.on_error_frame(report.describe(), report.bus_off, now)
        elif isinstance(report, RejectedFrame):
            self.core.on_rejected(report.name, report.reason)
        return None

    def spin_once(self, wait_s: float = 0.0) -> SpinResult:
        """Read what is waiting (the first read may wait up to `wait_s`), check the bus, send WHEEL_CMD if
        its cycle is due. Each frame is stamped with its receive time (`receive_time`)."""
        result = SpinResult()
        timeout = max(wait_s, 0.0)
        for _ in range(MAX_FRAMES_PER_SPIN):
            try:
                msg = self.bus.recv(timeout=timeout)
            except (can.CanError, OSError) as error:
                self.core.on_bus_io_error(f"receive: {error}", self.clock())
                break
            if msg is None:
                break
            timeout = 0.0
            odometry = self.handle_message(msg, self.receive_time(msg))
            if odometry is not None:
                result.odometry = odometry
        now = self.clock()
        try:
            self.core.on_bus_condition(bus_condition(self.bus), now)
        except (can.CanError, OSError, NotImplementedError) as error:
            self.core.on_bus_io_error(f"bus state: {error}", now)
        output = self.core.tick(now)
        if now + _SCHEDULE_EPS_S >= self._next_send:
            self._send(output, now)
            result.sent = output
            self._next_send += self._period
            if self._next_send + _SCHEDULE_EPS_S < now:  # fell behind: skip the missed cycles
                self._next_send = now + self._period
        result.faults = self.core.drain_events()
        return result

    def receive_time(self, msg: can.Message) -> float:
        """When the frame reached the host, on this driver's clock: the bus's own receive stamp (SocketCAN's
        kernel time, python-can's on the virtual bus) moved onto the monotonic clock by its age, else now.

        Stamping at read made odometry speed follow this process's scheduling: a read 20 ms late doubled one
        interval's speed and halved the next."""
        now = self.clock()
        stamp = getattr(msg, "timestamp", 0.0) or 0.0
        if self.clock is time.monotonic and stamp > 0.0:
            age = time.time() - stamp
            if 0.0 <= age < MAX_RECEIVE_AGE_S:
                return now - age
        return now

    def _send(self, output: WheelOutput, now: float) -> None:
        try:
            self.bus.send(encode_wheel_command(output, self._counter), timeout=self._period / 2)
        except (can.CanError, OSError) as error:
            self.core.on_bus_io_error(f"send: {error}", now)  # how a real bus-off often shows first
        self._counter = (self._counter + 1) % 16

    def run(self, stop: threading.Event, on_spin: Callable[[SpinResult], None] | None = None) -> None:
        """Real-time loop: wait for frames until the next WHEEL_CMD is due, spin, hand the result over."""
        while not stop.is_set():
            wait = min(max(self._next_send - self.clock(), 0.0), self._period)
            result = self.spin_once(wait_s=wait)
            if on_spin is not None:
                on_spin(result)
