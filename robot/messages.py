"""Wire messages between sanav nodes: versioned msgspec structs, encoded as msgpack (design.md section 2).

Every message carries a schema version, a sequence number, the source time of what it describes (for a
sensor: the hardware timestamp mapped onto the host clock), the time it was received (filled in by the
decoder, 0 on the wire) and a frame id. Times are integer nanoseconds since the Unix epoch on the host's
realtime clock, so ``recv_ns - stamp_ns`` is the pipeline latency on one machine; a consumer judges
freshness with its own monotonic clock at arrival.

Images travel as one raw buffer plus a small header (shape, dtype, encoding). Decoding maps the buffer
into a `memoryview` of the received bytes and `Image.array()` wraps it with `np.frombuffer`: after the one
copy out of zenoh's `ZBytes` (it has no buffer protocol) nothing is copied.

Decoding validates - version, type, buffer size, NaN/inf, value ranges - and raises only `DecodeError`.
`Decoder` wraps that for a subscriber callback: it counts rejections per reason, logs at most once per
interval and never raises, so a node goes on whatever arrives.
"""

from __future__ import annotations

import enum
import logging
import math
import re
import time
from collections import Counter
from collections.abc import Callable
from typing import Any, ClassVar, Generic, TypeVar

import msgspec
import numpy as np

from robot.platform import V_MAX_MPS, W_MAX_RADPS

SCHEMA_VERSION = 1
"""Version of every message schema in this module; bump a type's own `SCHEMA_VERSION` when it changes."""

MAX_TEXT_CHARS = 1024
"""Longest string field accepted: names and reasons are short; anything longer is a bug or an attack."""
MAX_ITEMS = 256
"""Longest list, tuple or dict field accepted (transition history, debug values, distortion coefficients)."""
MAX_IMAGE_SIDE = 8192
_MAX_U63 = 2**63 - 1

NAME_PATTERN = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
"""Robot and node names: they become key-expression chunks, so no '/', '*', '$' or '?'."""


class RejectReason(enum.StrEnum):
    """Why a payload was rejected; the `Decoder` counts rejections by these."""

    MALFORMED = "malformed"
    """Not msgpack, or not the structure of the expected message."""
    WRONG_TYPE = "wrong_type"
    """A well-formed message of another type (published on the wrong topic)."""
    WRONG_VERSION = "wrong_version"
    WRONG_SIZE = "wrong_size"
    """An image buffer whose length is not shape x dtype."""
    NOT_FINITE = "not_finite"
    OUT_OF_RANGE = "out_of_range"


Problem = tuple[RejectReason, str]


