"""`sanav bench memory`: how near the egocentric memory's points are to where the obstacles are now.

The student steers round what its map shows; an obstacle that left the view is only as safe as its place in
the map is right. This drives a policy through a scenario and, at every step, scores the remembered points
(`policy.ego_memory.remembered_points`) against the simulator's ground truth, as they are (the map a new
student reads; the shipped policy's is its mirror image, "The egocentric map's side, mended") and carried
forward by the tracker (`policy.obstacle_tracker`, the `--ego-tracking`
map):

- for each obstacle out of the view (more than 40 degrees off the heading), within 1.5 m and inside the view
  in the last 1.5 s (a cone test; an occluded one counts too): the distance from its centre to the nearest
  remembered point (a perfect map gives the obstacle's radius, 0.05 m for the cylinders, 0.2 m for people);
- the share of the points within 1.5 m that are more than 0.15 m from any obstacle's surface and any wall
  (ghosts: a trail a moving obstacle left behind);
- the tracker's velocity error on the present frame's points that lie on an obstacle's surface.

Ground truth is read only to score; nothing here feeds the policy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from policy.ego_memory import EGO_STEPS, remembered_points, sector_width_rad
from policy.obstacle_tracker import track_forward
from robot.platform import CONTROL_PERIOD_S, AccelerationLimits
from sim.observation import PROFILE_BINS
from sim.world import WALL_THICKNESS_M

OUT_OF_VIEW_DEG = 40.0
NEAR_M = 1.5
GHOST_M = 0.15
ON_SURFACE_M = 0.08


@dataclass
class MapScore:
    """One map's errors, accumulated over steps."""

    errors_m: list[float]
    ghost_shares: list[float]

    def summary(self) -> dict[str, float]:
        errors = np.asarray(self.errors_m)
        return {
            "obstacles_scored": float(len(errors)),
            "median_error_m": float(np.median(errors)) if len(errors) else math.nan,
            "within_0.15_m": float(np.mean(errors < 0.15)) if len(errors) else math.nan,
            "within_0.3_m": float(np.mean(errors < 0.3)) if len(errors) else math.nan,
            "ghost_share": float(np.mean(self.ghost_shares)) if self.ghost_shares else math.nan,
        }


