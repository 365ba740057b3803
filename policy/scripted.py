"""A scripted baseline controller that sees only what the learned policy sees.

Turn toward the detected target and drive; stop and turn toward the freer side when the depth ahead is short;
when the target is lost, turn the way it was last seen. It is the floor every learned policy must beat, and
it makes `sanav eval` useful before any training.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.platform import V_MAX_MPS, W_MAX_RADPS
from sim.observation import HIST_U, HIST_VISIBLE, TARGET_U, TARGET_VISIBLE, TARGET_W


@dataclass(frozen=True)
class ScriptedConfig:
    """Gains and distances of the baseline (ours)."""

    turn_gain: float = 2.0
    stop_distance_m: float = 0.45
    slow_distance_m: float = 0.9
    search_turn_radps: float = 1.0
    horizon_rows: int = 3
    """Rows just above the image centre: they see obstacles at camera height, never the floor."""


class ScriptedController:
    """Reactive target-seeking with stop-and-turn obstacle avoidance."""

    name = "scripted"

    def __init__(self, config: ScriptedConfig | None = None) -> None:
        self.config = config or ScriptedConfig()

    def reset(self) -> None:
        """Stateless: everything it needs is in the observation's history."""

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        cfg = self.config
        depth = obs["depth"]
        h, w = depth.shape
        band = depth[h // 2 - cfg.horizon_rows : h // 2].copy()
        target = obs["target"]
        if target[TARGET_VISIBLE] > 0.5:
            # The cone itself is not an obstacle: blank its columns.
            centre = (target[TARGET_U] + 1.0) / 2.0 * w
            half = target[TARGET_W] * w / 2.0 + 1.0
            band[:, max(int(centre - half), 0) : int(np.ceil(centre + half))] = 0.0
        thirds = np.array_split(band, 3, axis=1)
        nearest = [float(part[part > 0].min()) if np.any(part > 0) else np.inf for part in thirds]
        left_free, ahead, right_free = nearest
        if target[TARGET_VISIBLE] > 0.5:
            u = float(target[TARGET_U])
            w_cmd = -cfg.turn_gain * u
            v_cmd = V_MAX_MPS * max(0.0, 1.0 - 1.5 * abs(u))
        else:
            history = obs["target_history"]
            seen = np.nonzero(history[:, HIST_VISIBLE] > 0.5)[0]
            last_u = float(history[seen[-1], HIST_U]) if seen.size else 1.0
            w_cmd = -np.sign(last_u or 1.0) * cfg.search_turn_radps
            v_cmd = 0.0
        if ahead < cfg.stop_distance_m:
            v_cmd = 0.0
            w_cmd = W_MAX_RADPS if left_free > right_free else -W_MAX_RADPS
        elif ahead < cfg.slow_distance_m:
            v_cmd *= (ahead - cfg.stop_distance_m) / (cfg.slow_distance_m - cfg.stop_distance_m)
            w_cmd += 0.8 if left_free > right_free else -0.8
        return np.array([np.clip(v_cmd, 0.0, V_MAX_MPS), np.clip(w_cmd, -W_MAX_RADPS, W_MAX_RADPS)], np.float32)
