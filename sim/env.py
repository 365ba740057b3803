"""`sanav/CrowdNav-v0`: the paper's task as a Gymnasium environment.

One step is one control period (0.1 s): the (v, w) command is tracked under acceleration limits for five
physics steps while the obstacles move; then the camera, the emulated detector and the reward are computed.
Episodes end by the rules in `safety.rules` (the same ones the safety supervisor enforces on the robot):
success and collision terminate, the 30 s timeout truncates (a learner should bootstrap through it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from robot.platform import (
    CONTROL_PERIOD_S,
    FOOTPRINT_RADIUS_M,
    V_MAX_MPS,
    V_MIN_MPS,
    W_MAX_RADPS,
    WHEEL_RADIUS_M,
    WHEEL_SEPARATION_M,
)
from safety.rules import DEFAULT_LIMITS, EpisodeLimits, Outcome, episode_outcome
from sim.collision_geometry import describe_collision, obstacles_in_view
from sim.d435 import D435Config, apply_depth_model
from sim.detection_emulation import (
    DETECTOR_CAMERA,
    DetectionEmulation,
    EmulatedDetection,
    convert_box,
    emulate_detection,
    full_resolution_target_depth,
    label_box,
)
from sim.layout import TARGET_BASE_RADIUS_M, sample_layout
from sim.motion import ObstacleMotion
from sim.observation import (
    HIST_U,
    HIST_V,
    HIST_VISIBLE,
    PROFILE_BINS,
    TARGET_FEATURES,
    TARGET_HISTORY_FEATURES,
    ObservationSpec,
    TargetMemory,
    action_space,
    depth_profile,
    observation_space,
)
from sim.reward import RewardConfig, RewardInputs, reward_terms
from sim.scenarios import Scenario, load_scenario
from sim.world import LABEL_OBSTACLE, LABEL_TARGET, LABEL_WALL, Gaps, World, WorldConfig

PEDESTRIAN_NEAR_M = 0.45
PEDESTRIAN_FAR_M = 1.2


@dataclass
class EpisodeStats:
    """Running totals for the evaluation metrics (design.md section 6)."""

    path_length_m: float = 0.0
    min_clearance_m: float = math.inf
    steps: int = 0
    steps_target_in_view: int = 0
    time_near_pedestrian_s: float = 0.0
    time_close_pedestrian_s: float = 0.0
    optimal_path_m: float = 0.0
    actions: list[tuple[float, float]] = field(default_factory=list)
    collision: dict[str, float | None] | None = None
    """How an obstacle collision happened (`sim.collision_geometry.CollisionReport`), else None."""

    def summary(self) -> dict[str, Any]:
        acts = np.array(self.actions, dtype=float).reshape(-1, 2)
        if len(acts) >= 3:
            jerk = np.diff(acts[:, 0], n=2) / CONTROL_PERIOD_S**2
            jerk_rms = float(np.sqrt(np.mean(jerk**2)))
        else:
            jerk_rms = 0.0
        return {
            "time_s": self.steps * CONTROL_PERIOD_S,
            "path_length_m": self.path_length_m,
            "optimal_path_m": self.optimal_path_m,
            "min_clearance_m": self.min_clearance_m,
            "target_in_view_fraction": self.steps_target_in_view / max(self.steps, 1),
            "jerk_rms_mps3": jerk_rms,
            "time_within_0.45m_s": self.time_close_pedestrian_s,
            "time_within_1.2m_s": self.time_near_pedestrian_s,
            "collision": self.collision,
        }


@dataclass(frozen=True)
class _PendingStep:
    """What `advance` leaves for `complete_step`."""

    action: np.ndarray
    previous_gaps: Gaps
    before_xy: np.ndarray
    outcome: Outcome | None


class CrowdNavEnv(gym.Env):
    """Visual target-driven crowd navigation with a limited-FOV depth camera (SAN-TD3's task)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / CONTROL_PERIOD_S)}

    def __init__(
        self,
        scenario: str | Scenario = "dynamic12",
        camera: D435Config | None = None,
        reward: RewardConfig | None = None,
        world: WorldConfig | None = None,
        detection: DetectionEmulation | None = None,
        limits: EpisodeLimits = DEFAULT_LIMITS,
        depth_backend: str = "auto",
        max_obstacles: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.scenario = load_scenario(scenario) if isinstance(scenario, str) else scenario
        self.camera = camera or D435Config()
        self.reward_config = reward or RewardConfig()
        self.detection_model = detection or DetectionEmulation()
        self.limits = limits
        self.spec_obs = ObservationSpec(
            depth_height=self.camera.height, depth_width=self.camera.width, depth_max_m=self.camera.max_z_m
        )
        self.observation_space = observation_space(self.spec_obs)
        self.action_space = action_space()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: expected one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.world = World(self.scenario, max_obstacles=max_obstacles, config=world)
        self.depth_backend = _pick_backend(depth_backend)
        self.obstacle_count = self.scenario.obstacles.count
        n = self.spec_obs.history_len
        self._target_history = np.zeros((n, TARGET_HISTORY_FEATURES), np.float32)
        self._action_history = np.zeros((n, 2), np.float32)
        self._mask = np.zeros(n, np.float32)
        self._depth_history = np.zeros((n, PROFILE_BINS), np.float32)
        self._target_memory = TargetMemory(DETECTOR_CAMERA.hfov_deg)
        self._motion: ObstacleMotion | None = None
        self._stats = EpisodeStats()
        self._outcome: Outcome | None = None
        self._pending: _PendingStep | None = None

    # -- configuration -----------------------------------------------------------------------------------
    def set_obstacle_count(self, count: int) -> None:
        """Curriculum hook: obstacle count for the next episodes (at most what the world was built for)."""
        if not 0 <= count <= self.world.max_obstacles:
            raise ValueError(f"obstacle count {count}: this env holds 0..{self.world.max_obstacles}")
        self.obstacle_count = count

    # -- gymnasium API -----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options and "obstacle_count" in options:
            self.set_obstacle_count(int(options["obstacle_count"]))
        layout = sample_layout(self.scenario, self.np_random, obstacle_count=self.obstacle_count)
        self.world.reset(layout)
        self._odometry = self.world.robot_pose
        self._motion = ObstacleMotion(self.scenario, layout, self.np_random)
        self._target_history[:] = 0.0
        self._action_history[:] = 0.0
        self._mask[:] = 0.0
        self._depth_history[:] = 0.0
        self._target_memory.reset()
        self._outcome = None
        self._pending = None
        gaps = self.world.gaps()
        self._gaps = gaps
        self._stats = EpisodeStats(optimal_path_m=max(gaps.target - self.limits.success_gap_m, 0.0))
        self._stats.min_clearance_m = min(gaps.obstacle, gaps.wall)
        self._last_in_view_s = np.full(len(self.world.obstacle_xy), -np.inf)
        self._note_obstacles_in_view()
        detection, depth, _ = self._sense()
        self._push_history(detection, np.zeros(2, np.float32), depth)
        self._last_detection = detection
        return self._observation(depth, detection), self._info(detection)

    def advance(self, action) -> Outcome | None:
        """The first half of `step`: one control period of the world (robot, pedestrians, physics) and the
        episode's outcome. `complete_step` must follow before the next `advance`; the stack's sim world calls it
        after its own camera frame, so the policy's depth render and emulated detection (about a millisecond)
        are not between that frame's stamp and its render. The random stream is that of `step`."""
        if self._motion is None:
            raise RuntimeError("call reset() before step()")
        if self._outcome is not None:
            raise RuntimeError("episode has ended: call reset()")
        if self._pending is not None:
            raise RuntimeError("advance() twice: call complete_step() in between")
        act = np.asarray(action, dtype=np.float32).reshape(2)
        if not np.all(np.isfinite(act)):
            act = np.zeros(2, np.float32)  # fail safe, as the supervisor does on the robot
        act = np.array([np.clip(act[0], V_MIN_MPS, V_MAX_MPS), np.clip(act[1], -W_MAX_RADPS, W_MAX_RADPS)], np.float32)
        previous, before_xy = self._gaps, self.world.robot_pose[:2]
        self.world.step(act, self._motion.step(CONTROL_PERIOD_S))
        self._integrate_odometry()
        gaps = self._gaps = self.world.gaps()
        outcome = episode_outcome(gaps.target, gaps.obstacle, gaps.wall, self.world.time_s, self.limits)
        self._pending = _PendingStep(act, previous, before_xy, outcome)
        return outcome

    @property
    def step_pending(self) -> bool:
        """An `advance` waits for its `complete_step`."""
        return self._pending is not None

    def complete_step(self):
        """The second half of `step`: observation, reward, statistics; returns what `step` returns."""
        pending = self._pending
        if pending is None:
            raise RuntimeError("complete_step() without advance()")
        self._pending = None
        act, previous, gaps, outcome = pending.action, pending.previous_gaps, self._gaps, pending.outcome
        detection, depth, label = self._sense()
        self._push_history(detection, act, depth)
        clearance = min(gaps.obstacle, gaps.wall)
        terms = reward_terms(
            RewardInputs(
                target_gap_m=gaps.target,
                previous_target_gap_m=previous.target,
                clearance_m=clearance,
                previous_clearance_m=min(previous.obstacle, previous.wall),
                target_detected=detection.detected,
                target_u=detection.u,
                obstacle_depth_m=self._obstacle_pixels(depth, label),
                outcome=outcome,
            ),
            self.reward_config,
        )
        self._update_stats(pending.before_xy, clearance, detection, act, gaps)
        self._note_obstacles_in_view()
        if outcome is Outcome.COLLISION_OBSTACLE:
            self._stats.collision = self._collision_report()
        self._outcome = outcome
        self._last_detection = detection
        terminated = outcome in (Outcome.SUCCESS, Outcome.COLLISION_OBSTACLE, Outcome.COLLISION_WALL)
        truncated = outcome is Outcome.TIMEOUT
        info = self._info(detection)
        info["reward_terms"] = terms
        if outcome is not None:
            info["outcome"] = outcome.value
            info["episode_stats"] = self._stats.summary()
        return self._observation(depth, detection), float(sum(terms.values())), terminated, truncated, info

    def step(self, action):
        self.advance(action)
        return self.complete_step()

    def render(self):
        if self.render_mode == "rgb_array":
            return self.world.render_rgb(480, 480, camera="top")
        return None

    def close(self) -> None:
        self.world.close()

    # -- internals ---------------------------------------------------------------------------------------
    def _sense(self) -> tuple[EmulatedDetection, np.ndarray, np.ndarray]:
        clean, label, visible_fraction = self.world.depth_frame(self.camera, self.depth_backend)
        depth = apply_depth_model(clean, self.camera, self.np_random)
        return self.emulate_detection(label, visible_fraction, self.np_random), depth, label

    def emulate_detection(
        self, label: np.ndarray, visible_fraction: float, rng: np.random.Generator
    ) -> EmulatedDetection:
        """The training-time detection for the current state, given this frame's label map and visibility."""
        cam_xyz, cam_yaw = self.world.camera_pose()

        def read_depth(box_px):
            return full_resolution_target_depth(box_px, DETECTOR_CAMERA, self.world.depth_rays, rng)

        seen = label_box(label, LABEL_TARGET) if 0.0 < visible_fraction < 0.95 else None
        return emulate_detection(
            self.world.target_xy, cam_xyz, cam_yaw, visible_fraction, read_depth, self.detection_model, rng,
            visible_box=None if seen is None else convert_box(seen, self.camera, DETECTOR_CAMERA),
        )

    @staticmethod
    def _obstacle_pixels(depth: np.ndarray, label: np.ndarray) -> np.ndarray:
        solid = ((label == LABEL_OBSTACLE) | (label == LABEL_WALL)) & (depth > 0)
        return depth[solid]

    def _push_history(self, detection: EmulatedDetection, action: np.ndarray, depth: np.ndarray) -> None:
        for buf in (self._target_history, self._action_history, self._mask, self._depth_history):
            buf[:-1] = buf[1:]
        row = self._target_history[-1]
        row[HIST_U], row[HIST_V], row[HIST_VISIBLE] = detection.u, detection.v, float(detection.detected)
        self._action_history[-1] = action
        self._mask[-1] = 1.0
        self._depth_history[-1] = depth_profile(depth)
        self._target_memory.update(action, detection.detected, detection.u, detection.depth_m)

    def _observation(self, depth: np.ndarray, detection: EmulatedDetection) -> dict[str, np.ndarray]:
        target = np.zeros(TARGET_FEATURES, np.float32)
        if detection.detected:
            valid = detection.depth_m is not None
            target[:] = [
                1.0,
                detection.u,
                detection.v,
                detection.width_fraction,
                detection.height_fraction,
                float(valid),
                detection.depth_m if valid else 0.0,
            ]
        return {
            "depth": depth,
            "target": target,
            "target_history": self._target_history.copy(),
            "action_history": self._action_history.copy(),
            "history_mask": self._mask.copy(),
            "depth_history": self._depth_history.copy(),
            "target_memory": self._target_memory.features(),
        }

    def _integrate_odometry(self) -> None:
        """Dead reckoning from the noisy wheel speeds, as the base driver does on the robot."""
        left, right = self.world.wheel_speeds(self.np_random)
        v = (left + right) * WHEEL_RADIUS_M / 2.0
        w = (right - left) * WHEEL_RADIUS_M / WHEEL_SEPARATION_M
        x, y, yaw = self._odometry
        mid = yaw + 0.5 * w * CONTROL_PERIOD_S
        self._odometry = np.array(
            [x + v * CONTROL_PERIOD_S * math.cos(mid), y + v * CONTROL_PERIOD_S * math.sin(mid), yaw + w * CONTROL_PERIOD_S]
        )

    def _note_obstacles_in_view(self) -> None:
        """Stamp the obstacles inside the camera's FOV now (for the collision report's `unseen_s`)."""
        seen = obstacles_in_view(self.world.robot_pose, self.world.obstacle_xy, self.scenario.obstacles.radius_m,
                                 self.camera.hfov_deg, self.camera.max_z_m)
        self._last_in_view_s[seen] = self.world.time_s

    def _collision_report(self) -> dict[str, float | None]:
        pose = self.world.robot_pose
        forward, lateral, _w = self.world.robot_twist
        c, s = math.cos(pose[2]), math.sin(pose[2])
        velocity = np.array([c * forward - s * lateral, s * forward + c * lateral])
        obstacle_vel = self._motion.vel if self._motion is not None else np.zeros((0, 2))
        return describe_collision(pose, velocity, self.world.obstacle_xy, obstacle_vel,
                                  self.world.time_s - self._last_in_view_s).as_dict()

    def _update_stats(self, before_xy, clearance, detection, act, gaps) -> None:
        s = self._stats
        s.path_length_m += float(np.hypot(*(self.world.robot_pose[:2] - before_xy)))
        s.min_clearance_m = min(s.min_clearance_m, clearance)
        s.steps += 1
        s.steps_target_in_view += int(detection.detected)
        if self.scenario.pedestrian:
            s.time_close_pedestrian_s += CONTROL_PERIOD_S * (gaps.obstacle <= PEDESTRIAN_NEAR_M)
            s.time_near_pedestrian_s += CONTROL_PERIOD_S * (gaps.obstacle <= PEDESTRIAN_FAR_M)
        s.actions.append((float(act[0]), float(act[1])))

    def _info(self, detection: EmulatedDetection) -> dict[str, Any]:
        gaps = self._gaps
        pose = self.world.robot_pose
        return {
            "target_gap_m": gaps.target,
            "obstacle_gap_m": gaps.obstacle,
            "wall_gap_m": gaps.wall,
            "elapsed_s": self.world.time_s,
            "target_in_view": detection.in_view,
            "target_visible_fraction": detection.visible_fraction,
            "robot_pose": pose,
            "odometry_pose": self._odometry.copy(),
            "target_xy": self.world.target_xy.copy(),
            "target_distance_m": gaps.target + TARGET_BASE_RADIUS_M + FOOTPRINT_RADIUS_M,
        }

    # -- privileged state (for teachers, the dashboard and tests; never part of the observation) ----------
    def episode_summary(self) -> dict[str, float]:
        """The running episode's statistics so far (for an episode someone else ends, e.g. the supervisor)."""
        return self._stats.summary()

    @property
    def odometry_pose(self) -> np.ndarray:
        """The wheel-odometry pose (x, y, yaw): what the robot believes, drift included; a copy."""
        return self._odometry.copy()

    def privileged_state(self) -> dict[str, np.ndarray]:
        return {
            "robot_pose": self.world.robot_pose,
            "robot_twist": self.world.robot_twist,
            "target_xy": self.world.target_xy.copy(),
            "obstacle_xy": self.world.obstacle_xy.copy(),
            "obstacle_vel": self._motion.vel.copy() if self._motion is not None else np.zeros((0, 2)),
            # Whether the robot's detector has seen the target in this episode (what a search-aware teacher
            # may know; the student reads it from its target memory and history).
            "target_found": np.array(self._target_memory.known or bool(self._target_history[:, HIST_VISIBLE].any())),
            # The target memory's search waypoint, in the world frame, and how long the robot has searched.
            "search_waypoint_xy": self._robot_to_world(self._target_memory.search_xy),
            "search_s": np.array(self._target_memory.search_s),
        }

    def _robot_to_world(self, point: np.ndarray) -> np.ndarray:
        x, y, yaw = self.world.robot_pose
        c, s = np.cos(yaw), np.sin(yaw)
        return np.array([x + c * point[0] - s * point[1], y + s * point[0] + c * point[1]])


def _pick_backend(requested: str) -> str:
    if requested == "auto":
        return "prism"
    if requested not in ("prism", "mujoco"):
        raise ValueError(f"depth_backend {requested!r}: expected 'auto', 'prism' or 'mujoco'")
    return requested
