"""The safety supervisor's pure core: episode state machine plus the velocity gate (design.md section 3).

Only the gate's output reaches the base. A node around this core feeds it timestamped inputs and calls
`tick(now)` at 50 Hz; each tick returns the safe command, the state and the transitions (with reasons) to
publish. There is no clock and no I/O in here: every call takes `now`, seconds on one monotonic clock, so the
simulator, the tests and the robot run the very same decisions.

Decisions in one tick, in this order (the first that holds wins):

1. Ultrasonic range at or below the stop distance `0.06 m + v * (sensor period + latency) + v^2 / (2 a_brake)`
   (the range at which the robot can no longer stop outside 6 cm, so the collision is already unavoidable)
   -> FAILED_COLLISION, *unless the echo is the target's*: the ranger sees the cone too, so when the target is
   centred ahead and the range agrees with the depth + odometry estimate (see success_estimator.py), the echo
   is the cone and is judged by the success rule instead; inside the stop distance it only holds the command
   at zero. A non-target echo beats success, as in `safety.rules.episode_outcome` (touching a person while
   reaching the cone is still a collision).
2. A required input (ultrasonic, camera, policy) silent for `fault_after_stale_s` -> FAULT.
3. Fused target gap at or below 0.15 m -> SUCCEEDED.
4. 30 s since the start -> FAILED_TIMEOUT.

E-stop latches ESTOP at once (from IDLE or RUNNING). Terminal states keep the command at zero until
`request_reset`; only `request_start` leaves IDLE. While RUNNING, the command is also zero when an input is
stale (each its own timeout), the policy command is NaN or out of range, or the target is inside the stop
distance; otherwise it is the policy's command, clamped, slowed down near obstacles (linear in the range
between 0.06 m and `slowdown_gap_m`, as Nav2's collision monitor slowdown zone; not for the target's own
echo unless `slowdown_for_target`) and rate-limited from the previous output. A hold to zero is not rate-limited: the base brakes at its own limit, which the stop
distance already assumes.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from robot.platform import V_MAX_MPS, V_MIN_MPS, W_MAX_RADPS, AccelerationLimits
from safety.rules import DEFAULT_LIMITS, EpisodeLimits, Outcome, is_success, is_timeout
from safety.success_estimator import SuccessEstimator, SuccessEstimatorConfig, TargetGapEstimate

CLOCK_EPS_S = 1e-9
"""Comparisons against thresholds allow this much float rounding (1 ns, 1 nm), so 1.2 - 1.0 >= 0.2 holds."""


class SafetyState(enum.StrEnum):
    IDLE = "idle"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED_COLLISION = "failed_collision"
    FAILED_TIMEOUT = "failed_timeout"
    ESTOP = "estop"
    FAULT = "fault"

    @property
    def is_terminal(self) -> bool:
        """Terminal states latch: only an explicit reset leaves them."""
        return self not in (SafetyState.IDLE, SafetyState.RUNNING)

    @property
    def outcome(self) -> Outcome | None:
        """The episode outcome this state means (the ranger cannot tell a wall from an obstacle)."""
        return {
            SafetyState.SUCCEEDED: Outcome.SUCCESS,
            SafetyState.FAILED_COLLISION: Outcome.COLLISION_OBSTACLE,
            SafetyState.FAILED_TIMEOUT: Outcome.TIMEOUT,
        }.get(self)


@dataclass(frozen=True)
class VelocityCommand:
    v_mps: float = 0.0
    w_radps: float = 0.0

    @property
    def is_zero(self) -> bool:
        return self.v_mps == 0.0 and self.w_radps == 0.0


ZERO_COMMAND = VelocityCommand()


@dataclass(frozen=True)
class Transition:
    at_s: float
    from_state: SafetyState
    to_state: SafetyState
    reason: str


@dataclass(frozen=True)
class RequestOutcome:
    accepted: bool
    reason: str


@dataclass(frozen=True)
class SupervisorConfig:
    """Every threshold of the supervisor. Defaults: safety/rules.py, robot/platform.py, Nav2/twist_mux habits."""

    limits: EpisodeLimits = DEFAULT_LIMITS
    v_min_mps: float = V_MIN_MPS
    v_max_mps: float = V_MAX_MPS
    w_max_radps: float = W_MAX_RADPS
    command_tolerance: float = 0.01
    """A command this far outside the clamps is clamped (float32 rounding); farther out it is rejected."""
    acceleration: AccelerationLimits = field(default_factory=AccelerationLimits)
    ultrasonic_period_s: float = 0.05
    pipeline_latency_s: float = 0.03
    """Sensor-to-wheel latency after a reading (ours): with the period, the reaction time in the margin."""
    ultrasonic_timeout_s: float = 0.2
    camera_timeout_s: float = 0.3
    policy_timeout_s: float = 0.5
    """As twist_mux / diff_drive_controller command timeouts."""
    fault_after_stale_s: float = 1.0
    """A required input silent this long while RUNNING (counted from the start at most) -> FAULT."""
    slowdown_gap_m: float | None = 0.40
    """v scales linearly from 1 at this range to 0 at the collision gap; None: no slow-down zone."""
    slowdown_for_target: bool = False
    """Slow down for the target's own echo too. Off: the zone keeps the robot clear of obstacles, while the
    cone is where it should go; the success rule stops it there, and the stop distance still holds it."""
    tick_period_s: float = 0.02
    """Nominal tick (50 Hz): the rate limiter's step on the first tick."""
    max_rate_dt_s: float = 0.1
    """After a late tick the rate limiter allows at most this much time's change."""
    success: SuccessEstimatorConfig = field(default_factory=SuccessEstimatorConfig)

    def __post_init__(self) -> None:
        positive = {
            "ultrasonic_timeout_s": self.ultrasonic_timeout_s,
            "camera_timeout_s": self.camera_timeout_s,
            "policy_timeout_s": self.policy_timeout_s,
            "fault_after_stale_s": self.fault_after_stale_s,
            "tick_period_s": self.tick_period_s,
            "max_rate_dt_s": self.max_rate_dt_s,
            "brake_mps2": self.acceleration.brake_mps2,
            "linear_mps2": self.acceleration.linear_mps2,
            "angular_radps2": self.acceleration.angular_radps2,
        }
        for name, value in positive.items():
            if not value > 0.0:
                raise ValueError(f"{name} must be > 0, got {value}")
        if self.ultrasonic_period_s < 0.0 or self.pipeline_latency_s < 0.0 or self.command_tolerance < 0.0:
            raise ValueError("period, latency and tolerance must be >= 0")
        if self.slowdown_gap_m is not None and not self.slowdown_gap_m > self.limits.collision_gap_m:
            raise ValueError("slowdown_gap_m must lie beyond the collision gap")

    def speed_margin_m(self, v_mps: float) -> float:
        """Distance covered before the wheels react, plus braking distance, from forward speed v."""
        v = max(v_mps, 0.0)
        reaction_s = self.ultrasonic_period_s + self.pipeline_latency_s
        return v * reaction_s + v * v / (2.0 * self.acceleration.brake_mps2)

    def stop_distance_m(self, v_mps: float) -> float:
        """Ultrasonic range at or below which the robot cannot stop outside the collision gap."""
        return self.limits.collision_gap_m + self.speed_margin_m(v_mps)

    def slowdown_scale(self, range_m: float) -> float:
        """Factor on v from the range ahead: 0 at the collision gap, 1 from `slowdown_gap_m` outward."""
        if self.slowdown_gap_m is None:
            return 1.0
        low = self.limits.collision_gap_m
        return min(max((range_m - low) / (self.slowdown_gap_m - low), 0.0), 1.0)


