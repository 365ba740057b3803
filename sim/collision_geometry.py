"""How a collision happened: where the obstacle came from, how fast each side was closing, when it was last in view.

Success rates say how often the robot crashes, not why. A limited-FOV robot mostly crashes into what it cannot
see, and one record per collision (bearing of the obstacle at contact, the robot's and the obstacle's closing
speeds, the time since the obstacle was last inside the camera's field of view) tells that apart from a
planner that drove into something in plain view. Pure functions of the simulator's truth, so the env, the
evaluation and the tests share one core.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


def obstacles_in_view(robot_pose: np.ndarray, obstacle_xy: np.ndarray, radius_m: float, hfov_deg: float,
                      range_m: float) -> np.ndarray:
    """Boolean mask of the obstacles some part of which lies inside the horizontal FOV and within `range_m`
    (discs in the plane, seen from the robot's centre; occlusion by nearer obstacles is not considered)."""
    xy = np.asarray(obstacle_xy, float).reshape(-1, 2)
    x, y, yaw = robot_pose
    rel = xy - np.array([x, y])
    dist = np.linalg.norm(rel, axis=1)
    bearing = np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - yaw)))
    angular_radius = np.arctan2(radius_m, np.maximum(dist, 1e-6))
    return (np.abs(bearing) - angular_radius < math.radians(hfov_deg) / 2.0) & (dist < range_m)


@dataclass(frozen=True)
class CollisionReport:
    """One obstacle collision, of the obstacle nearest the robot at contact."""

    bearing_deg: float
    """Where the obstacle was, from the robot's heading (left positive, -180..180)."""
    robot_closing_mps: float
    """The robot's own speed towards the obstacle (negative: moving away from it)."""
    obstacle_closing_mps: float
    """The obstacle's speed towards the robot (negative: moving away; 0 for a standing one)."""
    unseen_s: float | None
    """Seconds since the obstacle was last inside the camera's FOV (0: in view at contact; None: never seen)."""

    def as_dict(self) -> dict[str, float | None]:
        return asdict(self)


def describe_collision(robot_pose: np.ndarray, robot_velocity_xy: np.ndarray, obstacle_xy: np.ndarray,
                       obstacle_vel: np.ndarray, unseen_s: np.ndarray) -> CollisionReport:
    """The report for the obstacle nearest the robot; `unseen_s` per obstacle (inf where never in view)."""
    xy = np.asarray(obstacle_xy, float).reshape(-1, 2)
    if len(xy) == 0:
        raise ValueError("describe_collision: no obstacles to have collided with")
    x, y, yaw = robot_pose
    rel = xy - np.array([x, y])
    dist = np.linalg.norm(rel, axis=1)
    k = int(np.argmin(dist))
    towards = rel[k] / max(float(dist[k]), 1e-9)  # unit vector robot -> obstacle
    bearing = math.degrees(math.atan2(towards[1], towards[0]) - yaw)
    bearing = (bearing + 180.0) % 360.0 - 180.0
    vel = np.asarray(obstacle_vel, float).reshape(-1, 2)
    obstacle_closing = -float(vel[k] @ towards) if len(vel) == len(xy) else 0.0
    unseen = float(np.asarray(unseen_s, float)[k])
    return CollisionReport(
        bearing_deg=round(bearing, 3),
        robot_closing_mps=round(float(np.asarray(robot_velocity_xy, float) @ towards), 4),
        obstacle_closing_mps=round(obstacle_closing, 4),
        unseen_s=None if not math.isfinite(unseen) else round(unseen, 3),
    )


def collision_breakdown(reports: list[dict]) -> dict[str, float | int | None]:
    """Counts over an evaluation's obstacle collisions: the obstacle in the camera's view at contact, out of
    it for at most 1 s, out of it for longer or never seen; the median |bearing| at contact; how many
    obstacles closed faster than the robot did (walked into it rather than being driven into)."""
    unseen = [r["unseen_s"] for r in reports]
    bearings = np.abs([r["bearing_deg"] for r in reports])
    return {
        "obstacle_collisions": len(reports),
        "in_view_at_contact": sum(u == 0.0 for u in unseen),
        "out_of_view_up_to_1s": sum(u is not None and 0.0 < u <= 1.0 for u in unseen),
        "out_of_view_over_1s_or_never": sum(u is None or u > 1.0 for u in unseen),
        "median_abs_bearing_deg": float(np.median(bearings)) if reports else None,
        "obstacle_closing_faster": sum(r["obstacle_closing_mps"] > r["robot_closing_mps"] for r in reports),
    }
