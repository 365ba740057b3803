"""zenoh sessions for sanav: one router on loopback, every node a client of it (design.md section 1).

The robot-local layout is a router on `tcp/127.0.0.1:7447` and each node a `client` connected to it, with
multicast and gossip scouting off: nothing is discovered, nothing leaves 127.0.0.1. zenoh 1.9+ peers do
not relay for each other, so everything goes through the router.

The `eclipse-zenoh` wheel can itself be the router (`mode: "router"`), so no `zenohd` binary is needed:
`open_router` runs one in this process, `RouterProcess` (or `python -m robot.session`) in its own. A
systemd deployment may still prefer `zenohd` for its plugins; the config keys are the same.

Typed helpers on top: `TypedPublisher` validates, numbers and encodes messages for one `Topic`;
`subscribe` decodes with a never-raising `Decoder` and shields the callback, so bad input or a bug in a
handler is counted and logged instead of killing the node.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from robot.messages import Decoder, Message, encode
from robot.realtime import apply_realtime
from robot.topics import Priority, Qos, Topic

log = logging.getLogger("sanav.session")

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
LOOPBACK_HOST = "127.0.0.1"
_ENDPOINT = re.compile(r"^tcp/(?P<host>[0-9.]+):(?P<port>[0-9]{1,5})$")

M = TypeVar("M", bound=Message)


class EndpointError(ValueError):
    """An endpoint sanav refuses: anything but tcp on 127.0.0.1."""


def parse_endpoint(endpoint: str) -> tuple[str, int]:
    """(host, port) of a `tcp/127.0.0.1:PORT` endpoint; any other address is refused, by design."""
    match = _ENDPOINT.match(endpoint)
    if match is None:
        raise EndpointError(f"endpoint {endpoint!r} is not of the form tcp/127.0.0.1:PORT")
    host, port = match["host"], int(match["port"])
    if host != LOOPBACK_HOST:
        raise EndpointError(f"endpoint {endpoint!r}: sanav only talks on {LOOPBACK_HOST}")
    if not 1 <= port <= 65535:
        raise EndpointError(f"endpoint {endpoint!r}: port out of range")
    return host, port


def endpoint_for_port(port: int) -> str:
    return f"tcp/{LOOPBACK_HOST}:{port}"


def free_tcp_port() -> int:
    """A port on 127.0.0.1 nobody listens on right now, so parallel test runs do not collide."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((LOOPBACK_HOST, 0))
        return probe.getsockname()[1]


def free_endpoint() -> str:
    return endpoint_for_port(free_tcp_port())


def _base_config(mode: str) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    # No discovery at all: multicast scouting would send UDP to 224.0.0.224, gossip would hand out addresses.
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    return config


def client_config(router: str = DEFAULT_ROUTER_ENDPOINT, *, connect_timeout_s: float = 10.0) -> zenoh.Config:
    """A client connected to one router on loopback, listening nowhere.

    `connect_timeout_s`: how long `zenoh.open` keeps retrying a router that is not up yet (a node started
    before the router); 0 fails at once. Once connected, zenoh reconnects by itself if the router restarts.
    """
    parse_endpoint(router)
    config = _base_config("client")
    config.insert_json5("connect/endpoints", json.dumps([router]))
    config.insert_json5("connect/timeout_ms", json.dumps(max(0, round(connect_timeout_s * 1000))))
    config.insert_json5("connect/exit_on_failure", "true")
    config.insert_json5("listen/endpoints", "[]")
    return config


def router_config(listen: str = DEFAULT_ROUTER_ENDPOINT) -> zenoh.Config:
    """A router listening on one loopback endpoint, connecting nowhere."""
    parse_endpoint(listen)
    config = _base_config("router")
    config.insert_json5("listen/endpoints", json.dumps([listen]))
    config.insert_json5("connect/endpoints", "[]")
    # With scouting off there is nothing to wait for; the default delay costs 0.5 s per router start.
    config.insert_json5("scouting/delay", "0")
    return config


ZENOH_CONFIG_ENV = "SANAV_ZENOH_CONFIG"
"""A deployment's own client config (TLS + the node's certificate, see deploy/zenoh); it replaces the loopback
tcp default, so the router endpoint then comes from that file."""