@dataclass(frozen=True)
class TickResult:
    """What the node publishes after a tick, and what tests and the simulator inspect."""

    now_s: float
    command: VelocityCommand
    state: SafetyState
    transitions: tuple[Transition, ...]
    """Every transition since the previous tick (requests, e-stop, this tick's decision), oldest first."""
    hold_reasons: tuple[str, ...]
    """Why the command is zero this tick; empty when the policy's (shaped) command passed."""
    range_m: float | None
    """The fresh ultrasonic range used (inf: no echo); None when stale."""
    stop_distance_m: float
    """Stop distance at `speed_bound_mps`: a non-target echo at or inside it is FAILED_COLLISION."""
    speed_bound_mps: float
    """The base's forward speed the stop distance is for: last command, braking at a_brake, or odometry."""
    slowdown_scale: float
    target: TargetGapEstimate
    elapsed_s: float | None
    """Seconds since the episode start, while one is running or latched."""


@dataclass
class _PolicyCommand:
    at_s: float
    command: VelocityCommand | None
    """None: the last command was rejected (NaN, out of range); the gate holds zero until a valid one."""
    rejection: str = ""


class SafetySupervisor:
    """State machine and velocity gate. Feed inputs as they arrive; call `tick(now)` at 50 Hz.

    Input methods return False for input they reject (non-finite time, time before the latest call,
    NaN/negative range); rejections are counted in `rejected_inputs`. Call `tick` right after an e-stop to
    publish the zero command without waiting for the next period.
    """

    def __init__(self, config: SupervisorConfig | None = None) -> None:
        self.config = config or SupervisorConfig()
        self.estimator = SuccessEstimator(self.config.success)
        self.rejected_inputs: dict[str, int] = {}
        self._state = SafetyState.IDLE
        self._pending: list[Transition] = []
        self._latest_now = -math.inf
        self._last_tick_s: float | None = None
        self._episode_start_s: float | None = None
        self._range_m: float | None = None
        self._range_at_s: float | None = None
        self._camera_at_s: float | None = None
        self._policy: _PolicyCommand | None = None
        self._estop_engaged = False
        self._output = ZERO_COMMAND
        self._speed_bound_mps = 0.0

    # -- read-only views -----------------------------------------------------------------------------------
    @property
    def state(self) -> SafetyState:
        return self._state

    @property
    def estop_engaged(self) -> bool:
        return self._estop_engaged

    @property
    def episode_start_s(self) -> float | None:
        return self._episode_start_s

    # -- inputs --------------------------------------------------------------------------------------------
    def _reject(self, kind: str) -> bool:
        self.rejected_inputs[kind] = self.rejected_inputs.get(kind, 0) + 1
        return False

    def _accept_time(self, now: float, kind: str) -> bool:
        if not math.isfinite(now) or now < self._latest_now - CLOCK_EPS_S:
            return self._reject(f"{kind}_time")
        self._latest_now = max(self._latest_now, now)
        return True

    def on_range(self, now: float, range_m: float | None) -> bool:
        """Ultrasonic reading: the gap straight ahead in metres, or None for "no echo" (nothing in range)."""
        if not self._accept_time(now, "range"):
            return False
        if range_m is None:
            range_m = math.inf
        if math.isnan(range_m) or range_m < 0.0:
            return self._reject("range_value")
        self._range_m, self._range_at_s = range_m, now
        return True

    def on_camera_frame(self, now: float) -> bool:
        """A camera frame arrived (the camera's liveness; detections come separately)."""
        if not self._accept_time(now, "camera"):
            return False
        self._camera_at_s = now
        return True

    def on_target(
        self, now: float, visible: bool, u: float = 0.0, depth_m: float = 0.0, captured_s: float | None = None
    ) -> bool:
        """Target detection: visibility, image position u in [-1, 1], z-depth in metres (0 = no data).

        `captured_s` is the frame's capture time on the same clock (default `now`), so the estimator can
        look up the pose the robot had when the cone was seen.
        """
        if not self._accept_time(now, "target"):
            return False
        stamp = now if captured_s is None else captured_s
        if self._episode_start_s is not None and stamp < self._episode_start_s:
            return self._reject("target_before_start")  # a frame of the previous episode's target
        return self.estimator.update_target(stamp, visible, u, depth_m) or self._reject("target_value")

    def on_odometry_pose(
        self, now: float, x: float, y: float, yaw: float, captured_s: float | None = None
    ) -> bool:
        """Wheel-odometry pose in the odometry frame (use either this or `on_odometry_twist`)."""
        if not self._accept_time(now, "odometry"):
            return False
        stamp = now if captured_s is None else captured_s
        return self.estimator.update_odometry_pose(stamp, x, y, yaw) or self._reject("odometry_value")

    def on_odometry_twist(
        self, now: float, v_mps: float, w_radps: float, captured_s: float | None = None
    ) -> bool:
        """Wheel-odometry twist over the interval ending at the capture time."""
        if not self._accept_time(now, "odometry"):
            return False
        stamp = now if captured_s is None else captured_s
        return self.estimator.update_odometry_twist(stamp, v_mps, w_radps) or self._reject("odometry_value")

    def on_policy_command(self, now: float, v_mps: float, w_radps: float) -> bool:
        """The policy's proposal. A NaN or out-of-range one is recorded as invalid: the gate then holds zero."""
        if not self._accept_time(now, "policy"):
            return False
        cfg, tol = self.config, self.config.command_tolerance
        if not (math.isfinite(v_mps) and math.isfinite(w_radps)):
            self._policy = _PolicyCommand(now, None, f"non-finite policy command ({v_mps}, {w_radps})")
            return self._reject("policy_value")
        if not (
            cfg.v_min_mps - tol <= v_mps <= cfg.v_max_mps + tol and abs(w_radps) <= cfg.w_max_radps + tol
        ):
            self._policy = _PolicyCommand(
                now, None, f"out-of-range policy command ({v_mps:.3f}, {w_radps:.3f})"
            )
            return self._reject("policy_value")
        self._policy = _PolicyCommand(now, VelocityCommand(v_mps, w_radps))
        return True

    def on_estop(self, now: float, engaged: bool) -> bool:
        """E-stop switch state. Engaging latches ESTOP (from IDLE or RUNNING) even if `now` is bad."""
        time_ok = self._accept_time(now, "estop")
        at = now if time_ok else self._latest_now
        if engaged and not self._estop_engaged and self._state in (SafetyState.IDLE, SafetyState.RUNNING):
            self._enter(SafetyState.ESTOP, at, "e-stop engaged")
        if engaged or time_ok:
            self._estop_engaged = bool(engaged)
        return time_ok

    def request_start(self, now: float) -> RequestOutcome:
        """Start an episode: IDLE -> RUNNING; the 30 s clock starts at `now`."""
        if not self._accept_time(now, "start"):
            return RequestOutcome(False, "bad timestamp")
        if self._estop_engaged:
            return RequestOutcome(False, "e-stop engaged")
        if self._state is not SafetyState.IDLE:
            return RequestOutcome(False, f"state is {self._state}, not idle: reset first")
        self._episode_start_s = now
        self.estimator.forget_target()
        self._enter(SafetyState.RUNNING, now, "start requested")
        return RequestOutcome(True, "started")

    def request_reset(self, now: float) -> RequestOutcome:
        """Leave any state for IDLE (from RUNNING: abort the episode). Refused while the e-stop is engaged."""
        if not self._accept_time(now, "reset"):
            return RequestOutcome(False, "bad timestamp")
        if self._estop_engaged:
            return RequestOutcome(False, "e-stop engaged: release it first")
        if self._state is SafetyState.IDLE:
            return RequestOutcome(True, "already idle")
        self._episode_start_s = None
        self.estimator.forget_target()
        self._enter(SafetyState.IDLE, now, "reset requested")
        return RequestOutcome(True, "reset")

    def _enter(self, state: SafetyState, at_s: float, reason: str) -> None:
        self._pending.append(Transition(at_s, self._state, state, reason))
        self._state = state

    # -- the tick ------------------------------------------------------------------------------------------
    def _age(self, now: float, at_s: float | None) -> float:
        return math.inf if at_s is None else now - at_s

    def _stale(self, age_s: float, timeout_s: float) -> bool:
        return age_s >= timeout_s - CLOCK_EPS_S

    def _shaped_policy_command(
        self, dt_s: float, range_m: float | None, echo_is_target: bool
    ) -> tuple[VelocityCommand | None, float]:
        """The policy's command clamped, slowed down by the range ahead and rate-limited; and the slow-down."""
        cfg, acc = self.config, self.config.acceleration
        slow = range_m is not None and (cfg.slowdown_for_target or not echo_is_target)
        scale = cfg.slowdown_scale(range_m) if slow and range_m is not None else 1.0
        if self._policy is None or self._policy.command is None:
            return None, scale
        wanted = self._policy.command
        v = min(max(wanted.v_mps, cfg.v_min_mps), cfg.v_max_mps) * scale
        w = min(max(wanted.w_radps, -cfg.w_max_radps), cfg.w_max_radps)
        prev = self._output
        v = _step_towards(prev.v_mps, v, up=acc.linear_mps2 * dt_s, down=acc.brake_mps2 * dt_s)
        w = _step_towards(prev.w_radps, w, up=acc.angular_radps2 * dt_s, down=acc.angular_radps2 * dt_s)
        v = min(max(v, cfg.v_min_mps), cfg.v_max_mps)
        w = min(max(w, -cfg.w_max_radps), cfg.w_max_radps)
        return VelocityCommand(v, w), scale

    def tick(self, now: float) -> TickResult:
        """One gate period: decide transitions, then the command the base may obey."""
        cfg = self.config
        if not math.isfinite(now) or now < self._latest_now - CLOCK_EPS_S:
            return self._clock_fault(now)
        self._latest_now = max(self._latest_now, now)
        elapsed_real = now - self._last_tick_s if self._last_tick_s is not None else cfg.tick_period_s
        dt = min(max(elapsed_real, 0.0), cfg.max_rate_dt_s)
        self._last_tick_s = now

        range_age = self._age(now, self._range_at_s)
        range_m = self._range_m if not self._stale(range_age, cfg.ultrasonic_timeout_s) else None
        estimate = self.estimator.estimate(now, range_m)
        candidate, scale = self._shaped_policy_command(dt, range_m, estimate.ultrasonic_is_target)

        # The base follows the last command, braking no faster than a_brake; odometry may say it is faster.
        modelled = max(self._output.v_mps, self._speed_bound_mps - cfg.acceleration.brake_mps2 * elapsed_real)
        speed = max(modelled, self.estimator.forward_speed(now) or 0.0, 0.0)
        stop_distance = cfg.stop_distance_m(speed)
        inside_stop = range_m is not None and range_m <= stop_distance + CLOCK_EPS_S
        # The command must be stoppable too: at its speed (if faster) the range must still lie beyond.
        candidate_stop = cfg.stop_distance_m(max(speed, candidate.v_mps if candidate else 0.0))
        candidate_unstoppable = (
            candidate is not None and range_m is not None and range_m <= candidate_stop + CLOCK_EPS_S
        )

        start = self._episode_start_s
        elapsed = now - start if start is not None else None
        stale_inputs: list[tuple[str, float, float]] = []
        if self._state is SafetyState.RUNNING and start is not None and elapsed is not None:
            policy_at = self._policy.at_s if self._policy is not None else None
            if policy_at is not None and policy_at < start:
                policy_at = None  # the previous episode's command does not carry over
            for name, at_s, timeout in (
                ("ultrasonic", self._range_at_s, cfg.ultrasonic_timeout_s),
                ("camera", self._camera_at_s, cfg.camera_timeout_s),
                ("policy", policy_at, cfg.policy_timeout_s),
            ):
                age = self._age(now, at_s)
                if self._stale(age, timeout):
                    stale_inputs.append((name, age, timeout))
            self._decide(now, elapsed, range_m, stop_distance, speed, inside_stop, estimate, stale_inputs)

        holds: list[str] = []
        if self._state is not SafetyState.RUNNING:
            holds.append(f"state {self._state}")
        else:
            holds += [f"stale {name} ({age:.3f} s >= {timeout:.3f} s)" for name, age, timeout in stale_inputs]
            if self._policy is not None and self._policy.command is None:
                holds.append(self._policy.rejection)
            if inside_stop:
                assert range_m is not None
                holds.append(f"target echo {range_m:.3f} m inside stop distance {stop_distance:.3f} m")
            elif candidate_unstoppable:
                assert range_m is not None and candidate is not None
                holds.append(
                    f"command {candidate.v_mps:.3f} m/s cannot stop before the range {range_m:.3f} m "
                    f"(stop distance {candidate_stop:.3f} m)"
                )
        if self._estop_engaged:
            holds.append("e-stop engaged")
        output = candidate if not holds and candidate is not None else ZERO_COMMAND
        if not holds and candidate is None:
            holds.append("no policy command")

        self._output = output
        self._speed_bound_mps = speed
        transitions, self._pending = tuple(self._pending), []
        if self._state is SafetyState.IDLE:
            elapsed = None
        return TickResult(
            now_s=now,
            command=output,
            state=self._state,
            transitions=transitions,
            hold_reasons=tuple(holds),
            range_m=range_m,
            stop_distance_m=stop_distance,
            speed_bound_mps=speed,
            slowdown_scale=scale,
            target=estimate,
            elapsed_s=elapsed,
        )

    def _decide(
        self,
        now: float,
        elapsed: float,
        range_m: float | None,
        stop_distance: float,
        speed: float,
        inside_stop: bool,
        estimate: TargetGapEstimate,
        stale_inputs: list[tuple[str, float, float]],
    ) -> None:
        """RUNNING -> a terminal state, by the precedence in the module docstring."""
        cfg = self.config
        start = now - elapsed
        if inside_stop and not estimate.ultrasonic_is_target:
            self._enter(
                SafetyState.FAILED_COLLISION,
                now,
                f"ultrasonic range {range_m:.4f} m <= stop distance {stop_distance:.4f} m "
                f"({cfg.limits.collision_gap_m:.2f} m + margin at {speed:.2f} m/s)",
            )
            return
        for name, age, _timeout in stale_inputs:
            # Silence counts from the start at most: inputs get the grace period to appear.
            silent = min(age, now - start)
            if silent >= cfg.fault_after_stale_s - CLOCK_EPS_S:
                self._enter(
                    SafetyState.FAULT,
                    now,
                    f"{name} silent for {silent:.3f} s >= {cfg.fault_after_stale_s:.2f} s",
                )
                return
        gap = estimate.gap_m
        if gap is not None and is_success(gap - CLOCK_EPS_S, cfg.limits):
            self._enter(
                SafetyState.SUCCEEDED,
                now,
                f"target gap {gap:.3f} m <= {cfg.limits.success_gap_m:.2f} m ({estimate.source})",
            )
            return
        if is_timeout(elapsed + CLOCK_EPS_S, cfg.limits):
            self._enter(
                SafetyState.FAILED_TIMEOUT,
                now,
                f"{elapsed:.3f} s since start >= {cfg.limits.timeout_s:.1f} s",
            )

    def _clock_fault(self, now: float) -> TickResult:
        """Time went backwards (or is not a number): nothing this core decides can be trusted; stop."""
        at = self._latest_now
        if not self._state.is_terminal:
            self._enter(SafetyState.FAULT, at, f"clock went backwards or is invalid: {now} < {at}")
        self._output = ZERO_COMMAND
        transitions, self._pending = tuple(self._pending), []
        return TickResult(
            now_s=at,
            command=ZERO_COMMAND,
            state=self._state,
            transitions=transitions,
            hold_reasons=("clock went backwards or is invalid",),
            range_m=None,
            stop_distance_m=self.config.stop_distance_m(self._speed_bound_mps),
            speed_bound_mps=self._speed_bound_mps,
            slowdown_scale=0.0,
            target=self.estimator.estimate(at, None),
            elapsed_s=None,
        )


def _step_towards(current: float, target: float, up: float, down: float) -> float:
    """Move from current towards target by at most `up` (away from zero) or `down` (towards zero)."""
    delta = target - current
    moving_away_from_zero = abs(target) > abs(current) and (current == 0.0 or (target > 0) == (current > 0))
    limit = up if moving_away_from_zero else down
    if abs(delta) <= limit:
        return target
    return current + math.copysign(limit, delta)
