"""Where things start in an episode: robot pose, target, obstacles, drawn from the episode's seed.

Rejection sampling keeps the robot, the target and the obstacles clear of each other and of the walls, so
no episode starts in a collision or a success.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.platform import FOOTPRINT_RADIUS_M
from sim.scenarios import Scenario

TARGET_BASE_RADIUS_M = 0.08
TARGET_HEIGHT_M = 0.30
WALL_CLEARANCE_M = 0.35
"""Robot and target start at least this far (centre) from any wall."""
START_CLEARANCE_M = 0.5
"""Obstacles start at least this far (gap) from the robot's footprint and the target."""


@dataclass
class Layout:
    """One episode's initial placement (world frame, metres and radians)."""

    robot_xy: np.ndarray
    robot_yaw: float
    target_xy: np.ndarray
    obstacle_xy: np.ndarray  # (N, 2)


def _inside_walls(xy: np.ndarray, scenario: Scenario, clearance: float) -> bool:
    for x0, y0, x1, y1, _h in scenario.walls:
        if x0 - clearance <= xy[0] <= x1 + clearance and y0 - clearance <= xy[1] <= y1 + clearance:
            return True
    return False


def _uniform_point(rng: np.random.Generator, scenario: Scenario, margin: float) -> np.ndarray:
    hx, hy = scenario.half_extent
    return rng.uniform([-hx + margin, -hy + margin], [hx - margin, hy - margin])


def _free_point(rng: np.random.Generator, scenario: Scenario, margin: float) -> np.ndarray:
    for _ in range(1000):
        xy = _uniform_point(rng, scenario, margin)
        if not _inside_walls(xy, scenario, margin):
            return xy
    raise RuntimeError(f"scenario {scenario.name}: no free position found; are the walls covering the arena?")


def _robot_and_target(rng: np.random.Generator, scenario: Scenario) -> tuple[np.ndarray, float, np.ndarray]:
    hx, hy = scenario.half_extent
    for _ in range(1000):
        if scenario.robot_start == "random":
            robot = _free_point(rng, scenario, WALL_CLEARANCE_M)
            yaw = float(rng.uniform(-np.pi, np.pi))
        elif scenario.robot_start == "west_end":
            robot = np.array([-hx + 0.6, rng.uniform(-0.5, 0.5) * min(hy, 1.0)])
            yaw = float(rng.uniform(-0.3, 0.3))
        else:
            robot = np.array(scenario.robot_start[:2], dtype=float)
            yaw = float(scenario.robot_start[2])
        if scenario.target == "random":
            target = _free_point(rng, scenario, WALL_CLEARANCE_M)
        elif scenario.target == "ahead":
            bearing = yaw + rng.uniform(-0.4, 0.4)
            target = robot + rng.uniform(0.8, 2.0) * np.array([np.cos(bearing), np.sin(bearing)])
            hx_in, hy_in = hx - WALL_CLEARANCE_M, hy - WALL_CLEARANCE_M
            if abs(target[0]) > hx_in or abs(target[1]) > hy_in:
                continue
        elif scenario.target == "east_end":
            target = np.array([hx - 0.6, rng.uniform(-0.5, 0.5) * min(hy, 1.0)])
        else:
            target = np.array(scenario.target, dtype=float)
        fixed = not isinstance(scenario.robot_start, str) and not isinstance(scenario.target, str)
        if fixed or np.linalg.norm(target - robot) >= scenario.min_start_target_m:
            return robot, yaw, target
    raise RuntimeError(f"scenario {scenario.name}: cannot place robot and target {scenario.min_start_target_m} m apart")


def _path_point(rng, robot, target, lateral_low, lateral_high, along=(0.25, 0.8)) -> np.ndarray:
    """A point beside the robot-target segment: `along` in fractions of it, lateral offset either side."""
    axis = target - robot
    length = float(np.linalg.norm(axis))
    unit = axis / max(length, 1e-9)
    normal = np.array([-unit[1], unit[0]])
    side = rng.choice([-1.0, 1.0])
    return robot + rng.uniform(*along) * axis + side * rng.uniform(lateral_low, lateral_high) * normal


def sample_layout(scenario: Scenario, rng: np.random.Generator, obstacle_count: int | None = None) -> Layout:
    """Draw one episode's placement; `obstacle_count` overrides the scenario's (curriculum).

    When the obstacles do not fit around one robot/target draw (a short path in a crowded crossing scenario),
    the whole layout is drawn again.
    """
    for _attempt in range(100):
        layout = _try_layout(scenario, rng, obstacle_count)
        if layout is not None:
            return layout
    count = scenario.obstacles.count if obstacle_count is None else obstacle_count
    raise RuntimeError(f"scenario {scenario.name}: cannot place {count} obstacles clear of the robot and target")


def _try_layout(scenario: Scenario, rng: np.random.Generator, obstacle_count: int | None) -> Layout | None:
    robot, yaw, target = _robot_and_target(rng, scenario)
    obs = scenario.obstacles
    count = obs.count if obstacle_count is None else obstacle_count
    moving = np.arange(count) < round(count * obs.moving_fraction)
    radius = obs.radius_m
    placed: list[np.ndarray] = []
    for i in range(count):
        for _attempt in range(200):
            if obs.motion == "crossing":
                xy = _path_point(rng, robot, target, 0.0, obs.crossing_amplitude_m)
            elif obs.motion == "ped_standing" or (obs.motion in ("ped_crossing", "ped_toward") and not moving[i]):
                standing_on_path = obs.motion == "ped_standing"
                xy = _path_point(rng, robot, target, *((0.0, 0.7) if standing_on_path else (0.9, 2.5)))
            elif obs.motion == "ped_crossing":
                xy = _path_point(rng, robot, target, 1.2, 2.6)
            elif obs.motion == "ped_toward":
                xy = _path_point(rng, robot, target, 0.8, 2.0, along=(0.05, 0.45))
            else:
                xy = _free_point(rng, scenario, radius + 0.05)
            hx, hy = scenario.half_extent
            if abs(xy[0]) > hx - radius - 0.05 or abs(xy[1]) > hy - radius - 0.05:
                continue
            if _inside_walls(xy, scenario, radius + 0.05):
                continue
            if np.linalg.norm(xy - robot) < FOOTPRINT_RADIUS_M + radius + START_CLEARANCE_M:
                continue
            if np.linalg.norm(xy - target) < TARGET_BASE_RADIUS_M + radius + START_CLEARANCE_M:
                continue
            if any(np.linalg.norm(xy - p) < 2 * radius + 0.1 for p in placed):
                continue
            placed.append(xy)
            break
        else:
            return None
    obstacle_xy = np.array(placed, dtype=float).reshape(count, 2)
    return Layout(robot_xy=robot, robot_yaw=yaw, target_xy=target, obstacle_xy=obstacle_xy)
