"""MuJoCo-backed CAN devices for the hil profile: the motor controller and the front ranger.

They speak the DBC on python-can's virtual bus, so the real drivers (`drivers.base.driver`,
`drivers.ultrasonic.driver`) run unchanged against them. Both devices share one `sim.world.World`: the motor
controller owns its stepping (0.1 s per `World.step`) and reports encoder counts every 20 ms; the ranger
reports `World.ultrasonic_range` every 50 ms.

Encoder counts are the wheel rotation that produces each step's true pose change without slip (spread
evenly over the step), times (1 + N(0, `WorldConfig.odometry_noise`)) per wheel and step when an rng is
given. Integrating `World.wheel_speeds` between steps instead was tried and rejected: those are end-of-step
speeds, and when the command changes within a step the trapezoid over them misses the true travel by up to
about a millimetre per step (8 mm over the 1 m drive test) - an error of the simulator, not of the driver.

Like a real controller the simulated one has its own deadman (no fresh WHEEL_CMD within 100 ms -> wheels
zero, CommsTimeout set) and latches fault flags until ClearFaults arrives with the condition gone.

Fault injection for tests and demos: `inject_error_frame` puts an error frame on the bus;
`StateControlledBus` is a virtual bus whose `state` the test sets (BusState.ERROR = bus-off: its sends fail
and it hears nothing); `SimMotorController.set_condition` raises over-current, over-temperature or
under-voltage; `transmitting = False` silences a device.

Everything steps on an injected clock, so tests run the devices and the drivers in lockstep, in simulated
time; `HilRig.run` is the real-time loop for the hil profile.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
from can.interfaces.virtual import VirtualBus

from drivers.base.core import TICK_MODULUS, TICKS_PER_REV, wheels_to_twist
from drivers.can.codec import (
    ENCODER_STATUS,
    MC_HEARTBEAT,
    RANGE_FRONT,
    WHEEL_CMD,
    BusErrorFrame,
    DecodedFrame,
    RejectedFrame,
    decode_message,
    encode_message,
)
from drivers.ultrasonic.core import NO_ECHO_MM, RANGE_MAX_MM, RANGE_MIN_MM
from robot.platform import CONTROL_PERIOD_S, WHEEL_RADIUS_M, WHEEL_SEPARATION_M
from sim.layout import Layout
from sim.scenarios import load_scenario
from sim.world import World, WorldConfig

Clock = Callable[[], float]
WORLD_STEP_S = CONTROL_PERIOD_S
_EPS_S = 1e-6
CONDITIONS = ("over_current", "over_temperature", "under_voltage")


class SimClock:
    """A settable clock shared by devices and drivers in lockstep tests."""

    def __init__(self, start: float = 0.0):
        self.now = start

    def __call__(self) -> float:
        return self.now

    def advance(self, dt: float) -> float:
        self.now += dt
        return self.now


class StateControlledBus(VirtualBus):
    """A virtual bus whose controller state the test sets; in BusState.ERROR (bus-off) it is cut off:
    sends raise CanOperationError and nothing is received, as with a real controller gone bus-off."""

    def __init__(self, channel: Any = "channel-0", **kwargs: Any):
        super().__init__(channel=channel, **kwargs)
        self._state = can.BusState.ACTIVE

    @property
    def state(self) -> can.BusState:
        return self._state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self._state = new_state

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._state is can.BusState.ERROR:
            raise can.CanOperationError("bus off: transmit refused")
        super().send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._state is can.BusState.ERROR:
            while not self.queue.empty():  # frames on the wire are lost to a bus-off node
                self.queue.get_nowait()
            return None, False
        return super()._recv_internal(timeout)


def inject_error_frame(bus: can.BusABC, error_class: int, controller_status: int = 0) -> None:
    """Put an error frame on the bus with SocketCAN's layout: class bits in the id, status in data[1]."""
    data = bytes([0, controller_status & 0xFF, 0, 0, 0, 0, 0, 0])
    bus.send(can.Message(arbitration_id=error_class, is_error_frame=True, is_extended_id=False, data=data))


