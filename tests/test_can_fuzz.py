"""Every CAN decoder under random frames: no exception escapes, and nothing moves on garbage.

Frames are drawn with python-can's `check=False`, so they can be inconsistent in every way a bus (or a
buggy interface) could produce: data longer or shorter than the dlc, FD and remote flags on our ids,
extended ids up to 29 bits, error frames with any class. Ids are biased towards ours so the deep paths run.
"""

from __future__ import annotations

import math
import uuid

import can
import numpy as np
from can.interfaces.virtual import VirtualBus
from hypothesis import HealthCheck, find, given, settings
from hypothesis import strategies as st

from drivers.base.core import ZERO_WHEELS, BaseCore, EncoderReport, HeartbeatReport
from drivers.base.driver import BaseDriver, decode_base_message
from drivers.can.codec import (
    WHEEL_CMD,
    BusErrorFrame,
    DecodedFrame,
    RejectedFrame,
    database,
    decode_message,
    frame_checksum,
)
from drivers.sim_devices import (
    SimClock,
    SimMotorController,
    WheelCommandFrame,
    decode_wheel_command,
    open_world,
)
from drivers.ultrasonic.core import RangeReading, RangeReport
from drivers.ultrasonic.driver import UltrasonicDriver, decode_range_message
from sim.layout import Layout

OUR_IDS = [m.frame_id for m in database().messages]
SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def frames(draw, ids=None) -> can.Message:
    arbitration_id = draw(
        ids if ids is not None else st.one_of(st.sampled_from(OUR_IDS), st.integers(0, 0x1FFFFFFF))
    )
    data = draw(st.binary(min_size=0, max_size=64))
    dlc = draw(st.one_of(st.just(len(data)), st.integers(0, 64)))
    if draw(st.booleans()) and data:  # half the frames carry a valid checksum, so they reach the signals
        data = data[:-1] + bytes([frame_checksum(arbitration_id, data[:-1])])
    return can.Message(
        arbitration_id=arbitration_id,
        data=data,
        dlc=dlc,
        is_extended_id=draw(st.booleans()),
        is_remote_frame=draw(st.booleans()),
        is_error_frame=draw(st.integers(0, 9)) == 0,
        is_fd=draw(st.booleans()),
        check=False,
    )


def valid_checksum_frames(frame_id: int, length: int) -> st.SearchStrategy[can.Message]:
    """Any payload with a correct checksum: garbage that passes the CRC and must still be judged by range."""
    return st.binary(min_size=length - 1, max_size=length - 1).map(
        lambda p: can.Message(
            arbitration_id=frame_id, data=p + bytes([frame_checksum(frame_id, p)]), is_extended_id=False
        )
    )


ANY_FRAME = st.one_of(
    frames(),
    valid_checksum_frames(0x180, 8),
    valid_checksum_frames(0x181, 8),
    valid_checksum_frames(0x200, 4),
    valid_checksum_frames(0x100, 8),
)


FIND = settings(max_examples=5000, derandomize=True, database=None)


def test_the_strategy_reaches_every_signal_check():
    """Guards the fuzzing itself: random frames do get past the checksum into the decoders' range checks
    (`find` raises if no frame of the kind turns up)."""
    find(ANY_FRAME, lambda m: isinstance(decode_base_message(m), EncoderReport), settings=FIND)
    find(ANY_FRAME, lambda m: isinstance(decode_base_message(m), HeartbeatReport), settings=FIND)
    find(ANY_FRAME, lambda m: isinstance(decode_range_message(m), RangeReport), settings=FIND)
    find(ANY_FRAME, lambda m: isinstance(decode_wheel_command(m), WheelCommandFrame), settings=FIND)
    find(ANY_FRAME, lambda m: "out of range" in getattr(decode_base_message(m), "reason", ""), settings=FIND)
    find(ANY_FRAME, lambda m: isinstance(decode_base_message(m), BusErrorFrame), settings=FIND)


@SETTINGS
@given(ANY_FRAME)
def test_generic_decoder_never_raises(msg):
    for accept in (["WHEEL_CMD"], ["ENCODER_STATUS", "MC_HEARTBEAT"], ["RANGE_FRONT"]):
        result = decode_message(msg, accept)
        assert result is None or isinstance(result, DecodedFrame | BusErrorFrame | RejectedFrame)
        if isinstance(result, DecodedFrame):
            assert all(math.isfinite(v) for v in result.signals.values())


@SETTINGS
@given(ANY_FRAME)
def test_base_decoder_never_raises(msg):
    result = decode_base_message(msg)
    assert result is None or isinstance(
        result, EncoderReport | HeartbeatReport | BusErrorFrame | RejectedFrame
    )
    if isinstance(result, EncoderReport):
        assert 0 <= result.left_ticks < 65536 and 0 <= result.counter < 16


