"""How cornered the robot is: the best escape any constant command leaves it (a privileged training aid, ours).

A crash in a Brownian crowd is decided about half a second before contact: by then every command the
robot can give comes too close to something. The terminal reward tells the learner only at contact, in one
episode in seven; this gauge reads the true state at every step and says how near the robot is to having
no way out, so a fine-tune is told of the near misses as well as the crashes, and earlier. It is the
privileged teacher's rollout test (`policy.teacher`) with every obstacle known and carried on by its present
velocity, over a short horizon, and each command reached from the robot's present twist under the base's
acceleration limits (the teacher's arcs change speed at once, so a robot at full speed a stride from a walker
would still read as able to stop). Never deployed: the robot cannot know the true state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from policy.teacher import PrivilegedTeacher, TeacherConfig
from safety.rules import COLLISION_GAP_M


@dataclass(frozen=True)
class DangerConfig:
    """The gauge's constants (ours). On 120 dynamic8 episodes of the shipped policy (session 31) it reads 1.0
    at the last two steps before every crash and sums to 6.8 over a crashed episode, against 1.4 over one
    that succeeds (a third of those pass a near miss)."""

    horizon_s: float = 1.0
    """Look-ahead of each constant command (a walker's velocity forgets itself within about 0.5 s)."""
    uncertainty_mps: float = 0.1
    """Berth added per second of look-ahead, as the teacher's."""
    margin_m: float = 0.1
    """Danger starts when the best command comes within this of the episode's collision gap (0.06 m) of
    anything; it is 1 when the best command reaches the collision gap."""


class DangerGauge:
    """`danger(state)` in [0, 1]: 0 while some command stays `margin_m` outside the collision gap over the
    horizon, 1 when every command reaches the collision gap, linear between."""

    def __init__(self, obstacle_radius_m: float, walls: np.ndarray, config: DangerConfig | None = None) -> None:
        self.config = config or DangerConfig()
        planner = TeacherConfig(horizon_s=self.config.horizon_s, uncertainty_mps=self.config.uncertainty_mps,
                                acceleration_limited=True)
        self._planner = PrivilegedTeacher(obstacle_radius_m, walls, planner)

    def escape_gap(self, state: dict[str, np.ndarray]) -> float:
        """The largest, over the planner's commands, of how far (m) its rollout stays outside the collision gap
        of everything (negative: every command collides)."""
        return float(self._planner.candidate_gaps(state).max()) - COLLISION_GAP_M

    def danger(self, state: dict[str, np.ndarray]) -> float:
        return float(danger_of(self.escape_gap(state), self.config.margin_m))


def danger_of(escape_gap_m: float | np.ndarray, margin_m: float) -> float | np.ndarray:
    """Escape gap(s) (m, `DangerGauge.escape_gap`) to danger in [0, 1]: 0 at `margin_m` or more, 1 at 0 or less."""
    return np.clip((margin_m - np.asarray(escape_gap_m)) / margin_m, 0.0, 1.0)