class MessageError(ValueError):
    """A message that must not travel: `reason` says which rule it broke, the text says where."""

    def __init__(self, reason: RejectReason, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail


class DecodeError(MessageError):
    """A received payload was rejected (the only exception `decode` raises)."""


class EncodeError(MessageError):
    """A message failed validation before it was sent: publishers never put invalid data on the wire."""


def _limit_problem(name: str, value: Any, low: float, high: float) -> Problem | None:
    if value is None:
        return None
    if not low <= value <= high:
        return RejectReason.OUT_OF_RANGE, f"{name}={value!r} outside [{low:g}, {high:g}]"
    return None


def _first_bad_value(value: Any, path: str) -> Problem | None:
    """NaN/inf anywhere, over-long text or collections, walking nested structs (not byte buffers)."""
    if isinstance(value, float):
        if not math.isfinite(value):
            return RejectReason.NOT_FINITE, f"{path} is {value!r}"
    elif isinstance(value, str):
        if len(value) > MAX_TEXT_CHARS:
            return RejectReason.OUT_OF_RANGE, f"{path} has {len(value)} characters (max {MAX_TEXT_CHARS})"
    elif isinstance(value, tuple | list):
        if len(value) > MAX_ITEMS:
            return RejectReason.OUT_OF_RANGE, f"{path} has {len(value)} items (max {MAX_ITEMS})"
        for index, item in enumerate(value):
            if (problem := _first_bad_value(item, f"{path}[{index}]")) is not None:
                return problem
    elif isinstance(value, dict):
        if len(value) > MAX_ITEMS:
            return RejectReason.OUT_OF_RANGE, f"{path} has {len(value)} items (max {MAX_ITEMS})"
        for key, item in value.items():
            if (problem := _first_bad_value(key, f"{path} key")) is not None:
                return problem
            if (problem := _first_bad_value(item, f"{path}[{key!r}]")) is not None:
                return problem
    elif isinstance(value, msgspec.Struct):
        for field in value.__struct_fields__:
            if (problem := _first_bad_value(getattr(value, field), f"{path}.{field}")) is not None:
                return problem
    return None


class Message(msgspec.Struct, kw_only=True, tag=True, tag_field="type"):
    """Fields every message carries. Subclasses add their payload, `LIMITS` and `_check`."""

    SCHEMA_VERSION: ClassVar[int] = SCHEMA_VERSION
    LIMITS: ClassVar[dict[str, tuple[float, float]]] = {}
    """Inclusive bounds of scalar fields (None values are skipped)."""
    _BASE_LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
        "seq": (0, _MAX_U63),
        "stamp_ns": (0, _MAX_U63),
        "recv_ns": (0, _MAX_U63),
    }

    version: int = SCHEMA_VERSION
    seq: int = 0
    """Per-publisher sequence number: a gap means a message was lost, a repeat means a restart."""
    stamp_ns: int = 0
    """Source time in ns since the epoch: the sensor's hardware timestamp on the host clock, or when made."""
    recv_ns: int = 0
    """Receive time in ns since the epoch, set by the decoder (0 on the wire)."""
    frame_id: str = ""

    def problem(self) -> Problem | None:
        """The first rule this message breaks, or None when it may be sent and used."""
        if self.version != self.SCHEMA_VERSION:
            return RejectReason.WRONG_VERSION, (
                f"{type(self).__name__} schema version {self.version!r}, this build speaks {self.SCHEMA_VERSION}"
            )
        if (problem := _first_bad_value(self, type(self).__name__)) is not None:
            return problem
        for limits in (self._BASE_LIMITS, self.LIMITS):
            for name, (low, high) in limits.items():
                if (problem := _limit_problem(name, getattr(self, name), low, high)) is not None:
                    return problem
        return self._check()

    def _check(self) -> Problem | None:
        """Cross-field rules of one message type."""
        return None


def _one_of(name: str, value: str, allowed: frozenset[str]) -> Problem | None:
    if value not in allowed:
        return RejectReason.OUT_OF_RANGE, f"{name}={value!r} is not one of {sorted(allowed)}"
    return None


# --- images -------------------------------------------------------------------------------------------------

IMAGE_ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("|u1", 3),
    "bgr8": ("|u1", 3),
    "mono8": ("|u1", 1),
    "z16": ("<u2", 1),
}
"""Encoding -> (numpy dtype string, channels). z16 is the D435's depth format: uint16 in `depth_scale` metres."""
DEPTH_ENCODINGS = frozenset({"z16"})
D435_DEPTH_SCALE_M = 0.001
"""The D435's default depth unit: 1 mm per count."""


def _nbytes(buffer: Any) -> int:
    return memoryview(buffer).nbytes


