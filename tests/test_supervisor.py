"""Safety supervisor core: the numbers of design.md section 3 checked by hand, and closed-loop approaches."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from robot.platform import FOOTPRINT_RADIUS_M, AccelerationLimits
from safety.rules import EpisodeLimits, Outcome
from safety.success_estimator import GapSource
from safety.supervisor import (
    SafetyState,
    SafetySupervisor,
    SupervisorConfig,
    TickResult,
    VelocityCommand,
)

DT = 0.02
CFG = SupervisorConfig()


class Rig:
    """Drives a supervisor at 50 Hz with every input fresh unless told otherwise."""

    def __init__(self, config: SupervisorConfig = CFG, start_s: float = 0.0) -> None:
        self.sup = SafetySupervisor(config)
        self.t = start_s
        self.range_m: float | None = 2.0
        self.cmd = (0.3, 0.0)
        self.feed_range = self.feed_camera = self.feed_policy = True

    def start(self) -> None:
        self.feed()
        assert self.sup.request_start(self.t).accepted

    def feed(self) -> None:
        if self.feed_range:
            self.sup.on_range(self.t, self.range_m)
        if self.feed_camera:
            self.sup.on_camera_frame(self.t)
        if self.feed_policy:
            self.sup.on_policy_command(self.t, *self.cmd)

    def step(self, n: int = 1) -> TickResult:
        result = None
        for _ in range(n):
            self.t = round(self.t + DT, 9)
            self.feed()
            result = self.sup.tick(self.t)
        assert result is not None
        return result


def cruising(v: float, config: SupervisorConfig = CFG) -> Rig:
    """A running rig whose output has settled at forward speed v, far from anything."""
    rig = Rig(config)
    rig.cmd = (v, 0.0)
    rig.start()
    result = rig.step(40)
    assert result.command == VelocityCommand(v, 0.0) and result.state is SafetyState.RUNNING
    return rig


# -- thresholds ---------------------------------------------------------------------------------------------
def test_stop_distance_by_hand():
    # 0.06 + v * (0.05 + 0.03) + v^2 / (2 * 2.0)
    assert CFG.stop_distance_m(0.0) == pytest.approx(0.06)
    assert CFG.stop_distance_m(0.3) == pytest.approx(0.06 + 0.024 + 0.0225)
    assert CFG.stop_distance_m(0.55) == pytest.approx(0.06 + 0.044 + 0.075625)
    assert AccelerationLimits().brake_mps2 == 2.0


@pytest.mark.parametrize("v", [0.1, 0.3, 0.55])
def test_gate_fires_at_the_stop_distance_and_not_1_mm_before(v: float):
    stop = 0.06 + v * 0.08 + v * v / 4.0
    outside = cruising(v)
    outside.range_m = stop + 0.001
    result = outside.step()
    assert result.state is SafetyState.RUNNING
    assert result.command.v_mps > 0.0
    assert result.stop_distance_m == pytest.approx(stop)

    inside = cruising(v)
    inside.range_m = stop
    result = inside.step()
    assert result.state is SafetyState.FAILED_COLLISION
    assert result.command == VelocityCommand(0.0, 0.0)
    (transition,) = result.transitions
    assert transition.from_state is SafetyState.RUNNING and "stop distance" in transition.reason
    assert result.state.outcome is Outcome.COLLISION_OBSTACLE


def test_a_command_that_could_not_stop_in_time_is_held_not_failed():
    # Cruising at 0.2 m/s (stop distance 0.086 m); the policy asks for 0.55: the next step would be 0.23 m/s,
    # whose stop distance is 0.0916 m. At 0.09 m the robot can still stop, but not if it speeds up.
    rig = cruising(0.2, dataclasses.replace(CFG, slowdown_gap_m=None))
    rig.cmd = (0.55, 0.0)
    rig.range_m = 0.09
    result = rig.step()
    assert result.state is SafetyState.RUNNING and result.command.is_zero
    assert result.stop_distance_m == pytest.approx(0.06 + 0.2 * 0.08 + 0.04 / 4)
    assert any("cannot stop" in reason for reason in result.hold_reasons)


def test_static_collision_gap_applies_at_rest():
    rig = Rig()
    rig.cmd = (0.0, 0.5)
    rig.range_m = 0.0601
    rig.start()
    assert rig.step(5).state is SafetyState.RUNNING  # turning in place 0.1 mm outside 6 cm is fine
    rig.range_m = 0.06
    assert rig.step().state is SafetyState.FAILED_COLLISION


def test_no_echo_counts_as_clear():
    rig = cruising(0.55)
    rig.range_m = None
    result = rig.step()
    assert result.command.v_mps == 0.55 and result.range_m == math.inf


@pytest.mark.parametrize("start_s", [0.0, 7.3, 1234.56])
def test_timeout_at_exactly_30_s(start_s: float):
    rig = Rig(start_s=start_s)
    rig.start()
    result = rig.step(round(29.98 / DT))
    assert result.state is SafetyState.RUNNING and result.elapsed_s == pytest.approx(29.98)
    assert result.command.v_mps > 0.0
    result = rig.step()
    assert result.elapsed_s == pytest.approx(30.0)
    assert result.state is SafetyState.FAILED_TIMEOUT
    assert result.command == VelocityCommand(0.0, 0.0)
    assert result.transitions[0].reason.startswith("30.000 s since start")


@pytest.mark.parametrize(
    ("which", "timeout"),
    [("range", 0.2), ("camera", 0.3), ("policy", 0.5)],
)
def test_each_input_goes_stale_at_its_own_timeout(which: str, timeout: float):
    rig = cruising(0.3)
    last_fresh = rig.t
    setattr(rig, f"feed_{which}", False)
    ticks_to_stale = round(timeout / DT)
    result = rig.step(ticks_to_stale - 1)
    assert rig.t == pytest.approx(last_fresh + timeout - DT)
    assert result.command.v_mps > 0.0, result.hold_reasons
    result = rig.step()
    assert rig.t == pytest.approx(last_fresh + timeout)
    assert result.command == VelocityCommand(0.0, 0.0)
    assert result.state is SafetyState.RUNNING  # stale holds the robot; it is not an episode end
    name = {"range": "ultrasonic"}.get(which, which)
    assert any(reason.startswith(f"stale {name}") for reason in result.hold_reasons)
    # Fresh again: the command comes back, ramping up from zero.
    setattr(rig, f"feed_{which}", True)
    result = rig.step()
    assert result.command.v_mps == pytest.approx(CFG.acceleration.linear_mps2 * DT)


def test_stale_ultrasonic_at_0_2_s_from_an_odd_clock():
    # 1.2 - 1.0 is 0.19999999999999996 in floating point; it still counts as 0.2 s.
    sup = SafetySupervisor()
    sup.on_range(0.9, 2.0)
    sup.on_camera_frame(0.9)
    sup.request_start(0.9)
    sup.on_range(1.0, 2.0)
    for t in (1.1, 1.2):
        sup.on_camera_frame(t)
        sup.on_policy_command(t, 0.2, 0.0)
        result = sup.tick(t)
    assert result.range_m is None
    assert any(reason.startswith("stale ultrasonic") for reason in result.hold_reasons)


def test_long_silence_is_a_fault():
    rig = cruising(0.3)
    rig.feed_camera = False
    silent_since = rig.t
    result = rig.step(round(CFG.fault_after_stale_s / DT) - 1)
    assert result.state is SafetyState.RUNNING
    result = rig.step()
    assert rig.t - silent_since == pytest.approx(1.0)
    assert result.state is SafetyState.FAULT and "camera silent" in result.transitions[0].reason


def test_inputs_get_the_grace_period_after_start():
    rig = Rig()
    rig.feed_policy = False  # the policy has not said anything yet this episode
    rig.start()
    result = rig.step(round(CFG.fault_after_stale_s / DT) - 1)
    assert result.state is SafetyState.RUNNING and result.command.is_zero
    assert result.state is SafetyState.RUNNING
    assert rig.step().state is SafetyState.FAULT


@pytest.mark.parametrize(
    "bad",
    [(math.nan, 0.0), (0.2, math.nan), (math.inf, 0.0), (0.7, 0.0), (-0.1, 0.0), (0.2, 2.0), (0.2, -1.6)],
)
def test_nan_or_out_of_range_command_gives_zero(bad: tuple[float, float]):
    rig = cruising(0.3)
    rig.cmd = bad
    result = rig.step()
    assert result.command == VelocityCommand(0.0, 0.0)
    assert result.state is SafetyState.RUNNING
    assert any("policy command" in reason for reason in result.hold_reasons)
    assert rig.sup.rejected_inputs["policy_value"] >= 1
    # The invalid command is not forgotten by keeping the older one: zero until a valid one arrives.
    rig.feed_policy = False
    assert rig.step(3).command.is_zero
    rig.feed_policy, rig.cmd = True, (0.3, 0.0)
    assert rig.step().command.v_mps > 0.0


def test_float32_rounding_beyond_the_clamp_is_clamped_not_rejected():
    rig = cruising(0.55)
    rig.cmd = (0.5500000119, 1.5000000596)
    result = rig.step(20)
    assert result.command == VelocityCommand(0.55, 1.5)
    rig.cmd = (-0.005, -1.505)
    result = rig.step(40)
    assert result.command == VelocityCommand(0.0, -1.5)


def test_rate_limit_bounds_the_change_per_tick():
    acc = CFG.acceleration
    rig = Rig()
    rig.cmd = (0.55, 1.5)
    rig.start()
    previous = VelocityCommand()
    ramp: list[VelocityCommand] = []
    for _ in range(30):
        cmd = rig.step().command
        assert cmd.v_mps - previous.v_mps <= acc.linear_mps2 * DT + 1e-12
        assert abs(cmd.w_radps - previous.w_radps) <= acc.angular_radps2 * DT + 1e-12
        ramp.append(cmd)
        previous = cmd
    assert ramp[0] == pytest.approx(VelocityCommand(0.03, 0.12))
    assert ramp[-1] == VelocityCommand(0.55, 1.5)  # 0.55 / 0.03 = 18.3 ticks, 1.5 / 0.12 = 12.5 ticks
    # Slowing down is limited by the brake deceleration (2.0 m/s^2 -> 0.04 m/s per tick).
    rig.cmd = (0.0, -1.5)
    cmd = rig.step().command
    assert cmd.v_mps == pytest.approx(0.55 - 0.04) and cmd.w_radps == pytest.approx(1.5 - 0.12)
    # A late tick may not jump: the step is bounded by max_rate_dt_s (0.1 s -> 0.2 m/s braking).
    rig.t += 1.0
    cmd = rig.step().command
    assert cmd.v_mps == pytest.approx(0.51 - acc.brake_mps2 * CFG.max_rate_dt_s)


def test_a_hold_is_not_rate_limited():
    rig = cruising(0.55)
    rig.cmd = (math.nan, 0.0)
    assert rig.step().command.is_zero


def test_slowdown_zone_scales_v_linearly():
    rig = cruising(0.4)
    rig.range_m = 0.23  # halfway between 0.06 and 0.40
    result = rig.step(10)
    assert result.slowdown_scale == pytest.approx(0.5)
    assert result.command.v_mps == pytest.approx(0.2)
    rig.range_m = 0.40
    assert rig.step(10).command.v_mps == pytest.approx(0.4)
    no_zone = cruising(0.4, dataclasses.replace(CFG, slowdown_gap_m=None))
    no_zone.range_m = 0.23
    assert no_zone.step().command.v_mps == 0.4


def test_estop_latches_until_reset_and_only_start_runs_again():
    rig = cruising(0.3)
    assert rig.sup.on_estop(rig.t, True)
    assert rig.sup.state is SafetyState.ESTOP  # at once, before the next tick
    result = rig.sup.tick(rig.t)
    assert result.command.is_zero and result.transitions[-1].reason == "e-stop engaged"
    assert not rig.sup.request_reset(rig.t).accepted  # refused while still pressed
    rig.sup.on_estop(rig.t, False)
    assert rig.step(50).state is SafetyState.ESTOP  # released, still latched
    assert not rig.sup.request_start(rig.t).accepted
    assert rig.sup.request_reset(rig.t).accepted
    result = rig.step()
    assert [(t.from_state, t.to_state) for t in result.transitions] == [(SafetyState.ESTOP, SafetyState.IDLE)]
    result = rig.step(50)
    assert result.state is SafetyState.IDLE and result.command.is_zero  # fresh inputs do not start it
    assert rig.sup.request_start(rig.t).accepted
    result = rig.step()
    assert result.state is SafetyState.RUNNING and result.command.v_mps > 0.0


def test_estop_from_idle_and_not_over_a_latched_outcome():
    sup = SafetySupervisor()
    sup.on_estop(0.0, True)
    assert sup.state is SafetyState.ESTOP
    rig = cruising(0.3)
    rig.range_m = 0.05
    assert rig.step().state is SafetyState.FAILED_COLLISION
    rig.sup.on_estop(rig.t, True)
    result = rig.step()
    assert result.state is SafetyState.FAILED_COLLISION  # the outcome stays latched
    assert "e-stop engaged" in result.hold_reasons
    assert not rig.sup.request_reset(rig.t).accepted


@pytest.mark.parametrize("condition", ["collision", "timeout"])
def test_terminal_states_latch_and_reset_returns_to_idle(condition: str):
    config = dataclasses.replace(CFG, limits=EpisodeLimits(timeout_s=1.0))
    rig = cruising(0.3, config)
    if condition == "collision":
        rig.range_m = 0.05
    result = rig.step(60)
    latched = result.state
    assert latched in (SafetyState.FAILED_COLLISION, SafetyState.FAILED_TIMEOUT)
    rig.range_m = 2.0  # the cause goes away: nothing changes
    result = rig.step(100)
    assert result.state is latched and result.command.is_zero and result.transitions == ()
    assert not rig.sup.request_start(rig.t).accepted
    assert rig.sup.request_reset(rig.t).accepted
    assert rig.step(20).state is SafetyState.IDLE
    assert rig.sup.request_start(rig.t).accepted
    result = rig.step()
    assert result.state is SafetyState.RUNNING and result.elapsed_s == pytest.approx(DT)


def test_reset_aborts_a_running_episode():
    rig = cruising(0.3)
    assert rig.sup.request_reset(rig.t).accepted
    result = rig.step()
    assert result.state is SafetyState.IDLE and result.elapsed_s is None
    assert result.transitions[0].reason == "reset requested"


def test_previous_episode_command_does_not_carry_over():
    rig = cruising(0.3)
    rig.sup.request_reset(rig.t)
    rig.feed_policy = False
    rig.step()
    assert rig.sup.request_start(rig.t).accepted  # the last command is 0.02 s old, but from before the start
    result = rig.step()
    assert result.command.is_zero
    assert any(reason.startswith("stale policy") for reason in result.hold_reasons)


def test_clock_going_backwards_is_a_fault():
    rig = cruising(0.3)
    result = rig.sup.tick(rig.t - 0.5)
    assert result.state is SafetyState.FAULT and result.command.is_zero
    assert "clock" in result.transitions[0].reason
    assert not rig.sup.on_range(rig.t - 0.5, 1.0)
    assert rig.sup.rejected_inputs["range_time"] == 1


def test_bad_ranges_are_rejected_and_do_not_refresh():
    rig = cruising(0.3)
    rig.feed_range = False
    for _ in range(round(0.2 / DT)):
        assert not rig.sup.on_range(rig.t, math.nan)
        assert not rig.sup.on_range(rig.t, -0.1)
        result = rig.step()
    assert result.range_m is None and result.command.is_zero
    assert rig.sup.rejected_inputs["range_value"] == 20


def test_invalid_config_is_refused():
    with pytest.raises(ValueError):
        SupervisorConfig(ultrasonic_timeout_s=0.0)
    with pytest.raises(ValueError):
        SupervisorConfig(slowdown_gap_m=0.05)


# -- closed loop: a kinematic robot driving at a cone -------------------------------------------------------
class Approach:
    """Straight-line approach at a cone with a D435 (MinZ 0.17 m), twist odometry and the ranger.

    The robot obeys the gate's command but brakes no faster than a_brake; gaps are exact geometry.
    """

    def __init__(
        self,
        config: SupervisorConfig = CFG,
        cone_gap_m: float = 1.5,
        min_z_m: float = 0.17,
        cone_in_view: bool = True,
        noise_seed: int | None = None,
    ) -> None:
        self.sup = SafetySupervisor(config)
        self.config = config
        self.t = 0.0
        self.x = 0.0
        self.v = 0.0
        self.cone_gap0 = cone_gap_m
        self.min_z = min_z_m
        self.cone_in_view = cone_in_view
        # Noise as sim/d435.py and a TurtleBot's wheels: depth sigma 0.004 Z^2, ranger 1 cm, odometry +3 %.
        self.rng = np.random.default_rng(noise_seed) if noise_seed is not None else None
        self.odometry_scale = 1.03 if noise_seed is not None else 1.0
        self.holds: list[str] = []
        self.occluder_x: float | None = None
        """Where a person stands on the line to the cone (base-centre travel at which the gap would be 0)."""
        self.sup.on_range(0.0, self.cone_gap0)
        self.sup.on_camera_frame(0.0)
        self.sup.on_odometry_twist(0.0, 0.0, 0.0)
        assert self.sup.request_start(0.0).accepted

    @property
    def cone_gap(self) -> float:
        return self.cone_gap0 - self.x

    def run(self, policy_v: float, max_s: float = 20.0) -> TickResult:
        result = None
        first = round(self.t / DT) + 1
        for k in range(first, first + round(max_s / DT)):
            self.t = k * DT
            self.sup.on_odometry_twist(self.t, self.v * self.odometry_scale, 0.0)
            occluder_gap = math.inf if self.occluder_x is None else self.occluder_x - self.x
            ahead = min(self.cone_gap, occluder_gap)
            z = self.cone_gap + FOOTPRINT_RADIUS_M - 0.05  # camera 0.05 m ahead of the base centre
            if self.rng is not None:
                ahead += self.rng.normal(0.0, 0.01)
                z += self.rng.normal(0.0, 0.004 * z * z)
            self.sup.on_range(self.t, max(ahead, 0.0))
            self.sup.on_camera_frame(self.t)
            if self.cone_in_view and occluder_gap > self.cone_gap:
                self.sup.on_target(self.t, True, 0.0, z if z >= self.min_z else 0.0)
            else:
                self.sup.on_target(self.t, False)
            if k % 5 == 0:  # the policy runs at 10 Hz
                self.sup.on_policy_command(self.t, policy_v, 0.0)
            result = self.sup.tick(self.t)
            self.holds += result.hold_reasons
            if result.state is not SafetyState.RUNNING:
                break
            target_v = result.command.v_mps
            brake = self.config.acceleration.brake_mps2 * DT
            self.v = max(target_v, self.v - brake)
            self.x += self.v * DT
        assert result is not None
        return result


@pytest.mark.parametrize("policy_v", [0.1, 0.3, 0.55])
def test_driving_at_the_cone_succeeds_not_collides(policy_v: float):
    loop = Approach()
    result = loop.run(policy_v)
    assert result.state is SafetyState.SUCCEEDED, result.transitions
    assert result.state.outcome is Outcome.SUCCESS
    assert 0.13 <= loop.cone_gap <= 0.15  # decided within one tick's travel of 15 cm
    assert result.target.ultrasonic_is_target and result.target.source is GapSource.ULTRASONIC


def test_driving_at_the_cone_with_a_1280x720_camera_uses_dead_reckoning():
    # MinZ 0.28 m: no depth below a 0.225 m gap; odometry carries the last fix, the ranger confirms it.
    loop = Approach(min_z_m=0.28)
    result = loop.run(0.55)
    assert result.state is SafetyState.SUCCEEDED
    assert result.target.depth_odometry_gap_m == pytest.approx(loop.cone_gap, abs=0.02)


def test_fast_approach_holds_at_the_target_echo_instead_of_failing():
    # The slow-down zone ignores the cone's own echo, and the stop distance at 0.55 m/s (0.18 m) lies beyond
    # the 15 cm success gap: the gate holds zero there (braking), and success comes while braking.
    loop = Approach()
    result = loop.run(0.55)
    assert result.state is SafetyState.SUCCEEDED
    assert any(reason.startswith("target echo") for reason in loop.holds)
    assert loop.v < 0.55


def test_slowdown_for_the_target_is_an_option():
    loop = Approach(dataclasses.replace(CFG, slowdown_for_target=True))
    result = loop.run(0.55)
    assert result.state is SafetyState.SUCCEEDED
    assert loop.v == pytest.approx(0.55 * (loop.cone_gap - 0.06) / 0.34, abs=0.02)
    assert not any(reason.startswith("target echo") for reason in loop.holds)


def test_a_person_stepping_in_front_of_the_cone_is_a_collision():
    loop = Approach(cone_gap_m=1.0)
    loop.run(0.3, max_s=2.0)  # 2 s at up to 0.3 m/s: near the cone but not there
    assert loop.sup.state is SafetyState.RUNNING and 0.35 < loop.cone_gap < 0.5 and loop.v == 0.3
    loop.occluder_x = loop.x + 0.09  # steps in 9 cm ahead: inside the 0.1065 m stop distance at 0.3 m/s
    result = loop.run(0.3, max_s=0.1)
    assert result.state is SafetyState.FAILED_COLLISION
    assert not result.target.ultrasonic_is_target
    assert loop.t == pytest.approx(2.02)  # on the first reading


def test_a_person_standing_in_front_of_the_cone_is_approached_slowly_and_not_hit():
    loop = Approach(cone_gap_m=1.5)
    loop.occluder_x = 1.0  # 0.5 m short of the cone
    result = loop.run(0.55, max_s=10.0)
    assert result.state is SafetyState.RUNNING
    assert 0.06 < loop.occluder_x - loop.x < 0.08 and loop.v < 0.02


def test_obstacle_without_a_target_slows_the_robot_to_a_halt_short_of_6_cm():
    loop = Approach(cone_gap_m=0.8, cone_in_view=False)  # no cone in sight: the echo is an obstacle
    result = loop.run(0.55, max_s=8.0)
    assert result.state is SafetyState.RUNNING  # still creeping; never inside the stop distance
    assert 0.06 < loop.cone_gap < 0.08
    assert loop.v < 0.02


def test_noisy_sensors_still_decide_success_near_15_cm():
    errors = []
    for seed in range(20):
        loop = Approach(noise_seed=seed, cone_gap_m=2.0)
        result = loop.run(0.4)
        assert result.state is SafetyState.SUCCEEDED, (seed, result.transitions)
        # A single noisy reading can end it early: 1 cm ranger noise, first passage below 15 cm.
        assert 0.12 <= loop.cone_gap <= 0.18, (seed, loop.cone_gap)
        assert result.target.gap_m is not None
        errors.append(result.target.gap_m - loop.cone_gap)
    assert float(np.mean(np.abs(errors))) < 0.015
    assert max(abs(e) for e in errors) < 0.05
