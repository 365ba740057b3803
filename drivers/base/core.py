"""The base driver's decisions, without I/O: kinematics, odometry, deadman and fault latching.

Everything takes the time as an argument (seconds on one monotonic clock), so tests drive it with exact
numbers and the python-can shell (`drivers.base.driver`) stays a loop that reads, calls and sends.

Rules the core enforces:
- Wheel speeds come only from a fresh, finite command: none within `command_timeout_s` (200 ms) -> zero.
- Any error frame, bus-off, a failed send or read, a silent controller, or a controller fault flag latches a
  fault: zero wheel command until `clear_faults`, and after the clear only commands newer than the clear move
  the wheels (an old command must not resume motion by itself).
- Encoder counts always update odometry, faulted or not: a coasting robot still moves.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from robot.platform import V_MAX_MPS, V_MIN_MPS, W_MAX_RADPS, WHEEL_RADIUS_M, WHEEL_SEPARATION_M

TICKS_PER_REV = 4096
"""Encoder ticks per wheel revolution: the Dynamixel XL430-W250 of the TurtleBot3 Burger (12-bit)."""
TICK_MODULUS = 1 << 16
"""ENCODER_STATUS carries 16-bit counts; at 20 rad/s that wraps every 5 s, far beyond one 20 ms cycle."""
MAX_WHEEL_RADPS = (V_MAX_MPS + W_MAX_RADPS * WHEEL_SEPARATION_M / 2) / WHEEL_RADIUS_M
"""The fastest wheel the action space can ask for (about 20.3 rad/s)."""
WHEEL_CMD_LIMIT_RADPS = 30.0
"""The DBC range of WHEEL_CMD's wheel speeds."""


class Fault(enum.StrEnum):
    ERROR_FRAME = "error_frame"
    BUS_OFF = "bus_off"
    BUS_IO = "bus_io"
    """A send or receive on the bus raised."""
    CONTROLLER_SILENT = "controller_silent"
    OVER_CURRENT = "over_current"
    OVER_TEMPERATURE = "over_temperature"
    UNDER_VOLTAGE = "under_voltage"
    CONTROLLER_FAULT_STATE = "controller_fault_state"
    """The heartbeat says FAULT."""
    CLEAR_FAILED = "clear_failed"
    """The controller kept a fault flag set (or stayed silent) after a clear."""


class BaseState(enum.StrEnum):
    OK = "ok"
    FAULT = "fault"
    CLEARING = "clearing"
    """Clear requested: ClearFaults is sent, wheels held at zero until the controller reports no flags."""


class BusCondition(enum.StrEnum):
    """The bus as the CAN controller sees it (python-can's BusState, named for what it means here)."""

    ACTIVE = "active"
    PASSIVE = "passive"
    """Error-passive: many errors but frames still flow; reported, not a fault."""
    BUS_OFF = "bus_off"


class HeartbeatState(enum.IntEnum):
    BOOT = 0
    READY = 1
    DRIVING = 2
    FAULT = 3


@dataclass(frozen=True)
class BaseConfig:
    command_timeout_s: float = 0.2
    """Deadman: no fresh command within this -> zero wheels (the design's 200 ms)."""
    command_period_s: float = 0.02
    """WHEEL_CMD cycle (DBC GenMsgCycleTime)."""
    controller_timeout_s: float = 0.15
    """No valid ENCODER_STATUS (20 ms cycle) within this -> CONTROLLER_SILENT."""
    heartbeat_timeout_s: float = 0.35
    """No valid MC_HEARTBEAT (100 ms cycle) within this -> CONTROLLER_SILENT."""
    clear_timeout_s: float = 0.3
    """How long a clear waits for a flag-free ENCODER_STATUS before it fails."""
    ticks_per_rev: int = TICKS_PER_REV
    max_wheel_radps: float = MAX_WHEEL_RADPS

    def __post_init__(self) -> None:
        if not 0 < self.max_wheel_radps <= WHEEL_CMD_LIMIT_RADPS:
            raise ValueError(f"max_wheel_radps {self.max_wheel_radps}: WHEEL_CMD carries at most +-30 rad/s")


