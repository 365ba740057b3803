"""The base driver as a node: `cmd/safe` in (nothing else moves the wheels), `odom` and `base/fault` out.

The bus comes from the profile's `[nodes.base]`: `interface = "socketcan"`, `channel = "can0"` on the robot;
`interface = "virtual"` in hil, where python-can's virtual bus only connects buses of one process, so the hil
profile runs this node inside `drivers.hil_rig_node.HilRigNode` beside the simulated devices.

Standalone, each tick runs the driver until just before the next tick is due (`spin_until`): frames are read,
and stamped, as they arrive, and WHEEL_CMD keeps its own 20 ms cycle whatever the loop rate; the runtime's
tick only adds the heartbeat. Commands arrive on a zenoh thread and wait in a one-slot mailbox (with their
arrival time, which is what the deadman measures) for the loop thread, the only one that touches the driver.

Published faults: each `drivers.base.core.Fault` once when it becomes active (and again every
`fault_repeat_s` while it stays active, for late subscribers), `active=False` when a clear succeeds, and
`code="deadman"` when the wheels stop because cmd/safe went silent (`active=False` when commands resume). A
deadman stop is not a fault of the base; it is reported because it means the supervisor went quiet.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Mapping
from typing import Any

import can
import msgspec

from drivers.base.core import BaseConfig, BaseState, Fault, OdometryState, wrap_angle
from drivers.base.driver import BaseDriver, SpinResult
from robot.messages import BaseFault, EncodeError, Odometry, VelocityCommand
from robot.platform import WHEEL_RADIUS_M, WHEEL_SEPARATION_M
from robot.runtime import Node, NodeContext
from robot.topics import BASE_FAULT, CMD_SAFE, ODOM

log = logging.getLogger("sanav.base")

ODOM_FRAME = "odom"
DEADMAN_CODE = "deadman"
FRAME_WAIT_MARGIN_S = 0.002
"""`spin_until` hands the loop back this long before its next tick is due (time for the heartbeat)."""
MAX_FRAME_WAIT_S = 0.01
"""One blocking read waits at most this long, so WHEEL_CMD leaves within 10 ms of its slot on a silent bus."""


class CanBusOptions(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """`[nodes.base]` / `[nodes.ultrasonic]` of a profile; an unknown key is an error at start-up."""

    interface: str = "socketcan"
    channel: str = "can0"
    rate_hz: float | None = None
    """Loop (heartbeat) rate; default the profile's `rates.base_hz` / `rates.ultrasonic_hz`."""
    fault_repeat_s: float = 1.0
    """Base only: how often a still-active fault is published again."""


def parse_bus_options(options: Mapping[str, Any], section: str) -> CanBusOptions:
    try:
        return msgspec.convert(dict(options), CanBusOptions)
    except msgspec.ValidationError as exc:
        raise ValueError(f"[nodes.{section}]: {exc}") from None


def open_can_bus(options: CanBusOptions, node: str, *, warn_virtual: bool = True) -> can.BusABC:
    """The bus a driver node reads; raises `can.CanError`/`OSError` when it cannot be opened (exit 1)."""
    if options.interface == "virtual" and warn_virtual:
        log.warning("%s: python-can's virtual bus %r only reaches buses of this process; for hil run "
                    "drivers.hil_rig_node:HilRigNode, which holds the drivers and the simulated devices",
                    node, options.channel)
    return can.Bus(interface=options.interface, channel=options.channel)


def frame_deadline_s(ctx: NodeContext) -> float:
    """When a driver's spinning must hand the loop back: just before the next tick is due (now if unknown)."""
    if ctx.schedule is None:
        return time.monotonic()
    return ctx.schedule.next_due_s - FRAME_WAIT_MARGIN_S


def monotonic_to_epoch_ns(stamp_s: float, now_s: float | None = None, now_ns: int | None = None) -> int:
    """A monotonic-clock time as ns since the epoch on the host's realtime clock (messages carry those)."""
    now_s = time.monotonic() if now_s is None else now_s
    now_ns = time.time_ns() if now_ns is None else now_ns
    return max(0, now_ns - round((now_s - stamp_s) * 1e9))


