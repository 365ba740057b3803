"""The node runtime every sanav process runs in: profile, session, fixed-rate loop, heartbeat, systemd.

A node is a `Node` subclass with `setup`, `step` and `teardown`; `run_node` gives it:

- a zenoh client session to the profile's router, and a liveliness token `sanav/<robot>/node/<name>`
  (the session lives);
- a fixed-rate loop on a monotonic deadline schedule (tick k due at start + k * period; a tick that starts
  after the next one was due counts as an overrun and the missed ticks are skipped, never bunched);
- a `Heartbeat` with a sequence number published from inside the loop (the loop runs, which a liveliness
  token cannot show);
- systemd notify over a plain AF_UNIX datagram socket: READY=1 once set up, WATCHDOG=1 from inside the
  loop every half WatchdogSec (so a hung loop gets the unit restarted), STOPPING=1 on shutdown;
- a clean exit 0 on SIGTERM or Ctrl-C (a second signal exits at once).

Profiles (`robot/profiles/{sim,real,hil}.toml`, or any TOML path) hold the router endpoint, the robot's
name, rates and timeouts, per-node options under `[nodes.<name>]`, and the real-time priorities of the
processes on the frame-to-wheel path under `[realtime]` and the CPU wake-up bound every node holds under
`[cpu]` (`robot.realtime`), both taken before the session opens.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar

import msgspec
import zenoh

from robot.messages import Heartbeat
from robot.realtime import PRIORITY_MAX, PRIORITY_MIN, apply_realtime, hold_cpu_wakeup_latency
from robot.session import (
    DEFAULT_ROUTER_ENDPOINT,
    TypedPublisher,
    TypedSubscriber,
    open_client,
    parse_endpoint,
    subscribe,
)
from robot.topics import HEARTBEAT, Topic, check_name, liveliness_key

log = logging.getLogger("sanav.runtime")

PROFILE_DIR = Path(__file__).resolve().parent / "profiles"
PROFILE_NAMES = ("sim", "real", "hil")

Positive = Annotated[float, msgspec.Meta(gt=0.0)]
RealtimePriority = Annotated[int, msgspec.Meta(ge=PRIORITY_MIN, le=PRIORITY_MAX)]


# --- profiles ------------------------------------------------------------------------------------------------


class ZenohSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    router: str = DEFAULT_ROUTER_ENDPOINT
    """The router every node connects to (tcp/127.0.0.1:PORT only)."""
    start_router: bool = False
    """Whether the bringup starts a router itself (sim, hil) or expects one (real: zenohd / its unit)."""


class Rates(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Loop rates in Hz."""

    camera_hz: Positive = 30.0
    ultrasonic_hz: Positive = 20.0
    base_hz: Positive = 50.0
    policy_hz: Positive = 10.0
    safety_hz: Positive = 50.0
    heartbeat_hz: Positive = 5.0
    """Heartbeats per second at most (a faster loop sends one every few ticks)."""
    idle_hz: Positive = 10.0


