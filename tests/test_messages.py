"""Wire messages: round trips of every type, each rejection reason, zero-copy images, and fuzzing.

The fuzz tests throw random bytes, byte-level mutations and structural mutations (one field replaced by a
random msgpack value) of valid payloads at every decoder: only `DecodeError` may escape `decode`, and the
`Decoder` must never raise.
"""

from __future__ import annotations

import logging
import math
import time

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robot import topics
from robot.messages import (
    MESSAGE_TYPES,
    SAFETY_STATES,
    SCHEMA_VERSION,
    BaseFault,
    CameraInfo,
    DecodeError,
    Decoder,
    EncodeError,
    Episode,
    EStop,
    Heartbeat,
    Image,
    Message,
    Odometry,
    PolicyDebug,
    Range,
    RejectReason,
    SafetyState,
    SimTruth,
    StateTransition,
    Target,
    VelocityCommand,
    decode,
    encode,
)

STAMP = 1_765_000_000_000_000_000


def samples(small_images: bool = False) -> dict[type[Message], Message]:
    """One valid message of every type (small images for the fuzzers, D435-sized ones otherwise)."""
    h, w = (4, 6) if small_images else (480, 848)
    rng = np.random.default_rng(1)
    return {
        Image: Image.from_array(rng.integers(0, 8000, (h, w), dtype=np.uint16), "z16", seq=7, stamp_ns=STAMP,
                                frame_id="camera_depth_optical"),
        CameraInfo: CameraInfo(seq=1, stamp_ns=STAMP, frame_id="camera_color_optical", width=848, height=480,
                               fx=421.0, fy=421.0, cx=424.0, cy=240.0, model="brown_conrady",
                               coeffs=(0.1, -0.2, 0.0, 0.0, 0.01), min_z_m=0.17, max_z_m=10.0),
        Range: Range(seq=2, stamp_ns=STAMP, frame_id="ultrasonic_front", range_m=0.42, min_range_m=0.02,
                     max_range_m=4.0, fov_rad=0.26),
        Odometry: Odometry(seq=3, stamp_ns=STAMP, frame_id="odom", x_m=1.5, y_m=-0.25, yaw_rad=3.1, v_mps=0.2,
                           w_radps=-0.5, wheel_left_radps=8.5, wheel_right_radps=3.6),
        Target: Target(seq=4, stamp_ns=STAMP, visible=True, box_xyxy=(400.0, 200.0, 450.0, 300.0), u=0.01, v=0.04,
                       score=0.9, depth_m=1.25, image_width=848, image_height=480, label="cone"),
        VelocityCommand: VelocityCommand(seq=5, stamp_ns=STAMP, v_mps=0.3, w_radps=-1.2, source="policy"),
        SafetyState: SafetyState(seq=6, stamp_ns=STAMP, state="running", reason="start requested",
                                 transitions=(StateTransition(at_s=12.5, from_state="idle", to_state="running",
                                                              reason="start requested"),)),
        EStop: EStop(seq=8, stamp_ns=STAMP, engaged=True, source="keyboard"),
        Heartbeat: Heartbeat(seq=9, stamp_ns=STAMP, node="safety", loop_seq=1234, period_s=0.02, overruns=3,
                             loop_duration_s=0.001, pid=4242),
        Episode: Episode(seq=10, stamp_ns=STAMP, event="end", episode=3, seed=17, scenario="dynamic8",
                         outcome="success", elapsed_s=12.3),
        BaseFault: BaseFault(seq=11, stamp_ns=STAMP, active=True, code="deadman", detail="no cmd/safe for 0.2 s"),
        PolicyDebug: PolicyDebug(seq=12, stamp_ns=STAMP, values={"q1": 3.5, "inference_ms": 4.2}, text="ok"),
        SimTruth: SimTruth(seq=13, stamp_ns=STAMP, frame_id="world", episode=3, elapsed_s=4.2,
                           robot_pose=(0.5, -1.0, 0.3), robot_twist=(0.2, -0.1), target_xy=(2.0, 1.0),
                           obstacle_xy=((0.0, 0.5), (1.0, -1.5)), obstacle_radius_m=0.05, target_gap_m=1.4,
                           obstacle_gap_m=0.3, wall_gap_m=1.2, outcome=None, commands_accepted=40,
                           commands_rejected=2),
    }