class IntervalTwist:
    """Body velocity over the interval between successive odometry poses that are at least `min_dt_s` apart.

    Why not the core's per-frame twist: the driver stamps a frame when it reads it, so two ENCODER_STATUS
    frames read in one spin (after a late loop) are microseconds apart and the second one's v is ds / ~0.
    Poses closer than `min_dt_s` keep the previous twist and the older reference.
    """

    def __init__(self, min_dt_s: float = 0.005) -> None:
        self.min_dt_s = min_dt_s
        self._reference: OdometryState | None = None
        self.v = self.w = 0.0

    def update(self, state: OdometryState) -> tuple[float, float]:
        ref = self._reference
        if ref is None or not math.isfinite(ref.stamp):
            self._reference = state
            return self.v, self.w
        dt = state.stamp - ref.stamp
        if dt < self.min_dt_s:
            return self.v, self.w
        d_yaw = wrap_angle(state.yaw - ref.yaw)
        heading = ref.yaw + d_yaw / 2.0
        ds = (state.x - ref.x) * math.cos(heading) + (state.y - ref.y) * math.sin(heading)
        self.v, self.w = ds / dt, d_yaw / dt
        self._reference = state
        return self.v, self.w


def odometry_message(state: OdometryState, v: float, w: float, stamp_ns: int) -> Odometry:
    left = (v - w * WHEEL_SEPARATION_M / 2.0) / WHEEL_RADIUS_M
    right = (v + w * WHEEL_SEPARATION_M / 2.0) / WHEEL_RADIUS_M
    return Odometry(stamp_ns=stamp_ns, frame_id=ODOM_FRAME, x_m=state.x, y_m=state.y, yaw_rad=state.yaw,
                    v_mps=v, w_radps=w, wheel_left_radps=left, wheel_right_radps=right)


