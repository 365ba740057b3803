"""The base driver's pure core and codec, by hand-computed numbers; the python-can shell on a virtual bus.

Geometry (robot/platform.py): wheel radius r = 0.033 m, separation L = 0.160 m; 4096 ticks per revolution,
so one tick is 2 pi r / 4096 = 5.0621e-5 m of wheel travel.
"""

from __future__ import annotations

import math
import time
import uuid

import can
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.base.core import (
    MAX_WHEEL_RADPS,
    ZERO_WHEELS,
    BaseConfig,
    BaseCore,
    BaseState,
    BusCondition,
    EncoderReport,
    Fault,
    HeartbeatReport,
    HeartbeatState,
    WheelOdometry,
    tick_delta,
    twist_to_wheels,
    wheels_to_twist,
)
from drivers.base.driver import BaseDriver, decode_base_message
from drivers.can.codec import (
    ENCODER_STATUS,
    MC_HEARTBEAT,
    WHEEL_CMD,
    BusErrorFrame,
    DecodedFrame,
    RejectedFrame,
    crc8_j1850,
    database,
    decode_message,
    encode_message,
    frame_checksum,
)
from drivers.sim_devices import SimClock

M_PER_TICK = 2 * math.pi * 0.033 / 4096


def encoder(left: int = 0, right: int = 0, counter: int = 0, **flags: bool) -> EncoderReport:
    return EncoderReport(
        left_ticks=left,
        right_ticks=right,
        over_current=flags.get("over_current", False),
        over_temperature=flags.get("over_temperature", False),
        under_voltage=flags.get("under_voltage", False),
        comms_timeout=flags.get("comms_timeout", False),
        counter=counter,
    )


class LiveController:
    """Feeds a core the frames of a healthy controller, so only the behaviour under test changes."""

    def __init__(self, core: BaseCore):
        self.core = core
        self.counter = 0

    def frame(self, now: float, **flags: bool) -> None:
        self.counter = (self.counter + 1) % 16
        self.core.on_encoder(encoder(counter=self.counter, **flags), now)
        self.core.on_heartbeat(HeartbeatReport(HeartbeatState.READY, 11.1, 35.0, self.counter), now)


# -- kinematics --------------------------------------------------------------------------------------------
def test_twist_to_wheels_by_hand():
    straight = twist_to_wheels(0.33, 0.0)
    assert straight.left_radps == pytest.approx(10.0) and straight.right_radps == pytest.approx(10.0)
    spin = twist_to_wheels(0.0, 1.0)  # each wheel 0.08 m from the centre: 0.08 / 0.033
    assert spin.left_radps == pytest.approx(-2.424242, abs=1e-6)
    assert spin.right_radps == pytest.approx(2.424242, abs=1e-6)
    arc = twist_to_wheels(0.2, 0.5)  # (0.2 -+ 0.04) / 0.033
    assert arc.left_radps == pytest.approx(4.848485, abs=1e-6)
    assert arc.right_radps == pytest.approx(7.272727, abs=1e-6)
    assert wheels_to_twist(arc.left_radps, arc.right_radps) == pytest.approx((0.2, 0.5))


def test_twist_is_clamped_to_the_action_space():
    assert twist_to_wheels(1.0, 0.0).left_radps == pytest.approx(0.55 / 0.033)
    assert twist_to_wheels(-0.3, 0.0) == ZERO_WHEELS, "v_min is 0: the base never reverses"
    assert twist_to_wheels(0.0, 5.0).right_radps == pytest.approx(0.12 / 0.033)
    fastest = twist_to_wheels(0.55, 1.5)
    assert fastest.right_radps == pytest.approx(0.67 / 0.033) == pytest.approx(MAX_WHEEL_RADPS)
    assert pytest.approx(20.303, abs=1e-3) == MAX_WHEEL_RADPS
    assert twist_to_wheels(math.nan, 0.0) == ZERO_WHEELS
    assert twist_to_wheels(0.1, math.inf) == ZERO_WHEELS


def test_a_wheel_limit_scales_both_wheels_and_keeps_the_turn_radius():
    limited = twist_to_wheels(0.55, 1.5, max_wheel_radps=10.0)
    assert limited.right_radps == pytest.approx(10.0)
    assert limited.left_radps == pytest.approx((0.43 / 0.033) * 10.0 / (0.67 / 0.033))
    v, w = wheels_to_twist(limited.left_radps, limited.right_radps)
    assert v / w == pytest.approx(0.55 / 1.5)


