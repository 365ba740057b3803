"""Obstacle motion models, vectorised over all obstacles (one numpy expression per step, no per-obstacle loop).

static / ped_standing: stand still. brownian: a velocity random walk, speed capped, reflecting at the
walls (paper: Brownian motion, max 0.4 m/s). crossing / ped_crossing: back and forth across the
robot-target line, turning at a lateral amplitude. ped_toward: walk to a point beside the target and stop.
"""

from __future__ import annotations

import numpy as np

from sim.layout import Layout
from sim.scenarios import Scenario


class ObstacleMotion:
    """Positions and velocities of every obstacle, stepped at the control period."""

    def __init__(self, scenario: Scenario, layout: Layout, rng: np.random.Generator) -> None:
        self.model = scenario.obstacles.motion
        self.params = scenario.obstacles
        self.rng = rng
        self.pos = layout.obstacle_xy.copy()
        n = len(self.pos)
        hx, hy = scenario.half_extent
        margin = self.params.radius_m
        self.low = np.array([-hx + margin, -hy + margin])
        self.high = np.array([hx - margin, hy - margin])
        self.moving = np.arange(n) < round(n * self.params.moving_fraction)
        if self.model in ("static", "ped_standing"):
            self.moving[:] = False
        if self.model == "brownian":
            self.moving[:] = True
        vmax, vmin = self.params.speed_max_mps, self.params.speed_min_mps
        speed = rng.uniform(max(vmin, 0.5 * vmax), vmax, n) if n else np.zeros(0)
        axis = layout.target_xy - layout.robot_xy
        unit = axis / max(float(np.linalg.norm(axis)), 1e-9)
        normal = np.array([-unit[1], unit[0]])
        self.normal = normal
        self.line_point = layout.robot_xy.copy()
        self.goal = np.zeros((n, 2))
        self.vel = np.zeros((n, 2))
        if self.model == "brownian":
            heading = rng.uniform(-np.pi, np.pi, n)
            self.vel = (rng.uniform(0.0, vmax, n))[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
        elif self.model in ("crossing", "ped_crossing"):
            lateral = (self.pos - self.line_point) @ normal
            # Walk toward (and across) the line first; lateral == 0 picks a random side.
            direction = np.where(lateral > 0, -1.0, np.where(lateral < 0, 1.0, rng.choice([-1.0, 1.0], n)))
            self.vel = (direction * speed)[:, None] * normal[None, :]
        elif self.model == "ped_toward":
            lateral = np.sign((self.pos - self.line_point) @ normal)
            self.goal = layout.target_xy[None, :] + 0.8 * lateral[:, None] * normal[None, :]
            self.speed = speed
            self._walk_toward_goal()
        self.vel[~self.moving] = 0.0
        self.amplitude = max(self.params.crossing_amplitude_m, float(np.max(np.abs(self._lateral()), initial=0.0)))

    def _lateral(self) -> np.ndarray:
        return (self.pos - self.line_point) @ self.normal

    def _walk_toward_goal(self) -> None:
        to_goal = self.goal - self.pos
        dist = np.linalg.norm(to_goal, axis=1)
        arrived = dist < 0.3
        self.vel = np.where(
            arrived[:, None], 0.0, to_goal / np.maximum(dist, 1e-9)[:, None] * self.speed[:, None]
        )

    def step(self, dt: float) -> np.ndarray:
        """Advance by dt seconds and return the new positions (N, 2)."""
        if not self.moving.any():
            return self.pos
        if self.model == "brownian":
            self.vel = self.vel + self.rng.normal(0.0, self.params.brownian_sigma * np.sqrt(dt), self.vel.shape)
            speed = np.linalg.norm(self.vel, axis=1, keepdims=True)
            cap = self.params.speed_max_mps
            self.vel = np.where(speed > cap, self.vel * (cap / np.maximum(speed, 1e-12)), self.vel)
        elif self.model == "ped_toward":
            self._walk_toward_goal()
        self.vel[~self.moving] = 0.0
        pos = self.pos + self.vel * dt
        if self.model in ("crossing", "ped_crossing"):
            lateral = (pos - self.line_point) @ self.normal
            heading_out = np.sign(self.vel @ self.normal) == np.sign(lateral)
            turn = (np.abs(lateral) > self.amplitude) & heading_out
            self.vel[turn] = -self.vel[turn]
        # Reflect at the arena walls: mirror the position back inside and flip that velocity component.
        below, above = pos < self.low, pos > self.high
        pos = np.where(below, 2 * self.low - pos, np.where(above, 2 * self.high - pos, pos))
        pos = np.clip(pos, self.low, self.high)
        self.vel = np.where(below | above, -self.vel, self.vel)
        self.pos = pos
        return pos
