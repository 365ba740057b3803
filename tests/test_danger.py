"""The danger gauge (policy/danger.py): how near the robot is to having no command that keeps clear."""

from __future__ import annotations

import numpy as np
import pytest

from policy.danger import DangerConfig, DangerGauge
from robot.platform import FOOTPRINT_RADIUS_M
from sim.env import CrowdNavEnv


def _state(env: CrowdNavEnv, obstacle_xy: list[tuple[float, float]], obstacle_vel: list[tuple[float, float]]) -> dict:
    """The env's true state with the robot at the arena's centre (the origin) facing +x, target ahead, the
    obstacles given."""
    centre = np.zeros(2)
    return {"robot_pose": np.array([*centre, 0.0]), "robot_twist": np.zeros(3),
            "target_xy": centre + (1.5, 0.0),
            "obstacle_xy": centre + np.array(obstacle_xy, float).reshape(-1, 2),
            "obstacle_vel": np.array(obstacle_vel, float).reshape(-1, 2)}


def test_open_space_is_no_danger_and_a_walker_at_the_bumper_is_full_danger() -> None:
    env = CrowdNavEnv(scenario="dynamic8")
    env.reset(seed=0)
    radius = env.scenario.obstacles.radius_m
    gauge = DangerGauge(radius, env.world.walls)
    assert gauge.danger(_state(env, [], [])) == 0.0
    assert gauge.escape_gap(_state(env, [], [])) > 1.0  # nothing but the far walls
    touching = FOOTPRINT_RADIUS_M + radius + 0.01
    # Dead ahead, touching and walking into the robot: every command, turning on the spot too, meets it.
    assert gauge.danger(_state(env, [(touching, 0.0)], [(-0.4, 0.0)])) == 1.0
    # The same walker walking away at its top speed leaves the robot a way out.
    assert gauge.danger(_state(env, [(touching + 0.05, 0.0)], [(0.4, 0.0)])) < 1.0


def test_danger_is_linear_in_the_escape_gap_below_the_margin() -> None:
    env = CrowdNavEnv(scenario="dynamic8")
    env.reset(seed=0)
    gauge = DangerGauge(env.scenario.obstacles.radius_m, env.world.walls, DangerConfig(margin_m=0.1))
    boxed = _state(env, [(0.4, 0.0), (0.0, 0.4), (0.0, -0.4), (-0.4, 0.0), (0.3, 0.3), (0.3, -0.3),
                         (-0.3, 0.3), (-0.3, -0.3)], np.zeros((8, 2)))
    gap = gauge.escape_gap(boxed)
    assert gap < 0.1  # walled in on every side
    assert gauge.danger(boxed) == pytest.approx(float(np.clip((0.1 - gap) / 0.1, 0.0, 1.0)))
    # Closing the ring by 2 cm takes 2 cm off the escape and adds 0.2 to the danger, still short of 1.
    tighter = {**boxed, "obstacle_xy": boxed["obstacle_xy"] * (0.38 / 0.4)}
    assert 0.0 < gauge.danger(boxed) < gauge.danger(tighter) < 1.0
    assert gauge.escape_gap(tighter) == pytest.approx(gap - 0.02, abs=1e-6)
    assert gauge.danger(tighter) - gauge.danger(boxed) == pytest.approx(0.2, abs=1e-6)


def test_a_drive_into_a_walker_ends_in_full_danger_because_the_base_cannot_stop_at_once() -> None:
    """A real episode steered at the nearest walker at full speed: the last steps before the crash read 1.0
    (no command, braking at the base's limit included, stays outside the collision gap), the first do not."""
    env = CrowdNavEnv(scenario="dynamic8")
    env.reset(seed=1)
    gauge = DangerGauge(env.scenario.obstacles.radius_m, env.world.walls)
    dangers = []
    for _ in range(300):
        state = env.privileged_state()
        dangers.append(gauge.danger(state))
        rel = state["obstacle_xy"] - state["robot_pose"][:2]
        nearest = rel[np.argmin(np.linalg.norm(rel, axis=1))]
        heading = np.angle(np.exp(1j * (np.arctan2(nearest[1], nearest[0]) - state["robot_pose"][2])))
        _obs, _r, terminated, truncated, info = env.step(np.array([0.55, np.clip(3.0 * heading, -1.5, 1.5)], np.float32))
        if terminated or truncated:
            break
    assert info["outcome"] == "collision_obstacle"
    assert all(0.0 <= d <= 1.0 for d in dangers)
    assert dangers[0] == 0.0 and dangers[-1] == 1.0