# -- odometry ----------------------------------------------------------------------------------------------
def test_tick_delta_across_the_wrap():
    assert tick_delta(65000, 3560) == 4096
    assert tick_delta(3560, 65000) == -4096
    assert tick_delta(100, 100) == 0
    assert tick_delta(0, 32767) == 32767
    assert tick_delta(0, 32769) == -32767


def test_one_revolution_forward_across_the_wrap():
    odometry = WheelOdometry()
    odometry.update(65000, 65000, 0.0)
    state = odometry.update(3560, 3560, 1.0)  # 65000 + 4096 - 65536
    assert state.x == pytest.approx(2 * math.pi * 0.033)  # 0.207345 m
    assert state.y == pytest.approx(0.0) and state.yaw == pytest.approx(0.0)
    assert state.v == pytest.approx(0.207345, abs=1e-6) and state.w == pytest.approx(0.0)


def test_turn_in_place_by_hand():
    odometry = WheelOdometry()
    odometry.update(0, 0, 0.0)
    state = odometry.update(-2483 % 65536, 2483, 0.5)
    # each wheel 2483 ticks = 0.1256928 m; yaw = 2 * 0.1256928 / 0.16
    assert state.yaw == pytest.approx(1.571160, abs=1e-6)
    assert math.hypot(state.x, state.y) == pytest.approx(0.0, abs=1e-12)
    assert state.w == pytest.approx(1.571160 / 0.5, abs=1e-5)


def test_one_wheel_arc_uses_the_midpoint_heading():
    odometry = WheelOdometry()
    odometry.update(0, 0, 0.0)
    state = odometry.update(0, 4096, 1.0)
    # ds = 0.2073450 / 2 = 0.1036725 m, dyaw = 0.2073450 / 0.16 = 1.295906 rad, heading dyaw / 2
    assert state.yaw == pytest.approx(1.295906, abs=1e-6)
    assert state.x == pytest.approx(0.1036725 * math.cos(0.647953), abs=1e-6)
    assert state.y == pytest.approx(0.1036725 * math.sin(0.647953), abs=1e-6)


def test_odometry_reset_sets_a_new_origin():
    odometry = WheelOdometry()
    odometry.update(10, 10, 0.0)
    odometry.reset(1.0, 2.0, 3 * math.pi)
    first = odometry.update(5000, 5000, 1.0)
    assert (first.x, first.y) == (1.0, 2.0) and first.yaw == pytest.approx(-math.pi)
    assert first.v == 0.0, "the first counts after a reset are the reference, not a jump"


# -- deadman -----------------------------------------------------------------------------------------------
def test_deadman_zeroes_the_wheels_after_200_ms():
    core = BaseCore(0.0)
    controller = LiveController(core)
    controller.frame(0.0)
    assert core.tick(0.0).wheels == ZERO_WHEELS, "no command yet"
    assert core.command(0.33, 0.0, now=0.05)
    controller.frame(0.1)
    controller.frame(0.2)
    assert core.tick(0.25).wheels.left_radps == pytest.approx(10.0), "200 ms after the command: still fresh"
    assert core.tick(0.2501).wheels == ZERO_WHEELS
    assert core.status(0.2501).deadman_expired
    assert core.state is BaseState.OK, "the deadman is not a fault: a fresh command moves again"
    core.command(0.33, 0.0, now=0.26)
    assert core.tick(0.26).wheels.left_radps == pytest.approx(10.0)


def test_non_finite_commands_are_refused_and_do_not_feed_the_deadman():
    core = BaseCore(0.0)
    LiveController(core).frame(0.0)
    core.command(0.33, 0.0, now=0.0)
    assert not core.command(math.nan, 0.0, now=0.1)
    assert core.counters.commands_rejected == 1
    assert core.tick(0.1).wheels.left_radps == pytest.approx(10.0), "the last good command still stands"
    assert core.tick(0.21).wheels == ZERO_WHEELS, "...but only until its own deadline"


# -- faults ------------------------------------------------------------------------------------------------
def test_error_frame_latches_until_an_explicit_clear_and_a_fresh_command():
    core = BaseCore(0.0)
    controller = LiveController(core)
    controller.frame(0.0)
    core.command(0.33, 0.0, now=0.0)
    core.on_error_frame("protocol,bus_error", bus_off=False, now=0.01)
    assert core.tick(0.01).wheels == ZERO_WHEELS
    events = core.drain_events()
    assert [(e.fault, e.detail) for e in events] == [(Fault.ERROR_FRAME, "protocol,bus_error")]
    core.on_error_frame("protocol", bus_off=False, now=0.02)
    assert core.drain_events() == [], "a fault is published once when it becomes active"
    core.command(0.33, 0.0, now=0.03)
    controller.frame(0.04)
    assert core.tick(0.04).wheels == ZERO_WHEELS, "commands do not clear a fault"

    assert core.clear_faults(0.05)
    out = core.tick(0.05)
    assert core.state is BaseState.CLEARING and out.clear_faults and out.wheels == ZERO_WHEELS
    controller.frame(0.06)
    assert core.state is BaseState.OK
    assert core.tick(0.06).wheels == ZERO_WHEELS, "the command from before the clear must not resume motion"
    core.command(0.33, 0.0, now=0.07)
    out = core.tick(0.07)
    assert out.wheels.left_radps == pytest.approx(10.0) and not out.clear_faults