def deployed_client_config(path: str, *, connect_timeout_s: float) -> zenoh.Config:
    """The client config from a deployment file, with discovery forced off and the profile's timeout."""
    config = zenoh.Config.from_file(path)
    config.insert_json5("mode", json.dumps("client"))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("connect/timeout_ms", json.dumps(max(0, round(connect_timeout_s * 1000))))
    return config


def open_client(router: str = DEFAULT_ROUTER_ENDPOINT, *, connect_timeout_s: float = 10.0) -> zenoh.Session:
    """Open a node's session: a client of the router at `router` (raises `zenoh.ZError` if unreachable).

    With `$SANAV_ZENOH_CONFIG` set (the systemd units set it), the deployment's TLS client config is used.
    """
    deployed = os.environ.get(ZENOH_CONFIG_ENV)
    if deployed:
        return zenoh.open(deployed_client_config(deployed, connect_timeout_s=connect_timeout_s))
    return zenoh.open(client_config(router, connect_timeout_s=connect_timeout_s))


def open_router(listen: str = DEFAULT_ROUTER_ENDPOINT) -> zenoh.Session:
    """Run a router inside this process; it routes until the returned session is closed."""
    return zenoh.open(router_config(listen))


def wait_for_port(endpoint: str, timeout_s: float = 10.0) -> None:
    """Block until something accepts TCP connections at `endpoint` (raises TimeoutError)."""
    host, port = parse_endpoint(endpoint)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() >= deadline:
                raise TimeoutError(f"nothing listening at {endpoint} after {timeout_s:g} s") from None
            time.sleep(0.02)


class RouterProcess:
    """A zenoh router in a child process (`python -m robot.session --listen ...`), for tests and the sim.

    Use as a context manager; `stop()` sends SIGTERM and kills after `stop_timeout_s`.
    """

    def __init__(self, listen: str | None = None, *, start_timeout_s: float = 15.0, stop_timeout_s: float = 5.0):
        self.endpoint = listen or free_endpoint()
        parse_endpoint(self.endpoint)
        self.start_timeout_s = start_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.process: subprocess.Popen[bytes] | None = None

    def start(self) -> RouterProcess:
        repo_root = str(Path(__file__).resolve().parents[1])
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [repo_root, env.get("PYTHONPATH")]))
        self.process = subprocess.Popen(
            [sys.executable, "-m", "robot.session", "--listen", self.endpoint], env=env, cwd=repo_root
        )
        try:
            wait_for_port(self.endpoint, self.start_timeout_s)
        except TimeoutError:
            self.stop()
            raise
        if self.process.poll() is not None:
            raise RuntimeError(f"router exited with {self.process.returncode} (port {self.endpoint} taken?)")
        return self

    def stop(self) -> int | None:
        if self.process is None:
            return None
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return self.process.returncode

    def __enter__(self) -> RouterProcess:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()


@contextlib.contextmanager
def router_in_process(listen: str | None = None) -> Iterator[str]:
    """A router in this process for the duration of a `with`; yields its endpoint."""
    endpoint = listen or free_endpoint()
    router = open_router(endpoint)
    try:
        yield endpoint
    finally:
        router.close()


# --- typed publish / subscribe -------------------------------------------------------------------------------

_PRIORITIES = {
    Priority.REAL_TIME: zenoh.Priority.REAL_TIME,
    Priority.INTERACTIVE_HIGH: zenoh.Priority.INTERACTIVE_HIGH,
    Priority.INTERACTIVE_LOW: zenoh.Priority.INTERACTIVE_LOW,
    Priority.DATA_HIGH: zenoh.Priority.DATA_HIGH,
    Priority.DATA: zenoh.Priority.DATA,
    Priority.DATA_LOW: zenoh.Priority.DATA_LOW,
    Priority.BACKGROUND: zenoh.Priority.BACKGROUND,
}


def zenoh_qos(qos: Qos) -> dict[str, Any]:
    """Keyword arguments for `declare_publisher` that realise a `Qos`."""
    return {
        "priority": _PRIORITIES[qos.priority],
        "congestion_control": zenoh.CongestionControl.DROP if qos.drop else zenoh.CongestionControl.BLOCK,
        "express": qos.express,
    }


