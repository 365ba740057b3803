"""The one list of zenoh key expressions sanav uses, with the message type and delivery settings of each.

Every key lives under `sanav/<robot>/`; a node never writes a key by hand, it asks this module, so a typo
is an error at start-up rather than a silent topic nobody listens to. Pure data: no zenoh import here
(`robot.session` maps `Qos` onto zenoh's enums).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from robot.messages import (
    NAME_PATTERN,
    BaseFault,
    CameraInfo,
    Episode,
    EStop,
    Heartbeat,
    Image,
    Message,
    Odometry,
    PolicyDebug,
    Range,
    SafetyState,
    SimTruth,
    Target,
    VelocityCommand,
)

PREFIX = "sanav"


class Priority(enum.StrEnum):
    """zenoh's priorities by name (highest first); the router serves higher ones first on a shared link."""

    REAL_TIME = "real_time"
    INTERACTIVE_HIGH = "interactive_high"
    INTERACTIVE_LOW = "interactive_low"
    DATA_HIGH = "data_high"
    DATA = "data"
    DATA_LOW = "data_low"
    BACKGROUND = "background"


@dataclass(frozen=True)
class Qos:
    """How a topic is delivered.

    `drop`: under congestion drop the sample rather than block the publisher (sensor streams: a newer
    frame is coming). `express`: send at once, no batching (small latency-critical messages).
    """

    priority: Priority = Priority.DATA
    drop: bool = True
    express: bool = False


SENSOR_STREAM = Qos(Priority.DATA, drop=True)
CONTROL = Qos(Priority.INTERACTIVE_HIGH, drop=True, express=True)
SAFETY = Qos(Priority.REAL_TIME, drop=False, express=True)
"""E-stop and the gated command must not be dropped for bandwidth: they are tiny and they matter most."""
STATUS = Qos(Priority.DATA_LOW, drop=True)


def check_name(kind: str, name: str) -> str:
    """A robot or node name that is safe as one key-expression chunk."""
    if not NAME_PATTERN.match(name):
        raise ValueError(f"{kind} name {name!r} must match {NAME_PATTERN.pattern}")
    return name


@dataclass(frozen=True)
class Topic:
    """One key under `sanav/<robot>/`, the message type it carries and how it is delivered.

    `suffix` may contain one `{node}` placeholder (heartbeats: one key per node).
    """

    suffix: str
    message: type[Message]
    qos: Qos
    description: str

    @property
    def per_node(self) -> bool:
        return "{node}" in self.suffix

    def key(self, robot: str, node: str | None = None) -> str:
        """The full key expression, e.g. `sanav/burger/camera/depth`."""
        check_name("robot", robot)
        if self.per_node:
            if node is None:
                raise ValueError(f"topic {self.suffix} needs a node name")
            return f"{PREFIX}/{robot}/{self.suffix.format(node=check_name('node', node))}"
        if node is not None:
            raise ValueError(f"topic {self.suffix} is not per node")
        return f"{PREFIX}/{robot}/{self.suffix}"

    def wildcard(self, robot: str) -> str:
        """A key expression matching every node's key of a per-node topic (or the key itself)."""
        check_name("robot", robot)
        return f"{PREFIX}/{robot}/{self.suffix.format(node='*')}"


CAMERA_COLOR = Topic("camera/color", Image, SENSOR_STREAM, "D435 colour frames, rgb8")
CAMERA_DEPTH = Topic("camera/depth", Image, SENSOR_STREAM, "D435 depth frames, z16 (uint16 x depth_scale m)")
CAMERA_INFO = Topic("camera/info", CameraInfo, STATUS, "intrinsics and MinZ/max range of the streams")
RANGE_FRONT = Topic("range/front", Range, CONTROL, "front ultrasonic ranger: the gap straight ahead")
ODOM = Topic("odom", Odometry, CONTROL, "wheel odometry of the base")
TARGET = Topic("target", Target, CONTROL, "the detector's view of the target (box, centre, depth)")
CMD_POLICY = Topic("cmd/policy", VelocityCommand, CONTROL, "the policy's proposed command (never reaches the base)")
CMD_SAFE = Topic("cmd/safe", VelocityCommand, SAFETY, "the safety supervisor's gated command: the only one the base obeys")
SAFETY_STATE = Topic("safety/state", SafetyState, SAFETY, "supervisor state, reason and transitions")
ESTOP = Topic("estop", EStop, SAFETY, "emergency stop request")
EPISODE = Topic("episode", Episode, Qos(Priority.INTERACTIVE_LOW, drop=False), "simulation episode start/end and outcome")
HEARTBEAT = Topic("heartbeat/{node}", Heartbeat, STATUS, "per-node heartbeat from inside its main loop")
DEBUG_POLICY = Topic("debug/policy", PolicyDebug, STATUS, "policy internals for the dashboard")
DEBUG_SAFETY = Topic("debug/safety", PolicyDebug, STATUS, "supervisor internals: input rejections, holds, margins")
DEBUG_SIM_WORLD = Topic("debug/sim_world", PolicyDebug, STATUS, "sim camera: each frame's render time and its lag from the world state it shows")
BASE_FAULT = Topic("base/fault", BaseFault, SAFETY, "faults reported by the base driver")
EPISODE_REQUEST = Topic("episode/request", Episode, Qos(Priority.INTERACTIVE_LOW, drop=False), "asks the sim world to start or abort an episode")
SIM_TRUTH = Topic("sim/truth", SimTruth, STATUS, "simulator ground truth per world step (dashboard, evaluation; never a robot input)")

TOPICS: tuple[Topic, ...] = (
    CAMERA_COLOR,
    CAMERA_DEPTH,
    CAMERA_INFO,
    RANGE_FRONT,
    ODOM,
    TARGET,
    CMD_POLICY,
    CMD_SAFE,
    SAFETY_STATE,
    ESTOP,
    EPISODE,
    HEARTBEAT,
    DEBUG_POLICY,
    DEBUG_SAFETY,
    DEBUG_SIM_WORLD,
    BASE_FAULT,
    EPISODE_REQUEST,
    SIM_TRUTH,
)
BY_SUFFIX: dict[str, Topic] = {topic.suffix: topic for topic in TOPICS}


def liveliness_key(robot: str, node: str) -> str:
    """The liveliness token a node's session declares: `sanav/<robot>/node/<node>`."""
    return f"{PREFIX}/{check_name('robot', robot)}/node/{check_name('node', node)}"


def liveliness_wildcard(robot: str) -> str:
    return f"{PREFIX}/{check_name('robot', robot)}/node/*"


def keys(robot: str) -> dict[str, str]:
    """Suffix -> full key for one robot (per-node topics as their wildcard): for dashboards and docs."""
    return {topic.suffix: topic.wildcard(robot) for topic in TOPICS}
