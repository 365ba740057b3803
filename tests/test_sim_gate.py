"""`sanav eval --supervisor`: the safety supervisor's core between controller and env, as in the stack."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from policy.evaluation import evaluate, run_episode
from safety.sim_gate import SupervisedController, sim_profile_supervisor_config
from sim.env import CrowdNavEnv

SEED_INTO_A_WALL = 0
"""`empty` with this seed: driving straight ahead meets a wall, not the target (checked in the tests)."""


class StraightAhead:
    name = "straight"

    def __init__(self, v: float = 0.5) -> None:
        self.v = v

    def reset(self) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.array([self.v, 0.0], np.float32)


def test_config_is_the_sim_profiles_safety_node() -> None:
    config = sim_profile_supervisor_config()
    assert config.slowdown_gap_m == 0.40 and config.tick_period_s == 0.02
    assert config.ultrasonic_period_s == 0.05


def test_slow_down_zone_brakes_the_approach_to_a_wall() -> None:
    env = CrowdNavEnv(scenario="empty")
    bare = run_episode(env, StraightAhead(), 0, SEED_INTO_A_WALL)
    assert bare.outcome == "collision_wall", "precondition: straight ahead meets a wall"
    gated = SupervisedController(StraightAhead())
    result = run_episode(env, gated, 0, SEED_INTO_A_WALL)
    assert gated.gated_ticks > 0
    last = gated.supervisor.tick(gated._now)  # the gate's view at the end: nearly stopped
    assert last.command.v_mps < 0.1
    assert result.stats["min_clearance_m"] > bare.stats["min_clearance_m"]


def test_a_latched_verdict_ends_the_episode_as_in_the_stack() -> None:
    """Without the slow-down zone, the ranger's stop distance latches FAILED_COLLISION before any contact."""
    env = CrowdNavEnv(scenario="empty")
    config = dataclasses.replace(sim_profile_supervisor_config(), slowdown_gap_m=None)
    gated = SupervisedController(StraightAhead(), config)
    result = run_episode(env, gated, 0, SEED_INTO_A_WALL)
    assert gated.supervisor.state.value == "failed_collision"
    assert result.outcome == "collision_obstacle"  # the ranger cannot tell a wall from an obstacle
    assert result.stats["min_clearance_m"] > 0.06, "stopped before touching"


def test_gating_never_shifts_the_episodes_the_env_draws() -> None:
    """Same seeds, same layouts: the ranger's noise has its own stream."""
    bare = evaluate("static4", "scripted", 3, seed=5, workers=1)
    gated = evaluate("static4", "scripted", 3, seed=5, workers=1, supervised=True)
    assert [r.seed for r in bare] == [r.seed for r in gated]
    env = CrowdNavEnv(scenario="static4")
    for r in gated:
        _obs, info = env.reset(seed=r.seed)
        assert r.outcome in ("success", "collision_obstacle", "collision_wall", "timeout")
        assert info["target_xy"] is not None
    # A robot that stands still: gated or not, the walkers must walk exactly the same paths (the ranger's
    # draws would otherwise come out of the env's stream and move them).
    paths = []
    for controller in (StraightAhead(0.0), SupervisedController(StraightAhead(0.0))):
        env = CrowdNavEnv(scenario="dynamic8")
        obs, _info = env.reset(seed=7)
        if hasattr(controller, "bind"):
            controller.bind(env)
        controller.reset()
        for _ in range(20):
            obs, *_ = env.step(controller.act(obs))
        paths.append(env.world.obstacle_xy.copy())
    np.testing.assert_array_equal(paths[0], paths[1])


def test_proposal_latency_shortens_the_ramp_within_the_period() -> None:
    """The gate ramps toward a proposal only from its arrival, one 1.5 m/s^2 step per 20 ms tick: on time, six
    ticks (the first one's step, then five through the period); 40 ms late, the four from 40 ms on."""
    env = CrowdNavEnv(scenario="empty")
    outputs = {}
    for latency in (0.0, 0.04):
        gated = SupervisedController(StraightAhead(), proposal_latency_s=latency)
        obs, _info = env.reset(seed=SEED_INTO_A_WALL)
        gated.bind(env)
        gated.reset()
        outputs[latency] = float(gated.act(obs)[0])
    assert outputs[0.0] == pytest.approx(1.5 * 0.12, abs=1e-6)
    assert outputs[0.04] == pytest.approx(1.5 * 0.08, abs=1e-6)
