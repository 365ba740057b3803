"""The observation the policy sees, in simulation and on the robot alike.

Only what the robot has: a depth image, the detector's view of the target, and the histories the SAN
needs. No odometry, no map. The policy service on the robot builds exactly this dict from the camera
and the detector, so a policy trained in `sim` runs unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from robot.platform import CAMERA_FORWARD_M, CONTROL_PERIOD_S, V_MAX_MPS, V_MIN_MPS, W_MAX_RADPS
from sim.layout import TARGET_BASE_RADIUS_M

HISTORY_LEN = 20
"""The SAN looks at the last 20 target positions and the last 20 actions (paper 3.3)."""

# Layout of obs["target"]: the current detection.
TARGET_VISIBLE, TARGET_U, TARGET_V, TARGET_W, TARGET_H, TARGET_DEPTH_VALID, TARGET_DEPTH = range(7)
TARGET_FEATURES = 7
# Layout of one row of obs["target_history"]: image-plane centre in [-1, 1] and visibility.
HIST_U, HIST_V, HIST_VISIBLE = range(3)
TARGET_HISTORY_FEATURES = 3
# One row of obs["depth_history"]: the depth frame's horizon line (`depth_profile`), ours.
PROFILE_BINS = 16
PROFILE_MAX_M = 3.0
"""Profiles are cut at 3 m: nearer is what a passing obstacle is, and the floor stays beyond it even with the
camera pitched 1 degree down (at 0 degrees it first shows in the band at 5.8 m)."""
PROFILE_BAND_ROWS = 4


@dataclass(frozen=True)
class ObservationSpec:
    """Sizes the networks are built for; a checkpoint stores it so a mismatch is caught by name."""

    depth_height: int = 48
    depth_width: int = 80
    depth_max_m: float = 8.0
    history_len: int = HISTORY_LEN


def observation_space(spec: ObservationSpec) -> gym.spaces.Dict:
    """Gymnasium space of the observation dict.

    - depth: z-depth in metres, 0 where the camera has no data (holes, nearer than MinZ, beyond range).
    - target: [visible, u, v, box_w, box_h, depth_valid, depth_m] with u, v in [-1, 1] (image centre 0),
      box size as a fraction of the image, depth in metres (0 when not valid).
    - target_history: the last `history_len` rows of [u, v, visible], oldest first.
    - action_history: the last `history_len` actions [v m/s, w rad/s], oldest first.
    - history_mask: 1 for history rows that happened in this episode, 0 for padding at its start.
    - depth_history: the last `history_len` depth profiles (`depth_profile`), oldest first; only networks
      built with a depth memory read it.
    - target_memory: where the target was last seen, in the present robot frame (`TargetMemory.features`);
      only networks built with a target memory read it.
    """
    n = spec.history_len
    return gym.spaces.Dict(
        {
            "depth": gym.spaces.Box(0.0, spec.depth_max_m, (spec.depth_height, spec.depth_width), np.float32),
            "target": gym.spaces.Box(
                np.array([0, -1, -1, 0, 0, 0, 0], np.float32),
                np.array([1, 1, 1, 1, 1, 1, spec.depth_max_m], np.float32),
                dtype=np.float32,
            ),
            "target_history": gym.spaces.Box(
                np.tile(np.array([-1, -1, 0], np.float32), (n, 1)),
                np.ones((n, TARGET_HISTORY_FEATURES), np.float32),
                dtype=np.float32,
            ),
            "action_history": gym.spaces.Box(
                np.tile(np.array([V_MIN_MPS, -W_MAX_RADPS], np.float32), (n, 1)),
                np.tile(np.array([V_MAX_MPS, W_MAX_RADPS], np.float32), (n, 1)),
                dtype=np.float32,
            ),
            "history_mask": gym.spaces.Box(0.0, 1.0, (n,), np.float32),
            "depth_history": gym.spaces.Box(0.0, 1.0, (n, PROFILE_BINS), np.float32),
            "target_memory": gym.spaces.Box(np.array([0, -TARGET_MEMORY_BOUND, -TARGET_MEMORY_BOUND, 0], np.float32),
                                            np.array([1, TARGET_MEMORY_BOUND, TARGET_MEMORY_BOUND, 1], np.float32),
                                            dtype=np.float32),
        }
    )


def depth_profile(depth: np.ndarray) -> np.ndarray:
    """The policy's depth image -> (PROFILE_BINS,) nearness along the horizon: 1 - range / 3 m, in [0, 1].

    A laser-scan line (as depthimage_to_laserscan makes one): the nearest valid reading in the
    `PROFILE_BAND_ROWS` rows around the optical axis, per column, min-pooled to `PROFILE_BINS` sectors, as
    nearness, so open space is 0 and only what is near moves the network (a range, 1.0 almost everywhere,
    entered the embedding as a bias and the student barely used it). The camera looks level from 0.20 m, so
    every obstacle of the scenarios (0.24 m cylinders, walls, pedestrians) crosses those rows and the floor
    does not. Kept over 20 steps it is the SAN's memory of what the camera saw: an obstacle beside the robot
    has left the view, and a student without it collides with what the FOV-limited teacher, which remembers
    what it saw for 1.5 s, avoids.
    """
    height, width = depth.shape
    top = height // 2 - PROFILE_BAND_ROWS // 2
    band = np.asarray(depth[top : top + PROFILE_BAND_ROWS], np.float32)
    nearest = np.where(band > 0.0, band, np.float32(PROFILE_MAX_M)).min(axis=0)
    sectors = nearest[: width - width % PROFILE_BINS].reshape(PROFILE_BINS, -1).min(axis=1)
    return np.float32(1.0) - np.minimum(sectors, np.float32(PROFILE_MAX_M)) / np.float32(PROFILE_MAX_M)


def action_space() -> gym.spaces.Box:
    """v in [0, 0.55] m/s, w in [-1.5, 1.5] rad/s (paper 4.2)."""
    return gym.spaces.Box(
        np.array([V_MIN_MPS, -W_MAX_RADPS], np.float32),
        np.array([V_MAX_MPS, W_MAX_RADPS], np.float32),
        dtype=np.float32,
    )


# obs["target_memory"] (ours): where the target was last seen, carried into the present robot frame.
TARGET_MEMORY_FEATURES = 4
TARGET_MEMORY_SCALE_M = 5.0
"""Positions enter the features divided by this (the arenas are 5 to 9.5 m across)."""
TARGET_MEMORY_BOUND = 8.0
"""Feature bound of the positions (40 m: more than 30 s at full speed from the far corner of a room)."""
DETECTOR_HFOV_DEG = 69.4
"""Horizontal field of view of the image the detector's u is measured in (the D435 colour stream, as the
sim's `DETECTOR_CAMERA`)."""
TARGET_MEMORY_AGE_S = 10.0
"""Ages enter as a fraction of this, capped at 1."""
SEARCH_WAYPOINT_M = 7.0
"""Until the target is first seen, the memory carries a search waypoint this far ahead of the start pose."""


