"""The front ranger's core and decoder by hand numbers; the python-can shell on a virtual bus."""

from __future__ import annotations

import math
import uuid

import can
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.can.codec import RANGE_FRONT, BusErrorFrame, RejectedFrame, encode_message, frame_checksum
from drivers.sim_devices import SimClock
from drivers.ultrasonic.core import RangeCore, RangeReport, range_report_from_mm
from drivers.ultrasonic.driver import UltrasonicDriver, decode_range_message


def test_range_in_metres_and_explicit_no_echo():
    core = RangeCore(0.0)
    reading = core.on_report(RangeReport(1234, 0), 0.0)
    assert reading.range_m == pytest.approx(1.234) and not reading.no_echo and not reading.stale
    reading = core.on_report(RangeReport(None, 1), 0.05)
    assert reading.range_m is None and reading.no_echo and not reading.stale


def test_wire_values_to_reports():
    assert range_report_from_mm(20, 3) == RangeReport(20, 3)
    assert range_report_from_mm(4000, 3) == RangeReport(4000, 3)
    assert range_report_from_mm(65535, 3) == RangeReport(None, 3)
    assert range_report_from_mm(19, 3) is None
    assert range_report_from_mm(4001, 3) is None


def test_stale_after_three_periods():
    core = RangeCore(0.0, period_s=0.05, stale_periods=3)
    assert core.reading(0.0).stale and core.reading(0.0).age_s == math.inf, "no frame yet is stale"
    core.on_report(RangeReport(500, 0), 1.0)
    assert not core.reading(1.15).stale
    late = core.reading(1.1501)
    assert late.stale and not late.usable
    assert late.range_m == pytest.approx(0.5), "the last value is kept, flagged"
    assert late.age_s == pytest.approx(0.1501)


def test_counter_gaps_wrap_and_repeats():
    core = RangeCore(0.0)
    for counter in (254, 255, 0, 1, 5):  # 255 -> 0 wraps; 1 -> 5 loses three
        assert core.on_report(RangeReport(500, counter), 0.0) is not None
    assert core.counters.lost == 3
    assert core.on_report(RangeReport(900, 5), 0.01) is None, "a repeated counter is not fresh"
    assert core.counters.repeated == 1
    assert core.reading(0.01).range_m == pytest.approx(0.5) and core.reading(0.01).stamp == 0.0


def test_core_refuses_out_of_range_reports():
    core = RangeCore(0.0)
    assert core.on_report(RangeReport(5000, 0), 0.0) is None
    assert core.reading(0.0).stale and core.counters.rejected == {"range 5000 mm": 1}


def test_decoder_by_hand():
    msg = encode_message(RANGE_FRONT, {"RangeMm": 1234, "Counter": 7})
    assert bytes(msg.data[:3]) == bytes([0xD2, 0x04, 0x07])  # 1234 = 0x04D2 little-endian
    assert decode_range_message(msg) == RangeReport(1234, 7)
    no_echo = encode_message(RANGE_FRONT, {"RangeMm": 0xFFFF, "Counter": 8})
    assert decode_range_message(no_echo) == RangeReport(None, 8)


def _range_frame(mm: int, counter: int) -> can.Message:
    payload = mm.to_bytes(2, "little") + bytes([counter])
    return can.Message(
        arbitration_id=0x200, data=payload + bytes([frame_checksum(0x200, payload)]), is_extended_id=False
    )


@pytest.mark.parametrize("mm", [0, 19, 4001, 65534])
def test_decoder_rejects_values_the_ranger_cannot_send(mm):
    result = decode_range_message(_range_frame(mm, 0))
    assert isinstance(result, RejectedFrame) and "RangeMm" in result.reason


def test_decoder_rejects_a_wrong_checksum_and_ignores_other_frames():
    msg = _range_frame(500, 0)
    msg.data[3] ^= 0x10
    assert isinstance(decode_range_message(msg), RejectedFrame)
    assert (
        decode_range_message(can.Message(arbitration_id=0x180, data=bytes(8), is_extended_id=False)) is None
    )
    error = decode_range_message(can.Message(arbitration_id=0x080, is_error_frame=True, data=bytes(8)))
    assert isinstance(error, BusErrorFrame)


def test_driver_on_a_virtual_bus():
    channel = f"test-can-ultrasonic-{uuid.uuid4().hex}"
    clock = SimClock()
    ranger = VirtualBus(channel=channel)
    driver_bus = VirtualBus(channel=channel)
    driver = UltrasonicDriver(driver_bus, clock)
    try:
        ranger.send(_range_frame(750, 10))
        ranger.send(_range_frame(740, 12))  # counter 11 lost on the wire
        ranger.send(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8)))
        clock.now = 0.01
        latest = driver.spin_once()
        assert latest.range_m == pytest.approx(0.740) and latest.counter == 12
        assert driver.core.counters.lost == 1 and driver.core.counters.bus_errors == 1
        assert driver.spin_once() is None, "nothing new"
        clock.now = 0.16
        assert not driver.reading().stale
        clock.now = 0.1601
        assert driver.reading().stale
    finally:
        driver_bus.shutdown()
        ranger.shutdown()