@dataclass(frozen=True)
class WheelCommand:
    left_radps: float
    right_radps: float

    @property
    def is_zero(self) -> bool:
        return self.left_radps == 0.0 and self.right_radps == 0.0


ZERO_WHEELS = WheelCommand(0.0, 0.0)


@dataclass(frozen=True)
class WheelOutput:
    """What the driver puts in the next WHEEL_CMD."""

    wheels: WheelCommand
    clear_faults: bool


@dataclass(frozen=True)
class EncoderReport:
    left_ticks: int
    right_ticks: int
    over_current: bool
    over_temperature: bool
    under_voltage: bool
    comms_timeout: bool
    counter: int

    def fault_flags(self) -> set[Fault]:
        flags = set()
        if self.over_current:
            flags.add(Fault.OVER_CURRENT)
        if self.over_temperature:
            flags.add(Fault.OVER_TEMPERATURE)
        if self.under_voltage:
            flags.add(Fault.UNDER_VOLTAGE)
        return flags


@dataclass(frozen=True)
class HeartbeatReport:
    state: HeartbeatState
    supply_v: float
    temperature_c: float
    counter: int


@dataclass(frozen=True)
class OdometryState:
    x: float
    y: float
    yaw: float
    v: float
    w: float
    stamp: float


@dataclass(frozen=True)
class FaultEvent:
    fault: Fault
    detail: str
    stamp: float


@dataclass
class FrameCounters:
    encoder_frames: int = 0
    heartbeat_frames: int = 0
    encoder_lost: int = 0
    """Frames missing according to the rolling counter."""
    encoder_repeated: int = 0
    """Frames that repeated the previous counter (a stuck sender): not fresh, not integrated."""
    rejected: dict[str, int] = field(default_factory=dict)
    commands_rejected: int = 0


@dataclass(frozen=True)
class BaseStatus:
    state: BaseState
    faults: frozenset[Fault]
    deadman_expired: bool
    bus: BusCondition
    controller_deadman_tripped: bool
    """The controller's own CommsTimeout flag from the last ENCODER_STATUS."""
    odometry: OdometryState
    heartbeat: HeartbeatReport | None


def wrap_angle(angle: float) -> float:
    """Angle in [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def clamp_twist(v: float, w: float) -> tuple[float, float] | None:
    """The action space's limits; None for a non-finite command (it is refused, not clamped)."""
    if not (math.isfinite(v) and math.isfinite(w)):
        return None
    return min(max(v, V_MIN_MPS), V_MAX_MPS), min(max(w, -W_MAX_RADPS), W_MAX_RADPS)


def twist_to_wheels(v: float, w: float, max_wheel_radps: float = MAX_WHEEL_RADPS) -> WheelCommand:
    """(v, w) -> wheel speeds, clamped to the action space; if a wheel would exceed `max_wheel_radps`, both
    are scaled by the same factor so the robot keeps its path (turn radius) and only slows down."""
    clamped = clamp_twist(v, w)
    if clamped is None:
        return ZERO_WHEELS
    v, w = clamped
    left = (v - w * WHEEL_SEPARATION_M / 2) / WHEEL_RADIUS_M
    right = (v + w * WHEEL_SEPARATION_M / 2) / WHEEL_RADIUS_M
    peak = max(abs(left), abs(right))
    if peak > max_wheel_radps > 0:
        scale = max_wheel_radps / peak
        left, right = left * scale, right * scale
    return WheelCommand(left + 0.0, right + 0.0)  # + 0.0 turns -0.0 into 0.0


def wheels_to_twist(left_radps: float, right_radps: float) -> tuple[float, float]:
    v = WHEEL_RADIUS_M * (left_radps + right_radps) / 2
    w = WHEEL_RADIUS_M * (right_radps - left_radps) / WHEEL_SEPARATION_M
    return v, w


def tick_delta(previous: int, current: int, modulus: int = TICK_MODULUS) -> int:
    """Signed count difference across a wrap: the shortest way round (valid while |delta| < modulus / 2)."""
    half = modulus // 2
    return (current - previous + half) % modulus - half