class Image(Message, kw_only=True):
    """A colour or depth frame: one contiguous buffer and the header needed to view it as an array."""

    encoding: str
    shape: tuple[int, ...]
    """(height, width) for one channel, (height, width, channels) otherwise."""
    dtype: str
    """numpy dtype string, fixed by the encoding ('|u1' or '<u2'): explicit byte order on the wire."""
    data: memoryview
    depth_scale: float = 0.0
    """Metres per count for depth encodings (0.001 for the D435's z16); 0 for colour."""

    LIMITS: ClassVar[dict[str, tuple[float, float]]] = {"depth_scale": (0.0, 1.0)}

    @classmethod
    def from_array(
        cls,
        array: np.ndarray,
        encoding: str,
        *,
        seq: int = 0,
        stamp_ns: int = 0,
        frame_id: str = "",
        depth_scale: float | None = None,
    ) -> Image:
        """Wrap an array without copying it when it already is contiguous with the encoding's dtype."""
        if encoding not in IMAGE_ENCODINGS:
            raise EncodeError(RejectReason.OUT_OF_RANGE, f"unknown image encoding {encoding!r}")
        dtype, _ = IMAGE_ENCODINGS[encoding]
        if array.dtype != np.dtype(dtype):
            # No silent casts: float metres passed as z16 would truncate to whole metres.
            raise EncodeError(RejectReason.OUT_OF_RANGE, f"{encoding} needs {dtype} pixels, got {array.dtype}")
        contiguous = np.ascontiguousarray(array)
        if depth_scale is None:
            depth_scale = D435_DEPTH_SCALE_M if encoding in DEPTH_ENCODINGS else 0.0
        image = cls(
            seq=seq,
            stamp_ns=stamp_ns,
            frame_id=frame_id,
            encoding=encoding,
            shape=tuple(int(n) for n in contiguous.shape),
            dtype=dtype,
            data=memoryview(contiguous).cast("B"),
            depth_scale=float(depth_scale),
        )
        if (problem := image.problem()) is not None:
            raise EncodeError(*problem)
        return image

    def array(self) -> np.ndarray:
        """The pixels as an array over the message's own buffer (read-only after decoding; no copy)."""
        return np.frombuffer(self.data, dtype=np.dtype(self.dtype)).reshape(self.shape)

    def depth_m(self) -> np.ndarray:
        """Depth in metres as float32 (a new array; 0 stays 0 = no data)."""
        if self.encoding not in DEPTH_ENCODINGS:
            raise ValueError(f"{self.encoding} is not a depth encoding")
        return self.array().astype(np.float32) * np.float32(self.depth_scale)

    @property
    def height(self) -> int:
        return self.shape[0]

    @property
    def width(self) -> int:
        return self.shape[1]

    def _check(self) -> Problem | None:
        if self.encoding not in IMAGE_ENCODINGS:
            return RejectReason.OUT_OF_RANGE, f"unknown image encoding {self.encoding!r}"
        dtype, channels = IMAGE_ENCODINGS[self.encoding]
        if self.dtype != dtype:
            return RejectReason.OUT_OF_RANGE, f"dtype {self.dtype!r} does not match {self.encoding} ({dtype})"
        expected_rank = 2 if channels == 1 else 3
        if len(self.shape) != expected_rank or (channels > 1 and self.shape[2] != channels):
            return RejectReason.WRONG_SIZE, f"shape {self.shape} does not fit {self.encoding}"
        if not all(1 <= side <= MAX_IMAGE_SIDE for side in self.shape[:2]):
            return RejectReason.OUT_OF_RANGE, f"shape {self.shape}: sides must be in [1, {MAX_IMAGE_SIDE}]"
        expected = self.shape[0] * self.shape[1] * channels * np.dtype(dtype).itemsize
        if (actual := _nbytes(self.data)) != expected:
            return RejectReason.WRONG_SIZE, f"buffer has {actual} bytes, shape {self.shape} x {dtype} needs {expected}"
        if self.encoding in DEPTH_ENCODINGS and not self.depth_scale > 0.0:
            return RejectReason.OUT_OF_RANGE, f"{self.encoding} needs depth_scale > 0, got {self.depth_scale}"
        return None


CAMERA_MODELS = frozenset(
    {"pinhole", "brown_conrady", "modified_brown_conrady", "inverse_brown_conrady", "kannala_brandt4", "ftheta"}
)
"""Distortion models: 'pinhole' (none) and librealsense's rs2_distortion names."""