def test_bus_off_error_frame_raises_both_faults():
    core = BaseCore(0.0)
    core.on_error_frame("bus_off", bus_off=True, now=0.0)
    assert core.status(0.0).faults == {Fault.ERROR_FRAME, Fault.BUS_OFF}


def test_bus_condition_bus_off_is_a_fault_and_error_passive_is_not():
    core = BaseCore(0.0)
    LiveController(core).frame(0.0)
    core.on_bus_condition(BusCondition.PASSIVE, 0.0)
    assert core.state is BaseState.OK and core.status(0.0).bus is BusCondition.PASSIVE
    core.on_bus_condition(BusCondition.BUS_OFF, 0.01)
    assert core.state is BaseState.FAULT and Fault.BUS_OFF in core.status(0.01).faults


def test_controller_fault_flag_and_a_clear_that_fails():
    core = BaseCore(0.0)
    controller = LiveController(core)
    controller.frame(0.0, over_current=True)
    assert core.status(0.0).faults == {Fault.OVER_CURRENT}
    core.clear_faults(0.01)
    controller.frame(0.02, over_current=True)  # the controller has not acted on ClearFaults yet
    assert core.state is BaseState.CLEARING
    controller.frame(0.3, over_current=True)
    assert core.state is BaseState.CLEARING
    core.tick(0.3)
    assert core.state is BaseState.CLEARING, "clear_timeout_s is 0.3 s after the clear at 0.01"
    core.tick(0.32)
    assert core.state is BaseState.FAULT and Fault.CLEAR_FAILED in core.status(0.32).faults
    assert "over_current" in core.drain_events()[-1].detail


@pytest.mark.parametrize(
    ("flag", "fault"),
    [
        ("over_current", Fault.OVER_CURRENT),
        ("over_temperature", Fault.OVER_TEMPERATURE),
        ("under_voltage", Fault.UNDER_VOLTAGE),
    ],
)
def test_each_controller_flag_is_its_own_fault(flag, fault):
    core = BaseCore(0.0)
    core.command(0.33, 0.0, 0.0)
    LiveController(core).frame(0.0, **{flag: True})
    assert core.status(0.0).faults == {fault}
    assert core.tick(0.0).wheels == ZERO_WHEELS


def test_comms_timeout_flag_is_status_not_fault():
    core = BaseCore(0.0)
    LiveController(core).frame(0.0, comms_timeout=True)
    status = core.status(0.0)
    assert status.controller_deadman_tripped and status.state is BaseState.OK


def test_silent_controller_is_a_fault():
    core = BaseCore(0.0)
    controller = LiveController(core)
    controller.frame(0.0)
    core.command(0.33, 0.0, now=0.1)
    assert core.tick(0.15).wheels.left_radps == pytest.approx(10.0)
    assert core.tick(0.1501).wheels == ZERO_WHEELS
    assert core.status(0.1501).faults == {Fault.CONTROLLER_SILENT}


def test_heartbeat_fault_state_is_a_fault():
    core = BaseCore(0.0)
    core.on_heartbeat(HeartbeatReport(HeartbeatState.FAULT, 11.1, 35.0, 0), 0.0)
    assert core.status(0.0).faults == {Fault.CONTROLLER_FAULT_STATE}


def test_encoder_counter_gaps_and_repeats():
    core = BaseCore(0.0)
    for counter in (14, 15, 0, 3):  # 15 -> 0 wraps without loss; 0 -> 3 loses two frames
        assert core.on_encoder(encoder(counter=counter), 0.0) is not None
    assert core.on_encoder(encoder(left=500, counter=3), 0.0) is None, "a repeated counter is not fresh"
    assert core.counters.encoder_lost == 2 and core.counters.encoder_repeated == 1
    assert core.odometry.state.x == 0.0, "the repeated frame was not integrated"


def test_config_refuses_wheel_limits_the_frame_cannot_carry():
    with pytest.raises(ValueError, match="30 rad/s"):
        BaseConfig(max_wheel_radps=31.0)