class WheelOdometry:
    """Encoder counts -> pose and twist by midpoint integration of each count delta."""

    def __init__(self, ticks_per_rev: int = TICKS_PER_REV, modulus: int = TICK_MODULUS):
        self.metres_per_tick = 2 * math.pi * WHEEL_RADIUS_M / ticks_per_rev
        self.modulus = modulus
        self._last: tuple[int, int, float] | None = None
        self.state = OdometryState(0.0, 0.0, 0.0, 0.0, 0.0, math.nan)

    def reset(self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> None:
        """New origin; the next counts only set the reference."""
        self._last = None
        self.state = OdometryState(x, y, wrap_angle(yaw), 0.0, 0.0, math.nan)

    def update(self, left_ticks: int, right_ticks: int, stamp: float) -> OdometryState:
        if self._last is None:
            self._last = (left_ticks, right_ticks, stamp)
            self.state = OdometryState(self.state.x, self.state.y, self.state.yaw, 0.0, 0.0, stamp)
            return self.state
        last_left, last_right, last_stamp = self._last
        d_left = tick_delta(last_left, left_ticks, self.modulus) * self.metres_per_tick
        d_right = tick_delta(last_right, right_ticks, self.modulus) * self.metres_per_tick
        ds = (d_left + d_right) / 2
        d_yaw = (d_right - d_left) / WHEEL_SEPARATION_M
        s = self.state
        heading = s.yaw + d_yaw / 2
        dt = stamp - last_stamp
        v, w = (ds / dt, d_yaw / dt) if dt > 0 else (s.v, s.w)
        self.state = OdometryState(
            s.x + ds * math.cos(heading), s.y + ds * math.sin(heading), wrap_angle(s.yaw + d_yaw), v, w, stamp
        )
        self._last = (left_ticks, right_ticks, stamp)
        return self.state


class BaseCore:
    """Decides each WHEEL_CMD from the latest command, the deadman and the fault latch."""

    def __init__(self, now: float, config: BaseConfig | None = None):
        self.config = config or BaseConfig()
        self.odometry = WheelOdometry(self.config.ticks_per_rev)
        self.counters = FrameCounters()
        self._state = BaseState.OK
        self._faults: set[Fault] = set()
        self._events: list[FaultEvent] = []
        self._wheels = ZERO_WHEELS
        self._command_stamp: float | None = None
        self._bus = BusCondition.ACTIVE
        self._last_encoder: float = now
        self._last_heartbeat: float = now
        self._last_encoder_counter: int | None = None
        self._controller_flags: set[Fault] = set()
        self._controller_deadman = False
        self._heartbeat: HeartbeatReport | None = None
        self._clear_deadline = math.inf

    # -- inputs ------------------------------------------------------------------------------------------
    def command(self, v: float, w: float, now: float) -> bool:
        """A fresh (v, w) from the supervisor. Non-finite commands are refused and do not feed the deadman."""
        if clamp_twist(v, w) is None:
            self.counters.commands_rejected += 1
            return False
        self._wheels = twist_to_wheels(v, w, self.config.max_wheel_radps)
        self._command_stamp = now
        return True

    def on_encoder(self, report: EncoderReport, now: float) -> OdometryState | None:
        """Integrate counts, track the controller's liveness and flags. None if the frame was a repeat."""
        self.counters.encoder_frames += 1
        if self._last_encoder_counter is not None:
            if report.counter == self._last_encoder_counter:
                self.counters.encoder_repeated += 1
                return None
            self.counters.encoder_lost += (report.counter - self._last_encoder_counter - 1) % 16
        self._last_encoder_counter = report.counter
        self._last_encoder = now
        self._controller_deadman = report.comms_timeout
        self._controller_flags = report.fault_flags()
        if self._state is BaseState.CLEARING:
            if not self._controller_flags:
                self._state = BaseState.OK
                self._clear_deadline = math.inf
        else:
            for flag in sorted(self._controller_flags):
                self._raise(flag, "controller fault flag", now)
        return self.odometry.update(report.left_ticks, report.right_ticks, now)

    def on_heartbeat(self, report: HeartbeatReport, now: float) -> None:
        self.counters.heartbeat_frames += 1
        self._heartbeat = report
        self._last_heartbeat = now
        if report.state is HeartbeatState.FAULT and self._state is not BaseState.CLEARING:
            self._raise(Fault.CONTROLLER_FAULT_STATE, "heartbeat state FAULT", now)

    def on_error_frame(self, description: str, bus_off: bool, now: float) -> None:
        self._raise(Fault.ERROR_FRAME, description, now)
        if bus_off:
            self._raise(Fault.BUS_OFF, "error frame: bus off", now)

    def on_bus_condition(self, condition: BusCondition, now: float) -> None:
        self._bus = condition
        if condition is BusCondition.BUS_OFF:
            self._raise(Fault.BUS_OFF, "controller reports bus off", now)

    def on_bus_io_error(self, detail: str, now: float) -> None:
        self._raise(Fault.BUS_IO, detail, now)

    def on_rejected(self, name: str, reason: str) -> None:
        """A frame with our id that failed a check: counted, never acted on, and no sign of liveness."""
        key = f"{name}: {reason}"
        self.counters.rejected[key] = self.counters.rejected.get(key, 0) + 1

    def clear_faults(self, now: float) -> bool:
        """Explicit clear: ask the controller to clear, hold zero until it reports no flags. False if OK."""
        if self._state is BaseState.OK:
            return False
        self._faults.clear()
        self._state = BaseState.CLEARING
        # A controller cut off by the fault (bus-off) gets its timeouts afresh to show it is back.
        self._last_encoder = max(self._last_encoder, now)
        self._last_heartbeat = max(self._last_heartbeat, now)
        self._clear_deadline = now + self.config.clear_timeout_s
        self._command_stamp = None
        self._wheels = ZERO_WHEELS
        return True

    # -- output ------------------------------------------------------------------------------------------
    def tick(self, now: float) -> WheelOutput:
        """Check the timeouts and return the wheel command to send now."""
        cfg = self.config
        if now - self._last_encoder > cfg.controller_timeout_s:
            self._raise(
                Fault.CONTROLLER_SILENT, f"no ENCODER_STATUS for {now - self._last_encoder:.3f} s", now
            )
        if now - self._last_heartbeat > cfg.heartbeat_timeout_s:
            self._raise(
                Fault.CONTROLLER_SILENT, f"no MC_HEARTBEAT for {now - self._last_heartbeat:.3f} s", now
            )
        if self._state is BaseState.CLEARING and now > self._clear_deadline:
            left = ",".join(sorted(self._controller_flags)) or "no flag-free ENCODER_STATUS"
            self._raise(Fault.CLEAR_FAILED, left, now)
        moving = self._state is BaseState.OK and not self.deadman_expired(now)
        return WheelOutput(self._wheels if moving else ZERO_WHEELS, self._state is BaseState.CLEARING)

    def deadman_expired(self, now: float) -> bool:
        stamp = self._command_stamp
        return stamp is None or now - stamp > self.config.command_timeout_s

    def drain_events(self) -> list[FaultEvent]:
        """Faults raised since the last drain, each once when it became active (for publishing)."""
        events, self._events = self._events, []
        return events

    def status(self, now: float) -> BaseStatus:
        return BaseStatus(
            state=self._state,
            faults=frozenset(self._faults),
            deadman_expired=self.deadman_expired(now),
            bus=self._bus,
            controller_deadman_tripped=self._controller_deadman,
            odometry=self.odometry.state,
            heartbeat=self._heartbeat,
        )

    @property
    def state(self) -> BaseState:
        return self._state

    def _raise(self, fault: Fault, detail: str, now: float) -> None:
        self._state = BaseState.FAULT
        self._clear_deadline = math.inf
        self._command_stamp = None
        if fault not in self._faults:
            self._faults.add(fault)
            self._events.append(FaultEvent(fault, detail, now))