class CameraInfo(Message, kw_only=True):
    """Intrinsics of one stream and its valid depth band (the D435 reports 0 nearer than MinZ)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "pinhole"
    coeffs: tuple[float, ...] = ()
    min_z_m: float = 0.0
    max_z_m: float = 10.0

    LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
        "width": (1, MAX_IMAGE_SIDE),
        "height": (1, MAX_IMAGE_SIDE),
        "fx": (1e-3, 1e5),
        "fy": (1e-3, 1e5),
        "min_z_m": (0.0, 100.0),
        "max_z_m": (0.0, 100.0),
    }

    def _check(self) -> Problem | None:
        if not (0.0 <= self.cx <= self.width and 0.0 <= self.cy <= self.height):
            return RejectReason.OUT_OF_RANGE, f"principal point ({self.cx}, {self.cy}) outside {self.width}x{self.height}"
        if not self.min_z_m < self.max_z_m:
            return RejectReason.OUT_OF_RANGE, f"min_z_m {self.min_z_m} not below max_z_m {self.max_z_m}"
        if len(self.coeffs) > 14:
            return RejectReason.OUT_OF_RANGE, f"{len(self.coeffs)} distortion coefficients (max 14)"
        return _one_of("model", self.model, CAMERA_MODELS)


# --- other sensors and state ---------------------------------------------------------------------------------


class Range(Message, kw_only=True):
    """One ranger reading. `no_echo` says "nothing within max range" explicitly instead of a magic value."""

    range_m: float = 0.0
    no_echo: bool = False
    min_range_m: float
    max_range_m: float
    fov_rad: float

    LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
        "min_range_m": (0.0, 50.0),
        "max_range_m": (0.0, 50.0),
        "fov_rad": (1e-6, math.pi),
    }

    def _check(self) -> Problem | None:
        if not self.min_range_m < self.max_range_m:
            return RejectReason.OUT_OF_RANGE, f"min_range_m {self.min_range_m} not below max_range_m {self.max_range_m}"
        if not self.no_echo:
            # Below min_range (the blind zone) is legal: the sensor saturates there and it still means "close".
            return _limit_problem("range_m", self.range_m, 0.0, self.max_range_m)
        return None


class Odometry(Message, kw_only=True):
    """Wheel odometry of the base: pose in the odom frame, body velocity and the two wheel speeds."""

    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    w_radps: float
    wheel_left_radps: float
    wheel_right_radps: float

    LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
        "x_m": (-1e4, 1e4),
        "y_m": (-1e4, 1e4),
        "yaw_rad": (-math.pi - 1e-6, math.pi + 1e-6),
        "v_mps": (-5.0, 5.0),
        "w_radps": (-20.0, 20.0),
        "wheel_left_radps": (-200.0, 200.0),
        "wheel_right_radps": (-200.0, 200.0),
    }


class Target(Message, kw_only=True):
    """The detector's view of the target in one colour frame.

    `box_xyxy` is in pixels of an `image_width` x `image_height` frame; `u`, `v` are the box centre in
    [-1, 1] with 0 at the image centre (the policy's convention, sim/observation.py); `depth_m` is the
    target depth from the aligned depth frame, or None when the D435 gave no valid depth there.
    """

    visible: bool
    box_xyxy: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    u: float = 0.0
    v: float = 0.0
    score: float = 0.0
    depth_m: float | None = None
    image_width: int
    image_height: int
    label: str = ""

    LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
        "u": (-1.0, 1.0),
        "v": (-1.0, 1.0),
        "score": (0.0, 1.0),
        "depth_m": (0.0, 100.0),
        "image_width": (1, MAX_IMAGE_SIDE),
        "image_height": (1, MAX_IMAGE_SIDE),
    }

    def _check(self) -> Problem | None:
        if self.visible:
            x0, y0, x1, y1 = self.box_xyxy
            if not (0.0 <= x0 <= x1 <= self.image_width and 0.0 <= y0 <= y1 <= self.image_height):
                return RejectReason.OUT_OF_RANGE, (
                    f"box {self.box_xyxy} not ordered inside {self.image_width}x{self.image_height}"
                )
        return None


Detection = Target
"""The same message under the detector's name."""


COMMAND_SANITY_FACTOR = 2.0
"""A command beyond twice the action limits is a bug, rejected at decode; within it the supervisor clamps."""


class VelocityCommand(Message, kw_only=True):
    """A body velocity command: the policy's proposal on cmd/policy, the gated one on cmd/safe."""

    v_mps: float
    w_radps: float
    source: str = ""

    LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
        "v_mps": (-COMMAND_SANITY_FACTOR * V_MAX_MPS, COMMAND_SANITY_FACTOR * V_MAX_MPS),
        "w_radps": (-COMMAND_SANITY_FACTOR * W_MAX_RADPS, COMMAND_SANITY_FACTOR * W_MAX_RADPS),
    }