# -- codec -------------------------------------------------------------------------------------------------
def test_crc8_j1850_check_value():
    assert crc8_j1850(b"123456789") == 0x4B  # the catalogued check value of CRC-8/SAE-J1850


def test_dbc_layout():
    db = database()
    layout = {m.name: (m.frame_id, m.length, m.cycle_time, tuple(m.senders)) for m in db.messages}
    assert layout == {
        "WHEEL_CMD": (0x100, 8, 20, ("SANAV_PC",)),
        "ENCODER_STATUS": (0x180, 8, 20, ("BASE_MC",)),
        "MC_HEARTBEAT": (0x181, 8, 100, ("BASE_MC",)),
        "RANGE_FRONT": (0x200, 4, 50, ("RANGER",)),
    }
    for message in db.messages:
        checksum = message.get_signal_by_name("Checksum")
        assert checksum.start == 8 * message.length - 8, f"{message.name}: checksum is the last byte"


def test_wheel_cmd_bytes_by_hand():
    msg = encode_message(
        WHEEL_CMD, {"LeftWheelSpeed": -1.234, "RightWheelSpeed": 20.0, "ClearFaults": 1, "Counter": 9}
    )
    # -1234 = 0xFB2E and 20000 = 0x4E20, little-endian; ClearFaults bit 32; Counter in bits 48..51
    assert bytes(msg.data[:7]) == bytes([0x2E, 0xFB, 0x20, 0x4E, 0x01, 0x00, 0x09])
    assert msg.data[7] == frame_checksum(0x100, bytes(msg.data[:7]))
    decoded = decode_message(msg, [WHEEL_CMD])
    assert isinstance(decoded, DecodedFrame)
    assert decoded.signals["LeftWheelSpeed"] == pytest.approx(-1.234)
    assert decoded.signals["ClearFaults"] == 1 and decoded.signals["Counter"] == 9


def _good_encoder_frame() -> can.Message:
    return encode_message(
        ENCODER_STATUS, {"LeftTicks": 65535, "RightTicks": 1, "OverCurrent": 1, "Counter": 5}
    )


def test_decoder_accepts_a_good_frame():
    report = decode_base_message(_good_encoder_frame())
    assert report == encoder(left=65535, right=1, counter=5, over_current=True)


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        (lambda m: m.data.__setitem__(0, m.data[0] ^ 0x01), "checksum"),
        (lambda m: setattr(m, "is_remote_frame", True), "remote"),
        (lambda m: setattr(m, "is_fd", True), "FD"),
        (lambda m: setattr(m, "dlc", 7), "length"),
        (lambda m: setattr(m, "data", m.data[:7]), "length"),
    ],
)
def test_decoder_rejects_bad_frames(change, reason):
    msg = _good_encoder_frame()
    change(msg)
    result = decode_base_message(msg)
    assert isinstance(result, RejectedFrame) and reason in result.reason


def test_decoder_ignores_frames_that_are_not_its_own():
    msg = _good_encoder_frame()
    msg.is_extended_id = True
    assert decode_base_message(msg) is None, "an extended id with the same number is another frame"
    assert decode_base_message(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)) is None
    wheel = encode_message(WHEEL_CMD, {"LeftWheelSpeed": 1.0, "RightWheelSpeed": 1.0, "Counter": 0})
    assert decode_base_message(wheel) is None, "the driver does not listen to its own command"


def _with_checksum(frame_id: int, payload7: bytes) -> can.Message:
    data = payload7 + bytes([frame_checksum(frame_id, payload7)])
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)


def test_signals_outside_the_dbc_range_are_rejected_even_with_a_good_checksum():
    too_fast = _with_checksum(0x100, (31000).to_bytes(2, "little") + bytes(5))  # 31 rad/s > 30
    result = decode_message(too_fast, [WHEEL_CMD])
    assert isinstance(result, RejectedFrame) and "LeftWheelSpeed" in result.reason
    bad_state = _with_checksum(0x181, bytes([7, 111, 35, 0, 0, 0, 0]))
    result = decode_message(bad_state, [MC_HEARTBEAT])
    assert isinstance(result, RejectedFrame) and "State" in result.reason


def test_error_frame_description():
    bus_off = decode_base_message(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))
    assert isinstance(bus_off, BusErrorFrame) and bus_off.bus_off and bus_off.describe() == "bus_off"
    passive = decode_base_message(
        can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes([0, 0x20, 0, 0, 0, 0, 0, 0]))
    )
    assert isinstance(passive, BusErrorFrame) and not passive.bus_off
    assert passive.describe() == "controller,controller:tx_passive"


