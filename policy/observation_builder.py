"""The policy's observation built from live frames and detections, exactly as the simulator builds it.

`sim.env.CrowdNavEnv` keeps the SAN's histories inside the environment; on the robot nobody does that for us,
so this module replicates it as a pure class (no I/O, no clocks) that the policy service drives once per
control tick. A test feeds it the env's own detections and actions and checks the observations come out
bit-identical, so a policy trained in `sim` sees the same inputs on the robot.

The env's history rule, replicated here: every step shifts the histories by one row; the newest target row
is the current detection and the action row paired with it is the action applied just *before* that frame
(zeros for the first frame of an episode); the mask marks rows that belong to this episode.

`policy_depth` turns a camera depth frame into the policy's 48 x 80 image: the training camera has the
colour stream's 69.4 deg HFOV at a 5:3 aspect, so a 4:3 frame aligned to colour is cropped to its central
rows (a wider one is padded with "no data"), readings outside the camera's trusted band become holes, and
the rest is min-pooled (`policy.cnn.min_pool_depth`, which keeps thin obstacles and ignores holes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from policy.cnn import min_pool_depth
from robot.platform import V_MAX_MPS, V_MIN_MPS, W_MAX_RADPS
from sim.observation import (
    DETECTOR_HFOV_DEG,
    HIST_U,
    HIST_V,
    HIST_VISIBLE,
    HISTORY_LEN,
    PROFILE_BINS,
    TARGET_FEATURES,
    TARGET_HISTORY_FEATURES,
    ObservationSpec,
    TargetMemory,
    depth_profile,
)

Observation = dict[str, np.ndarray]


@dataclass(frozen=True)
class TargetReading:
    """One frame's view of the target in the policy's units (sim/observation.py).

    `u`, `v` in [-1, 1] with 0 at the image centre, `w`, `h` as fractions of the detector's image, `depth_m`
    None when the depth camera had no valid reading at the box.
    """

    visible: bool
    u: float = 0.0
    v: float = 0.0
    w: float = 0.0
    h: float = 0.0
    depth_m: float | None = None

    @staticmethod
    def missing() -> TargetReading:
        return TargetReading(False)

    def features(self) -> np.ndarray:
        """obs["target"]: [visible, u, v, w, h, depth_valid, depth_m], all zeros when not visible."""
        target = np.zeros(TARGET_FEATURES, np.float32)
        if self.visible:
            valid = self.depth_m is not None
            target[:] = [1.0, self.u, self.v, self.w, self.h, float(valid), self.depth_m if valid else 0.0]
        return target


def clip_action(action: np.ndarray) -> np.ndarray:
    """The action as the env applies it: float32, NaN/inf -> zeros, clipped to the action limits."""
    act = np.asarray(action, dtype=np.float32).reshape(2)
    if not np.all(np.isfinite(act)):
        act = np.zeros(2, np.float32)
    return np.array([np.clip(act[0], V_MIN_MPS, V_MAX_MPS), np.clip(act[1], -W_MAX_RADPS, W_MAX_RADPS)], np.float32)


class ObservationBuilder:
    """The SAN's target and action histories, kept across control ticks of one episode.

    Per tick: `observe(depth, reading)` pushes the reading with the pending action and returns the
    observation; then `record_action(action)` stores the action about to be applied, which is paired with the
    next tick's reading. `reset()` at an episode start.
    """

    def __init__(self, history_len: int = HISTORY_LEN, detector_hfov_deg: float = DETECTOR_HFOV_DEG) -> None:
        if history_len < 1:
            raise ValueError(f"history_len must be >= 1, got {history_len}")
        self.history_len = history_len
        self._target_history = np.zeros((history_len, TARGET_HISTORY_FEATURES), np.float32)
        self._action_history = np.zeros((history_len, 2), np.float32)
        self._mask = np.zeros(history_len, np.float32)
        self._depth_history = np.zeros((history_len, PROFILE_BINS), np.float32)
        self._target_memory = TargetMemory(detector_hfov_deg)
        self._pending_action = np.zeros(2, np.float32)
        self.steps = 0
        """Readings pushed since the last reset."""

    def reset(self) -> None:
        """A new episode: empty histories, and the first frame is paired with a zero action (as in the env)."""
        self._target_history[:] = 0.0
        self._action_history[:] = 0.0
        self._mask[:] = 0.0
        self._depth_history[:] = 0.0
        self._target_memory.reset()
        self._pending_action[:] = 0.0
        self.steps = 0

    def push(self, reading: TargetReading, action: np.ndarray, depth: np.ndarray | None = None) -> None:
        """Shift the histories and append one (reading, action applied before it, depth profile) row.

        `depth` is the policy's depth image of this tick; without it the profile row says "nothing near" (0)."""
        for buffer in (self._target_history, self._action_history, self._mask, self._depth_history):
            buffer[:-1] = buffer[1:]
        row = self._target_history[-1]
        # The env writes u, v of a missed detection as its zeros; a TargetReading.missing() has them at 0 too.
        u, v = (reading.u, reading.v) if reading.visible else (0.0, 0.0)
        row[HIST_U], row[HIST_V], row[HIST_VISIBLE] = u, v, float(reading.visible)
        self._action_history[-1] = action
        self._mask[-1] = 1.0
        self._depth_history[-1] = 0.0 if depth is None else depth_profile(depth)
        self._target_memory.update(action, reading.visible, reading.u, reading.depth_m)
        self.steps += 1

    def record_action(self, action: np.ndarray) -> np.ndarray:
        """Store the action about to be applied (clipped as the env clips it); returns the stored action."""
        self._pending_action = clip_action(action)
        return self._pending_action.copy()

    def observe(self, depth: np.ndarray, reading: TargetReading) -> Observation:
        """Push this tick's reading (paired with the pending action) and return the observation."""
        self.push(reading, self._pending_action, depth)
        return self.observation(depth, reading)

    def observation(self, depth: np.ndarray, reading: TargetReading) -> Observation:
        """The observation for the current histories (copies: the caller may keep it)."""
        return {
            "depth": depth,
            "target": reading.features(),
            "target_history": self._target_history.copy(),
            "action_history": self._action_history.copy(),
            "history_mask": self._mask.copy(),
            "depth_history": self._depth_history.copy(),
            "target_memory": self._target_memory.features(),
        }


def policy_depth(
    depth_m: np.ndarray,
    spec: ObservationSpec | None = None,
    min_z_m: float = 0.17,
    max_z_m: float | None = None,
) -> np.ndarray:
    """A depth frame (metres, 0 = no data, same HFOV as the training camera) -> the policy's depth image.

    The frame is cut (or padded with holes) to the training aspect around its centre, readings outside
    [min_z_m, max_z_m] (default: the spec's depth range) become 0 as in the simulator's D435 model, and the
    result is min-pooled to (spec.depth_height, spec.depth_width).
    """
    spec = spec or ObservationSpec()
    max_z_m = spec.depth_max_m if max_z_m is None else max_z_m
    depth = np.asarray(depth_m, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"expected an (H, W) depth frame, got shape {depth.shape}")
    height, width = depth.shape
    rows_needed = round(width * spec.depth_height / spec.depth_width)
    if height > rows_needed:
        top = (height - rows_needed) // 2
        depth = depth[top : top + rows_needed]
    elif height < rows_needed:
        padded = np.zeros((rows_needed, width), np.float32)
        top = (rows_needed - height) // 2
        padded[top : top + height] = depth
        depth = padded
    return min_pool_depth(depth, (spec.depth_height, spec.depth_width), valid_range=(min_z_m, max_z_m))