class Timeouts(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """How old an input may be, in seconds, before its consumer treats it as missing."""

    ultrasonic_s: Positive = 0.2
    camera_s: Positive = 0.3
    policy_s: Positive = 0.5
    fault_after_stale_s: Positive = 1.0
    base_deadman_s: Positive = 0.2
    """The base driver zeroes the wheels when cmd/safe is older than this."""
    heartbeat_s: Positive = 1.0
    connect_s: Annotated[float, msgspec.Meta(ge=0.0)] = 10.0
    """How long a node waits for the router at start-up."""


class CpuSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    wakeup_latency_us: Annotated[int, msgspec.Meta(ge=0)] | None = None
    """PM QoS request every node holds while it runs (`robot.realtime.hold_cpu_wakeup_latency`); None: none."""


class Profile(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One deployment profile, decoded strictly from TOML (an unknown key is an error, not ignored)."""

    name: str
    robot: str
    description: str = ""
    zenoh: ZenohSettings = msgspec.field(default_factory=ZenohSettings)
    rates: Rates = msgspec.field(default_factory=Rates)
    timeouts: Timeouts = msgspec.field(default_factory=Timeouts)
    nodes: dict[str, dict[str, Any]] = msgspec.field(default_factory=dict)
    realtime: dict[str, RealtimePriority] = msgspec.field(default_factory=dict)
    """SCHED_FIFO priority per process on the frame-to-wheel path, by node name (and `router` for the router
    the bringup starts); the rest run at ordinary priority (`robot.realtime`)."""
    cpu: CpuSettings = msgspec.field(default_factory=CpuSettings)

    def __post_init__(self) -> None:
        check_name("robot", self.robot)
        parse_endpoint(self.zenoh.router)

    def with_router(self, endpoint: str) -> Profile:
        return msgspec.structs.replace(self, zenoh=msgspec.structs.replace(self.zenoh, router=endpoint))

    def node_options(self, node: str) -> dict[str, Any]:
        return dict(self.nodes.get(node, {}))


class ProfileError(ValueError):
    pass


def load_profile(name_or_path: str | Path) -> Profile:
    """A shipped profile by name (`sim`, `real`, `hil`) or a TOML file by path."""
    path = PROFILE_DIR / f"{name_or_path}.toml" if str(name_or_path) in PROFILE_NAMES else Path(name_or_path)
    try:
        return msgspec.toml.decode(path.read_bytes(), type=Profile)
    except FileNotFoundError:
        raise ProfileError(f"no profile {name_or_path!r} (shipped: {', '.join(PROFILE_NAMES)}; or a .toml path)") from None
    except (msgspec.ValidationError, msgspec.DecodeError, ValueError) as exc:
        raise ProfileError(f"{path}: {exc}") from None


# --- the loop's schedule (pure) ------------------------------------------------------------------------------


class RateSchedule:
    """Deadline schedule for a fixed-rate loop; pure, the caller passes monotonic time.

    Tick k is due at `start + k * period`, so jitter never accumulates into drift. Starting a tick at or
    after the *next* tick's deadline is an overrun; the ticks it missed are skipped (counted in `skipped`).
    """

    def __init__(self, period_s: float, start_s: float):
        if not period_s > 0.0:
            raise ValueError(f"period must be > 0, got {period_s}")
        self.period_s = period_s
        self.next_due_s = start_s
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0

    def wait_s(self, now_s: float) -> float:
        """How long to sleep before the next tick is due (0 when it is due or late)."""
        return max(0.0, self.next_due_s - now_s)

    def tick(self, now_s: float) -> None:
        """Record that a tick starts at `now_s` and move the deadline on."""
        self.ticks += 1
        self.next_due_s += self.period_s
        if now_s >= self.next_due_s:
            missed = math.floor((now_s - self.next_due_s) / self.period_s) + 1
            self.overruns += 1
            self.skipped += missed
            self.next_due_s += missed * self.period_s


# --- systemd notify ------------------------------------------------------------------------------------------


def notify_address(notify_socket: str) -> str:
    """The socket address for `$NOTIFY_SOCKET`: '@name' is Linux's abstract namespace ('\\0name')."""
    if notify_socket.startswith("@"):
        return "\0" + notify_socket[1:]
    return notify_socket


class SystemdNotifier:
    """sd_notify without libsystemd: datagrams to `$NOTIFY_SOCKET`; every method is a no-op without it.

    The watchdog period comes from `$WATCHDOG_USEC` (honouring `$WATCHDOG_PID` when set); `watchdog()`
    sends WATCHDOG=1 only when half of it has passed since the last one, so calling it every tick is fine.
    """

    def __init__(self, env: Mapping[str, str] | None = None, *, monotonic: Callable[[], float] = time.monotonic):
        env = os.environ if env is None else env
        self._monotonic = monotonic
        raw_address = env.get("NOTIFY_SOCKET", "")
        self.address = notify_address(raw_address) if raw_address else None
        self.watchdog_period_s: float | None = None
        watchdog_usec, watchdog_pid = env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID")
        try:
            pid_ok = watchdog_pid is None or int(watchdog_pid) == os.getpid()
            if watchdog_usec is not None and pid_ok and int(watchdog_usec) > 0:
                self.watchdog_period_s = int(watchdog_usec) / 1e6
        except ValueError:
            log.warning("ignoring malformed WATCHDOG_USEC=%r / WATCHDOG_PID=%r", watchdog_usec, watchdog_pid)
        self._socket: socket.socket | None = None
        if self.address is not None:
            self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._socket.setblocking(False)
        self._ready_sent = False
        self._last_watchdog_s: float | None = None
        self._send_failures = 0

    @property
    def enabled(self) -> bool:
        return self._socket is not None

    def notify(self, state: str) -> bool:
        """Send one state string (e.g. 'STATUS=...'); False when there is no socket or sending failed."""
        if self._socket is None or self.address is None:
            return False
        try:
            self._socket.sendto(state.encode(), self.address)
            return True
        except OSError as exc:
            self._send_failures += 1
            if self._send_failures == 1:
                log.warning("sd_notify to %r failed: %s (further failures not logged)", self.address, exc)
            return False

    def ready(self, status: str = "") -> bool:
        """READY=1, once: later calls do nothing."""
        if self._ready_sent:
            return False
        self._ready_sent = True
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        """WATCHDOG=1 if half the watchdog period has passed since the last; call it from the loop."""
        if self.watchdog_period_s is None:
            return False
        now = self._monotonic()
        if self._last_watchdog_s is not None and now - self._last_watchdog_s < self.watchdog_period_s / 2:
            return False
        self._last_watchdog_s = now
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None


# --- nodes ---------------------------------------------------------------------------------------------------


@dataclass
class NodeContext:
    """What a node's hooks get: its name, profile, session and helpers bound to its robot."""

    name: str
    profile: Profile
    session: zenoh.Session
    stop: threading.Event
    rate_hz: float
    schedule: RateSchedule | None = None
    _publishers: list[TypedPublisher] = field(default_factory=list)
    _subscribers: list[TypedSubscriber] = field(default_factory=list)

    @property
    def robot(self) -> str:
        return self.profile.robot

    def publisher(self, topic: Topic, node: str | None = None) -> TypedPublisher:
        publisher = TypedPublisher(self.session, topic, self.robot, node)
        self._publishers.append(publisher)
        return publisher

    def subscribe(self, topic: Topic, callback: Callable[[Any], None], node: str | None = None) -> TypedSubscriber:
        subscriber = subscribe(self.session, topic, self.robot, callback, node=node)
        self._subscribers.append(subscriber)
        return subscriber

    def request_stop(self) -> None:
        self.stop.set()

    def _undeclare_all(self) -> None:
        for entity in [*self._subscribers, *self._publishers]:
            try:
                entity.undeclare()
            except Exception as exc:
                log.debug("undeclare failed: %s", exc)


class Node:
    """Base class of a node: override `step` (and `setup` / `teardown` as needed).

    `rate_key` names the `Rates` field that sets the loop rate; a node option `rate_hz` overrides it.
    `step` runs on the loop thread; subscriber callbacks run on zenoh's threads, so share state with care.
    """

    name: ClassVar[str] = "node"
    rate_key: ClassVar[str] = "idle_hz"

    def __init__(self, options: Mapping[str, Any] | None = None):
        self.options = dict(options or {})

    def setup(self, ctx: NodeContext) -> None:
        """Declare publishers and subscribers; runs before READY=1."""

    def step(self, ctx: NodeContext) -> None:
        """One tick of the loop."""

    def teardown(self, ctx: NodeContext) -> None:
        """Put outputs in a safe state (the base: wheels to zero); runs after STOPPING=1."""


class IdleNode(Node):
    """A node that only runs its loop and heartbeats: a smoke test of the runtime, and the tests' subject.

    Options: `hang_after_ticks` (> 0: the loop blocks forever after that many ticks, as a hung driver
    would; heartbeats and watchdog pings stop, only SIGKILL ends it), `step_sleep_s` (load per tick).
    """

    name = "idle"
    rate_key = "idle_hz"

    def __init__(self, options: Mapping[str, Any] | None = None):
        super().__init__(options)
        self.hang_after_ticks = int(self.options.get("hang_after_ticks", 0))
        self.step_sleep_s = float(self.options.get("step_sleep_s", 0.0))
        self.ticks = 0

    def step(self, ctx: NodeContext) -> None:
        self.ticks += 1
        if self.hang_after_ticks > 0 and self.ticks > self.hang_after_ticks:
            log.warning("idle node: simulating a hung loop after %d ticks", self.hang_after_ticks)
            threading.Event().wait()
        if self.step_sleep_s > 0.0:
            time.sleep(self.step_sleep_s)


NODE_FACTORIES: dict[str, str] = {
    "idle": "robot.runtime:IdleNode",
    "safety": "safety.node:SafetyNode",
    "base": "drivers.base.node:BaseNode",
    "ultrasonic": "drivers.ultrasonic.node:UltrasonicNode",
    "realsense": "drivers.realsense.node:RealSenseNode",
    "sim_world": "sim.world_node:SimWorldNode",
    "policy": "policy.service:PolicyServiceNode",
    "dashboard": "robot.dashboard:DashboardNode",
    "hil_rig": "drivers.hil_rig_node:HilRigNode",
}
"""Node name -> 'module:attribute' of its `Node` subclass (imported only when that node runs)."""


class UnknownNodeError(LookupError):
    pass


def resolve_node(name_or_path: str) -> tuple[str, type[Node]]:
    """(node name, class) for a registered name or a 'package.module:Class' path."""
    target = NODE_FACTORIES.get(name_or_path, name_or_path)
    if ":" not in target:
        known = ", ".join(sorted(NODE_FACTORIES))
        raise UnknownNodeError(f"unknown node {name_or_path!r} (known: {known}; or package.module:Class)")
    module_name, attribute = target.split(":", 1)
    node_class = getattr(importlib.import_module(module_name), attribute)
    if not (isinstance(node_class, type) and issubclass(node_class, Node)):
        raise TypeError(f"{target} is not a robot.runtime.Node subclass")
    name = name_or_path if name_or_path in NODE_FACTORIES else node_class.name
    return check_name("node", name), node_class


# --- running a node ------------------------------------------------------------------------------------------


class _SignalStop:
    """SIGTERM / SIGINT set the stop event; a second one exits at once. Restores the old handlers."""

    def __init__(self, stop: threading.Event):
        self.stop = stop
        self.received: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, _frame: Any) -> None:
        if self.stop.is_set() and self.received is not None:
            raise SystemExit(128 + signum)
        self.received = signum
        self.stop.set()

    def __enter__(self) -> _SignalStop:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGTERM, signal.SIGINT):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *_exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


