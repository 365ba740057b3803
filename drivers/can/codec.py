"""Encode and decode sanav's CAN frames: the DBC through cantools, plus the checks cantools does not make.

cantools turns bytes into signal values; it does not know about our end-to-end protection. Every decoder in
sanav goes through `decode_message`, which rejects (never raises on) anything that is not exactly one of our
frames: remote, FD or wrongly sized frames, a wrong CRC-8, and signal values outside the DBC's range (a
choice value such as RangeMm's NO_ECHO counts as in range). Frames of other nodes are not errors, only not
ours, and come back as `None`.

Error frames are described with the SocketCAN error classes of `linux/can/error.h`: python-can's socketcan
interface delivers them with the class bits in the arbitration id and the controller status in data[1].
"""

from __future__ import annotations

import functools
import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path

import can
import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage

DBC_PATH = Path(__file__).with_name("sanav_base.dbc")

WHEEL_CMD = "WHEEL_CMD"
ENCODER_STATUS = "ENCODER_STATUS"
MC_HEARTBEAT = "MC_HEARTBEAT"
RANGE_FRONT = "RANGE_FRONT"

# SocketCAN error classes (linux/can/error.h), carried in an error frame's id.
ERROR_CLASSES: dict[int, str] = {
    0x001: "tx_timeout",
    0x002: "lost_arbitration",
    0x004: "controller",
    0x008: "protocol",
    0x010: "transceiver",
    0x020: "no_ack",
    0x040: "bus_off",
    0x080: "bus_error",
    0x100: "restarted",
    0x200: "error_counters",
}
ERROR_CLASS_BUS_OFF = 0x040
# Controller status in data[1] of a "controller" class error frame.
CONTROLLER_STATUS: dict[int, str] = {
    0x01: "rx_overflow",
    0x02: "tx_overflow",
    0x04: "rx_warning",
    0x08: "tx_warning",
    0x10: "rx_passive",
    0x20: "tx_passive",
    0x40: "active_again",
}


@functools.cache
def database() -> Database:
    """The DBC, parsed once per process (parsing takes milliseconds; decoders run at 100+ frames/s)."""
    return cantools.database.load_file(DBC_PATH, strict=True)


def frame_id(name: str) -> int:
    return database().get_message_by_name(name).frame_id


def crc8_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xor-out 0xFF), the AUTOSAR E2E profile 1 CRC."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def frame_checksum(arbitration_id: int, payload: bytes) -> int:
    """CRC over the id and the payload: the id is included so a frame cannot pass for another id's frame."""
    return crc8_j1850(bytes([arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF]) + payload)


@dataclass(frozen=True)
class DecodedFrame:
    """One of our frames that passed every check; signal values are scaled (physical units)."""

    name: str
    signals: Mapping[str, float]


@dataclass(frozen=True)
class BusErrorFrame:
    """An error frame seen on the bus, described by its SocketCAN classes."""

    error_class: int
    classes: tuple[str, ...]
    controller_status: tuple[str, ...]

    @property
    def bus_off(self) -> bool:
        return bool(self.error_class & ERROR_CLASS_BUS_OFF)

    def describe(self) -> str:
        parts = list(self.classes) or ["unspecified"]
        if self.controller_status:
            parts.append("controller:" + "+".join(self.controller_status))
        return ",".join(parts)


@dataclass(frozen=True)
class RejectedFrame:
    """A frame with one of our ids that failed a check; counted by the receiver, never acted on."""

    name: str
    reason: str


DecodeResult = DecodedFrame | BusErrorFrame | RejectedFrame | None


def describe_error_frame(msg: can.Message) -> BusErrorFrame:
    error_class = int(msg.arbitration_id) & 0x1FFFFFFF
    data = bytes(msg.data or b"")
    classes = tuple(name for bit, name in ERROR_CLASSES.items() if error_class & bit)
    status: tuple[str, ...] = ()
    if error_class & 0x004 and len(data) > 1:
        status = tuple(name for bit, name in CONTROLLER_STATUS.items() if data[1] & bit)
    return BusErrorFrame(error_class=error_class, classes=classes, controller_status=status)


def _in_range(value: float, signal) -> bool:
    if not math.isfinite(value):
        return False
    if signal.choices and int(value) == value and int(value) in signal.choices:
        return True
    low = signal.minimum if signal.minimum is not None else -math.inf
    high = signal.maximum if signal.maximum is not None else math.inf
    # Half a raw step of slack: scaled values such as 0.1 V steps are not exact in binary floating point.
    slack = abs(signal.scale) / 2
    return low - slack <= value <= high + slack


def _lookup(msg: can.Message) -> DbcMessage | None:
    if msg.is_extended_id:
        return None  # our network is 11-bit; an extended frame with the same number is someone else's
    try:
        return database().get_message_by_frame_id(int(msg.arbitration_id))
    except KeyError:
        return None


def decode_message(msg: can.Message, accept: Collection[str]) -> DecodeResult:
    """Decode `msg` if it is one of the frames named in `accept`; error frames are always reported.

    Returns None for frames this receiver does not listen to (other nodes' traffic, our own commands).
    """
    if msg.is_error_frame:
        return describe_error_frame(msg)
    spec = _lookup(msg)
    if spec is None or spec.name not in accept:
        return None
    if msg.is_remote_frame:
        return RejectedFrame(spec.name, "remote frame")
    if msg.is_fd:
        return RejectedFrame(spec.name, "CAN FD frame")
    data = bytes(msg.data or b"")
    if len(data) != spec.length or msg.dlc != spec.length:
        return RejectedFrame(spec.name, f"length {len(data)} (dlc {msg.dlc}), expected {spec.length}")
    if frame_checksum(spec.frame_id, data[:-1]) != data[-1]:
        return RejectedFrame(spec.name, "checksum")
    try:
        values = spec.decode(data, decode_choices=False, scaling=True)
    except Exception as error:  # cantools raises several types; a frame must never stop the receiver
        return RejectedFrame(spec.name, f"decode: {type(error).__name__}")
    signals: dict[str, float] = {}
    for signal in spec.signals:
        value = float(values[signal.name])
        if not _in_range(value, signal):
            return RejectedFrame(spec.name, f"{signal.name}={value} out of range")
        signals[signal.name] = value
    return DecodedFrame(spec.name, signals)


def encode_message(name: str, signals: Mapping[str, float]) -> can.Message:
    """A ready-to-send frame: signals encoded by the DBC (strict ranges), checksum filled in last.

    Signals not given are 0 (flags clear), so a sender names only what it sets."""
    spec = database().get_message_by_name(name)
    values = {signal.name: 0 for signal in spec.signals} | dict(signals)
    values["Checksum"] = 0
    data = bytearray(spec.encode(values, scaling=True, strict=True))
    data[-1] = frame_checksum(spec.frame_id, bytes(data[:-1]))
    return can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=bytes(data), dlc=len(data))
