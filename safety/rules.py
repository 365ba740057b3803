"""Episode rules shared by the simulator, the evaluator and the safety supervisor.

These are the paper's success/failure conditions (section 6.6), written once as pure functions so that
training, evaluation and the robot end an episode for exactly the same reasons. Distances are *gaps*:
robot footprint to the object's surface, in metres.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

SUCCESS_GAP_M = 0.15
"""Robot within 15 cm of the target -> success (paper 6.6)."""
COLLISION_GAP_M = 0.06
"""Robot within 6 cm of a human, obstacle or wall -> failure (paper 6.6, measured by the ultrasonic)."""
EPISODE_TIMEOUT_S = 30.0
"""No success within 30 s of the episode start -> failure (paper 6.6)."""


class Outcome(enum.StrEnum):
    """Why an episode ended. The string values are what JSON results and `info["outcome"]` carry."""

    SUCCESS = "success"
    COLLISION_OBSTACLE = "collision_obstacle"
    COLLISION_WALL = "collision_wall"
    TIMEOUT = "timeout"

    @property
    def is_collision(self) -> bool:
        return self in (Outcome.COLLISION_OBSTACLE, Outcome.COLLISION_WALL)


@dataclass(frozen=True)
class EpisodeLimits:
    """The three thresholds, grouped so a scenario or a test can change them in one place."""

    success_gap_m: float = SUCCESS_GAP_M
    collision_gap_m: float = COLLISION_GAP_M
    timeout_s: float = EPISODE_TIMEOUT_S


DEFAULT_LIMITS = EpisodeLimits()


def is_success(target_gap_m: float, limits: EpisodeLimits = DEFAULT_LIMITS) -> bool:
    """True once the footprint is within the success gap of the target's surface."""
    return target_gap_m <= limits.success_gap_m


def is_collision(gap_m: float, limits: EpisodeLimits = DEFAULT_LIMITS) -> bool:
    """True once the footprint is within the stop gap of an obstacle or wall (NaN counts as a collision)."""
    return not gap_m > limits.collision_gap_m


def is_timeout(elapsed_s: float, limits: EpisodeLimits = DEFAULT_LIMITS) -> bool:
    """True once the episode has run for the timeout."""
    return elapsed_s >= limits.timeout_s


def episode_outcome(
    target_gap_m: float,
    obstacle_gap_m: float,
    wall_gap_m: float,
    elapsed_s: float,
    limits: EpisodeLimits = DEFAULT_LIMITS,
) -> Outcome | None:
    """The outcome this instant decides, or None while the episode goes on.

    Precedence is collision, then success, then timeout: touching a person while reaching the cone is
    still a collision, which is the conservative reading of the paper's rules.
    """
    if is_collision(obstacle_gap_m, limits) and (math.isnan(obstacle_gap_m) or obstacle_gap_m <= wall_gap_m):
        return Outcome.COLLISION_OBSTACLE
    if is_collision(wall_gap_m, limits):
        return Outcome.COLLISION_WALL
    if is_collision(obstacle_gap_m, limits):
        return Outcome.COLLISION_OBSTACLE
    if is_success(target_gap_m, limits):
        return Outcome.SUCCESS
    if is_timeout(elapsed_s, limits):
        return Outcome.TIMEOUT
    return None
