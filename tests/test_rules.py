"""The episode rules fire exactly at 0.15 m / 0.06 m / 30 s and not a hair before."""

import math

from safety.rules import Outcome, episode_outcome, is_collision, is_success, is_timeout


def test_success_fires_at_15_cm_and_not_before():
    assert is_success(0.15)
    assert is_success(0.1499)
    assert not is_success(0.1501)


def test_collision_fires_at_6_cm_and_not_before():
    assert is_collision(0.06)
    assert not is_collision(0.0601)
    assert is_collision(-0.01)
    assert is_collision(math.nan), "an unknown gap must count as a collision"


def test_timeout_at_30_s():
    assert not is_timeout(29.999)
    assert is_timeout(30.0)


def test_outcome_precedence_and_kinds():
    far = 1.0
    assert episode_outcome(far, far, far, 1.0) is None
    assert episode_outcome(0.1, far, far, 1.0) is Outcome.SUCCESS
    assert episode_outcome(far, 0.05, far, 1.0) is Outcome.COLLISION_OBSTACLE
    assert episode_outcome(far, far, 0.05, 1.0) is Outcome.COLLISION_WALL
    assert episode_outcome(0.1, 0.05, far, 1.0) is Outcome.COLLISION_OBSTACLE, "collision beats success"
    assert episode_outcome(0.1, far, far, 30.0) is Outcome.SUCCESS, "success beats timeout"
    assert episode_outcome(far, far, far, 30.0) is Outcome.TIMEOUT
    assert episode_outcome(far, 0.04, 0.02, 1.0) is Outcome.COLLISION_WALL, "the nearer surface names it"
