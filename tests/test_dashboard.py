"""The rerun dashboard: log a short synthetic run, read the .rrd back, check entities and counts.

Also: the web viewer and its gRPC server listen on 127.0.0.1 only, memory stays flat over a long run with a
small server limit, and a real dashboard node process records what it hears on the topics.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
import urllib.request
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import zenoh
from rerun.chunk import RrdReader

from robot import dashboard as dash
from robot.dashboard import (
    DashboardLogger,
    DashboardNode,
    DashboardOptions,
    fov_wedge,
    open_recording,
    parse_options,
)
from robot.messages import (
    Episode,
    Heartbeat,
    Image,
    Odometry,
    PolicyDebug,
    SafetyState,
    SimTruth,
    StateTransition,
    Target,
    VelocityCommand,
)
from robot.session import TypedPublisher, free_tcp_port, open_client, router_in_process, subscribe
from robot.topics import (
    CAMERA_COLOR,
    CAMERA_DEPTH,
    CMD_POLICY,
    CMD_SAFE,
    DEBUG_POLICY,
    EPISODE,
    HEARTBEAT,
    ODOM,
    SAFETY_STATE,
    TARGET,
)

REPO = Path(__file__).resolve().parents[1]


def node_env() -> dict[str, str]:
    """This environment without the overrides `sanav sim` sets, so the profile written here decides."""
    env = {k: v for k, v in os.environ.items() if k not in ("SANAV_POLICY", "SANAV_VIEWER", "SANAV_RECORD")}
    return {**env, "PYTHONPATH": str(REPO)}
ROBOT = "dashtest"
T0 = 1_800_000_000_000_000_000
TICKS = 30
"""Three seconds at 10 Hz."""

pytestmark = pytest.mark.filterwarnings("ignore:RRD file has no footer")


def read_rows(path: Path) -> tuple[Counter[str], set[str]]:
    """Temporal rows per entity path, and the entities with static data, of the first recording in the file."""
    rows: Counter[str] = Counter()
    static: set[str] = set()
    for chunk in RrdReader(path).stream():
        entity = chunk.entity_path.lstrip("/")
        if chunk.is_static:
            static.add(entity)
        else:
            rows[entity] += chunk.num_rows
    return rows, static


def truth_at(k: int) -> SimTruth:
    return SimTruth(stamp_ns=T0 + k * 100_000_000, episode=3, elapsed_s=k * 0.1,
                    robot_pose=(-2.0 + 0.05 * k, 0.0, 0.1), robot_twist=(0.5, 0.0), target_xy=(2.0, 0.5),
                    obstacle_xy=((0.0, 0.5), (1.0, -0.8), (0.5, 1.5), (-1.0, -1.5)), obstacle_radius_m=0.05,
                    target_gap_m=3.0 - 0.05 * k, obstacle_gap_m=1.0, wall_gap_m=2.0)


def synthetic_run(logger: DashboardLogger) -> None:
    """One short episode as the topics would carry it: 10 Hz control, camera frames, states, heartbeats."""
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[200:280, 300:340] = (255, 100, 0)
    z16 = np.full((480, 640), 3000, np.uint16)
    logger.handle(EPISODE.suffix, Episode(stamp_ns=T0, event="start", episode=3, seed=9, scenario="static4"), 0.0)
    transitions = [StateTransition(at_s=1.0, from_state="idle", to_state="running", reason="episode 3 start")]
    for k in range(TICKS):
        stamp, now = T0 + k * 100_000_000, k / 10  # k / 10 is exact at the 0.5 s trajectory period
        logger.color(Image.from_array(rgb, "rgb8", stamp_ns=stamp), now)
        logger.depth(Image.from_array(z16, "z16", stamp_ns=stamp), now)
        visible = k % 3 != 2
        logger.handle(TARGET.suffix, Target(stamp_ns=stamp, visible=visible, box_xyxy=(300, 200, 340, 280) if visible
                                            else (0, 0, 0, 0), u=0.0, v=0.0, score=0.9, depth_m=3.0 if visible else None,
                                            image_width=640, image_height=480, label="cone"), now)
        logger.handle(CMD_POLICY.suffix, VelocityCommand(stamp_ns=stamp, recv_ns=stamp + 2_000_000, v_mps=0.4,
                                                         w_radps=0.1), now)
        for j in range(5):  # the supervisor at 50 Hz
            logger.handle(CMD_SAFE.suffix, VelocityCommand(stamp_ns=stamp + j * 20_000_000, v_mps=0.35, w_radps=0.1), now)
        attention = tuple(np.where(np.arange(20) >= 19 - k, 1.0 / min(k + 1, 20), 0.0))
        logger.handle(DEBUG_POLICY.suffix, PolicyDebug(stamp_ns=stamp, attention=attention,
                                                       values={"latency_ms": 30.0, "detect_ms": 2.0, "act_ms": 1.0}), now)
        logger.handle(ODOM.suffix, Odometry(stamp_ns=stamp, x_m=0.05 * k, y_m=0.0, yaw_rad=0.0, v_mps=0.4, w_radps=0.0,
                                            wheel_left_radps=12.0, wheel_right_radps=12.0), now)
        logger.handle("sim/truth", truth_at(k), now)
        if k % 2 == 0:  # heartbeats at 5 Hz from two nodes
            for node in ("policy", "safety"):
                logger.handle(HEARTBEAT.suffix, Heartbeat(stamp_ns=stamp, node=node, loop_seq=k, period_s=0.1,
                                                          loop_duration_s=0.004), now)
        if k == 25:
            transitions.append(StateTransition(at_s=3.5, from_state="running", to_state="succeeded",
                                               reason="target within 0.15 m"))
        if k % 2 == 0 or k == 25:  # safety/state at 5 Hz and on the transition; transitions repeat in each
            state = transitions[-1].to_state
            logger.handle(SAFETY_STATE.suffix, SafetyState(stamp_ns=stamp, state=state, transitions=tuple(transitions)),
                          now)
    logger.handle(EPISODE.suffix, Episode(stamp_ns=T0 + TICKS * 100_000_000, event="end", episode=3, seed=9,
                                          scenario="static4", outcome="success", elapsed_s=2.6), TICKS * 0.1)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Counter[str], set[str], Path, DashboardLogger]:
    path = tmp_path_factory.mktemp("dash") / "run.rrd"
    options = DashboardOptions(record=str(path), image_hz=10.0, depth_hz=5.0, trajectory_hz=2.0)
    rec, viewer = open_recording(options, recording_id="test-run")
    assert viewer is None
    rr.set_strict_mode(True)  # a log call rerun cannot use raises instead of warning
    try:
        logger = DashboardLogger(rec, options)
        synthetic_run(logger)
    finally:
        rr.set_strict_mode(False)
    rec.flush()
    rec.disconnect()
    rows, static = read_rows(path)
    return rows, static, path, logger


def test_recording_has_every_panel_with_the_expected_counts(recorded) -> None:
    rows, static, path, logger = recorded
    expected = {
        dash.COLOR: TICKS,  # 10 Hz frames, image_hz 10: all
        dash.DEPTH: TICKS // 2,  # depth_hz 5: every other
        dash.DETECTION: TICKS,  # a box or a clear per detection
        dash.TARGET_DEPTH: 20,  # only frames with a valid depth
        "commands/v/policy": TICKS, "commands/w/policy": TICKS,
        "commands/v/safe": 5 * TICKS, "commands/w/safe": 5 * TICKS,
        dash.ATTENTION: TICKS,
        "latency/policy/latency": TICKS, "latency/policy/detect": TICKS, "latency/policy/act": TICKS,
        "latency/transport/cmd_policy": TICKS,
        f"{dash.TRUTH}/robot": TICKS, f"{dash.TRUTH}/heading": TICKS, f"{dash.TRUTH}/fov": TICKS,
        f"{dash.TRUTH}/obstacles": TICKS, f"{dash.TRUTH}/target": TICKS, f"{dash.TRUTH}/gaps/target_m": TICKS,
        f"{dash.TRUTH}/trajectory": 5, f"{dash.ODOM_MAP}/trajectory": 5,  # 2 Hz over 3 s; the first has 1 point
        f"{dash.ODOM_MAP}/robot": TICKS, f"{dash.ODOM_MAP}/fov": TICKS,
        "health/policy/loop_ms": 15, "health/safety/overruns": 15,
        dash.SAFETY: 2,  # running, then succeeded: changes only
        dash.SAFETY_EVENTS: 2,  # each transition once, though every state message repeats them
        dash.EPISODE_EVENTS: 2,
        dash.POLICY_EVENTS: 1,  # "publishing commands", once: status changes only
        f"{dash.MAP}/walls": 1,
    }
    for entity, count in expected.items():
        assert rows[entity] == count, f"{entity}: {rows[entity]} rows, expected {count}"
    assert {"commands/v/policy", "commands/w/safe", dash.SAFETY} <= static, "series styles and state colours"
    reader = RrdReader(path)
    assert [entry.application_id for entry in reader.recordings()] == ["sanav"]
    assert reader.blueprints(), "the layout travels with the recording"
    assert logger.logged["color"] == TICKS and logger.logged[SAFETY_STATE.suffix] == 16


def test_recorded_values_read_back(recorded) -> None:
    _, _, path, _ = recorded
    values = {}
    for chunk in RrdReader(path).stream():
        if chunk.entity_path in ("/commands/v/safe", "/map/truth/obstacles", "/policy/attention") and not chunk.is_static:
            values.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    safe = np.concatenate([batch.column("Scalars:scalars").to_pylist() for batch in values["/commands/v/safe"]])
    assert np.allclose(safe, 0.35)
    obstacles = values["/map/truth/obstacles"][0]
    centres = obstacles.column("Ellipses2D:centers").to_pylist()[0]
    assert len(centres) == 4 and centres[1] == pytest.approx([1.0, 0.8]), "world y up -> view y down"
    labels = obstacles.column("Ellipses2D:labels").to_pylist()[0]
    assert labels == ["obstacle"] * 4, "static4 has cylinders, not pedestrians"
    bars = [row for batch in values["/policy/attention"] for row in batch.column("BarChart:values").to_pylist()]
    assert len(bars) == TICKS


def test_fov_wedge_geometry() -> None:
    wedge = fov_wedge((1.0, 2.0, math.pi / 2), range_m=2.0)
    assert wedge.shape == (4, 2) and np.allclose(wedge[0], wedge[-1]) and np.allclose(wedge[0], (1.0, 2.0))
    half = math.radians(69.4) / 2
    assert wedge[1] == pytest.approx((1.0 - 2.0 * math.sin(half), 2.0 + 2.0 * math.cos(half)))  # left of +y
    assert wedge[2][0] > 1.0


def test_options_are_checked() -> None:
    assert parse_options({}).viewer == "none"
    for bad in ({"viewer": "native"}, {"image_hz": 0}, {"jpeg_quality": 0}, {"web_port": 0}, {"recrod": "x"}):
        with pytest.raises(ValueError):
            parse_options(bad)


def test_viewer_and_record_from_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("SANAV_RECORD", str(tmp_path / "x.rrd"))
    monkeypatch.setenv("SANAV_VIEWER", "web")
    settings = DashboardNode({"record": ""}).settings
    assert settings.record == str(tmp_path / "x.rrd") and settings.viewer == "web"


def test_memory_stays_bounded_over_a_long_run() -> None:
    """Traces and the inbox are bounded, and the gRPC server drops old data at its limit."""
    options = DashboardOptions(viewer="web", grpc_port=free_tcp_port(), web_port=free_tcp_port(),
                               server_memory_limit="8MiB", trajectory_points=50)
    rec, viewer = open_recording(options)
    assert viewer is not None
    viewer.stop()  # the server lives in this process; the web page is not needed here
    logger = DashboardLogger(rec, options)
    frames = [np.random.default_rng(k).integers(0, 255, (240, 320, 3), dtype=np.uint8) for k in range(4)]

    def rss_mb() -> float:
        with open("/proc/self/status") as status:
            return next(int(line.split()[1]) for line in status if line.startswith("VmRSS")) / 1024

    samples = []
    for k in range(1500):  # ~70 kB JPEGs of noise: ~100 MB in all, 12x the server's limit
        logger.color(Image.from_array(frames[k % 4], "rgb8", stamp_ns=T0 + k * 10**8), k * 0.1)
        if k in (600, 1499):
            rec.flush()
            samples.append(rss_mb())
    # Without the limit the last 900 frames alone would add ~60 MB (measured with "1GiB": +44 MB).
    assert samples[1] - samples[0] < 15.0, f"RSS grew {samples[1] - samples[0]:.1f} MB over the last 900 frames"
    assert logger.logged["color"] == 1500
    for k in range(200):
        logger.handle(ODOM.suffix, Odometry(stamp_ns=T0 + k * 10**8, x_m=0.01 * k, y_m=0.0, yaw_rad=0.0, v_mps=0.1,
                                            w_radps=0.0, wheel_left_radps=3.0, wheel_right_radps=3.0), k * 0.1)
    rec.disconnect()
    assert len(logger.odom_trajectory) == 50, "the trajectory keeps its last trajectory_points"

    node = DashboardNode({"inbox_size": 16})
    put = node._queue(CMD_SAFE.suffix)
    for _ in range(20):
        put(VelocityCommand(v_mps=0.0, w_radps=0.0))
    assert len(node.inbox) == 16 and node.dropped == 4


def listening_addresses(port: int) -> set[str]:
    """Local addresses of the LISTEN sockets on `port` (IPv4 and IPv6), from /proc/net."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as lines:
            next(lines)
            for line in lines:
                local, state = line.split()[1], line.split()[3]
                address, hex_port = local.rsplit(":", 1)
                if state == "0A" and int(hex_port, 16) == port:
                    found.add(address)
    return found