def run_node(
    node: Node,
    profile: Profile,
    *,
    name: str | None = None,
    rate_hz: float | None = None,
    notifier: SystemdNotifier | None = None,
    stop: threading.Event | None = None,
    max_consecutive_errors: int = 100,
    monotonic: Callable[[], float] = time.monotonic,
) -> int:
    """Run `node` until SIGTERM, Ctrl-C, `stop` or `ctx.request_stop()`; returns the process exit code.

    0: clean stop. 1: could not connect, setup failed, or `step` raised `max_consecutive_errors` times in a
    row (systemd's Restart= then brings it back). A `step` exception is logged and counted, not fatal.
    """
    name = check_name("node", name or node.name)
    rate = float(rate_hz or node.options.get("rate_hz") or getattr(profile.rates, node.rate_key))
    if not rate > 0.0:
        raise ValueError(f"rate must be > 0, got {rate}")
    period = 1.0 / rate
    notifier = notifier or SystemdNotifier()
    if notifier.watchdog_period_s is not None and notifier.watchdog_period_s / 2 < period:
        log.warning("%s: loop period %.3f s is longer than half WatchdogSec (%.3f s)", name, period,
                    notifier.watchdog_period_s)
    stop = stop or threading.Event()
    heartbeat_every = max(1, round(rate / profile.rates.heartbeat_hz))

    # Before the session opens: the threads zenoh starts inherit the scheduling policy.
    apply_realtime(profile.realtime.get(name), name)
    wakeup_hold = hold_cpu_wakeup_latency(profile.cpu.wakeup_latency_us, name)
    with _SignalStop(stop):
        try:
            session = open_client(profile.zenoh.router, connect_timeout_s=profile.timeouts.connect_s)
        except zenoh.ZError as exc:
            log.error("%s: cannot reach the zenoh router at %s: %s", name, profile.zenoh.router, exc)
            return 1
        ctx = NodeContext(name=name, profile=profile, session=session, stop=stop, rate_hz=rate)
        token = None
        exit_code = 0
        try:
            token = session.liveliness().declare_token(liveliness_key(profile.robot, name))
            heartbeat = TypedPublisher(session, HEARTBEAT, profile.robot, name)
            try:
                node.setup(ctx)
            except Exception:
                log.exception("%s: setup failed", name)
                return 1
            notifier.ready(f"{name} running at {rate:g} Hz")
            log.info("%s: running at %g Hz on %s (robot %s)", name, rate, profile.zenoh.router, profile.robot)
            exit_code = _loop(node, ctx, heartbeat, heartbeat_every, period, notifier, max_consecutive_errors,
                              monotonic)
        finally:
            notifier.stopping()
            try:
                node.teardown(ctx)
            except Exception:
                log.exception("%s: teardown failed", name)
            ctx._undeclare_all()
            if token is not None:
                token.undeclare()
            session.close()
            notifier.close()
            if wakeup_hold is not None:
                os.close(wakeup_hold)  # the request ends with the node
    return exit_code


