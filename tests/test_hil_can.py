"""Hardware-in-the-loop on python-can's virtual bus: the real CAN drivers against the MuJoCo-backed devices.

Everything runs in lockstep in simulated time (10 ms ticks: driver spin, ranger spin, devices step), so the
timing assertions are exact and the tests take seconds. Each test has its own virtual channel.

Tolerances (odometry against the World's ground truth after "1 m forward, then 90 degrees left"):
- noise-free encoders: 2 mm and 0.2 degrees (the only error left is tick quantisation, 0.05 mm a tick);
- encoders with the World's odometry noise (2 % per wheel per 0.1 s step): 5 cm and 4 degrees, about three
  standard deviations of the random walk that noise makes over this path.
Deadman: the motor controller applies zero wheels at most 200 ms + one 20 ms WHEEL_CMD cycle after the last
fresh command.
"""

from __future__ import annotations

import math
import threading
import time
import uuid
from collections.abc import Callable

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.base.core import BaseState, Fault, OdometryState
from drivers.base.driver import BaseDriver
from drivers.can.codec import ERROR_CLASS_BUS_OFF
from drivers.sim_devices import HilRig, SimClock, StateControlledBus, open_world
from drivers.ultrasonic.driver import UltrasonicDriver
from robot.platform import FOOTPRINT_RADIUS_M

pytestmark = pytest.mark.hil

TICK_S = 0.01
COMMAND_PERIOD_S = 0.1  # the supervisor's rate
DEADMAN_BOUND_S = 0.2 + 0.02
START_XY = (-1.0, 0.0)
CRUISE_WHEEL_RADPS = 0.3 / 0.033  # both wheels at v = 0.3 m/s (WHEEL_CMD carries 0.001 rad/s steps)
CLASS_PROTOCOL_BUS_ERROR = 0x008 | 0x080

Policy = Callable[[OdometryState, float], tuple[float, float] | None]


class Bench:
    """One channel: HilRig (motor controller + ranger + World) and both real drivers, one clock."""

    def __init__(self, rng: np.random.Generator | None = None, robot_xy=START_XY, robot_yaw=0.0):
        self.channel = f"test-hil-can-{uuid.uuid4().hex}"
        self.clock = SimClock()
        self.world = open_world(robot_xy=robot_xy, robot_yaw=robot_yaw)
        self.start_pose = self.world.robot_pose
        # Counts start near the 16-bit wrap, so every drive crosses it.
        self.rig = HilRig(self.channel, self.world, self.clock, rng, initial_ticks=(60000, 64000))
        self.base_bus = StateControlledBus(channel=self.channel)
        self.range_bus = VirtualBus(channel=self.channel)
        self.base = BaseDriver(self.base_bus, self.clock)
        self.ranger = UltrasonicDriver(self.range_bus, self.clock)
        self.k = 0
        self.faults: list[tuple[float, Fault]] = []
        self.odometry: list[OdometryState] = []
        self.last_command_at: float | None = None
        self.driver_alive = True

    def run(
        self, seconds: float, policy: Policy | None = None, until: Callable[[], bool] | None = None
    ) -> None:
        """Tick for `seconds`; `policy(odometry, now)` gives a command every 100 ms (None: send none)."""
        end = self.k + round(seconds / TICK_S)
        while self.k < end:
            self.clock.now = self.k * TICK_S
            if policy is not None and self.k % round(COMMAND_PERIOD_S / TICK_S) == 0:
                command = policy(self.base.status().odometry, self.clock.now)
                if command is not None:
                    self.base.command(*command)
                    self.last_command_at = self.clock.now
            if self.driver_alive:
                result = self.base.spin_once()
                self.faults += [(e.stamp, e.fault) for e in result.faults]
                if result.odometry is not None:
                    self.odometry.append(result.odometry)
            self.ranger.spin_once()
            self.rig.step()
            self.k += 1
            if until is not None and until():
                return

    @property
    def motor(self):
        return self.rig.motor

    def truth(self) -> np.ndarray:
        """Ground truth relative to the start, in the start frame: (x, y, yaw)."""
        x, y, yaw = self.world.robot_pose - self.start_pose
        c, s = math.cos(self.start_pose[2]), math.sin(self.start_pose[2])
        return np.array([c * x + s * y, -s * x + c * y, math.remainder(yaw, 2 * math.pi)])

    def speed(self) -> float:
        v, _, w = self.world.robot_twist
        return abs(v) + abs(w)

    def zero_since(self, after: float) -> float | None:
        """When the motor controller first applied zero wheels at or after `after`."""
        for t, left, right in self.motor.applied_log:
            if t >= after - 1e-9 and left == 0.0 and right == 0.0:
                return t
        return None

    def close(self) -> None:
        self.base_bus.shutdown()
        self.range_bus.shutdown()
        self.rig.close()


