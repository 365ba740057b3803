"""The 15 cm success estimate against MuJoCo ground truth, over many approaches (`sanav bench safety`).

The supervisor's core runs in-process beside `CrowdNavEnv`, on the simulator's clock, fed what the robot
would feed it: the ultrasonic range, the (emulated) detection with its target depth, wheel odometry and the
policy's command. A scripted controller drives toward the cone. The env is given a success gap of 0 so that
the episode goes on until the supervisor decides, and at each step the estimator's target gap is compared
with the true gap; at the supervisor's SUCCEEDED the true gap tells whether that verdict was right.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import replace

import numpy as np

from policy.scripted import ScriptedController
from robot.platform import CONTROL_PERIOD_S
from safety.rules import DEFAULT_LIMITS
from safety.supervisor import SafetyState, SafetySupervisor
from sim.env import CrowdNavEnv
from sim.observation import TARGET_DEPTH, TARGET_DEPTH_VALID, TARGET_U, TARGET_VISIBLE


def evaluate_success_estimator(episodes: int = 100, seed: int = 0, scenario: str = "easy_ahead") -> dict:
    """Estimator error (estimate - truth) when the true gap is under 0.5 m, and the gap at SUCCEEDED."""
    limits = replace(DEFAULT_LIMITS, success_gap_m=-1.0)  # the env never declares success itself
    env = CrowdNavEnv(scenario=scenario, limits=limits)
    controller = ScriptedController()
    errors: list[float] = []
    gaps_at_success: list[float] = []
    outcomes: dict[str, int] = {}
    for index in range(episodes):
        obs, info = env.reset(seed=seed + index)
        supervisor = SafetySupervisor()
        now = 0.0
        x0, y0, yaw0 = info["odometry_pose"]
        supervisor.on_odometry_pose(now, x0, y0, yaw0)
        supervisor.on_range(now, env.world.ultrasonic_range(env.np_random))
        supervisor.on_camera_frame(now)
        supervisor.request_start(now)
        verdict = None
        for _step in range(int(DEFAULT_LIMITS.timeout_s / CONTROL_PERIOD_S) + 5):
            target = obs["target"]
            supervisor.on_camera_frame(now)
            depth = float(target[TARGET_DEPTH]) if target[TARGET_DEPTH_VALID] > 0.5 else 0.0
            supervisor.on_target(now, bool(target[TARGET_VISIBLE] > 0.5), float(target[TARGET_U]), depth)
            action = controller.act(obs)
            supervisor.on_policy_command(now, float(action[0]), float(action[1]))
            # Tick at 50 Hz within the control period; the command of the first tick drives the world.
            result = supervisor.tick(now)
            for k in range(1, 5):
                supervisor.tick(now + k * CONTROL_PERIOD_S / 5)
            if result.target.gap_m is not None and info["target_gap_m"] < 0.5:
                errors.append(result.target.gap_m - info["target_gap_m"])
            if result.state.is_terminal:
                verdict = result.state
                if verdict is SafetyState.SUCCEEDED:
                    gaps_at_success.append(info["target_gap_m"])
                break
            command = np.array([result.command.v_mps, result.command.w_radps], np.float32)
            obs, _r, terminated, truncated, info = env.step(command)
            now += CONTROL_PERIOD_S
            x, y, yaw = info["odometry_pose"]
            supervisor.on_odometry_pose(now, x, y, yaw)
            supervisor.on_range(now, env.world.ultrasonic_range(env.np_random))
            if terminated or truncated:
                verdict = info.get("outcome", "ended")
                break
        key = str(verdict.value if isinstance(verdict, SafetyState) else verdict)
        outcomes[key] = outcomes.get(key, 0) + 1
    abs_err = [abs(e) for e in errors]
    right = [g for g in gaps_at_success if g <= DEFAULT_LIMITS.success_gap_m + 0.02]

    def q(values: list[float], p: float) -> float | None:
        return float(np.quantile(values, p)) if values else None

    return {
        "episodes": episodes,
        "scenario": scenario,
        "outcomes": outcomes,
        "estimate_samples": len(errors),
        "estimate_error_mean_m": statistics.fmean(errors) if errors else None,
        "estimate_error_std_m": statistics.pstdev(errors) if len(errors) > 1 else None,
        "estimate_abs_error_p95_m": q(abs_err, 0.95),
        "true_gap_at_succeeded_mean_m": statistics.fmean(gaps_at_success) if gaps_at_success else None,
        "true_gap_at_succeeded_min_m": min(gaps_at_success) if gaps_at_success else None,
        "true_gap_at_succeeded_max_m": max(gaps_at_success) if gaps_at_success else None,
        "succeeded_within_17cm_fraction": len(right) / len(gaps_at_success) if gaps_at_success else math.nan,
    }