def _world_to_robot(yaw: float) -> np.ndarray:
    """R such that a world vector (row) times R is the same vector in the robot frame; robot times R.T: world."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def bench_memory(scenario: str, episodes: int, seed: int = 0, policy: str | None = None) -> dict[str, dict[str, float]]:
    """Scores of the plain and the tracked map over `episodes` episodes (episode i uses seed + i)."""
    from policy.evaluation import make_controller
    from policy.service import SHIPPED_POLICY
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario=scenario)
    controller = make_controller(policy or str(SHIPPED_POLICY))
    radius = env.scenario.obstacles.radius_m
    walls = env.world.walls
    scores = {"plain": MapScore([], []), "tracked": MapScore([], [])}
    velocity_errors: list[float] = []
    true_speeds: list[float] = []
    accel = AccelerationLimits()
    for episode in tqdm(range(episodes), desc=f"bench memory {scenario}", unit="episode"):
        obs, _info = env.reset(seed=seed + episode)
        if hasattr(controller, "bind"):
            controller.bind(env.unwrapped)
        controller.reset()
        last_in_view: dict[int, int] = {}
        step = 0
        while True:
            truth = env.privileged_state()
            pose, obstacle_xy = truth["robot_pose"], np.asarray(truth["obstacle_xy"], float).reshape(-1, 2)
            rotation = _world_to_robot(float(pose[2]))
            local = (obstacle_xy - pose[:2]) @ rotation
            bearing = np.degrees(np.arctan2(local[:, 1], local[:, 0]))
            distance = np.hypot(local[:, 0], local[:, 1])
            for index in np.flatnonzero((np.abs(bearing) < env.camera.hfov_deg / 2.0) & (distance < 3.0)):
                last_in_view[int(index)] = step
            scored = [i for i, seen_at in last_in_view.items()
                      if 0 < step - seen_at <= EGO_STEPS and abs(bearing[i]) > OUT_OF_VIEW_DEG and distance[i] < NEAR_M]
            rows = [torch.as_tensor(obs[key])[None] for key in ("depth_history", "action_history", "history_mask")]
            plain_x, plain_y, _range, _seen = remembered_points(*rows)
            x, y, range_m, seen = remembered_points(*rows, accel=accel)
            moved_x, moved_y, velocity = track_forward(x, y, range_m, seen, CONTROL_PERIOD_S,
                                                       sector_width_rad(PROFILE_BINS))
            mask = seen[0].numpy() > 0
            for name, (px, py) in (("plain", (plain_x, plain_y)), ("tracked", (moved_x, moved_y))):
                points = np.stack((px[0].numpy()[mask], py[0].numpy()[mask]), axis=-1)
                if len(points):
                    _score_points(scores[name], points, local, scored, points @ rotation.T + pose[:2], radius, walls)
            # The tracker's velocities on the present frame's points that lie on an obstacle.
            now_points = np.stack((x[0, -1].numpy(), y[0, -1].numpy()), axis=-1)[mask[-1]]
            now_velocity = velocity[0, -1].numpy()[mask[-1]]
            if len(now_points) and len(local):
                true_local = np.asarray(truth["obstacle_vel"], float).reshape(-1, 2) @ rotation
                gaps = np.linalg.norm(now_points[:, None] - local[None], axis=-1) - radius
                nearest = gaps.argmin(axis=1)
                on_surface = gaps[np.arange(len(now_points)), nearest] < ON_SURFACE_M
                for point, owner in zip(np.flatnonzero(on_surface), nearest[on_surface], strict=True):
                    velocity_errors.append(float(np.linalg.norm(now_velocity[point] - true_local[owner])))
                    true_speeds.append(float(np.linalg.norm(true_local[owner])))
            obs, _reward, terminated, truncated, _info = env.step(controller.act(obs))
            step += 1
            if terminated or truncated:
                break
    env.close()
    result = {name: score.summary() for name, score in scores.items()}
    result["tracker velocity"] = {
        "points": float(len(velocity_errors)),
        "median_error_mps": float(np.median(velocity_errors)) if velocity_errors else math.nan,
        "median_true_speed_mps": float(np.median(true_speeds)) if true_speeds else math.nan,
    }
    return result


def _wall_distance(points: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """(N, 2) world points -> (N,) distance to the nearest wall's face (segments x0, y0, x1, y1, height)."""
    start, end = walls[None, :, 0:2], walls[None, :, 2:4]
    along = end - start
    t = np.clip(np.sum((points[:, None] - start) * along, -1) / np.maximum(np.sum(along * along, -1), 1e-12), 0, 1)
    closest = start + t[..., None] * along
    return np.min(np.linalg.norm(points[:, None] - closest, axis=-1), axis=1) - WALL_THICKNESS_M / 2.0


def _score_points(score: MapScore, points: np.ndarray, local: np.ndarray, scored: list[int], world: np.ndarray,
                  radius: float, walls: np.ndarray) -> None:
    """Score one map's points (robot frame, and the same in the world frame) against the obstacles (robot frame)."""
    for index in scored:
        score.errors_m.append(float(np.min(np.linalg.norm(points - local[index], axis=1))))
    near = np.hypot(points[:, 0], points[:, 1]) < NEAR_M
    if not near.any():
        return
    to_wall = _wall_distance(world[near], walls)
    to_obstacle = (np.min(np.linalg.norm(points[near][:, None] - local[None], axis=-1), axis=1) - radius
                   if len(local) else np.full(int(near.sum()), np.inf))
    score.ghost_shares.append(float(np.mean(np.minimum(to_wall, to_obstacle) > GHOST_M)))
