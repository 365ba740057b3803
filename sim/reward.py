"""The paper's reward (section 4.3): six shaping terms plus terminal rewards.

The paper's constants were lost with its formulas; every constant here is OURS, chosen so that one step's
shaping stays within about +-1 and the terminal rewards dominate an episode. They live in `RewardConfig`,
so a training config can change them, and each term is reported separately in `info["reward_terms"]`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from safety.rules import Outcome


@dataclass(frozen=True)
class RewardConfig:
    """All reward constants (ours, not the paper's: its values are not in the text we have)."""

    step_penalty: float = -0.2
    """4.3.1 constant penalty per step; larger than the view rewards, so idling while looking at the target
    costs reward (a smaller one let TD3 settle on turning in place)."""
    distance_gain: float = 8.0
    """4.3.2 reward per metre the gap to the target shrinks."""
    view_visible: float = 0.05
    view_lost: float = -0.1
    """4.3.3 target in view (detected) vs lost."""
    centre_gain: float = 0.1
    """4.3.4 reward for centring the target: centre_gain * (1 - |u|), u in [-1, 1]."""
    obstacle_gain: float = 4.0
    obstacle_radius_m: float = 0.5
    """4.3.5 penalty per metre of approach to the nearest obstacle or wall while inside this gap."""
    risk_gain: float = 0.3
    danger_m: float = 0.4
    warning_m: float = 1.0
    """4.3.6 penalty risk_gain * N_danger / N_warning over obstacle/wall depth pixels."""
    success: float = 30.0
    collision: float = -30.0
    timeout: float = -5.0


@dataclass
class RewardInputs:
    """What the reward needs from one step; gaps are ground truth, view terms use the emulated detection."""

    target_gap_m: float
    previous_target_gap_m: float
    clearance_m: float
    previous_clearance_m: float
    target_detected: bool
    target_u: float
    obstacle_depth_m: np.ndarray
    """Depth values (metres) of the pixels that see an obstacle or a wall (floor and target excluded)."""
    outcome: Outcome | None


def reward_terms(inputs: RewardInputs, config: RewardConfig) -> dict[str, float]:
    """Each term of the reward for one step, by name; the step's reward is their sum."""
    approach = inputs.previous_clearance_m - inputs.clearance_m
    near = inputs.clearance_m < config.obstacle_radius_m
    depth = inputs.obstacle_depth_m
    warning = int(np.count_nonzero(depth < config.warning_m))
    danger = int(np.count_nonzero(depth < config.danger_m))
    terminal = 0.0
    if inputs.outcome is Outcome.SUCCESS:
        terminal = config.success
    elif inputs.outcome is not None and inputs.outcome.is_collision:
        terminal = config.collision
    elif inputs.outcome is Outcome.TIMEOUT:
        terminal = config.timeout
    return {
        "step": config.step_penalty,
        "distance": config.distance_gain * (inputs.previous_target_gap_m - inputs.target_gap_m),
        "camera_view": config.view_visible if inputs.target_detected else config.view_lost,
        "target_position": config.centre_gain * (1.0 - abs(inputs.target_u)) if inputs.target_detected else 0.0,
        "obstacle_distance": -config.obstacle_gain * max(approach, 0.0) if near else 0.0,
        "collision_risk": -config.risk_gain * danger / warning if warning else 0.0,
        "terminal": terminal,
    }


def config_table(config: RewardConfig) -> dict[str, float]:
    """The constants, for logs and checkpoints."""
    return asdict(config)