@dataclass(frozen=True)
class WheelCommandFrame:
    left_radps: float
    right_radps: float
    clear_faults: bool
    counter: int


def decode_wheel_command(msg: can.Message) -> WheelCommandFrame | BusErrorFrame | RejectedFrame | None:
    """A received frame as the motor controller sees it; None for frames that are not WHEEL_CMD."""
    result = decode_message(msg, (WHEEL_CMD,))
    if not isinstance(result, DecodedFrame):
        return result
    s = result.signals
    return WheelCommandFrame(
        s["LeftWheelSpeed"], s["RightWheelSpeed"], bool(s["ClearFaults"]), int(s["Counter"])
    )


def wheel_travel(dx: float, dy: float, yaw0: float, yaw1: float) -> np.ndarray:
    """Left and right wheel rotation (rad) that moves the base by (dx, dy) and turns it yaw0 -> yaw1 without
    slip: the travel along the mid-step heading and the turn; sideways motion (a push) turns no wheel."""
    d_yaw = (yaw1 - yaw0 + math.pi) % (2 * math.pi) - math.pi
    heading = yaw0 + d_yaw / 2
    ds = dx * math.cos(heading) + dy * math.sin(heading)
    half = d_yaw * WHEEL_SEPARATION_M / 2
    return np.array([ds - half, ds + half]) / WHEEL_RADIUS_M


