"""Obstacles never exceed their speed cap and never leave the arena, in every motion model."""

import numpy as np
import pytest

from sim.layout import sample_layout
from sim.motion import ObstacleMotion
from sim.scenarios import load_scenario


@pytest.mark.parametrize(
    "name", ["dynamic12", "crossing12", "room_static", "room_crossing", "room_toward", "static4"]
)
def test_speed_cap_and_arena_bounds(name):
    scenario = load_scenario(name)
    cap = scenario.obstacles.speed_max_mps
    hx, hy = scenario.half_extent
    r = scenario.obstacles.radius_m
    for seed in range(5):
        rng = np.random.default_rng(seed)
        layout = sample_layout(scenario, rng)
        motion = ObstacleMotion(scenario, layout, rng)
        pos = motion.pos.copy()
        moved = 0.0
        for _ in range(600):
            new = motion.step(0.1).copy()
            speed = np.linalg.norm(new - pos, axis=1) / 0.1
            assert np.all(speed <= cap + 1e-9), f"{name}: {speed.max():.3f} m/s > {cap}"
            assert np.all(np.linalg.norm(motion.vel, axis=1) <= cap + 1e-9)
            assert np.all(np.abs(new[:, 0]) <= hx - r + 1e-9) and np.all(np.abs(new[:, 1]) <= hy - r + 1e-9)
            moved += float(np.abs(new - pos).sum())
            pos = new
        if scenario.obstacles.motion in ("static", "ped_standing"):
            assert moved == 0.0
        else:
            assert moved > 1.0, f"{name}: obstacles should move"


def test_crossing_obstacles_cross_the_robot_target_line():
    scenario = load_scenario("crossing8")
    rng = np.random.default_rng(3)
    layout = sample_layout(scenario, rng)
    motion = ObstacleMotion(scenario, layout, rng)
    start_side = np.sign(motion._lateral())
    crossed = np.zeros(len(start_side), bool)
    for _ in range(200):
        motion.step(0.1)
        crossed |= np.sign(motion._lateral()) != start_side
    assert crossed.mean() >= 0.75


def test_pedestrians_walk_at_walking_speed():
    scenario = load_scenario("room_crossing")
    rng = np.random.default_rng(0)
    motion = ObstacleMotion(scenario, sample_layout(scenario, rng), rng)
    speeds = np.linalg.norm(motion.vel, axis=1)
    walking = speeds[speeds > 0]
    assert walking.size >= 2 and np.all((walking >= 1.0) & (walking <= 1.4))