VALID = samples(small_images=True)


def raw(message: Message) -> dict:
    """The untyped msgpack map of a valid message, for building broken payloads by hand."""
    return msgspec.msgpack.decode(encode(message))


def pack(obj: object) -> bytes:
    return msgspec.msgpack.encode(obj)


def test_every_type_has_a_sample_and_the_current_version() -> None:
    assert set(samples(small_images=True)) == set(MESSAGE_TYPES)
    for message_type, message in VALID.items():
        assert message.version == message_type.SCHEMA_VERSION == SCHEMA_VERSION
        assert raw(message)["type"] == message_type.__name__


@pytest.mark.parametrize("message_type", MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_round_trip(message_type: type[Message]) -> None:
    message = samples()[message_type]
    decoded = decode(encode(message), message_type, recv_ns=STAMP + 5)
    assert decoded == msgspec.structs.replace(message, recv_ns=STAMP + 5)
    assert decoded.recv_ns == STAMP + 5 and decoded.seq == message.seq and decoded.frame_id == message.frame_id


def test_decoder_fills_the_receive_time() -> None:
    before = time.time_ns()
    decoded = decode(encode(VALID[Odometry]), Odometry)
    assert before <= decoded.recv_ns <= time.time_ns()
    assert raw(VALID[Odometry])["recv_ns"] == 0


@pytest.mark.parametrize(("encoding", "shape", "dtype"), [("rgb8", (480, 848, 3), np.uint8), ("z16", (480, 848), np.uint16)])
def test_image_decodes_without_copying(encoding: str, shape: tuple[int, ...], dtype: type) -> None:
    pixels = np.random.default_rng(2).integers(0, 255, shape).astype(dtype)
    payload = encode(Image.from_array(pixels, encoding, stamp_ns=STAMP))
    assert len(payload) < pixels.nbytes + 200, "the header must stay small"
    image = decode(payload, Image)
    array = image.array()
    assert array.shape == shape and array.dtype == dtype
    np.testing.assert_array_equal(array, pixels)
    assert np.shares_memory(array, np.frombuffer(payload, np.uint8)), "decode must view the payload, not copy it"
    assert not array.flags.writeable


def test_depth_in_metres_uses_the_depth_scale() -> None:
    image = decode(encode(Image.from_array(np.array([[0, 170], [1000, 65535]], np.uint16), "z16")), Image)
    assert image.depth_scale == 0.001
    np.testing.assert_allclose(image.depth_m(), [[0.0, 0.17], [1.0, 65.535]], rtol=1e-6)
    colour = Image.from_array(np.zeros((2, 2, 3), np.uint8), "rgb8")
    with pytest.raises(ValueError, match="not a depth encoding"):
        colour.depth_m()


def test_from_array_fixes_layout_and_rejects_wrong_shapes() -> None:
    transposed = np.arange(12, dtype=np.uint16).reshape(3, 4).T  # not C-contiguous
    image = decode(encode(Image.from_array(transposed, "z16")), Image)
    np.testing.assert_array_equal(image.array(), transposed)
    with pytest.raises(EncodeError) as caught:
        Image.from_array(np.zeros((4, 4), np.uint8), "rgb8")
    assert caught.value.reason is RejectReason.WRONG_SIZE
    with pytest.raises(EncodeError, match="unknown image encoding"):
        Image.from_array(np.zeros((4, 4), np.uint8), "jpeg")
    with pytest.raises(EncodeError, match="needs <u2 pixels, got float32"):
        Image.from_array(np.full((4, 4), 1.7, np.float32), "z16")
    swapped = np.arange(6, dtype=">u2").reshape(2, 3)
    with pytest.raises(EncodeError, match="needs <u2"):
        Image.from_array(swapped, "z16")


def mutated(message: Message, **changes: object) -> bytes:
    fields = raw(message)
    fields.update(changes)
    return pack(fields)


REJECTIONS: list[tuple[str, type[Message], bytes, RejectReason, str]] = [
    ("empty", Odometry, b"", RejectReason.MALFORMED, "not msgpack"),
    ("never-used byte", Odometry, b"\xc1", RejectReason.MALFORMED, "not msgpack"),
    ("trailing garbage", Odometry, encode(VALID[Odometry]) + b"\x00", RejectReason.MALFORMED, "not msgpack"),
    ("a list", Odometry, pack([1, 2, 3]), RejectReason.MALFORMED, "not a valid Odometry"),
    ("missing field", Odometry, pack({k: v for k, v in raw(VALID[Odometry]).items() if k != "x_m"}),
     RejectReason.MALFORMED, "x_m"),
    ("string for a float", Odometry, mutated(VALID[Odometry], v_mps="fast"), RejectReason.MALFORMED, "v_mps"),
    ("other type", Range, encode(VALID[Odometry]), RejectReason.WRONG_TYPE, "expected Range"),
    ("newer version", Odometry, mutated(VALID[Odometry], version=2), RejectReason.WRONG_VERSION, "version 2"),
    ("newer version, new layout", Odometry, mutated(VALID[Odometry], version=3, x_m=[1.0, 2.0]),
     RejectReason.WRONG_VERSION, "version 3"),
    ("truncated image buffer", Image, mutated(VALID[Image], data=bytes(47)), RejectReason.WRONG_SIZE, "47 bytes"),
    ("shape does not match buffer", Image, mutated(VALID[Image], shape=[4, 7]), RejectReason.WRONG_SIZE, "needs 56"),
    ("colour shape for depth", Image, mutated(VALID[Image], shape=[4, 6, 3]), RejectReason.WRONG_SIZE, "does not fit"),
    ("dtype against encoding", Image, mutated(VALID[Image], dtype="<f4"), RejectReason.OUT_OF_RANGE, "does not match"),
    ("object dtype", Image, mutated(VALID[Image], dtype="O"), RejectReason.OUT_OF_RANGE, "does not match"),
    ("unknown encoding", Image, mutated(VALID[Image], encoding="jpeg"), RejectReason.OUT_OF_RANGE, "encoding"),
    ("depth without scale", Image, mutated(VALID[Image], depth_scale=0.0), RejectReason.OUT_OF_RANGE, "depth_scale"),
    ("NaN position", Odometry, mutated(VALID[Odometry], x_m=math.nan), RejectReason.NOT_FINITE, "x_m"),
    ("inf command", VelocityCommand, mutated(VALID[VelocityCommand], w_radps=-math.inf), RejectReason.NOT_FINITE,
     "w_radps"),
    ("NaN in a box", Target, mutated(VALID[Target], box_xyxy=[1.0, math.nan, 2.0, 3.0]), RejectReason.NOT_FINITE,
     "box_xyxy[1]"),
    ("NaN in a transition", SafetyState,
     mutated(VALID[SafetyState], transitions=[{"at_s": math.nan, "from_state": "idle", "to_state": "running",
                                               "reason": ""}]), RejectReason.NOT_FINITE, "at_s"),
    ("inf debug value", PolicyDebug, mutated(VALID[PolicyDebug], values={"q": math.inf}), RejectReason.NOT_FINITE, "q"),
    ("NaN range, no echo", Range, mutated(VALID[Range], no_echo=True, range_m=math.nan), RejectReason.NOT_FINITE,
     "range_m"),
    ("runaway command", VelocityCommand, mutated(VALID[VelocityCommand], v_mps=5.0), RejectReason.OUT_OF_RANGE,
     "v_mps"),
    ("range beyond max", Range, mutated(VALID[Range], range_m=4.5), RejectReason.OUT_OF_RANGE, "range_m"),
    ("negative range", Range, mutated(VALID[Range], range_m=-0.01), RejectReason.OUT_OF_RANGE, "range_m"),
    ("score above 1", Target, mutated(VALID[Target], score=1.5), RejectReason.OUT_OF_RANGE, "score"),
    ("box outside the image", Target, mutated(VALID[Target], box_xyxy=[800.0, 0.0, 900.0, 10.0]),
     RejectReason.OUT_OF_RANGE, "box"),
    ("yaw not wrapped", Odometry, mutated(VALID[Odometry], yaw_rad=7.0), RejectReason.OUT_OF_RANGE, "yaw_rad"),
    ("negative sequence", Odometry, mutated(VALID[Odometry], seq=-1), RejectReason.OUT_OF_RANGE, "seq"),
    ("unknown safety state", SafetyState, mutated(VALID[SafetyState], state="happy"), RejectReason.OUT_OF_RANGE,
     "state"),
    ("key-expression characters in a node name", Heartbeat, mutated(VALID[Heartbeat], node="a/*"),
     RejectReason.OUT_OF_RANGE, "node name"),
    ("episode end without outcome", Episode, mutated(VALID[Episode], outcome=None), RejectReason.OUT_OF_RANGE,
     "outcome"),
    ("principal point outside", CameraInfo, mutated(VALID[CameraInfo], cx=900.0), RejectReason.OUT_OF_RANGE,
     "principal point"),
    ("huge text", BaseFault, mutated(VALID[BaseFault], detail="x" * 5000), RejectReason.OUT_OF_RANGE, "detail"),
]


@pytest.mark.parametrize(("message_type", "payload", "reason", "needle"), [r[1:] for r in REJECTIONS],
                         ids=[r[0] for r in REJECTIONS])
def test_rejections(message_type: type[Message], payload: bytes, reason: RejectReason, needle: str) -> None:
    with pytest.raises(DecodeError) as caught:
        decode(payload, message_type)
    assert caught.value.reason is reason, str(caught.value)
    assert needle in str(caught.value)


def test_every_reason_is_exercised() -> None:
    assert {r[3] for r in REJECTIONS} == set(RejectReason)


def test_unknown_fields_are_ignored_for_forward_compatibility() -> None:
    decoded = decode(mutated(VALID[EStop], added_in_a_minor_release=[1, 2]), EStop)
    assert decoded.engaged is True


def test_no_echo_is_explicit() -> None:
    reading = decode(encode(Range(range_m=0.0, no_echo=True, min_range_m=0.02, max_range_m=4.0, fov_rad=0.3)), Range)
    assert reading.no_echo and reading.range_m == 0.0


def test_encode_refuses_invalid_messages() -> None:
    with pytest.raises(EncodeError) as caught:
        encode(VelocityCommand(v_mps=math.nan, w_radps=0.0))
    assert caught.value.reason is RejectReason.NOT_FINITE
    with pytest.raises(EncodeError):
        encode(Target(visible=True, box_xyxy=(10.0, 0.0, 5.0, 1.0), image_width=848, image_height=480))


def test_safety_states_match_the_supervisor() -> None:
    from safety.supervisor import SafetyState as SupervisorState

    assert {state.value for state in SupervisorState} == SAFETY_STATES


def test_episode_outcomes_cover_the_rules() -> None:
    from robot.messages import EPISODE_OUTCOMES
    from safety.rules import Outcome

    assert {outcome.value for outcome in Outcome} <= EPISODE_OUTCOMES


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_decoder_counts_per_reason_and_logs_once_per_interval(caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock()
    decoder = Decoder(Odometry, source="odom", log_interval_s=5.0, monotonic=clock, clock_ns=lambda: 42)
    good = encode(VALID[Odometry])
    with caplog.at_level(logging.WARNING, logger="sanav.messages"):
        assert decoder(b"\xc1") is None
        assert decoder(mutated(VALID[Odometry], x_m=math.nan)) is None
        assert decoder(mutated(VALID[Odometry], x_m=math.inf)) is None
        message = decoder(good)
        assert message is not None and message.recv_ns == 42
        assert len(caplog.records) == 1, "three rejections within the interval: one log line"
        clock.now += 5.0
        assert decoder(encode(VALID[Range])) is None
    assert len(caplog.records) == 2
    assert "not_finite=2" in caplog.records[1].getMessage() and "wrong_type=1" in caplog.records[1].getMessage()
    assert decoder.accepted == 1
    assert decoder.rejected == {RejectReason.MALFORMED: 1, RejectReason.NOT_FINITE: 2, RejectReason.WRONG_TYPE: 1}
    assert decoder.rejected_total == 4
    assert decoder.last_error is not None and decoder.last_error.reason is RejectReason.WRONG_TYPE


def test_decoder_reads_zenoh_bytes() -> None:
    import zenoh

    decoder = Decoder(Image)
    image = decoder(zenoh.ZBytes(encode(VALID[Image])))
    assert image is not None
    np.testing.assert_array_equal(image.array(), VALID[Image].array())
    assert decoder(object()) is None and decoder.rejected[RejectReason.MALFORMED] == 1


# --- topics --------------------------------------------------------------------------------------------------


def test_topic_keys() -> None:
    assert topics.CAMERA_DEPTH.key("burger") == "sanav/burger/camera/depth"
    assert topics.HEARTBEAT.key("burger", "safety") == "sanav/burger/heartbeat/safety"
    assert topics.HEARTBEAT.wildcard("burger") == "sanav/burger/heartbeat/*"
    assert topics.liveliness_key("burger", "safety") == "sanav/burger/node/safety"
    expected = {"camera/color", "camera/depth", "camera/info", "range/front", "odom", "target", "cmd/policy",
                "cmd/safe", "safety/state", "estop", "episode", "heartbeat/{node}", "debug/policy", "base/fault",
                "debug/safety", "episode/request", "sim/truth", "debug/sim_world"}
    assert set(topics.BY_SUFFIX) == expected and len(topics.TOPICS) == len(expected)
    assert all(topic.message in MESSAGE_TYPES for topic in topics.TOPICS)
    assert topics.CMD_SAFE.message is VelocityCommand and not topics.CMD_SAFE.qos.drop


@pytest.mark.parametrize("bad", ["", "a/b", "robot*", "$x", "with space", "x" * 65])
def test_topic_names_are_checked(bad: str) -> None:
    with pytest.raises(ValueError):
        topics.ODOM.key(bad)
    with pytest.raises(ValueError):
        topics.HEARTBEAT.key("burger", bad)


def test_per_node_topics_need_a_node() -> None:
    with pytest.raises(ValueError, match="needs a node"):
        topics.HEARTBEAT.key("burger")
    with pytest.raises(ValueError, match="not per node"):
        topics.ODOM.key("burger", "safety")


# --- fuzzing -------------------------------------------------------------------------------------------------

FUZZ = settings(max_examples=40, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
EVERY_TYPE = pytest.mark.parametrize("message_type", MESSAGE_TYPES, ids=lambda t: t.__name__)

msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.binary(max_size=64),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)


def only_decode_errors(payload: bytes, message_type: type[Message]) -> None:
    """`decode` raises DecodeError or returns a valid message; the Decoder agrees and never raises."""
    try:
        message = decode(payload, message_type)
    except DecodeError:
        message = None
    else:
        assert message.problem() is None
        encode(message)  # anything accepted must be fit to send on
    decoder = Decoder(message_type, log_interval_s=0.0)
    assert (decoder(payload) is None) == (message is None)
    assert decoder.accepted + decoder.rejected_total == 1


@EVERY_TYPE
@FUZZ
@given(payload=st.binary(max_size=256))
def test_fuzz_random_bytes(message_type: type[Message], payload: bytes) -> None:
    only_decode_errors(payload, message_type)


@EVERY_TYPE
@FUZZ
@given(data=st.data())
def test_fuzz_byte_mutations_of_valid_payloads(message_type: type[Message], data: st.DataObject) -> None:
    payload = bytearray(encode(VALID[message_type]))
    for _ in range(data.draw(st.integers(1, 4))):
        where = data.draw(st.integers(0, len(payload) - 1))
        action = data.draw(st.sampled_from(["flip", "delete", "insert", "truncate"]))
        if action == "flip":
            payload[where] ^= 1 << data.draw(st.integers(0, 7))
        elif action == "delete":
            del payload[where]
        elif action == "insert":
            payload.insert(where, data.draw(st.integers(0, 255)))
        else:
            del payload[where:]
        if not payload:
            break
    only_decode_errors(bytes(payload), message_type)


@EVERY_TYPE
@FUZZ
@given(data=st.data())
def test_fuzz_field_mutations_of_valid_payloads(message_type: type[Message], data: st.DataObject) -> None:
    fields = raw(VALID[message_type])
    for _ in range(data.draw(st.integers(1, 3))):
        name = data.draw(st.sampled_from([*sorted(fields), "unknown_field"]))
        if data.draw(st.integers(0, 9)) == 0:
            fields.pop(name, None)
        else:
            fields[name] = data.draw(msgpack_values)
    only_decode_errors(pack(fields), message_type)