class TargetMemory:
    """Where the target stands in the robot's present frame, from its last sighting and the robot's own actions.

    The SAN's histories span 2 s. A student that lost the target for longer no longer knew where it was,
    while the teacher always does (in a throw-away analysis of an egocentric student, a third of its
    dynamic12 steps had not seen the target for 2 s, most of them before its first sighting, which the
    searching teacher answers, `TeacherConfig.search_until_found`). The target stands
    still, so its last sighting, carried by dead reckoning over the commands since, says where it is now,
    as well as the commands say where the robot went. The env and the robot's `ObservationBuilder` run this
    same code. `update` takes the action applied before this frame, as the histories pair them.

    Until the first sighting it carries a search waypoint instead, `SEARCH_WAYPOINT_M` ahead of the start
    pose, and the time searched: all a searching teacher (`TeacherConfig.search_mode`) goes by, so the
    student can know it too. In a room the target stands behind pedestrians at the far end, and turning on
    the spot never finds it.
    """

    def __init__(self, hfov_deg: float = DETECTOR_HFOV_DEG) -> None:
        self.tan_half_fov = math.tan(math.radians(hfov_deg) / 2.0)
        self.reset()

    def reset(self) -> None:
        self.known = False
        self.xy = np.zeros(2)  # robot frame: x forward, y left, metres
        self.age_s = 0.0
        # Before the first sighting: where to search (ahead of the start pose) and for how long it has searched.
        self.search_xy = np.array([SEARCH_WAYPOINT_M, 0.0])
        self.search_s = 0.0

    def update(self, action: np.ndarray, visible: bool, u: float, depth_m: float | None,
               period_s: float = CONTROL_PERIOD_S) -> None:
        """Carry the points through one period of `action` (exact unicycle arc), then take a sighting with depth."""
        if self.known:
            self.xy = carried(self.xy, action, period_s)
            self.age_s += period_s
        else:
            self.search_xy = carried(self.search_xy, action, period_s)
            self.search_s += period_s
        if visible and depth_m is not None and depth_m > 0.0:
            lateral = -u * self.tan_half_fov * depth_m  # image u grows to the right; y is to the left
            centre = np.array([depth_m, lateral])
            # Depth is read on the cone's near face; its centre is a base radius further along the ray.
            centre = centre + TARGET_BASE_RADIUS_M * centre / max(float(np.hypot(*centre)), 1e-6)
            self.xy = centre + np.array([CAMERA_FORWARD_M, 0.0])
            self.known = True
            self.age_s = 0.0

    def features(self) -> np.ndarray:
        """[known, x / 5 m, y / 5 m, age / 10 s capped at 1]; until the target was first seen, [0, the search
        waypoint's x / 5 m and y / 5 m, the time searched / 10 s capped at 1]."""
        if not self.known:
            x, y = np.clip(self.search_xy / TARGET_MEMORY_SCALE_M, -TARGET_MEMORY_BOUND, TARGET_MEMORY_BOUND)
            return np.array([0.0, x, y, min(self.search_s / TARGET_MEMORY_AGE_S, 1.0)], np.float32)
        x, y = np.clip(self.xy / TARGET_MEMORY_SCALE_M, -TARGET_MEMORY_BOUND, TARGET_MEMORY_BOUND)
        return np.array([1.0, x, y, min(self.age_s / TARGET_MEMORY_AGE_S, 1.0)], np.float32)


def carried(point: np.ndarray, action: np.ndarray, period_s: float) -> np.ndarray:
    """A world-fixed point in the robot frame after the robot drove `action` for `period_s` (exact unicycle arc)."""
    v, w = float(action[0]), float(action[1])
    turn = w * period_s
    # The robot's displacement in its old frame, along the chord of its arc.
    chord = v * period_s if abs(turn) < 1e-9 else 2.0 * v / w * math.sin(turn / 2.0)
    moved = np.array([chord * math.cos(turn / 2.0), chord * math.sin(turn / 2.0)])
    c, s = math.cos(turn), math.sin(turn)
    rel = point - moved
    return np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]])
