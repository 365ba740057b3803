"""The safety supervisor as a node: the only publisher of `cmd/safe`, the command the base obeys.

A thin shell around the pure core (`safety.supervisor.SafetySupervisor`):

- Subscriber callbacks (zenoh's threads) only decode - the `Decoder` rejects and counts bad payloads - and
  record each input in an `Inbox`, stamped with this process's monotonic clock at receipt. The core is only
  touched under one lock, by the tick.
- The runtime's loop ticks at a fixed rate (`rates.safety_hz`, 50 Hz), whatever the policy's rate: drain the
  inbox into the core in arrival order, `tick(now)`, publish `cmd/safe` (zero when gated) every tick, and
  `safety/state` (state, reason, the recent transitions) on every transition and at `state_hz`.
- Urgent inputs do not wait for the next period: an ultrasonic range inside the stop distance (at the speed
  the base may have), an e-stop, or a rejected policy command wake an extra tick on a small thread at once,
  so the zero command leaves within the transport time rather than up to one period later. The same thread
  ticks at the instant a required input would go stale while the robot moves (`urgent_ticks`).

Inputs and what they mean to the core:

- `range/front`: `on_range` (no echo -> None, "nothing in range").
- `camera/depth`: each *valid* depth frame is the camera's liveness (`on_camera_frame`). Depth, not colour
  or `camera/info`: the policy's observation is built from the depth stream, `camera/info` is a slow status
  topic, and colour frames show up as `target` detections. A corrupt frame is rejected and does not count.
- `target`: `on_target`, with the capture time from the message's stamp (age at receipt, on this clock).
- `odom`: `on_odometry_pose` (the pose form; speed comes from consecutive poses), capture time likewise.
- `cmd/policy`: `on_policy_command`. A payload the decoder *rejects* on this topic (NaN, out of range,
  garbage) is recorded as an invalid command, so the gate holds zero until the next valid one: the policy
  meant to say something and the gate cannot follow an older command instead.
- `estop`: `on_estop` (engaging latches ESTOP; a payload that cannot be read is counted, not obeyed).
- `episode`: the episode owner's boundaries. `start` of a new episode number -> reset (if not idle) then
  `request_start`; a repeated start of the running episode is ignored. `end` of the current episode (or any
  end while none is known) -> `request_reset`. The supervisor itself never publishes on `episode`: its
  outcome is its state on `safety/state`.

Rejections (decoder, core, handler errors) are published with the gate's margins and hold reasons on
`debug/safety` at `debug_hz`, and available as `SafetyNode.counts()`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

import msgspec

from robot.messages import (
    Decoder,
    Episode,
    EStop,
    Image,
    M,
    Odometry,
    PolicyDebug,
    Range,
    StateTransition,
    Target,
    VelocityCommand,
)
from robot.messages import SafetyState as SafetyStateMessage
from robot.runtime import Node, NodeContext, Profile
from robot.session import TypedPublisher, TypedSubscriber, subscribe
from robot.topics import (
    CAMERA_DEPTH,
    CMD_POLICY,
    CMD_SAFE,
    DEBUG_SAFETY,
    EPISODE,
    ESTOP,
    ODOM,
    RANGE_FRONT,
    SAFETY_STATE,
    TARGET,
    Topic,
)
from safety.supervisor import SafetyState, SafetySupervisor, SupervisorConfig, TickResult, Transition

log = logging.getLogger("sanav.safety")

MAX_TEXT = 1000
"""Debug text is cut to this (messages refuse strings over 1024 characters)."""


class SafetyNodeOptions(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """`[nodes.safety]` in a profile; an unknown key is an error, not silently ignored."""

    rate_hz: float | None = None
    """Overrides `rates.safety_hz` (read by the runtime)."""
    urgent_ticks: bool = True
    """Tick at once on an urgent input (range inside the stop distance, e-stop, rejected policy command)."""
    tick_on_command: bool = True
    """Tick at once when a policy command arrives (as Nav2's collision monitor gates cmd_vel on arrival), so
    a proposal reaches the base without waiting up to a tick period (on the urgent-tick thread); the 50 Hz
    loop still runs."""
    urgent_speed_margin_mps: float = 0.05
    """A range is urgent inside the stop distance at (last speed bound + this): the base may speed up."""
    state_hz: float = 5.0
    """`safety/state` at least this often, besides every transition."""
    debug_hz: float = 5.0
    history: int = 16
    """Transitions carried in each `safety/state` (oldest first), so a late subscriber sees what happened."""
    inbox_size: int = 4096
    pipeline_latency_s: float = 0.03
    slowdown_gap_m: float = 0.40
    """0 turns the slow-down zone off."""
    slowdown_for_target: bool = False

    def __post_init__(self) -> None:
        for name in ("state_hz", "debug_hz", "urgent_speed_margin_mps", "pipeline_latency_s", "slowdown_gap_m"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"[nodes.safety] {name} must be >= 0")
        if self.rate_hz is not None and not self.rate_hz > 0.0:
            raise ValueError("[nodes.safety] rate_hz must be > 0")
        if not 1 <= self.history <= 256 or self.inbox_size < 16:
            raise ValueError("[nodes.safety] history must be in [1, 256] and inbox_size >= 16")


def parse_options(options: Mapping[str, Any]) -> SafetyNodeOptions:
    try:
        return msgspec.convert(dict(options), SafetyNodeOptions)
    except msgspec.ValidationError as exc:
        raise ValueError(f"[nodes.safety]: {exc}") from None


def supervisor_config(profile: Profile, options: SafetyNodeOptions, rate_hz: float) -> SupervisorConfig:
    """The core's thresholds from the profile's timeouts and rates plus the node's options."""
    timeouts = profile.timeouts
    return SupervisorConfig(
        ultrasonic_period_s=1.0 / profile.rates.ultrasonic_hz,
        pipeline_latency_s=options.pipeline_latency_s,
        ultrasonic_timeout_s=timeouts.ultrasonic_s,
        camera_timeout_s=timeouts.camera_s,
        policy_timeout_s=timeouts.policy_s,
        fault_after_stale_s=timeouts.fault_after_stale_s,
        slowdown_gap_m=options.slowdown_gap_m or None,
        slowdown_for_target=options.slowdown_for_target,
        tick_period_s=1.0 / rate_hz,
    )


class Inbox:
    """Inputs recorded by subscriber callbacks, each stamped on one monotonic clock *under the lock*.

    Stamping and appending together keeps the inbox in time order across zenoh's threads, and the drain
    reads its `now` under the same lock, so everything it returns is at or before `now` and everything
    recorded later is after it: the core never sees time go backwards. Bounded: under a flood the oldest
    entries go (counted), except that an e-stop engagement is never lost.
    """

    def __init__(self, maxlen: int = 4096, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._items: deque[tuple[float, str, tuple[Any, ...]]] = deque(maxlen=maxlen)
        self._estop_engaged_at: float | None = None
        self.dropped = 0

    def put(self, kind: str, data: tuple[Any, ...]) -> float:
        with self._lock:
            now = self._clock()
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append((now, kind, data))
            if kind == "estop" and data[0] and self._estop_engaged_at is None:
                self._estop_engaged_at = now
            return now

    def drain(self) -> tuple[list[tuple[float, str, tuple[Any, ...]]], float]:
        """(inputs oldest first, now)."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            engaged_at, self._estop_engaged_at = self._estop_engaged_at, None
            now = self._clock()
        if engaged_at is not None and not any(kind == "estop" and data[0] for _, kind, data in items):
            items.insert(0, (engaged_at, "estop", (True,)))  # dropped by the bound; all the rest is later
        return items, now


class _ReportingDecoder(Decoder[M]):
    """A `Decoder` that also tells the node when it rejected a payload (cmd/policy: hold zero)."""

    def __init__(self, message_type: type[M], *, source: str, on_reject: Callable[[], None]) -> None:
        super().__init__(message_type, source=source)
        self._on_reject = on_reject

    def __call__(self, payload: Any) -> M | None:
        message = super().__call__(payload)
        if message is None:
            self._on_reject()
        return message


def _age_s(message: Any) -> float:
    """Seconds from the source stamp to receipt (both host realtime); 0 when unset or from the future."""
    if message.stamp_ns <= 0 or message.recv_ns <= 0:
        return 0.0
    return max(0.0, (message.recv_ns - message.stamp_ns) / 1e9)


def _transition_message(transition: Transition) -> StateTransition:
    return StateTransition(
        at_s=transition.at_s,
        from_state=transition.from_state.value,
        to_state=transition.to_state.value,
        reason=transition.reason[:MAX_TEXT],
    )


class SafetyNode(Node):
    """Feeds the supervisor core, ticks it at a fixed rate and publishes the gated command and its state."""

    name = "safety"
    rate_key = "safety_hz"

    def __init__(self, options: Mapping[str, Any] | None = None) -> None:
        super().__init__(options)
        self.settings = parse_options(self.options)
        self.supervisor: SafetySupervisor | None = None
        self.inbox = Inbox(self.settings.inbox_size)
        self.ticks = 0
        self._policy_stamp_ns = 0
        """Capture stamp of the frame behind the newest policy command (0: none yet)."""
        self.urgent_ticks = 0
        self.episode_refusals = 0
        self.last_result: TickResult | None = None
        self._core_lock = threading.Lock()
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._urgent_thread: threading.Thread | None = None
        self._subscribers: dict[str, TypedSubscriber] = {}
        self._cmd: TypedPublisher | None = None
        self._state: TypedPublisher | None = None
        self._debug: TypedPublisher | None = None
        self._history: deque[Transition] = deque(maxlen=self.settings.history)
        self._reason = "node started: waiting for an episode start"
        self._last_state_s = -math.inf
        self._last_debug_s = -math.inf
        self._episode: int | None = None
        self._last_capture: dict[str, float] = {}
        self._urgent_range_m = -math.inf
        """Ranges at or below this wake an extra tick; -inf while nothing moves (read from zenoh threads)."""
        self._input_at: dict[str, float] = {}
        self._stale_deadline_s: float | None = None
        """While the command moves the robot: when the first required input goes stale (urgent thread)."""

    # -- set-up --------------------------------------------------------------------------------------------
    def setup(self, ctx: NodeContext) -> None:
        config = supervisor_config(ctx.profile, self.settings, ctx.rate_hz)
        self.supervisor = SafetySupervisor(config)
        self._cmd = ctx.publisher(CMD_SAFE)
        self._state = ctx.publisher(SAFETY_STATE)
        self._debug = ctx.publisher(DEBUG_SAFETY)
        self._subscribe(ctx, RANGE_FRONT, self._on_range)
        self._subscribe(ctx, CAMERA_DEPTH, self._on_depth)
        self._subscribe(ctx, TARGET, self._on_target)
        self._subscribe(ctx, ODOM, self._on_odometry)
        self._subscribe(ctx, CMD_POLICY, self._on_policy, on_reject=self._on_policy_rejected)
        self._subscribe(ctx, ESTOP, self._on_estop)
        self._subscribe(ctx, EPISODE, self._on_episode)
        if self.settings.urgent_ticks:
            self._urgent_thread = threading.Thread(target=self._urgent_loop, name="safety-urgent", daemon=True)
            self._urgent_thread.start()
        log.info("safety: stop distance %.3f m at rest, %.3f m at %.2f m/s; timeouts us %.2f cam %.2f pol %.2f s",
                 config.stop_distance_m(0.0), config.stop_distance_m(config.v_max_mps), config.v_max_mps,
                 config.ultrasonic_timeout_s, config.camera_timeout_s, config.policy_timeout_s)

    def _subscribe(
        self, ctx: NodeContext, topic: Topic, callback: Callable[[Any], None],
        on_reject: Callable[[], None] | None = None,
    ) -> None:
        key = topic.key(ctx.robot)
        decoder = _ReportingDecoder(topic.message, source=key, on_reject=on_reject) if on_reject else None
        self._subscribers[topic.suffix] = subscribe(ctx.session, topic, ctx.robot, callback, decoder=decoder)

    # -- callbacks (zenoh threads): record only ------------------------------------------------------------
    def _on_range(self, message: Range) -> None:
        value = None if message.no_echo else message.range_m
        self.inbox.put("range", (value,))
        if value is not None and value <= self._urgent_range_m:
            self._wake.set()

    def _on_depth(self, _message: Image) -> None:
        self.inbox.put("camera", ())

    def _on_target(self, message: Target) -> None:
        depth = message.depth_m if message.depth_m is not None else 0.0
        self.inbox.put("target", (message.visible, message.u, depth, _age_s(message)))

    def _on_odometry(self, message: Odometry) -> None:
        self.inbox.put("odometry", (message.x_m, message.y_m, message.yaw_rad, _age_s(message)))

    def _on_policy(self, message: VelocityCommand) -> None:
        # Provenance: the camera frame the proposal was computed from, carried on to cmd/safe.
        self._policy_stamp_ns = message.stamp_ns
        self.inbox.put("policy", (message.v_mps, message.w_radps))
        supervisor = self.supervisor
        if self.settings.tick_on_command and supervisor is not None and supervisor.state is SafetyState.RUNNING:
            self._wake.set()

    def _on_policy_rejected(self) -> None:
        self.inbox.put("policy", (math.nan, math.nan))
        self._wake.set()

    def _on_estop(self, message: EStop) -> None:
        self.inbox.put("estop", (message.engaged,))
        if message.engaged:
            self._wake.set()

    def _on_episode(self, message: Episode) -> None:
        if message.event == "end" and message.outcome not in (None, "aborted"):
            # The world's ground truth ended the episode: the supervisor keeps its own judgement (its
            # outcome is the robot's authority) until the next start resets it; only an abort resets now.
            return
        self.inbox.put("episode", (message.event, message.episode))

    # -- the tick (loop thread, or the urgent thread) ------------------------------------------------------
    def step(self, ctx: NodeContext) -> None:
        self._tick(urgent=False)

    def _urgent_loop(self) -> None:
        """Extra ticks: when woken by an urgent input, and when a required input goes stale while moving."""
        while not self._closing.is_set():
            deadline = self._stale_deadline_s
            wait = 0.1 if deadline is None else min(0.1, max(0.0, deadline - time.monotonic()))
            woken = self._wake.wait(wait)
            if self._closing.is_set():
                return
            if woken:
                self._wake.clear()
            elif deadline is None or time.monotonic() < deadline or deadline != self._stale_deadline_s:
                continue
            try:
                self._tick(urgent=True)
            except Exception:
                log.exception("safety: urgent tick failed")

    def _tick(self, *, urgent: bool) -> TickResult:
        supervisor, cmd = self.supervisor, self._cmd
        assert supervisor is not None and cmd is not None, "setup() first"
        with self._core_lock:
            items, now = self.inbox.drain()
            for at_s, kind, data in items:
                self._apply(supervisor, at_s, kind, data)
            result = supervisor.tick(now)
            self.last_result = result
            # A passed command keeps the stamp of the frame it came from (frame-to-base latency); a zero
            # command is the supervisor's own, stamped now.
            stamp = 0 if result.command.is_zero else self._policy_stamp_ns
            cmd.put(VelocityCommand(v_mps=result.command.v_mps, w_radps=result.command.w_radps, source="safety",
                                    stamp_ns=stamp))
            self._urgent_range_m = self._urgent_threshold(supervisor, result)
            self._stale_deadline_s = self._first_stale_deadline(supervisor, result)
            if urgent:
                self.urgent_ticks += 1
            else:
                self.ticks += 1
            if result.transitions:
                self._history.extend(result.transitions)
                self._reason = result.transitions[-1].reason
                for transition in result.transitions:
                    log.info("safety: %s -> %s: %s", transition.from_state, transition.to_state, transition.reason)
            if result.transitions or now - self._last_state_s >= 1.0 / max(self.settings.state_hz, 1e-9):
                self._publish_state(result, now)
            if not urgent and now - self._last_debug_s >= 1.0 / max(self.settings.debug_hz, 1e-9):
                self._last_debug_s = now
                try:
                    self._publish_debug(result)
                except Exception:  # a debug message must never be what stops the gate
                    log.exception("safety: debug message failed")
        return result

    def _urgent_threshold(self, supervisor: SafetySupervisor, result: TickResult) -> float:
        if not self.settings.urgent_ticks or result.state is not SafetyState.RUNNING:
            return -math.inf
        speed = max(result.speed_bound_mps, result.command.v_mps) + self.settings.urgent_speed_margin_mps
        return supervisor.config.stop_distance_m(speed)

    def _first_stale_deadline(self, supervisor: SafetySupervisor, result: TickResult) -> float | None:
        if not self.settings.urgent_ticks or result.state is not SafetyState.RUNNING or result.command.is_zero:
            return None
        cfg = supervisor.config
        deadlines = [
            self._input_at[kind] + timeout
            for kind, timeout in (("range", cfg.ultrasonic_timeout_s), ("camera", cfg.camera_timeout_s),
                                  ("policy", cfg.policy_timeout_s))
            if kind in self._input_at
        ]
        return min(deadlines) if deadlines else None

    def _publish_state(self, result: TickResult, now: float) -> None:
        assert self._state is not None
        self._last_state_s = now
        self._state.put(
            SafetyStateMessage(
                frame_id="safety",
                state=result.state.value,
                reason=self._reason[:MAX_TEXT],
                transitions=tuple(_transition_message(t) for t in self._history),
            )
        )

    def _apply(self, supervisor: SafetySupervisor, at_s: float, kind: str, data: tuple[Any, ...]) -> None:
        """Feed one recorded input to the core (loop side: the core is not thread-safe)."""
        self._input_at[kind] = at_s
        if kind == "range":
            supervisor.on_range(at_s, data[0])
        elif kind == "camera":
            supervisor.on_camera_frame(at_s)
        elif kind == "target":
            visible, u, depth, age = data
            supervisor.on_target(at_s, visible, u, depth, captured_s=self._capture_time(kind, at_s, age))
        elif kind == "odometry":
            x, y, yaw, age = data
            supervisor.on_odometry_pose(at_s, x, y, yaw, captured_s=self._capture_time(kind, at_s, age))
        elif kind == "policy":
            supervisor.on_policy_command(at_s, *data)
        elif kind == "estop":
            supervisor.on_estop(at_s, data[0])
        elif kind == "episode":
            self._apply_episode(supervisor, at_s, *data)

    def _capture_time(self, kind: str, at_s: float, age_s: float) -> float:
        """The capture time on the monotonic clock: never after receipt, never before the previous one."""
        horizon_s = self.supervisor.config.success.pose_history_s if self.supervisor else 2.0
        captured = max(at_s - min(age_s, horizon_s), self._last_capture.get(kind, -math.inf))
        captured = min(captured, at_s)
        self._last_capture[kind] = captured
        return captured

    def _apply_episode(self, supervisor: SafetySupervisor, at_s: float, event: str, number: int) -> None:
        if event == "start":
            if supervisor.state is SafetyState.RUNNING and number == self._episode:
                return  # a repeated start of the running episode must not restart its clock
            if supervisor.state is not SafetyState.IDLE:
                outcome = supervisor.request_reset(at_s)
                if not outcome.accepted:
                    self._refuse(f"episode {number} start: reset refused ({outcome.reason})")
                    return
            outcome = supervisor.request_start(at_s)
            if outcome.accepted:
                self._episode = number
            else:
                self._refuse(f"episode {number} start refused: {outcome.reason}")
        elif self._episode is None or number == self._episode:
            outcome = supervisor.request_reset(at_s)
            if outcome.accepted:
                self._episode = None
            else:
                self._refuse(f"episode {number} end: reset refused ({outcome.reason})")
        else:
            self._refuse(f"end of episode {number} ignored: episode {self._episode} is the current one")

    def _refuse(self, text: str) -> None:
        self.episode_refusals += 1
        log.warning("safety: %s", text)

    # -- counts and debug ----------------------------------------------------------------------------------
    def counts(self) -> dict[str, float]:
        """Accepted/rejected payloads per topic, core rejections, ticks: for the debug topic and tests."""
        values: dict[str, float] = {}
        total = 0
        for suffix, subscriber in self._subscribers.items():
            rejected = subscriber.decoder.rejected_total + subscriber.callback_errors
            total += rejected
            values[f"accepted.{suffix}"] = float(subscriber.decoder.accepted)
            values[f"rejected.{suffix}"] = float(rejected)
        values["rejected_total"] = float(total)
        if self.supervisor is not None:
            for kind, count in sorted(self.supervisor.rejected_inputs.items()):
                values[f"core_rejected.{kind}"] = float(count)
        values["ticks"] = float(self.ticks)
        values["urgent_ticks"] = float(self.urgent_ticks)
        values["inbox_dropped"] = float(self.inbox.dropped)
        values["episode_refusals"] = float(self.episode_refusals)
        return values

    def _publish_debug(self, result: TickResult) -> None:
        assert self._debug is not None
        values = self.counts()
        extra = {
            "cmd_v_mps": result.command.v_mps,
            "cmd_w_radps": result.command.w_radps,
            "range_m": result.range_m,
            "stop_distance_m": result.stop_distance_m,
            "speed_bound_mps": result.speed_bound_mps,
            "slowdown_scale": result.slowdown_scale,
            "target_gap_m": result.target.gap_m,
            "elapsed_s": result.elapsed_s,
            "episode": None if self._episode is None else float(self._episode),
        }
        values.update({k: float(v) for k, v in extra.items() if v is not None and math.isfinite(v)})
        text = f"{result.state.value}: " + ("; ".join(result.hold_reasons) or "command passes")
        self._debug.put(PolicyDebug(frame_id="safety", values=values, text=text[:MAX_TEXT]))

    # -- shutdown ------------------------------------------------------------------------------------------
    def teardown(self, ctx: NodeContext) -> None:
        self._closing.set()
        self._wake.set()
        if self._urgent_thread is not None:
            self._urgent_thread.join(1.0)
        for subscriber in self._subscribers.values():
            try:
                subscriber.undeclare()
            except Exception as exc:
                log.debug("undeclare failed: %s", exc)
        if self._cmd is not None:
            with self._core_lock:
                self._cmd.put(VelocityCommand(v_mps=0.0, w_radps=0.0, source="safety"))
