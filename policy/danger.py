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
from robot.platform import AccelerationLimits
from safety.rules import COLLISION_GAP_M

SUBSTEPS = 5
"""Integration steps per 0.1 s of rollout (the sim's physics tracks the command every 0.02 s)."""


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
        planner = TeacherConfig(horizon_s=self.config.horizon_s, uncertainty_mps=self.config.uncertainty_mps)
        self._planner = _AccelerationLimitedPlanner(obstacle_radius_m, walls, planner)

    def escape_gap(self, state: dict[str, np.ndarray]) -> float:
        """The largest, over the planner's commands, of how far (m) its rollout stays outside the collision gap
        of everything (negative: every command collides)."""
        self._planner.twist = np.asarray(state["robot_twist"], float)
        return float(self._planner.candidate_gaps(state).max()) - COLLISION_GAP_M

    def danger(self, state: dict[str, np.ndarray]) -> float:
        margin = self.config.margin_m
        return float(np.clip((margin - self.escape_gap(state)) / margin, 0.0, 1.0))


class _AccelerationLimitedPlanner(PrivilegedTeacher):
    """The teacher's planner whose rollouts start from the present twist (`twist`, set before each query) and
    reach each command at the base's acceleration limits, as `sim.world` tracks a command."""

    twist = np.zeros(3)
    limits = AccelerationLimits()

    def _rollout(self, pose: np.ndarray) -> np.ndarray:
        h = self.config.dt_s / SUBSTEPS
        goal_v, goal_w = self.candidates[:, 0], self.candidates[:, 1]
        v = np.full(len(self.candidates), float(self.twist[0]))
        w = np.full(len(self.candidates), float(self.twist[2]))
        x = np.full(len(self.candidates), float(pose[0]))
        y = np.full(len(self.candidates), float(pose[1]))
        yaw = np.full(len(self.candidates), float(pose[2]))
        dv, dw = self.limits.linear_mps2 * h, self.limits.angular_radps2 * h
        path = np.empty((len(self.candidates), len(self.times), 2))
        for step in range(len(self.times) * SUBSTEPS):
            v += np.clip(goal_v - v, -dv, dv)
            w += np.clip(goal_w - w, -dw, dw)
            x += v * np.cos(yaw) * h
            y += v * np.sin(yaw) * h
            yaw += w * h
            if (step + 1) % SUBSTEPS == 0:
                path[:, (step + 1) // SUBSTEPS - 1] = np.stack((x, y), -1)
        return path