@pytest.fixture
def bench_factory():
    benches: list[Bench] = []

    def make(**kwargs) -> Bench:
        benches.append(Bench(**kwargs))
        return benches[-1]

    yield make
    for bench in benches:
        bench.close()


def cruise(v: float = 0.3, w: float = 0.0) -> Policy:
    return lambda _odom, _now: (v, w)


def forward_then_turn() -> tuple[Policy, dict]:
    """1 m forward on odometry, then 90 degrees left in place, slowing down to each goal."""
    phase = {"name": "forward"}

    def policy(odometry: OdometryState, _now: float) -> tuple[float, float]:
        if phase["name"] == "forward":
            remaining = 1.0 - odometry.x
            if remaining > 0.002:
                return min(0.3, max(0.03, 1.5 * remaining)), 0.0
            phase["name"] = "turn"
        if phase["name"] == "turn":
            remaining = math.pi / 2 - odometry.yaw
            if remaining > 0.002:
                return 0.0, min(1.0, max(0.05, 2.0 * remaining))
            phase["name"] = "done"
        return 0.0, 0.0

    return policy, phase


# -- drive 1 m and turn 90 degrees ------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("seed", "position_tol_m", "yaw_tol_deg"),
    [(None, 0.002, 0.2), (0, 0.05, 4.0), (1, 0.05, 4.0), (2, 0.05, 4.0)],
    ids=["noise-free", "noise-seed0", "noise-seed1", "noise-seed2"],
)
def test_drive_1m_and_turn_90_degrees(bench_factory, seed, position_tol_m, yaw_tol_deg):
    rng = None if seed is None else np.random.default_rng(seed)
    bench = bench_factory(rng=rng)
    policy, phase = forward_then_turn()
    bench.run(15.0, policy, until=lambda: phase["name"] == "done" and bench.speed() < 1e-4)
    assert phase["name"] == "done", "the drive did not finish in 15 s of simulated time"
    bench.run(0.3)  # let the last encoder frames arrive
    odom = bench.base.status().odometry
    truth = bench.truth()
    position_error = math.hypot(odom.x - truth[0], odom.y - truth[1])
    yaw_error = abs(math.degrees(math.remainder(odom.yaw - truth[2], 2 * math.pi)))
    assert position_error < position_tol_m, f"odometry {odom} vs truth {truth}"
    assert yaw_error < yaw_tol_deg
    assert truth[0] == pytest.approx(1.0, abs=0.01 + position_tol_m), "the robot really went about 1 m"
    assert math.degrees(truth[2]) == pytest.approx(90.0, abs=0.5 + yaw_tol_deg)
    assert bench.base.status().state is BaseState.OK and not bench.faults
    assert bench.base.core.counters.encoder_lost == 0
    left_ticks, right_ticks = bench.motor.ticks_at(bench.clock.now)
    assert left_ticks < 60000 and right_ticks < 64000, "the counts wrapped past 65535 on the way"


def test_odometry_tracks_truth_along_the_way(bench_factory):
    """Noise-free: every World step's true pose against the odometry from the frame sent at that instant
    (the driver reads it one tick later)."""
    bench = bench_factory(rng=None)
    policy, phase = forward_then_turn()
    bench.run(15.0, policy, until=lambda: phase["name"] == "done")
    by_stamp = {round(o.stamp, 3): o for o in bench.odometry}
    x0, y0, yaw0 = bench.start_pose
    errors = []
    for t, x, y, yaw in bench.motor.truth_log:
        odom = by_stamp.get(round(t + TICK_S, 3))
        if odom is not None:
            errors.append(
                (
                    math.hypot(odom.x - (x - x0), odom.y - (y - y0)),
                    abs(math.remainder(odom.yaw - (yaw - yaw0), 2 * math.pi)),
                )
            )
    assert len(errors) > 50
    worst_position, worst_yaw = np.max(errors, axis=0)
    assert worst_position < 0.002 and math.degrees(worst_yaw) < 0.2