SAFETY_STATES = frozenset({"idle", "running", "succeeded", "failed_collision", "failed_timeout", "estop", "fault"})
"""The values of `safety.supervisor.SafetyState` (a test keeps the two in step)."""


class StateTransition(msgspec.Struct, kw_only=True):
    """One supervisor transition; `at_s` is on the supervisor's monotonic clock."""

    at_s: float
    from_state: str
    to_state: str
    reason: str


class SafetyState(Message, kw_only=True):
    """The supervisor's state, why it is there, and its recent transitions (oldest first)."""

    state: str
    reason: str = ""
    transitions: tuple[StateTransition, ...] = ()

    def _check(self) -> Problem | None:
        if (problem := _one_of("state", self.state, SAFETY_STATES)) is not None:
            return problem
        for index, transition in enumerate(self.transitions):
            for name in ("from_state", "to_state"):
                if (problem := _one_of(f"transitions[{index}].{name}", getattr(transition, name), SAFETY_STATES)):
                    return problem
        return None


class EStop(Message, kw_only=True):
    """Emergency stop request; the supervisor latches ESTOP while it is engaged."""

    engaged: bool
    source: str = ""


class Heartbeat(Message, kw_only=True):
    """Published from inside a node's loop: a liveliness token only shows the session lives, this the loop."""

    node: str
    loop_seq: int
    period_s: float
    overruns: int = 0
    loop_duration_s: float = 0.0
    pid: int = 0

    LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
        "loop_seq": (0, _MAX_U63),
        "period_s": (1e-6, 3600.0),
        "overruns": (0, _MAX_U63),
        "loop_duration_s": (0.0, 1e6),
        "pid": (0, 2**31 - 1),
    }

    def _check(self) -> Problem | None:
        if not NAME_PATTERN.match(self.node):
            return RejectReason.OUT_OF_RANGE, f"node name {self.node!r} does not match {NAME_PATTERN.pattern}"
        return None


EPISODE_EVENTS = frozenset({"start", "end"})
EPISODE_OUTCOMES = frozenset({"success", "collision_obstacle", "collision_wall", "timeout", "aborted"})
"""`safety.rules.Outcome` values plus 'aborted' (an episode ended by the operator or a fault)."""


class Episode(Message, kw_only=True):
    """Simulation episode boundaries, so recorders and dashboards can cut the stream into episodes."""

    event: str
    episode: int
    seed: int
    scenario: str
    outcome: str | None = None
    elapsed_s: float | None = None

    LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
        "episode": (0, _MAX_U63),
        "seed": (0, 2**64 - 1),
        "elapsed_s": (0.0, 1e7),
    }

    def _check(self) -> Problem | None:
        if (problem := _one_of("event", self.event, EPISODE_EVENTS)) is not None:
            return problem
        if self.outcome is not None:
            return _one_of("outcome", self.outcome, EPISODE_OUTCOMES)
        if self.event == "end":
            return RejectReason.OUT_OF_RANGE, "an episode end needs an outcome"
        return None