class BaseNode(Node):
    """The differential-drive base on CAN: obeys cmd/safe only; publishes odometry and faults."""

    name = "base"
    rate_key = "base_hz"

    def __init__(self, options: Mapping[str, Any] | None = None, *, bus: can.BusABC | None = None) -> None:
        super().__init__(options)
        self.config = parse_bus_options(self.options, "base")
        self.bus = bus
        """Given: used as is and left open (hil, tests). None: opened from the options in setup, closed after."""
        self._owns_bus = bus is None
        self.driver: BaseDriver | None = None
        self.twist = IntervalTwist()
        self.odometry_dropped = 0
        self._mailbox: tuple[float, float, float] | None = None
        self._mailbox_lock = threading.Lock()
        self._clear_requested = threading.Event()
        self._last_command_s: float | None = None
        """Arrival of the last accepted command: what the deadman report measures."""
        self._deadman_reported = False
        self._was_faulted: frozenset[Fault] = frozenset()
        self._fault_since_s: float | None = None
        self._last_repeat_s = -math.inf
        self.warn_virtual = True

    # -- lifecycle -----------------------------------------------------------------------------------------
    def setup(self, ctx: NodeContext) -> None:
        if self.bus is None:
            self.bus = open_can_bus(self.config, ctx.name, warn_virtual=self.warn_virtual)
        self.driver = BaseDriver(self.bus, time.monotonic, BaseConfig(command_timeout_s=ctx.profile.timeouts.base_deadman_s))
        self._odom = ctx.publisher(ODOM)
        self._faults = ctx.publisher(BASE_FAULT)
        self.commands = ctx.subscribe(CMD_SAFE, self._on_command)

    def step(self, ctx: NodeContext) -> None:
        self.spin_until(ctx, frame_deadline_s(ctx))

    def teardown(self, ctx: NodeContext) -> None:
        """Wheels to zero: a zero command, sent at once (the next WHEEL_CMD slot is at most 20 ms away)."""
        driver = self.driver
        if driver is not None:
            driver.core.command(0.0, 0.0, time.monotonic())
            deadline = time.monotonic() + 0.05
            while time.monotonic() < deadline:
                if driver.spin_once(wait_s=0.005).sent is not None:
                    break
        if self._owns_bus and self.bus is not None:
            self.bus.shutdown()

    # -- inputs --------------------------------------------------------------------------------------------
    def _on_command(self, command: VelocityCommand) -> None:
        """zenoh thread: leave the newest command, with its arrival time, for the loop thread."""
        with self._mailbox_lock:
            self._mailbox = (command.v_mps, command.w_radps, time.monotonic())

    def request_clear_faults(self) -> None:
        """Ask for an explicit fault clear (thread-safe; done on the loop thread's next spin)."""
        self._clear_requested.set()

    # -- the driver ----------------------------------------------------------------------------------------
    def spin_until(self, ctx: NodeContext, deadline_s: float) -> None:
        """Spin the driver, waiting for frames, until `deadline_s` (at least once)."""
        while True:
            self.spin(ctx, min(max(deadline_s - time.monotonic(), 0.0), MAX_FRAME_WAIT_S))
            if time.monotonic() >= deadline_s:
                return

    def spin(self, ctx: NodeContext, wait_s: float = 0.0) -> SpinResult:
        """One driver spin (reads may wait up to `wait_s`), then publish what it produced."""
        assert self.driver is not None, "setup() first"
        driver = self.driver
        with self._mailbox_lock:
            command, self._mailbox = self._mailbox, None
        if command is not None and driver.core.command(command[0], command[1], command[2]):
            self._last_command_s = command[2]
        if self._clear_requested.is_set():
            self._clear_requested.clear()
            driver.clear_faults()
        result = driver.spin_once(wait_s)
        now_s, now_ns = time.monotonic(), time.time_ns()
        if result.odometry is not None:
            self._publish_odometry(result.odometry, now_s, now_ns)
        for event in result.faults:
            self._faults.put(BaseFault(stamp_ns=monotonic_to_epoch_ns(event.stamp, now_s, now_ns), active=True,
                                       code=event.fault.value, detail=event.detail))
            log.warning("base: fault %s: %s", event.fault.value, event.detail)
        self._report_status(now_s, now_ns)
        return result

    def _publish_odometry(self, state: OdometryState, now_s: float, now_ns: int) -> None:
        v, w = self.twist.update(state)
        try:
            self._odom.put(odometry_message(state, v, w, monotonic_to_epoch_ns(state.stamp, now_s, now_ns)))
        except EncodeError as exc:  # an implausible twist must not take the driver loop down
            self.odometry_dropped += 1
            if self.odometry_dropped == 1:
                log.warning("base: odometry not published (further ones only counted): %s", exc)

    def _report_status(self, now_s: float, now_ns: int) -> None:
        assert self.driver is not None
        status = self.driver.core.status(now_s)
        if status.state is BaseState.FAULT:
            self._was_faulted |= status.faults
            if self._fault_since_s is None:
                self._fault_since_s = self._last_repeat_s = now_s
            elif now_s - self._last_repeat_s >= self.config.fault_repeat_s:
                for fault in sorted(status.faults):
                    self._faults.put(BaseFault(stamp_ns=now_ns, active=True, code=fault.value, detail="still active"))
                self._last_repeat_s = now_s
        else:
            self._fault_since_s = None
            if status.state is BaseState.OK and self._was_faulted:
                for fault in sorted(self._was_faulted):
                    self._faults.put(BaseFault(stamp_ns=now_ns, active=False, code=fault.value, detail="cleared"))
                log.info("base: faults cleared")
                self._was_faulted = frozenset()
        timeout = self.driver.core.config.command_timeout_s
        last = self._last_command_s
        expired = last is not None and now_s - last > timeout
        if expired != self._deadman_reported:
            detail = f"no cmd/safe for {timeout:g} s: wheels zero" if expired else "cmd/safe resumed"
            self._faults.put(BaseFault(stamp_ns=now_ns, active=expired, code=DEADMAN_CODE, detail=detail))
            self._deadman_reported = expired
