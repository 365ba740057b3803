"""The observation the policy sees, in simulation and on the robot alike.

Only what the robot has: a depth image, the detector's view of the target, and the histories the SAN
needs. No odometry, no map. The policy service on the robot builds exactly this dict from the camera
and the detector, so a policy trained in `sim` runs unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from robot.platform import V_MAX_MPS, V_MIN_MPS, W_MAX_RADPS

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
