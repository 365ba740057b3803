"""zenoh sessions on loopback: two clients through a router, D435-sized images, liveliness, robustness.

Every router listens on a random free port of 127.0.0.1 so parallel runs do not collide; scouting is off,
so nothing is sent anywhere else.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zenoh

from robot.messages import EStop, Image, RejectReason, VelocityCommand
from robot.session import (
    EndpointError,
    RouterProcess,
    TypedPublisher,
    client_config,
    open_client,
    parse_endpoint,
    router_config,
    router_in_process,
    subscribe,
)
from robot.topics import CAMERA_COLOR, CAMERA_DEPTH, CMD_POLICY, ESTOP, liveliness_key, liveliness_wildcard

ROBOT = "testbot"


def wait_until(condition: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    with router_in_process() as endpoint:
        yield endpoint


@pytest.fixture
def clients(router: str) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    first, second = open_client(router, connect_timeout_s=5.0), open_client(router, connect_timeout_s=5.0)
    yield first, second
    first.close()
    second.close()


@pytest.mark.parametrize(
    "endpoint", ["tcp/0.0.0.0:7447", "tcp/192.168.1.10:7447", "udp/127.0.0.1:7447", "tcp/[::]:7447",
                 "tcp/127.0.0.1:0", "tcp/127.0.0.1:99999", "tcp/localhost:7447"]
)
def test_only_loopback_endpoints(endpoint: str) -> None:
    with pytest.raises(EndpointError):
        parse_endpoint(endpoint)
    with pytest.raises(EndpointError):
        client_config(endpoint)
    with pytest.raises(EndpointError):
        router_config(endpoint)


def test_configs_turn_discovery_off_and_stay_on_loopback() -> None:
    client = client_config("tcp/127.0.0.1:17447")
    assert json.loads(client.get_json("mode")) == "client"
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17447"]
    assert json.loads(client.get_json("listen/endpoints")) == []
    router = router_config("tcp/127.0.0.1:17447")
    assert json.loads(router.get_json("mode")) == "router"
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17447"]
    assert json.loads(router.get_json("connect/endpoints")) == []
    for config in (client, router):
        assert json.loads(config.get_json("scouting/multicast/enabled")) is False
        assert json.loads(config.get_json("scouting/gossip/enabled")) is False


def test_client_without_router_fails_fast() -> None:
    from robot.session import free_endpoint

    started = time.monotonic()
    with pytest.raises(zenoh.ZError):
        open_client(free_endpoint(), connect_timeout_s=0.0)
    assert time.monotonic() - started < 2.0


def test_clients_are_connected_through_the_router(clients: tuple[zenoh.Session, zenoh.Session]) -> None:
    first, second = clients
    assert len(first.info.routers_zid()) == 1
    assert str(first.info.routers_zid()[0]) == str(second.info.routers_zid()[0])
    assert first.info.peers_zid() == [] and second.info.peers_zid() == []


def test_d435_sized_colour_and_depth_pub_sub(clients: tuple[zenoh.Session, zenoh.Session]) -> None:
    publisher_session, subscriber_session = clients
    received: dict[str, list[Image]] = {"color": [], "depth": []}
    done = threading.Event()

    def collect(label: str) -> Callable[[Image], None]:
        def on_image(image: Image) -> None:
            received[label].append(image)
            if len(received["color"]) >= 3 and len(received["depth"]) >= 3:
                done.set()
        return on_image

    subscribers = [subscribe(subscriber_session, CAMERA_COLOR, ROBOT, collect("color")),
                   subscribe(subscriber_session, CAMERA_DEPTH, ROBOT, collect("depth"))]
    color_pub = TypedPublisher(publisher_session, CAMERA_COLOR, ROBOT)
    depth_pub = TypedPublisher(publisher_session, CAMERA_DEPTH, ROBOT)
    rng = np.random.default_rng(3)
    colours = [rng.integers(0, 256, (480, 848, 3), dtype=np.uint8) for _ in range(3)]
    depths = [rng.integers(0, 10_000, (480, 848), dtype=np.uint16) for _ in range(3)]
    assert color_pub.wait_for_subscribers() and depth_pub.wait_for_subscribers()
    # At the camera's rate; sensor topics drop under congestion by design (QoS drop), so a frame may be lost
    # on a loaded machine: keep sending the three in turn (at most 1 s) until three of each have arrived,
    # and check every one that did arrive bit for bit against the frame of its sequence number.
    for i in range(30):
        color_pub.put(Image.from_array(colours[i % 3], "rgb8", frame_id="camera_color_optical"))
        depth_pub.put(Image.from_array(depths[i % 3], "z16", frame_id="camera_depth_optical"))
        if done.wait(1 / 30):
            break
    assert done.wait(5.0), {label: len(images) for label, images in received.items()}
    for label, sent in (("color", colours), ("depth", depths)):
        images = list(received[label])
        seqs = [image.seq for image in images]
        assert seqs == sorted(set(seqs)) and seqs[0] >= 1, seqs
        for image in images:
            np.testing.assert_array_equal(image.array(), sent[(image.seq - 1) % 3])
            assert image.recv_ns >= image.stamp_ns > 0
    assert received["depth"][0].frame_id == "camera_depth_optical" and received["depth"][0].depth_scale == 0.001
    for subscriber in subscribers:
        assert subscriber.decoder.rejected_total == 0
        subscriber.undeclare()


def test_liveliness_token_seen_and_lost(clients: tuple[zenoh.Session, zenoh.Session], router: str) -> None:
    watcher, _ = clients
    events: list[tuple[str, zenoh.SampleKind]] = []
    listener = watcher.liveliness().declare_subscriber(
        liveliness_wildcard(ROBOT), lambda sample: events.append((str(sample.key_expr), sample.kind)), history=True
    )
    node = open_client(router, connect_timeout_s=5.0)
    token = node.liveliness().declare_token(liveliness_key(ROBOT, "policy"))
    key = liveliness_key(ROBOT, "policy")
    assert wait_until(lambda: (key, zenoh.SampleKind.PUT) in events)
    token.undeclare()
    assert wait_until(lambda: (key, zenoh.SampleKind.DELETE) in events)
    # A session that goes away (a crashed node) takes its token with it.
    node.liveliness().declare_token(liveliness_key(ROBOT, "safety"))
    safety = liveliness_key(ROBOT, "safety")
    assert wait_until(lambda: (safety, zenoh.SampleKind.PUT) in events)
    node.close()
    assert wait_until(lambda: (safety, zenoh.SampleKind.DELETE) in events)
    listener.undeclare()


def test_subscriber_survives_garbage_and_callback_errors(clients: tuple[zenoh.Session, zenoh.Session]) -> None:
    publisher_session, subscriber_session = clients
    commands: list[VelocityCommand] = []

    def on_command(command: VelocityCommand) -> None:
        commands.append(command)
        if command.v_mps == 0.1:
            raise RuntimeError("a bug in the handler")

    subscriber = subscribe(subscriber_session, CMD_POLICY, ROBOT, on_command)
    key = CMD_POLICY.key(ROBOT)
    publisher = TypedPublisher(publisher_session, CMD_POLICY, ROBOT)
    assert publisher.wait_for_subscribers()
    # The publisher can see its subscriber a moment before the router carries samples to it (seen here: nothing
    # of four samples sent right after `wait_for_subscribers` arrived, about one run in four): probe until one
    # arrives, let the stragglers land, then start from a clean slate.
    assert wait_until(lambda: publisher.put(VelocityCommand(v_mps=0.0, w_radps=0.0)) or bool(commands))
    time.sleep(0.3)
    commands.clear()
    assert subscriber.decoder.rejected_total == 0 and subscriber.callback_errors == 0
    # Raw puts block rather than drop (zenoh's default for a put is to drop under congestion, as on a loaded
    # CI machine): the test is about what the subscriber does with garbage, not about delivery.
    block = zenoh.CongestionControl.BLOCK
    publisher_session.put(key, b"\xc1 not msgpack", congestion_control=block)
    publisher_session.put(key, json.dumps({"v_mps": 0.2, "w_radps": 0.0}).encode(), congestion_control=block)
    publisher.put(VelocityCommand(v_mps=0.1, w_radps=0.0))
    publisher.put(VelocityCommand(v_mps=0.2, w_radps=0.0))
    assert wait_until(lambda: len(commands) == 2 and subscriber.decoder.rejected_total == 2), (
        [command.v_mps for command in commands], subscriber.decoder.rejected)
    assert subscriber.decoder.rejected[RejectReason.MALFORMED] == 2
    assert subscriber.callback_errors == 1
    assert [command.v_mps for command in commands] == [0.1, 0.2]
    with pytest.raises(TypeError, match="carries VelocityCommand"):
        publisher.put(EStop(engaged=True))  # type: ignore[arg-type]
    subscriber.undeclare()


def test_router_in_its_own_process() -> None:
    with RouterProcess() as router:
        first = open_client(router.endpoint, connect_timeout_s=5.0)
        second = open_client(router.endpoint, connect_timeout_s=5.0)
        got: list[EStop] = []
        subscriber = subscribe(second, ESTOP, ROBOT, got.append)
        publisher = TypedPublisher(first, ESTOP, ROBOT)
        assert wait_until(lambda: (publisher.put(EStop(engaged=True)), len(got) > 0)[1], timeout_s=5.0)
        assert got[0].engaged is True
        subscriber.undeclare()
        first.close()
        second.close()
    assert router.process is not None and router.process.returncode == 0, "SIGTERM stops the router cleanly"


def test_camera_transport_benchmark_smoke() -> None:
    from robot.bench_transport import bench_camera_transport

    result = bench_camera_transport(seconds=1.0, warmup_s=0.2)
    for stream in ("color", "depth"):
        numbers = result[stream]
        assert numbers["bad_frames"] == 0 and numbers["rejected"] == {}
        assert numbers["delivered_fraction"] >= 0.9, numbers
        assert numbers["latency_to_callback_ms"]["p50"] < 500.0, numbers  # sanity, not a target
    assert result["color"]["payload_bytes"] > 848 * 480 * 3 > result["depth"]["payload_bytes"] > 848 * 480 * 2