class TypedPublisher(Generic[M]):
    """Publishes one topic's messages: checks the type, numbers them, stamps unset times, validates, encodes.

    The sequence number is the publisher's own (a gap at the subscriber means a lost message). Not
    thread-safe: one publisher per producing thread.
    """

    def __init__(self, session: zenoh.Session, topic: Topic, robot: str, node: str | None = None):
        self.topic = topic
        self.key = topic.key(robot, node)
        self._publisher = session.declare_publisher(self.key, **zenoh_qos(topic.qos))
        self.seq = 0

    def put(self, message: M) -> M:
        if not isinstance(message, self.topic.message):
            raise TypeError(f"{self.key} carries {self.topic.message.__name__}, not {type(message).__name__}")
        self.seq += 1
        message.seq = self.seq
        if message.stamp_ns == 0:
            message.stamp_ns = time.time_ns()
        self._publisher.put(encode(message))
        return message

    @property
    def matched(self) -> bool:
        """Whether any subscriber to this key is known (through the router)."""
        return bool(self._publisher.matching_status)

    def wait_for_subscribers(self, timeout_s: float = 5.0) -> bool:
        """Block until a subscriber matches (a put before that reaches nobody); False on timeout. A put just
        after may still reach nobody while the router finishes the route (seen in about one test run in four),
        so a one-shot message that must arrive needs an acknowledgement or a repeat."""
        deadline = time.monotonic() + timeout_s
        while not self.matched:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def undeclare(self) -> None:
        self._publisher.undeclare()


class TypedSubscriber(Generic[M]):
    """A subscription that hands validated messages to a callback; made by `subscribe`."""

    def __init__(self, key: str, decoder: Decoder[M], callback: Callable[[M], None]):
        self.key = key
        self.decoder = decoder
        self.callback = callback
        self.callback_errors = 0
        self._subscriber: Any = None

    def on_sample(self, sample: zenoh.Sample) -> None:
        """zenoh's callback: decode (never raises), then shield the node from the handler's exceptions."""
        message = self.decoder(sample.payload)
        if message is None:
            return
        try:
            self.callback(message)
        except Exception:
            self.callback_errors += 1
            if self.callback_errors == 1:
                log.exception("callback for %s raised (further errors are only counted)", self.key)

    def undeclare(self) -> None:
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None


def subscribe(
    session: zenoh.Session,
    topic: Topic,
    robot: str,
    callback: Callable[[M], None],
    *,
    node: str | None = None,
    decoder: Decoder | None = None,
) -> TypedSubscriber:
    """Subscribe to `topic` (a per-node topic without `node`: every node's key).

    The callback runs on a zenoh thread with each valid message; rejected payloads are counted in the
    decoder, and an exception in the callback is logged once with its traceback and then counted.
    """
    key = topic.key(robot, node) if (node is not None or not topic.per_node) else topic.wildcard(robot)
    typed = TypedSubscriber(key, decoder or Decoder(topic.message, source=key), callback)
    typed._subscriber = session.declare_subscriber(key, typed.on_sample)
    return typed


# --- `python -m robot.session`: a standalone router -----------------------------------------------------------


def serve_router(listen: str = DEFAULT_ROUTER_ENDPOINT) -> int:
    """Run a router until SIGTERM or Ctrl-C; returns the exit code (0 on a clean stop)."""
    stop = threading.Event()

    def on_signal(_signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    router = open_router(listen)
    log.info("zenoh router %s listening on %s", router.info.zid(), listen)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        router.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="sanav's zenoh router on loopback (no zenohd needed)")
    parser.add_argument("--listen", default=DEFAULT_ROUTER_ENDPOINT, help="tcp/127.0.0.1:PORT")
    parser.add_argument("--realtime-priority", type=int, default=0,
                        help="SCHED_FIFO priority (1-49; 0: ordinary), as a profile's [realtime] router entry")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        parse_endpoint(args.listen)
        apply_realtime(args.realtime_priority, "router")
    except (EndpointError, ValueError) as exc:
        parser.error(str(exc))
    return serve_router(args.listen)


if __name__ == "__main__":
    sys.exit(main())