def test_web_viewer_and_grpc_server_listen_on_loopback_only() -> None:
    grpc_port, web_port = free_tcp_port(), free_tcp_port()
    options = DashboardOptions(viewer="web", grpc_port=grpc_port, web_port=web_port, server_memory_limit="16MiB")
    rec, viewer = open_recording(options)
    assert viewer is not None
    try:
        deadline = time.monotonic() + 20.0
        while not listening_addresses(web_port) and time.monotonic() < deadline:
            assert viewer.process.poll() is None, "the rerun web viewer exited"
            time.sleep(0.1)
        assert listening_addresses(grpc_port) == {"0100007F"}, "gRPC server: 127.0.0.1 only"
        assert listening_addresses(web_port) == {"0100007F"}, "web viewer: 127.0.0.1 only"
        page = urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5).read()
        assert b"<html" in page.lower()
        assert viewer.browser_url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1")
    finally:
        viewer.stop()
        rec.disconnect()
    assert viewer.process.poll() is not None


# --- a real node process -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    with router_in_process() as endpoint:
        yield endpoint


def test_node_records_what_it_hears(tmp_path: Path, router: str) -> None:
    record = tmp_path / "node.rrd"
    profile = tmp_path / "profile.toml"
    profile.write_text(
        f'name = "test"\nrobot = "{ROBOT}"\n[zenoh]\nrouter = "{router}"\n[rates]\nidle_hz = 20.0\n'
        f'[timeouts]\nconnect_s = 5.0\n[nodes.dashboard]\nrecord = "{record}"\nimage_hz = 100.0\ndepth_hz = 100.0\n'
    )
    log_file = (tmp_path / "node.log").open("wb")
    node = subprocess.Popen([sys.executable, "-m", "robot.runtime", "dashboard", "--profile", str(profile)],
                            cwd=REPO, env=node_env(), stderr=log_file)
    session: zenoh.Session = open_client(router, connect_timeout_s=5.0)
    beats: list[Heartbeat] = []
    listener = subscribe(session, HEARTBEAT, ROBOT, beats.append, node="dashboard")
    try:
        colour, cmd = TypedPublisher(session, CAMERA_COLOR, ROBOT), TypedPublisher(session, CMD_POLICY, ROBOT)
        depth, beat = TypedPublisher(session, CAMERA_DEPTH, ROBOT), TypedPublisher(session, HEARTBEAT, ROBOT, "policy")
        deadline = time.monotonic() + 20.0
        while not beats and node.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert beats and cmd.wait_for_subscribers(5.0), (tmp_path / "node.log").read_text()
        time.sleep(0.5)  # the first samples after a subscription is declared may still miss it
        rgb, z16 = np.zeros((48, 64, 3), np.uint8), np.full((48, 64), 1000, np.uint16)
        for k in range(20):
            colour.put(Image.from_array(rgb, "rgb8"))
            depth.put(Image.from_array(z16, "z16"))
            cmd.put(VelocityCommand(v_mps=0.01 * k, w_radps=0.0))
            beat.put(Heartbeat(node="policy", loop_seq=k, period_s=0.1))
            time.sleep(0.1)  # slower than the node's loop, so no frame is overwritten before it is logged
        time.sleep(0.3)
        node.send_signal(signal.SIGTERM)
        assert node.wait(15.0) == 0, (tmp_path / "node.log").read_text()
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()
        listener.undeclare()
        session.close()
    rows, _ = read_rows(record)
    speeds = [value for chunk in RrdReader(record).stream() if chunk.entity_path == "/commands/v/policy"
              and not chunk.is_static for value in chunk.to_record_batch().column("Scalars:scalars").to_pylist()]
    # Everything from the first command received to the last, which SIGTERM's teardown flushed to the file.
    assert len(speeds) >= 15 and np.allclose(np.ravel(speeds), 0.01 * np.arange(20 - len(speeds), 20)), speeds
    assert abs(rows["health/policy/loop_ms"] - len(speeds)) <= 1 and rows["health/dashboard/loop_ms"] >= 10
    assert len(speeds) - 2 <= rows[dash.COLOR] <= len(speeds) and len(speeds) - 2 <= rows[dash.DEPTH] <= len(speeds), rows