def _loop(
    node: Node,
    ctx: NodeContext,
    heartbeat: TypedPublisher,
    heartbeat_every: int,
    period: float,
    notifier: SystemdNotifier,
    max_consecutive_errors: int,
    monotonic: Callable[[], float],
) -> int:
    schedule = ctx.schedule = RateSchedule(period, monotonic())
    consecutive_errors = 0
    step_errors = 0
    while not ctx.stop.is_set():
        wait = schedule.wait_s(monotonic())
        if wait > 0.0 and ctx.stop.wait(wait):
            break
        started = monotonic()
        schedule.tick(started)
        try:
            node.step(ctx)
            consecutive_errors = 0
        except Exception:
            step_errors += 1
            consecutive_errors += 1
            if step_errors == 1 or consecutive_errors >= max_consecutive_errors:
                log.exception("%s: step raised (%d so far)", ctx.name, step_errors)
            if consecutive_errors >= max_consecutive_errors:
                return 1
        duration = monotonic() - started
        if (schedule.ticks - 1) % heartbeat_every == 0:
            heartbeat.put(
                Heartbeat(
                    node=ctx.name,
                    loop_seq=schedule.ticks,
                    period_s=period,
                    overruns=schedule.overruns,
                    loop_duration_s=duration,
                    pid=os.getpid(),
                )
            )
        notifier.watchdog()
    return 0


