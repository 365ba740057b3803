"""The teacher's planner on the robot's own depth memory: what one reading of that memory makes of it (ours).

`sanav eval --policy teacher-memory[:gap=M,steps=N,spread=V,track=1,predict=1,carve=1]`. The privileged teacher
plans round the true obstacles; the student has only its depth memory, the horizon-line profile of its
last frames carried into the present frame by dead reckoning (`policy.ego_memory.remembered_points`). This
planner is the teacher with those points as its obstacles, each point's berth grown by `spread` m for
every second since it was seen. It still reads the true target (and the pose, only to put the points into
the world frame), and it leaves the target's own base out of the points, so it measures what one fixed
reading of the memory (each point an obstacle standing where it was seen) makes of the obstacles: an
evaluation planner, never deployable. It was meant as a ceiling of what the memory allows; it is not one,
since in crossing8 the shipped student gets twice its success rate out of the same frames (docs/experiments.md).

With `track=1` each point is first carried forward by the velocity the profile tracker gives its blob
(`policy.obstacle_tracker`), to where it should be now, as the second map of `sanav distill
--ego-tracking` holds it. With `predict=1` as well, the planner also takes each point to move on at that
velocity over its look-ahead, as the privileged teacher does with the true velocities. With `carve=1` the
points a later frame saw through are left out (`policy.ego_memory.seen_through`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from policy.ego_memory import EGO_STEPS, remembered_points, sector_bearings, sector_width_rad
from policy.obstacle_tracker import track_forward
from policy.teacher import PrivilegedTeacher, TeacherConfig
from robot.platform import CONTROL_PERIOD_S, AccelerationLimits
from sim.layout import TARGET_BASE_RADIUS_M
from sim.observation import HISTORY_LEN

SPREAD_MPS = 0.2
"""Berth growth per second since a point was seen (the belief teacher's, `TeacherConfig.belief_spread_mps`)."""
SAFETY_GAP_M = 0.2
"""The shipped policy's teacher gap."""
TARGET_MARGIN_M = 0.06
"""Points this near the target's base are the base (left out)."""
FAR_WALL = np.array([[100.0, 100.0, 101.0, 101.0, 0.5]])
"""The planner's only wall box, out of reach: the walls it plans round are the ones in the memory."""


def memory_obstacles(obs: dict[str, np.ndarray], steps: int = EGO_STEPS, track: bool = False, carve: bool = False
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One observation -> the remembered profile points in the present robot frame (N, 2), the seconds
    since each was seen (N,) and the velocity each is given (N, 2): zero, or with `track` its blob's tracked
    velocity, the point then carried forward by it to where it should be now. With `carve`, points a later
    frame saw through are left out (`policy.ego_memory.seen_through`)."""
    depth_history = torch.as_tensor(obs["depth_history"], dtype=torch.float32)[None]
    action_history = torch.as_tensor(obs["action_history"], dtype=torch.float32)[None]
    valid = torch.as_tensor(obs["history_mask"] > 0.5, dtype=torch.float32)[None]
    bins = depth_history.shape[-1]
    # The tracker pairs blobs across frames, so its dead reckoning models the base's acceleration limits (as the
    # student's tracking map does): without them a static cylinder seems to move while the robot speeds up.
    x, y, z, seen = remembered_points(depth_history, action_history, valid, steps, sector_bearings(bins),
                                      accel=AccelerationLimits() if track else None, carve=carve)
    velocity = torch.zeros(*x.shape, 2)
    if track:
        x, y, velocity = track_forward(x, y, z, seen, CONTROL_PERIOD_S, sector_width_rad(bins))
    x, y, seen, velocity = x[0].numpy(), y[0].numpy(), seen[0].numpy() > 0.5, velocity[0].numpy()
    age = np.broadcast_to((np.arange(x.shape[0])[::-1] * CONTROL_PERIOD_S)[:, None], x.shape)
    return np.stack((x[seen], y[seen]), axis=-1), age[seen].astype(float), velocity[seen].astype(float)


class _MemoryTeacher(PrivilegedTeacher):
    """Plans every obstacle point it is given, standing, with the berth `state["berth_m"]`."""

    def visible_obstacles(self, state: dict[str, np.ndarray]) -> np.ndarray:
        return np.ones(len(state["obstacle_xy"]), bool)

    def believed_obstacles(self, state: dict[str, np.ndarray], usable: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return state["obstacle_xy"][usable], state["obstacle_vel"][usable], state["berth_m"][usable]


class MemoryPlannerController:
    """The Controller behind `teacher-memory`: reads the observation's histories and the env's target."""

    def __init__(self, safety_gap_m: float = SAFETY_GAP_M, steps: int = EGO_STEPS, spread_mps: float = SPREAD_MPS,
                 track: bool = False, predict: bool = False, carve: bool = False) -> None:
        if not 1 <= steps <= HISTORY_LEN:
            raise ValueError(f"steps {steps}: 1 to the {HISTORY_LEN} frames of the history")
        if predict and not track:
            raise ValueError("predict=1 plans with the tracked velocities: it needs track=1")
        self.steps, self.spread, self.track, self.predict, self.carve = steps, spread_mps, track, predict, carve
        self.planner = _MemoryTeacher(0.0, FAR_WALL, TeacherConfig(safety_gap_m=safety_gap_m))
        self.env = None
        self.name = "teacher-memory"

    def bind(self, env) -> None:
        self.env = env

    def reset(self) -> None:
        self.planner.reset()

    def plan_state(self, obs: dict[str, np.ndarray]) -> dict[str, Any]:
        """The planner's state: the memory's points in the world frame, the true pose and target."""
        truth = self.env.privileged_state()
        points, age, velocity = memory_obstacles(obs, self.steps, self.track, self.carve)
        x, y, yaw = truth["robot_pose"]
        robot_to_world = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        world = np.array([x, y]) + points @ robot_to_world.T
        keep = np.hypot(*(world - truth["target_xy"]).T) > TARGET_BASE_RADIUS_M + TARGET_MARGIN_M
        planned_velocity = velocity[keep] @ robot_to_world.T if self.predict else np.zeros((int(keep.sum()), 2))
        return {"robot_pose": truth["robot_pose"], "robot_twist": truth["robot_twist"],
                "target_xy": truth["target_xy"], "obstacle_xy": world[keep],
                "obstacle_vel": planned_velocity, "berth_m": self.spread * age[keep]}

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.planner.act(self.plan_state(obs)).astype(np.float32)


MEMORY_OPTIONS = {"gap": "safety_gap_m", "steps": "steps", "spread": "spread_mps", "track": "track",
                  "predict": "predict", "carve": "carve"}
FLAGS = ("track", "predict", "carve")


def parse_memory_planner_spec(spec: str) -> MemoryPlannerController:
    """'teacher-memory', optionally with ':gap=M,steps=N,spread=V,track=T,predict=P,carve=C' (gap > 0, N frames
    1-20, V >= 0, T, P and C 0 or 1)."""
    _kind, _, options = spec.partition(":")
    kwargs: dict[str, Any] = {}
    for item in filter(None, options.split(",")):
        key, _, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = float("nan")
        ok = key in MEMORY_OPTIONS and (number > 0.0 if key == "gap" else number >= 0.0)
        if key == "steps":
            ok = ok and number.is_integer()
        if key in FLAGS:
            ok = ok and number in (0.0, 1.0)
        if not ok:
            raise ValueError(f"teacher-memory option {item!r}: expected gap=M (> 0), steps=N (1-{HISTORY_LEN}), "
                             "spread=V (>= 0), track=0|1, predict=0|1 or carve=0|1")
        kwargs[MEMORY_OPTIONS[key]] = int(number) if key == "steps" else bool(number) if key in FLAGS else number
    return MemoryPlannerController(**kwargs)