# -- the python-can shell ----------------------------------------------------------------------------------
@pytest.fixture
def wire():
    """A driver and a stand-in controller on a fresh virtual channel, on a settable clock."""
    channel = f"test-can-base-{uuid.uuid4().hex}"
    clock = SimClock()
    controller = VirtualBus(channel=channel)
    driver_bus = VirtualBus(channel=channel)
    driver = BaseDriver(driver_bus, clock)
    yield driver, controller, clock
    driver_bus.shutdown()
    controller.shutdown()


def _wheel_frames(bus: can.BusABC) -> list[DecodedFrame]:
    frames = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        decoded = decode_message(msg, [WHEEL_CMD])
        assert isinstance(decoded, DecodedFrame)
        frames.append(decoded)
    return frames


def test_driver_sends_wheel_cmd_every_20_ms_with_a_rolling_counter(wire):
    driver, controller, clock = wire
    driver.command(0.33, 0.0)
    counters = []
    for k in range(40):  # 0.4 s in 10 ms ticks
        clock.now = k * 0.01
        controller.send(encode_message(ENCODER_STATUS, {"LeftTicks": 0, "RightTicks": 0, "Counter": k % 16}))
        driver.spin_once()
        for frame in _wheel_frames(controller):
            counters.append((clock.now, frame.signals["Counter"], frame.signals["LeftWheelSpeed"]))
    assert [round(t, 3) for t, _, _ in counters] == [round(0.02 * i, 3) for i in range(20)]
    assert [c for _, c, _ in counters] == [i % 16 for i in range(20)]
    speeds = [s for t, _, s in counters]
    assert speeds[:11] == [pytest.approx(10.0)] * 11, "fresh until 0.20 s"
    assert speeds[11:] == [0.0] * 9, "deadman from 0.22 s"


def test_driver_odometry_from_the_wire_and_bus_off_error_frame(wire):
    driver, controller, clock = wire
    controller.send(encode_message(ENCODER_STATUS, {"LeftTicks": 65000, "RightTicks": 65000, "Counter": 0}))
    assert driver.spin_once().odometry is not None
    clock.now = 0.02
    controller.send(encode_message(ENCODER_STATUS, {"LeftTicks": 3560, "RightTicks": 3560, "Counter": 1}))
    result = driver.spin_once()
    assert result.odometry.x == pytest.approx(0.207345, abs=1e-6)
    assert result.odometry.v == pytest.approx(0.207345 / 0.02, abs=1e-4)
    controller.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))
    clock.now = 0.04
    driver.command(0.33, 0.0)
    result = driver.spin_once()
    assert {e.fault for e in result.faults} == {Fault.ERROR_FRAME, Fault.BUS_OFF}
    assert result.sent is not None and result.sent.wheels == ZERO_WHEELS


def test_driver_counts_rejected_frames_and_does_not_treat_them_as_liveness(wire):
    driver, controller, clock = wire
    bad = _good_encoder_frame()
    bad.data[7] ^= 0xFF
    for k in range(20):
        clock.now = k * 0.01
        controller.send(bad)
        driver.spin_once()
    assert driver.core.counters.rejected == {"ENCODER_STATUS: checksum": 20}
    assert driver.status().faults == {Fault.CONTROLLER_SILENT}


def test_failed_send_is_a_fault():
    class BrokenBus(VirtualBus):
        def send(self, msg, timeout=None):
            raise can.CanOperationError("ENOBUFS")

    bus = BrokenBus(channel=f"test-can-base-{uuid.uuid4().hex}")
    clock = SimClock()
    driver = BaseDriver(bus, clock)
    result = driver.spin_once()
    assert [e.fault for e in result.faults] == [Fault.BUS_IO] and "ENOBUFS" in result.faults[0].detail
    bus.shutdown()


def test_frames_are_stamped_with_their_receive_time_not_the_read() -> None:
    """A frame read 60 ms after it arrived is stamped 60 ms back, so odometry speed ignores read delays."""
    from drivers.base.driver import MAX_RECEIVE_AGE_S

    sender = can.Bus(interface="virtual", channel="stamp-test")
    receiver = can.Bus(interface="virtual", channel="stamp-test")
    try:
        driver = BaseDriver(receiver)
        sender.send(can.Message(arbitration_id=0x123, data=[1, 2]))
        time.sleep(0.06)
        msg = receiver.recv(0.5)
        age = time.monotonic() - driver.receive_time(msg)
        assert 0.05 <= age < 0.2
        msg.timestamp = time.time() - 2 * MAX_RECEIVE_AGE_S  # an untrusted stamp: read time instead
        assert time.monotonic() - driver.receive_time(msg) < 0.01
    finally:
        sender.shutdown()
        receiver.shutdown()