def run_named_node(
    name: str,
    profile: str | Path | Profile,
    *,
    router: str | None = None,
    rate_hz: float | None = None,
) -> int:
    """Entry point for `sanav node NAME --profile sim|real|hil|FILE.toml` (and `python -m robot.runtime`)."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    loaded = profile if isinstance(profile, Profile) else load_profile(profile)
    if router is not None:
        loaded = loaded.with_router(router)
    node_name, node_class = resolve_node(name)
    node = node_class(loaded.node_options(node_name))
    return run_node(node, loaded, name=node_name, rate_hz=rate_hz)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="run one sanav node")
    parser.add_argument("node", help=f"node name ({', '.join(sorted(NODE_FACTORIES))}) or package.module:Class")
    parser.add_argument("--profile", default="sim", help="sim, real, hil or a .toml path")
    parser.add_argument("--router", default=None, help="override the profile's router endpoint")
    parser.add_argument("--rate", type=float, default=None, help="override the loop rate (Hz)")
    args = parser.parse_args(argv)
    try:
        return run_named_node(args.node, args.profile, router=args.router, rate_hz=args.rate)
    except (ProfileError, LookupError, ImportError, TypeError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    # Run the imported module's main, not this `__main__` copy: node classes must subclass robot.runtime.Node.
    from robot.runtime import main as _main

    sys.exit(_main())