class BaseFault(Message, kw_only=True):
    """A fault the base driver reports (motor controller error, CAN bus off, deadman fired)."""

    active: bool
    code: str
    detail: str = ""


class PolicyDebug(Message, kw_only=True):
    """Whatever numbers the policy service wants on the dashboard (action, Q values, timings)."""

    values: dict[str, float] = msgspec.field(default_factory=dict)
    text: str = ""
    attention: tuple[float, ...] = ()
    """The SAN's attention over its history rows, oldest first (policy service; empty without a SAN)."""


class SimTruth(Message, kw_only=True):
    """The simulator's ground truth after each world step: for dashboards and evaluation, never a robot input."""

    episode: int
    elapsed_s: float
    robot_pose: tuple[float, float, float]
    """(x, y, yaw) of the base centre in the world frame."""
    robot_twist: tuple[float, float]
    """True (v forward, w) of the base."""
    target_xy: tuple[float, float]
    obstacle_xy: tuple[tuple[float, float], ...] = ()
    obstacle_radius_m: float = 0.0
    target_gap_m: float
    obstacle_gap_m: float | None = None
    """None when there are no obstacles."""
    wall_gap_m: float
    outcome: str | None = None
    """Set once the episode has ended (the world then holds still until the next start)."""
    commands_accepted: int = 0
    commands_rejected: int = 0
    """cmd/safe payloads that failed to decode: ignored, so the world's deadman stops the robot."""
    slipped_steps: int = 0
    """World steps dropped because the machine fell behind real time (the world's clock then lags the host's)."""

    LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
        "episode": (0, _MAX_U63),
        "elapsed_s": (0.0, 1e7),
        "obstacle_radius_m": (0.0, 10.0),
        "commands_accepted": (0, _MAX_U63),
        "commands_rejected": (0, _MAX_U63),
        "slipped_steps": (0, _MAX_U63),
    }

    def _check(self) -> Problem | None:
        return None if self.outcome is None else _one_of("outcome", self.outcome, EPISODE_OUTCOMES)


MESSAGE_TYPES: tuple[type[Message], ...] = (
    Image,
    CameraInfo,
    Range,
    Odometry,
    Target,
    VelocityCommand,
    SafetyState,
    EStop,
    Heartbeat,
    Episode,
    BaseFault,
    PolicyDebug,
    SimTruth,
)

M = TypeVar("M", bound=Message)


# --- encoding and decoding -----------------------------------------------------------------------------------

_ENCODER = msgspec.msgpack.Encoder()
_DECODERS: dict[type, msgspec.msgpack.Decoder] = {}


class _Envelope(msgspec.Struct):
    """Just enough of any message to say "wrong type" or "wrong version" when the full decode fails."""

    type: str | None = None
    version: int | None = None


_ENVELOPE_DECODER = msgspec.msgpack.Decoder(_Envelope)


def encode(message: Message) -> bytes:
    """msgpack bytes of a valid message; raises `EncodeError` rather than send an invalid one."""
    if (problem := message.problem()) is not None:
        raise EncodeError(*problem)
    return _ENCODER.encode(message)


def as_buffer(payload: Any) -> Any:
    """A buffer-protocol view of a payload; zenoh's `ZBytes` costs the one copy (it exposes no buffer)."""
    if isinstance(payload, bytes | bytearray | memoryview):
        return payload
    to_bytes = getattr(payload, "to_bytes", None)
    if callable(to_bytes):
        return to_bytes()
    return bytes(payload)


def _structural_problem(buffer: Any, message_type: type[Message], error: msgspec.ValidationError) -> Problem:
    try:
        envelope = _ENVELOPE_DECODER.decode(buffer)
    except Exception:  # any failure here just means "not even an envelope"
        envelope = None
    if envelope is not None and envelope.type is not None and envelope.type != message_type.__name__:
        return RejectReason.WRONG_TYPE, f"got a {envelope.type!r}, expected {message_type.__name__}"
    if envelope is not None and envelope.version is not None and envelope.version != message_type.SCHEMA_VERSION:
        return RejectReason.WRONG_VERSION, (
            f"{message_type.__name__} schema version {envelope.version}, this build speaks "
            f"{message_type.SCHEMA_VERSION}"
        )
    return RejectReason.MALFORMED, f"not a valid {message_type.__name__}: {error}"