# -- deadman ----------------------------------------------------------------------------------------------
def test_driver_deadman_stops_the_wheels_within_200_ms_plus_one_cycle(bench_factory):
    bench = bench_factory()
    bench.run(1.0, cruise(0.3))
    assert bench.motor.wheel_target[0] == pytest.approx(CRUISE_WHEEL_RADPS, abs=1e-3)
    last = bench.last_command_at
    bench.run(1.0, policy=None)  # the supervisor dies; the driver keeps sending WHEEL_CMD
    stopped = bench.zero_since(last)
    assert stopped is not None
    assert 0.2 - 1e-9 <= stopped - last <= DEADMAN_BOUND_S + 1e-9, f"wheels zero {stopped - last:.3f} s after"
    assert not bench.motor.deadman_tripped, "the driver's zero commands kept the controller's deadman quiet"
    assert bench.speed() < 1e-3 and bench.base.status().deadman_expired
    assert bench.base.status().state is BaseState.OK, "a deadman stop is not a fault"


def test_controller_deadman_stops_the_wheels_when_the_driver_dies(bench_factory):
    bench = bench_factory()
    bench.run(1.0, cruise(0.3))
    died = bench.clock.now - TICK_S
    bench.driver_alive = False
    bench.run(0.5, cruise(0.3))
    stopped = bench.zero_since(died)
    assert stopped is not None and stopped - died <= 0.1 + 0.02 + 1e-9
    assert bench.motor.deadman_tripped and bench.speed() < 1e-3
    bench.driver_alive = True
    bench.run(TICK_S)
    assert bench.base.status().controller_deadman_tripped, "CommsTimeout reaches the driver"


# -- fault injection --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("error_class", "expected"),
    [
        (CLASS_PROTOCOL_BUS_ERROR, {Fault.ERROR_FRAME}),
        (ERROR_CLASS_BUS_OFF, {Fault.ERROR_FRAME, Fault.BUS_OFF}),
    ],
    ids=["bus-error", "bus-off-error-frame"],
)
def test_error_frame_faults_and_stops_until_cleared(bench_factory, error_class, expected):
    bench = bench_factory()
    bench.run(1.0, cruise(0.3))
    injected = bench.clock.now
    bench.rig.inject_error_frame(error_class)
    bench.run(1.0, cruise(0.3))  # the supervisor keeps commanding: the fault must hold anyway
    assert {f for _, f in bench.faults} == expected
    assert all(t == pytest.approx(injected + TICK_S) for t, _ in bench.faults), "published on the next spin"
    stopped = bench.zero_since(injected)
    assert stopped is not None and stopped - injected <= 0.02 + TICK_S + 1e-9
    assert bench.speed() < 1e-3 and bench.base.status().state is BaseState.FAULT
    assert bench.base.clear_faults()
    bench.run(0.5, cruise(0.3))
    assert bench.base.status().state is BaseState.OK
    assert bench.motor.wheel_target[0] == pytest.approx(CRUISE_WHEEL_RADPS, abs=1e-3), (
        "fresh commands move it after the clear"
    )


def test_bus_off_faults_and_the_controller_stops_on_its_own(bench_factory):
    bench = bench_factory()
    bench.run(1.0, cruise(0.3))
    went_off = bench.clock.now
    bench.base_bus.state = can.BusState.ERROR
    bench.run(0.5, cruise(0.3))
    faults = {f for _, f in bench.faults}
    assert {Fault.BUS_OFF, Fault.BUS_IO} <= faults, faults
    stopped = bench.zero_since(went_off)
    assert stopped is not None and stopped - went_off <= 0.1 + 0.02 + 1e-9, (
        "the controller's own 100 ms deadman"
    )
    assert bench.speed() < 1e-3
    bench.base.clear_faults()
    bench.run(0.3, cruise(0.3))
    assert bench.base.status().state is BaseState.FAULT, "clearing while still bus-off does not stick"
    bench.base_bus.state = can.BusState.ACTIVE
    bench.base.clear_faults()
    bench.run(0.5, cruise(0.3))
    assert bench.base.status().state is BaseState.OK
    assert bench.motor.wheel_target[0] == pytest.approx(CRUISE_WHEEL_RADPS, abs=1e-3)