class SimMotorController:
    """The base's motor controller: WHEEL_CMD in, World stepped, ENCODER_STATUS and MC_HEARTBEAT out."""

    def __init__(
        self,
        bus: can.BusABC,
        world: World,
        rng: np.random.Generator | None = None,
        *,
        deadman_s: float = 0.1,
        encoder_period_s: float = 0.02,
        heartbeat_period_s: float = 0.1,
        initial_ticks: tuple[int, int] = (0, 0),
    ):
        self.bus = bus
        self.world = world
        self.rng = rng
        self.deadman_s = deadman_s
        self.encoder_period_s = encoder_period_s
        self.heartbeat_period_s = heartbeat_period_s
        self.initial_ticks = np.array(initial_ticks, dtype=np.int64)
        self.transmitting = True
        self.conditions = dict.fromkeys(CONDITIONS, False)
        self.latched: set[str] = set()
        self.rejected = 0
        self.repeated = 0
        self.applied_log: list[tuple[float, float, float]] = []
        """(time, left, right) each time the wheel target the controller applies changes."""
        self.truth_log: list[tuple[float, float, float, float]] = []
        """(time, x, y, yaw) of the World after each step."""
        self._command = (0.0, 0.0)
        self._command_stamp: float | None = None
        self._last_counter: int | None = None
        self._target = (0.0, 0.0)
        self._t0: float | None = None
        self._now = 0.0
        self._next_world_step = math.inf
        self._next_encoder = math.inf
        self._next_heartbeat = math.inf
        self._encoder_counter = 0
        self._heartbeat_counter = 0
        # Wheel angles over the current World step: angle0 at seg_start, then seg_travel at a steady rate.
        self._seg_start = 0.0
        self._seg_angle0 = np.zeros(2)
        self._seg_travel = np.zeros(2)

    # -- test hooks ---------------------------------------------------------------------------------------
    def set_condition(self, name: str, present: bool) -> None:
        """Start or end a fault condition; its flag latches while present and until a ClearFaults after."""
        if name not in self.conditions:
            raise ValueError(f"condition {name!r}: expected one of {CONDITIONS}")
        self.conditions[name] = present
        if present:
            self.latched.add(name)

    @property
    def wheel_target(self) -> tuple[float, float]:
        """The wheel speeds the controller is driving now (after its deadman and fault latch)."""
        return self._target

    @property
    def deadman_tripped(self) -> bool:
        return self._deadman_tripped(self._now)

    # -- cycle --------------------------------------------------------------------------------------------
    def step(self, now: float) -> None:
        """Everything due at `now`: read commands (every call), step the World, send due frames."""
        if self._t0 is None:
            self._t0 = now
            self._seg_start = now
            self._next_world_step = self._next_encoder = self._next_heartbeat = now
        self._now = now
        self._receive(now)
        for name, present in self.conditions.items():
            if present:
                self.latched.add(name)
        self._apply_target(now)
        while now + _EPS_S >= self._next_world_step:
            self._step_world(self._next_world_step)
            self._next_world_step += WORLD_STEP_S
        if now + _EPS_S >= self._next_encoder:
            self._send_encoder(now)
            self._next_encoder += self.encoder_period_s
        if now + _EPS_S >= self._next_heartbeat:
            self._send_heartbeat()
            self._next_heartbeat += self.heartbeat_period_s

    def _receive(self, now: float) -> None:
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError:
                return
            if msg is None:
                return
            frame = decode_wheel_command(msg)
            if isinstance(frame, RejectedFrame):
                self.rejected += 1
            if not isinstance(frame, WheelCommandFrame):
                continue
            if frame.counter == self._last_counter:
                self.repeated += 1  # a stuck sender: not fresh
                continue
            self._last_counter = frame.counter
            self._command = (frame.left_radps, frame.right_radps)
            self._command_stamp = now
            if frame.clear_faults:
                self.latched = {name for name in self.latched if self.conditions[name]}

    def _deadman_tripped(self, now: float) -> bool:
        return self._command_stamp is None or now - self._command_stamp > self.deadman_s

    def _apply_target(self, now: float) -> None:
        target = (0.0, 0.0) if self.latched or self._deadman_tripped(now) else self._command
        if target != self._target or not self.applied_log:
            self.applied_log.append((now, *target))
        self._target = target

    def _angles_at(self, t: float) -> np.ndarray:
        tau = min(max(t - self._seg_start, 0.0), WORLD_STEP_S)
        return self._seg_angle0 + self._seg_travel * (tau / WORLD_STEP_S)

    def _step_world(self, t: float) -> None:
        self._seg_angle0 = self._angles_at(t)
        x0, y0, yaw0 = self.world.robot_pose
        v, w = wheels_to_twist(*self._target)
        self.world.step(np.array([v, w]), self.world.obstacle_xy)
        x1, y1, yaw1 = self.world.robot_pose
        self._seg_start = t
        self._seg_travel = wheel_travel(x1 - x0, y1 - y0, yaw0, yaw1)
        noise = self.world.config.odometry_noise
        if self.rng is not None and noise > 0:
            self._seg_travel = self._seg_travel * (1.0 + self.rng.normal(0.0, noise, 2))
        self.truth_log.append((t + WORLD_STEP_S, float(x1), float(y1), float(yaw1)))

    def ticks_at(self, t: float) -> tuple[int, int]:
        counts = np.floor(self._angles_at(t) * TICKS_PER_REV / (2 * math.pi)).astype(np.int64)
        left, right = (counts + self.initial_ticks) % TICK_MODULUS
        return int(left), int(right)

    def _send(self, msg: can.Message) -> None:
        if not self.transmitting:
            return
        # A device whose frames are not acknowledged just goes on; the driver notices the silence.
        with contextlib.suppress(can.CanError):
            self.bus.send(msg)

    def _send_encoder(self, now: float) -> None:
        left, right = self.ticks_at(now)
        self._send(
            encode_message(
                ENCODER_STATUS,
                {
                    "LeftTicks": left,
                    "RightTicks": right,
                    "OverCurrent": int("over_current" in self.latched),
                    "OverTemperature": int("over_temperature" in self.latched),
                    "UnderVoltage": int("under_voltage" in self.latched),
                    "CommsTimeout": int(self._deadman_tripped(now)),
                    "Counter": self._encoder_counter,
                },
            )
        )
        self._encoder_counter = (self._encoder_counter + 1) % 16

    def _send_heartbeat(self) -> None:
        state = 3 if self.latched else (2 if self._target != (0.0, 0.0) else 1)
        self._send(
            encode_message(
                MC_HEARTBEAT,
                {
                    "State": state,
                    "SupplyVoltage": 9.0 if self.conditions["under_voltage"] else 11.1,
                    "Temperature": 90 if self.conditions["over_temperature"] else 35,
                    "Counter": self._heartbeat_counter,
                },
            )
        )
        self._heartbeat_counter = (self._heartbeat_counter + 1) % 16