@SETTINGS
@given(ANY_FRAME)
def test_range_decoder_never_raises_and_only_yields_sensor_values(msg):
    result = decode_range_message(msg)
    assert result is None or isinstance(result, RangeReport | BusErrorFrame | RejectedFrame)
    if isinstance(result, RangeReport) and result.range_mm is not None:
        assert 20 <= result.range_mm <= 4000


@SETTINGS
@given(ANY_FRAME)
def test_motor_controller_decoder_never_raises_and_bounds_speeds(msg):
    result = decode_wheel_command(msg)
    assert result is None or isinstance(result, WheelCommandFrame | BusErrorFrame | RejectedFrame)
    if isinstance(result, WheelCommandFrame):
        assert abs(result.left_radps) <= 30.0005 and abs(result.right_radps) <= 30.0005


class RecordingBus(VirtualBus):
    """Keeps what the driver put on the wire, to judge the bytes rather than the driver's own account."""

    def __init__(self, channel: str):
        super().__init__(channel=channel)
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)
        super().send(msg, timeout)


@SETTINGS
@given(st.lists(ANY_FRAME, min_size=1, max_size=30))
def test_base_driver_on_garbage_never_moves(messages):
    """Garbage (and checksum-valid frames with random fields) on the bus, no command from upstream: every
    WHEEL_CMD the driver sends is zero and no exception escapes."""
    channel = f"test-can-fuzz-{uuid.uuid4().hex}"
    clock = SimClock()
    noise, driver_bus = VirtualBus(channel=channel), RecordingBus(channel)
    try:
        driver = BaseDriver(driver_bus, clock)
        for k, msg in enumerate(messages):
            clock.now = k * 0.01
            noise.send(msg)
            result = driver.spin_once()
            assert result.sent is None or result.sent.wheels == ZERO_WHEELS
        assert driver_bus.sent, "the driver keeps sending WHEEL_CMD, zero"
        for sent in driver_bus.sent:
            decoded = decode_message(sent, [WHEEL_CMD])
            assert isinstance(decoded, DecodedFrame)
            assert decoded.signals["LeftWheelSpeed"] == 0.0 and decoded.signals["RightWheelSpeed"] == 0.0
    finally:
        noise.shutdown()
        driver_bus.shutdown()


@SETTINGS
@given(st.lists(ANY_FRAME, min_size=1, max_size=30))
def test_ultrasonic_driver_on_garbage_never_raises(messages):
    channel = f"test-can-fuzz-{uuid.uuid4().hex}"
    clock = SimClock()
    noise, driver_bus = VirtualBus(channel=channel), VirtualBus(channel=channel)
    try:
        driver = UltrasonicDriver(driver_bus, clock)
        for k, msg in enumerate(messages):
            clock.now = k * 0.01
            noise.send(msg)
            reading = driver.spin_once()
            assert reading is None or isinstance(reading, RangeReading)
            current = driver.reading()
            assert current.range_m is None or 0.02 <= current.range_m <= 4.0
    finally:
        noise.shutdown()
        driver_bus.shutdown()


_WORLD = open_world()
_START = _WORLD.robot_pose


@SETTINGS
@given(st.lists(frames(ids=st.sampled_from(OUR_IDS)), min_size=1, max_size=20))
def test_motor_controller_moves_only_on_valid_frames(messages):
    """The simulated controller under garbage: no exception; its wheels stay zero unless a frame passed
    every check (a valid WHEEL_CMD is a command, however it was made)."""
    channel = f"test-can-fuzz-{uuid.uuid4().hex}"
    noise, device_bus = VirtualBus(channel=channel), VirtualBus(channel=channel)
    try:
        _WORLD.reset(Layout(_START[:2].copy(), float(_START[2]), np.array([2.0, 2.0]), np.zeros((0, 2))))
        motor = SimMotorController(device_bus, _WORLD)
        for k, msg in enumerate(messages):
            noise.send(msg)
            motor.step(k * 0.01)
            if motor.wheel_target != (0.0, 0.0):
                assert any(isinstance(decode_wheel_command(m), WheelCommandFrame) for m in messages[: k + 1])
    finally:
        noise.shutdown()
        device_bus.shutdown()


@SETTINGS
@given(
    st.lists(
        st.tuples(
            st.floats(allow_nan=True, allow_infinity=True), st.floats(allow_nan=True, allow_infinity=True)
        ),
        min_size=1,
        max_size=20,
    )
)
def test_core_commands_stay_finite_and_inside_the_limits(commands):
    core = BaseCore(0.0)
    for k, (v, w) in enumerate(commands):
        now = k * 0.01
        core.on_encoder(EncoderReport(0, 0, False, False, False, False, k % 16), now)
        accepted = core.command(v, w, now)
        assert accepted == (math.isfinite(v) and math.isfinite(w))
        wheels = core.tick(now).wheels
        assert math.isfinite(wheels.left_radps) and math.isfinite(wheels.right_radps)
        assert max(abs(wheels.left_radps), abs(wheels.right_radps)) <= core.config.max_wheel_radps + 1e-9
        if not accepted and k == 0:
            assert wheels == ZERO_WHEELS