def test_controller_fault_flag_faults_and_needs_the_condition_gone_to_clear(bench_factory):
    bench = bench_factory()
    bench.run(1.0, cruise(0.3))
    bench.motor.set_condition("over_current", True)
    raised = bench.clock.now
    bench.run(0.5, cruise(0.3))
    assert Fault.OVER_CURRENT in {f for _, f in bench.faults}
    assert bench.zero_since(raised) == pytest.approx(raised + TICK_S)
    assert bench.speed() < 1e-3
    bench.base.clear_faults()
    bench.run(0.5, cruise(0.3))
    assert Fault.CLEAR_FAILED in bench.base.status().faults, "the condition is still there"
    bench.motor.set_condition("over_current", False)
    bench.base.clear_faults()
    bench.run(0.5, cruise(0.3))
    assert bench.base.status().state is BaseState.OK and not bench.motor.latched
    assert bench.motor.wheel_target[0] == pytest.approx(CRUISE_WHEEL_RADPS, abs=1e-3)


# -- ranger -----------------------------------------------------------------------------------------------
def test_ranger_reads_the_wall_ahead(bench_factory):
    bench = bench_factory(rng=np.random.default_rng(3))
    bench.run(0.5)
    reading = bench.ranger.reading()
    wall_gap = 2.5 - START_XY[0] - FOOTPRINT_RADIUS_M  # arena wall at x = 2.5 m, ranger on the front edge
    assert not reading.stale and not reading.no_echo
    assert reading.range_m == pytest.approx(wall_gap, abs=0.01)
    assert bench.ranger.core.counters.frames == 10 and bench.ranger.core.counters.lost == 0


def test_ranger_no_echo_in_open_space(bench_factory):
    bench = bench_factory(robot_xy=(-2.0, -2.0), robot_yaw=math.pi / 4)  # 6.4 m of diagonal ahead
    bench.run(0.2)
    reading = bench.ranger.reading()
    assert reading.no_echo and reading.range_m is None and not reading.stale


def test_ranger_silence_is_stale_and_drops_are_counted(bench_factory):
    bench = bench_factory()
    bench.run(0.5)
    bench.rig.ranger.drop_next = 2
    bench.run(0.5)
    assert bench.ranger.core.counters.lost == 2
    bench.rig.ranger.transmitting = False
    silent_from = bench.clock.now
    last_fresh = bench.ranger.reading().stamp
    bench.run(0.3)
    assert bench.ranger.reading().stale
    # stale exactly 3 periods after the last frame
    assert bench.ranger.core.reading(last_fresh + 0.15).stale is False
    assert bench.ranger.core.reading(last_fresh + 0.151).stale
    assert last_fresh <= silent_from


# -- real time --------------------------------------------------------------------------------------------
def test_real_time_loops_drive_and_stop():
    """The `run` loops on threads with the monotonic clock, as the hil profile runs them. Scheduling on a
    loaded machine adds jitter, so the deadman bound here has 150 ms of slack; lockstep tests are exact."""
    channel = f"test-hil-can-rt-{uuid.uuid4().hex}"
    world = open_world()
    rig = HilRig(channel, world, time.monotonic)
    base_bus, range_bus = VirtualBus(channel=channel), VirtualBus(channel=channel)
    base = BaseDriver(base_bus, time.monotonic)
    ranger = UltrasonicDriver(range_bus, time.monotonic)
    readings: list = []
    stop = threading.Event()
    threads = [
        threading.Thread(target=rig.run, args=(stop,)),
        threading.Thread(target=base.run, args=(stop,)),
        threading.Thread(target=ranger.run, args=(stop, readings.append)),
    ]
    for thread in threads:
        thread.start()
    try:
        start = time.monotonic()
        while time.monotonic() - start < 0.8:
            base.command(0.3, 0.0)
            last = time.monotonic()
            time.sleep(COMMAND_PERIOD_S)
        time.sleep(0.6)
    finally:
        stop.set()
        for thread in threads:
            thread.join(timeout=2.0)
        for bus in (base_bus, range_bus):
            bus.shutdown()
        rig.close()
    assert not any(thread.is_alive() for thread in threads)
    assert base.status().faults == frozenset(), base.status().faults
    assert world.robot_pose[0] - START_XY[0] > 0.1, "it drove"
    stopped = [t for t, left, right in rig.motor.applied_log if t > last and left == right == 0.0]
    assert stopped and stopped[0] - last <= DEADMAN_BOUND_S + 0.15, f"{stopped[0] - last:.3f} s"
    assert len(readings) >= 10 and not readings[-1].stale
