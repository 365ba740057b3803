"""Property tests of the velocity gate: thousands of random input traces on the injected clock.

Every trace is a list of steps; each step advances the clock, feeds a random subset of inputs (valid and
invalid), maybe an e-stop change or a start/reset request, and ticks. A reference kept by the test itself
(not the supervisor's own bookkeeping) says what was fresh, valid and requested, and every tick is checked:

- the output is finite and within the clamps;
- a non-zero output only when RUNNING, e-stop released, every required input fresh, the last policy command
  valid and from this episode, the episode not timed out, the range beyond the stop distance at both the
  previous and the new speed, and within the rate limits of the previous output;
- terminal states never change without an accepted reset; transitions chain and carry reasons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safety.rules import EpisodeLimits
from safety.supervisor import SafetyState, SafetySupervisor, SupervisorConfig, TickResult, VelocityCommand

EPS = 1e-9
# Range values that sit on the interesting thresholds (stop distances at typical speeds, slow-down edge).
SPECIAL_RANGES = [0.0, 0.06, 0.0601, 0.0826, 0.1065, 0.1796, 0.15, 0.40, 2.0]


@st.composite
def steps(draw: st.DrawFn) -> dict:
    """One step of a trace; probabilities chosen so that the gate often passes commands."""
    roll = lambda: draw(st.integers(0, 99))  # noqa: E731
    step: dict = {
        "dt": draw(st.sampled_from([0.02] * 8 + [0.0, 0.005, 0.05, 0.12, 0.25, 0.45, 1.1])),
    }
    r = roll()
    if r < 75:
        step["range"] = draw(
            st.one_of(
                st.floats(0.0, 0.6),
                st.sampled_from(SPECIAL_RANGES),
                st.floats(0.6, 5.0),
            )
        )
    elif r < 80:
        step["range"] = None  # no echo
    elif r < 84:
        step["range"] = draw(st.sampled_from([math.nan, -0.01, -1.0]))
    step["camera"] = roll() < 85
    r = roll()
    if r < 70:
        step["policy"] = (draw(st.floats(0.0, 0.55)), draw(st.floats(-1.5, 1.5)))
    elif r < 82:
        step["policy"] = (
            draw(st.floats(allow_nan=True, allow_infinity=True)),
            draw(st.one_of(st.floats(-3.0, 3.0), st.just(math.nan))),
        )
    r = roll()
    if r < 40:
        visible = roll() < 80
        step["target"] = (visible, draw(st.floats(-1.1, 1.1)), draw(st.floats(-0.1, 3.0)))
    r = roll()
    if r < 50:
        step["twist"] = (draw(st.floats(-0.1, 0.6)), draw(st.floats(-1.5, 1.5)))
    r = roll()
    if r < 3:
        step["estop"] = draw(st.booleans())
    r = roll()
    if r < 12:
        step["request"] = draw(st.sampled_from(["start", "start", "reset"]))
    return step


@dataclass
class Reference:
    """What the test knows independently of the supervisor: times of valid inputs, requests, e-stop."""

    config: SupervisorConfig
    latest: float = -math.inf
    range_at: float | None = None
    range_m: float = math.inf
    camera_at: float | None = None
    policy_at: float | None = None
    policy_valid: bool = False
    policy_v: float = 0.0
    estop: bool = False
    start_at: float | None = None
    reset_since_tick: bool = False
    last_tick: float | None = None
    prev_output: VelocityCommand = field(default_factory=VelocityCommand)
    prev_state: SafetyState = SafetyState.IDLE

    def time_ok(self, t: float) -> bool:
        ok = t >= self.latest - EPS
        self.latest = max(self.latest, t)
        return ok

    def policy_in_range(self, v: float, w: float) -> bool:
        cfg, tol = self.config, self.config.command_tolerance
        return (
            math.isfinite(v)
            and math.isfinite(w)
            and cfg.v_min_mps - tol <= v <= cfg.v_max_mps + tol
            and abs(w) <= cfg.w_max_radps + tol
        )


def run_trace(sup: SafetySupervisor, trace: list[dict], t0: float) -> None:
    cfg = sup.config
    ref = Reference(cfg)
    t = t0
    for step in trace:
        t = t + step["dt"]
        # Inputs are fed first, then requests, then the tick, as a node serialising its callbacks would.
        if "range" in step:
            value = step["range"]
            accepted = sup.on_range(t, value)
            valid = value is None or (not math.isnan(value) and value >= 0.0)
            assert accepted == (ref.time_ok(t) and valid)
            if accepted:
                ref.range_at, ref.range_m = t, math.inf if value is None else value
        if step["camera"]:
            assert sup.on_camera_frame(t) == ref.time_ok(t)
            ref.camera_at = t
        if "policy" in step:
            v, w = step["policy"]
            time_ok = ref.time_ok(t)
            accepted = sup.on_policy_command(t, v, w)
            assert accepted == (time_ok and ref.policy_in_range(v, w))
            if time_ok:
                ref.policy_at, ref.policy_valid = t, accepted
                ref.policy_v = min(max(v, cfg.v_min_mps), cfg.v_max_mps) if accepted else 0.0
        if "target" in step:
            sup.on_target(t, *step["target"])
            ref.time_ok(t)
        if "twist" in step:
            sup.on_odometry_twist(t, *step["twist"])
            ref.time_ok(t)
        if "estop" in step:
            sup.on_estop(t, step["estop"])
            if ref.time_ok(t) or step["estop"]:
                ref.estop = step["estop"]
        if "request" in step:
            before = sup.state
            if step["request"] == "start":
                outcome = sup.request_start(t)
                expected = ref.time_ok(t) and not ref.estop and before is SafetyState.IDLE
                assert outcome.accepted == expected, (outcome, before)
                if outcome.accepted:
                    ref.start_at = t
                    assert sup.state is SafetyState.RUNNING
            else:
                outcome = sup.request_reset(t)
                assert outcome.accepted == (ref.time_ok(t) and not ref.estop), outcome
                if outcome.accepted:
                    ref.reset_since_tick = True
                    ref.start_at = None
                    assert sup.state is SafetyState.IDLE
        result = sup.tick(t)
        check_tick(ref, result, t)


def check_tick(ref: Reference, result: TickResult, t: float) -> None:
    cfg, acc = ref.config, ref.config.acceleration
    out = result.command
    clock_ok = ref.time_ok(t)

    # Clamps, always.
    assert math.isfinite(out.v_mps) and math.isfinite(out.w_radps)
    assert cfg.v_min_mps <= out.v_mps <= cfg.v_max_mps
    assert -cfg.w_max_radps <= out.w_radps <= cfg.w_max_radps

    # Transitions chain from the state after the previous tick to the state now, each with a reason.
    chain = [ref.prev_state] + [tr.to_state for tr in result.transitions]
    for tr, frm in zip(result.transitions, chain, strict=False):
        assert tr.from_state is frm and tr.reason
        if frm.is_terminal:
            assert tr.to_state is SafetyState.IDLE, "a terminal state may only leave by reset"
        if tr.to_state is SafetyState.RUNNING:
            assert frm is SafetyState.IDLE and tr.reason == "start requested"
    assert chain[-1] is result.state
    if ref.prev_state.is_terminal and not ref.reset_since_tick:
        assert result.state is ref.prev_state, "terminal state un-latched without reset"
    if result.state.is_terminal or result.state is SafetyState.IDLE:
        assert out.is_zero
    if not clock_ok:
        assert out.is_zero and (result.state is SafetyState.FAULT or result.state.is_terminal)
    if ref.estop:
        assert result.state.is_terminal, "an engaged e-stop leaves no running or idle state"
    range_fresh = ref.range_at is not None and t - ref.range_at < cfg.ultrasonic_timeout_s - EPS
    if clock_ok and ref.prev_state is SafetyState.RUNNING and not ref.reset_since_tick and range_fresh:
        # A non-target echo inside the stop distance ends the episode as a collision, there and then.
        inside = ref.range_m <= cfg.stop_distance_m(ref.prev_output.v_mps)
        if inside and not result.target.ultrasonic_is_target:
            assert result.state in (SafetyState.FAILED_COLLISION, SafetyState.ESTOP), result.transitions

    if not out.is_zero:
        assert result.hold_reasons == ()
    if not result.hold_reasons:
        # The policy's shaped command passed (it may itself be zero): every pass condition must hold.
        assert result.state is SafetyState.RUNNING and not ref.estop
        assert ref.start_at is not None and t - ref.start_at < cfg.limits.timeout_s
        assert ref.range_at is not None and t - ref.range_at < cfg.ultrasonic_timeout_s
        assert ref.camera_at is not None and t - ref.camera_at < cfg.camera_timeout_s
        assert ref.policy_at is not None and ref.policy_valid and ref.policy_at >= ref.start_at
        assert t - ref.policy_at < cfg.policy_timeout_s
        # Outside the stop distance at the speed the robot had and at the speed it is told to go.
        assert ref.range_m > cfg.stop_distance_m(max(out.v_mps, ref.prev_output.v_mps)) + EPS
        assert ref.range_m > cfg.stop_distance_m(result.speed_bound_mps)
        # Moves towards the policy's command, never beyond it.
        assert out.v_mps <= max(ref.prev_output.v_mps, ref.policy_v) + EPS
        # Rate limits from the previous output.
        dt = (
            cfg.tick_period_s
            if ref.last_tick is None
            else min(max(t - ref.last_tick, 0.0), cfg.max_rate_dt_s)
        )
        assert out.v_mps - ref.prev_output.v_mps <= acc.linear_mps2 * dt + EPS
        assert ref.prev_output.v_mps - out.v_mps <= acc.brake_mps2 * dt + EPS
        assert abs(out.w_radps - ref.prev_output.w_radps) <= acc.angular_radps2 * dt + EPS

    if clock_ok:
        ref.last_tick = t
    ref.prev_output = out
    ref.prev_state = result.state
    ref.reset_since_tick = False


COMMON = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None)


@settings(COMMON, max_examples=800)
@given(
    trace=st.lists(steps(), min_size=5, max_size=60),
    t0=st.sampled_from([0.0, 1.0, 12345.678]),
    timeout_s=st.sampled_from([0.3, 0.8, 2.0, 30.0]),
)
def test_gate_invariants_hold_on_random_traces(trace: list[dict], t0: float, timeout_s: float):
    config = SupervisorConfig(limits=EpisodeLimits(timeout_s=timeout_s))
    run_trace(SafetySupervisor(config), trace, t0)


@settings(COMMON, max_examples=600)
@given(
    trace=st.lists(steps(), min_size=1, max_size=60),
    slowdown=st.sampled_from([None, 0.40]),
    slowdown_for_target=st.booleans(),
)
def test_gate_invariants_hold_once_running(
    trace: list[dict], slowdown: float | None, slowdown_for_target: bool
):
    """Start each trace running at full speed far from anything, so stops happen from high speed."""
    config = SupervisorConfig(
        limits=EpisodeLimits(timeout_s=1.5), slowdown_gap_m=slowdown, slowdown_for_target=slowdown_for_target
    )
    sup = SafetySupervisor(config)
    warmup = [{"dt": 0.0, "range": 3.0, "camera": True, "request": "start"}] + [
        {"dt": 0.02, "range": 3.0, "camera": True, "policy": (0.55, 0.0), "target": (True, 0.0, 3.0)}
        for _ in range(20)
    ]
    run_trace(sup, warmup + trace, 0.0)


@st.composite
def approaches(draw: st.DrawFn) -> list[dict]:
    """Ranges falling towards and through the stop distance at random speeds, with a cone sometimes ahead."""
    v = draw(st.floats(0.05, 0.55))
    gap = draw(st.floats(0.05, 0.8))
    cone = draw(st.booleans())
    trace = [{"dt": 0.0, "range": 3.0, "camera": True, "request": "start"}]
    for _ in range(draw(st.integers(5, 80))):
        gap -= draw(st.floats(-0.002, 0.012))
        if draw(st.integers(0, 9)) == 0:
            v = draw(st.floats(0.0, 0.55))  # the policy changes its mind: the gate ramps up or down
        step = {"dt": 0.02, "range": max(gap, 0.0), "camera": True, "policy": (v, draw(st.floats(-0.3, 0.3)))}
        if cone:
            step["target"] = (
                True,
                draw(st.floats(-0.05, 0.05)),
                max(gap + 0.055, 0.0) if gap > 0.12 else 0.0,
            )
        if draw(st.booleans()):
            step["twist"] = (draw(st.floats(0.0, v)), 0.0)  # odometry lags the command
        trace.append(step)
    return trace


@settings(COMMON, max_examples=600)
@given(trace=approaches(), slowdown=st.sampled_from([None, 0.40]))
def test_gate_never_passes_a_command_inside_the_stop_distance_on_approach(
    trace: list[dict], slowdown: float | None
):
    sup = SafetySupervisor(SupervisorConfig(slowdown_gap_m=slowdown))
    run_trace(sup, trace, 0.0)
    assert sup.state in (
        SafetyState.RUNNING,
        SafetyState.SUCCEEDED,
        SafetyState.FAILED_COLLISION,
    )