class SimRanger:
    """The front ranger: World.ultrasonic_range as RANGE_FRONT every 50 ms."""

    def __init__(
        self, bus: can.BusABC, world: World, rng: np.random.Generator | None = None, period_s: float = 0.05
    ):
        self.bus = bus
        self.world = world
        self.rng = rng
        self.period_s = period_s
        self.transmitting = True
        self.drop_next = 0
        """Measurements to skip sending (their counter values are lost on the wire)."""
        self.last_range_m: float | None = None
        self._counter = 0
        self._next = -math.inf

    def step(self, now: float) -> None:
        if now + _EPS_S < self._next:
            return
        self._next = now + self.period_s if self._next == -math.inf else self._next + self.period_s
        reading = self.world.ultrasonic_range(self.rng)
        self.last_range_m = reading
        mm = NO_ECHO_MM if reading is None else min(max(round(reading * 1000), RANGE_MIN_MM), RANGE_MAX_MM)
        msg = encode_message(RANGE_FRONT, {"RangeMm": mm, "Counter": self._counter})
        self._counter = (self._counter + 1) % 256
        if self.drop_next > 0:
            self.drop_next -= 1
            return
        if self.transmitting:
            with contextlib.suppress(can.CanError):
                self.bus.send(msg)


def open_world(
    robot_xy: tuple[float, float] = (-1.0, 0.0),
    robot_yaw: float = 0.0,
    target_xy: tuple[float, float] = (2.0, 2.0),
    scenario: str = "empty",
    config: WorldConfig | None = None,
) -> World:
    """A World with the robot placed and no obstacles: the bench the hil devices drive."""
    world = World(load_scenario(scenario), max_obstacles=0, config=config)
    world.reset(
        Layout(np.array(robot_xy, float), float(robot_yaw), np.array(target_xy, float), np.zeros((0, 2)))
    )
    return world


class HilRig:
    """Both simulated devices on one virtual channel, sharing one World, stepped on one clock."""

    def __init__(
        self,
        channel: str,
        world: World,
        clock: Clock,
        rng: np.random.Generator | None = None,
        initial_ticks: tuple[int, int] = (0, 0),
    ):
        self.channel = channel
        self.world = world
        self.clock = clock
        self.motor_bus = VirtualBus(channel=channel)
        self.ranger_bus = VirtualBus(channel=channel)
        self.motor = SimMotorController(self.motor_bus, world, rng, initial_ticks=initial_ticks)
        self.ranger = SimRanger(self.ranger_bus, world, rng)

    def step(self) -> None:
        now = self.clock()
        self.motor.step(now)
        self.ranger.step(now)

    def inject_error_frame(self, error_class: int, controller_status: int = 0) -> None:
        inject_error_frame(self.motor_bus, error_class, controller_status)

    def run(self, stop: threading.Event, tick_s: float = 0.01) -> None:
        """Real-time loop for the hil profile (clock = time.monotonic)."""
        while not stop.is_set():
            self.step()
            stop.wait(tick_s)

    def close(self) -> None:
        self.motor_bus.shutdown()
        self.ranger_bus.shutdown()
