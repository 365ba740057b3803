"""The CAN driver nodes over zenoh against the MuJoCo-backed devices on python-can's virtual bus (hil).

Two set-ups: the standalone `BaseNode` and `UltrasonicNode` (the robot's code path: each tick waits for frames)
in threads of this process beside a `HilRig` on its real-time loop, since the virtual bus only connects buses
of one process; and the hil profile's `HilRigNode` as a real child process, as `sanav node` runs it.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path

import msgspec
import pytest
import zenoh

from drivers.base.core import OdometryState
from drivers.base.node import BaseNode, IntervalTwist, monotonic_to_epoch_ns
from drivers.sim_devices import HilRig, open_world
from drivers.ultrasonic.core import RangeReading
from drivers.ultrasonic.node import UltrasonicNode, range_message
from robot.messages import BaseFault, Message, Odometry, Range, VelocityCommand
from robot.platform import FOOTPRINT_RADIUS_M
from robot.runtime import SystemdNotifier, load_profile, run_node
from robot.session import TypedPublisher, open_client, router_in_process, subscribe
from robot.topics import BASE_FAULT, CMD_POLICY, CMD_SAFE, HEARTBEAT, ODOM, RANGE_FRONT

pytestmark = pytest.mark.hil

REPO = Path(__file__).resolve().parents[1]
START_X = -1.0  # drivers.sim_devices.open_world's default pose: (-1, 0) facing +x
WALL_GAP_M = 2.5 - START_X - FOOTPRINT_RADIUS_M


# --- pure parts ----------------------------------------------------------------------------------------------


def test_interval_twist_ignores_frames_read_together() -> None:
    twist = IntervalTwist(min_dt_s=0.005)
    assert twist.update(OdometryState(0.0, 0.0, 0.0, 0.0, 0.0, 1.0)) == (0.0, 0.0)
    assert twist.update(OdometryState(0.006, 0.0, 0.0, 0.3, 0.0, 1.02)) == pytest.approx((0.3, 0.0))
    # A second frame read 10 us later: the core's per-frame v would be 600 m/s; ours keeps the last twist.
    assert twist.update(OdometryState(0.012, 0.0, 0.0, 600.0, 0.0, 1.02001)) == pytest.approx((0.3, 0.0))
    v, w = twist.update(OdometryState(0.018, 0.0, 0.1, 0.3, 0.0, 1.04))
    assert v == pytest.approx(0.6, rel=0.01) and w == pytest.approx(0.1 / 0.02), "over the whole 20 ms interval"


def test_range_message_and_stamps() -> None:
    open_space = range_message(RangeReading(None, True, False, 0.0, 1.0, 3), 7)
    assert open_space.no_echo and open_space.problem() is None
    wall = range_message(RangeReading(1.234, False, False, 0.0, 1.0, 4), 7)
    assert not wall.no_echo and wall.range_m == 1.234 and wall.max_range_m == 4.0
    assert monotonic_to_epoch_ns(9.5, now_s=10.0, now_ns=2_000_000_000) == 1_500_000_000


def test_bad_bus_options_are_refused() -> None:
    with pytest.raises(ValueError, match="interfce"):
        BaseNode({"interfce": "virtual"})
    with pytest.raises(ValueError, match="nodes.ultrasonic"):
        UltrasonicNode({"channel": 5})


# --- helpers -------------------------------------------------------------------------------------------------


class Recorder:
    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.lock = threading.Lock()
        self.messages: dict[str, list[tuple[float, Message]]] = defaultdict(list)
        self.subscribers = [subscribe(session, topic, robot, self._keeper(topic.suffix))
                            for topic in (ODOM, RANGE_FRONT, BASE_FAULT, HEARTBEAT)]

    def _keeper(self, suffix: str) -> Callable[[Message], None]:
        def keep(message: Message) -> None:
            with self.lock:
                self.messages[suffix].append((time.monotonic(), message))

        return keep

    def since(self, suffix: str, start: float) -> list[tuple[float, Message]]:
        with self.lock:
            return [(at, message) for at, message in self.messages[suffix] if at >= start]

    def last(self, suffix: str) -> Message | None:
        with self.lock:
            return self.messages[suffix][-1][1] if self.messages[suffix] else None


def wait_until(condition: Callable[[], object], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return bool(condition())


def drive(publisher: TypedPublisher, v: float, seconds: float, rate_hz: float = 20.0) -> float:
    """cmd/safe at `rate_hz` for `seconds`; returns when the last command was sent."""
    end = time.monotonic() + seconds
    last = time.monotonic()
    while time.monotonic() < end:
        publisher.put(VelocityCommand(v_mps=v, w_radps=0.0, source="test"))
        last = time.monotonic()
        time.sleep(1.0 / rate_hz)
    return last


def check_drive_then_deadman(recorder: Recorder, cmd: TypedPublisher, policy: TypedPublisher) -> float:
    """Shared by both set-ups: streams, policy commands ignored, a drive, the deadman. Returns the odometry's
    distance at rest."""
    assert wait_until(lambda: recorder.last("odom") is not None and recorder.last("range/front") is not None)
    start = time.monotonic()
    time.sleep(1.0)
    odometry, ranges = recorder.since("odom", start), recorder.since("range/front", start)
    seconds = time.monotonic() - start
    print(f"rates: odom {len(odometry) / seconds:.1f} Hz, range {len(ranges) / seconds:.1f} Hz")
    assert len(odometry) / seconds >= 40.0 and 15.0 <= len(ranges) / seconds <= 22.0  # 50 Hz and 20 Hz
    first = ranges[-1][1]
    assert isinstance(first, Range) and not first.no_echo and first.range_m == pytest.approx(WALL_GAP_M, abs=0.02)

    for _ in range(5):  # the base obeys cmd/safe only
        policy.put(VelocityCommand(v_mps=0.5, w_radps=0.0))
        time.sleep(0.05)
    rest = recorder.last("odom")
    assert isinstance(rest, Odometry) and abs(rest.x_m) < 1e-3 and abs(rest.v_mps) < 1e-3

    last_sent = drive(cmd, 0.3, 1.2)
    moving = recorder.last("odom")
    assert isinstance(moving, Odometry) and 0.2 < moving.x_m < 0.4 and abs(moving.y_m) < 0.02, moving
    assert moving.v_mps == pytest.approx(0.3, abs=0.06)
    near = recorder.last("range/front")
    assert isinstance(near, Range) and near.range_m == pytest.approx(WALL_GAP_M - moving.x_m, abs=0.04)

    assert wait_until(lambda: any(isinstance(f, BaseFault) and f.code == "deadman" and f.active
                                  for _, f in recorder.since("base/fault", last_sent)), 2.0)
    reported = next(at for at, f in recorder.since("base/fault", last_sent) if f.code == "deadman" and f.active)
    assert 0.15 < reported - last_sent < 0.2 + 0.15, reported - last_sent  # 200 ms deadman + loop and transport
    assert wait_until(lambda: abs(recorder.last("odom").v_mps) < 1e-3, 2.0), "the wheels stop"
    stopped = next(at for at, o in recorder.since("odom", last_sent) if abs(o.v_mps) < 1e-3)
    # deadman 0.2 s, the next World step (0.1 s), braking 0.3 m/s at 1.5 m/s^2 (0.2 s), and slack for load
    assert stopped - last_sent < 0.2 + 0.1 + 0.2 + 0.2, stopped - last_sent
    assert not any(f.active and f.code != "deadman" for _, f in recorder.since("base/fault", 0.0)), "no fault"
    time.sleep(0.1)
    return recorder.last("odom").x_m


# --- the standalone nodes, in threads of this process --------------------------------------------------------


def test_standalone_nodes_against_the_rig_in_this_process() -> None:
    channel = f"test-can-nodes-{uuid.uuid4().hex}"
    with router_in_process() as router:
        profile = load_profile("hil").with_router(router)
        profile = msgspec.structs.replace(profile, robot="cannodes", nodes={
            "base": {"interface": "virtual", "channel": channel},
            "ultrasonic": {"interface": "virtual", "channel": channel},
        })
        world = open_world()
        rig = HilRig(channel, world, time.monotonic)
        stop = threading.Event()
        base, ranger = BaseNode(profile.node_options("base")), UltrasonicNode(profile.node_options("ultrasonic"))
        threads = [threading.Thread(target=rig.run, args=(stop,))] + [
            threading.Thread(target=run_node, args=(node, profile),
                             kwargs={"notifier": SystemdNotifier({}), "stop": stop})
            for node in (base, ranger)
        ]
        session = open_client(router, connect_timeout_s=5.0)
        try:
            recorder = Recorder(session, profile.robot)
            cmd = TypedPublisher(session, CMD_SAFE, profile.robot)
            policy = TypedPublisher(session, CMD_POLICY, profile.robot)
            for thread in threads:
                thread.start()
            moved = check_drive_then_deadman(recorder, cmd, policy)
            assert world.robot_pose[0] - START_X == pytest.approx(moved, abs=0.03), "odometry matches the truth"
            assert rig.motor.wheel_target == (0.0, 0.0) and not rig.motor.deadman_tripped, (
                "the driver's deadman zeroed the wheels; its zero WHEEL_CMDs kept the controller's own quiet")
        finally:
            stop.set()
            for thread in threads:
                thread.join(5.0)
            session.close()
            rig.close()
        assert not any(thread.is_alive() for thread in threads)
        assert base.bus is not None and ranger.published > 20


# --- the hil rig node as a child process ---------------------------------------------------------------------


@pytest.fixture
def hil_process(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], zenoh.Session, str, Path]]:
    robot = "hiltest"
    channel = f"test-hil-{uuid.uuid4().hex}"
    with router_in_process() as router:
        profile = tmp_path / "hil.toml"
        profile.write_text(
            f'name = "hil-test"\nrobot = "{robot}"\n[zenoh]\nrouter = "{router}"\n'
            "[rates]\nbase_hz = 50.0\nultrasonic_hz = 20.0\nheartbeat_hz = 5.0\n"
            "[timeouts]\nconnect_s = 5.0\nbase_deadman_s = 0.2\n"
            f'[nodes.base]\ninterface = "virtual"\nchannel = "{channel}"\n'
            f'[nodes.ultrasonic]\ninterface = "virtual"\nchannel = "{channel}"\n'
            "[nodes.hil_rig]\nseed = 4\n"
        )
        env = {key: value for key, value in os.environ.items() if key not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
        env["PYTHONPATH"] = str(REPO)
        log_path = tmp_path / "node.log"
        with log_path.open("wb") as log_file:
            process = subprocess.Popen(
                [sys.executable, "-m", "robot.runtime", "drivers.hil_rig_node:HilRigNode", "--profile", str(profile)],
                cwd=REPO, env=env, stdout=log_file, stderr=subprocess.STDOUT,
            )
        session = open_client(router, connect_timeout_s=5.0)
        try:
            yield process, session, robot, log_path
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
            session.close()


def test_hil_rig_node_over_zenoh(hil_process) -> None:
    process, session, robot, log_path = hil_process
    recorder = Recorder(session, robot)
    cmd = TypedPublisher(session, CMD_SAFE, robot)
    policy = TypedPublisher(session, CMD_POLICY, robot)
    assert wait_until(lambda: recorder.last("odom") is not None or process.poll() is not None, 20.0)
    assert process.poll() is None, log_path.read_text()

    check_drive_then_deadman(recorder, cmd, policy)
    beats = {message.node for _, message in recorder.since("heartbeat/{node}", 0.0)}
    assert beats == {"hil_rig", "base", "ultrasonic"}, beats

    # Garbage on cmd/safe: decoded away, the robot stays, the process lives.
    rest = recorder.last("odom")
    for _ in range(10):
        session.put(CMD_SAFE.key(robot), b"\x93garbage")
        session.put(CMD_SAFE.key(robot), msgspec.msgpack.encode(VelocityCommand(v_mps=math.inf, w_radps=0.0)))
        time.sleep(0.02)
    time.sleep(0.3)
    after = recorder.last("odom")
    assert process.poll() is None and isinstance(after, Odometry) and isinstance(rest, Odometry)
    assert after.x_m == pytest.approx(rest.x_m, abs=1e-3) and abs(after.v_mps) < 1e-3

    process.send_signal(signal.SIGTERM)
    assert process.wait(10.0) == 0, log_path.read_text()
