"""Real static4 states for tests of what the robot's memory holds: a cylinder ahead, in view."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from sim.env import CrowdNavEnv


def cylinder_ahead_states(env: CrowdNavEnv, max_distance_m: float, max_bearing_deg: float
                          ) -> Iterator[tuple[dict[str, np.ndarray], np.ndarray, int]]:
    """Drives each seed's episode straight on at 0.3 m/s and yields, once per seed, the first state (after 3
    steps of memory) whose nearest cylinder is within `max_distance_m` and `max_bearing_deg` of straight
    ahead: (obs, every cylinder in the robot frame (N, 2), index of that one)."""
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        for step in range(60):
            state = env.privileged_state()
            x, y, yaw = state["robot_pose"]
            c, s = np.cos(yaw), np.sin(yaw)
            local = (state["obstacle_xy"] - (x, y)) @ np.array([[c, -s], [s, c]])
            distance = np.hypot(*local.T)
            i = int(np.argmin(distance))
            bearing = np.degrees(np.arctan2(local[i, 1], local[i, 0]))
            if step >= 3 and distance[i] < max_distance_m and abs(bearing) < max_bearing_deg:
                yield obs, local, i
                break
            obs, _r, terminated, truncated, _info = env.step(np.array([0.3, 0.0]))
            if terminated or truncated:
                break