def decode(payload: Any, message_type: type[M], *, recv_ns: int | None = None) -> M:
    """Decode and validate one payload; raises `DecodeError` and nothing else.

    Image buffers stay views of `payload` (or of its one copy out of ZBytes). `recv_ns` defaults to now.
    """
    try:
        buffer = as_buffer(payload)
    except Exception as exc:  # a payload we cannot even read is malformed, not a crash
        raise DecodeError(RejectReason.MALFORMED, f"unreadable payload {type(payload).__name__}: {exc}") from None
    decoder = _DECODERS.get(message_type)
    if decoder is None:
        decoder = _DECODERS[message_type] = msgspec.msgpack.Decoder(message_type)
    try:
        message = decoder.decode(buffer)
    except msgspec.ValidationError as exc:
        raise DecodeError(*_structural_problem(buffer, message_type, exc)) from None
    except msgspec.DecodeError as exc:
        raise DecodeError(RejectReason.MALFORMED, f"not msgpack: {exc}") from None
    except Exception as exc:  # e.g. RecursionError on absurdly nested input
        raise DecodeError(RejectReason.MALFORMED, f"{type(exc).__name__}: {exc}") from None
    try:
        problem = message.problem()
    except Exception as exc:  # a validator bug must not take a node down either
        problem = RejectReason.MALFORMED, f"validation failed: {type(exc).__name__}: {exc}"
    if problem is not None:
        raise DecodeError(*problem)
    message.recv_ns = time.time_ns() if recv_ns is None else recv_ns
    return message


class Decoder(Generic[M]):
    """A subscriber's decoder that never raises: counts rejections per reason and logs once per interval.

    Call it with a payload; it returns the message or None. `accepted`, `rejected` and `last_error` are
    there for heartbeats, dashboards and tests.
    """

    def __init__(
        self,
        message_type: type[M],
        *,
        source: str = "",
        log_interval_s: float = 5.0,
        logger: logging.Logger | None = None,
        clock_ns: Callable[[], int] = time.time_ns,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.message_type = message_type
        self.source = source or message_type.__name__
        self.log_interval_s = log_interval_s
        self.logger = logger or logging.getLogger("sanav.messages")
        self._clock_ns = clock_ns
        self._monotonic = monotonic
        self.accepted = 0
        self.rejected: Counter[RejectReason] = Counter()
        self.last_error: DecodeError | None = None
        self._unlogged: Counter[RejectReason] = Counter()
        self._last_log_s: float | None = None

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def __call__(self, payload: Any) -> M | None:
        try:
            message = decode(payload, self.message_type, recv_ns=self._clock_ns())
        except DecodeError as exc:
            self._reject(exc)
            return None
        except Exception as exc:  # belt and braces: decode promises only DecodeError
            self._reject(DecodeError(RejectReason.MALFORMED, f"{type(exc).__name__}: {exc}"))
            return None
        self.accepted += 1
        return message

    decode = __call__

    def _reject(self, error: DecodeError) -> None:
        self.rejected[error.reason] += 1
        self._unlogged[error.reason] += 1
        self.last_error = error
        try:
            now = self._monotonic()
            if self._last_log_s is None or now - self._last_log_s >= self.log_interval_s:
                counts = ", ".join(f"{reason.value}={count}" for reason, count in sorted(self._unlogged.items()))
                self.logger.warning(
                    "%s: rejected %s since last report (%d accepted in total); latest: %s",
                    self.source, counts, self.accepted, error,
                )
                self._unlogged.clear()
                self._last_log_s = now
        except Exception:  # logging must never be what kills a node
            pass
