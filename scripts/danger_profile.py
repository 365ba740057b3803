"""The danger gauge (policy/danger.py) along a policy's episodes: how often, and how long before a crash, the
robot is cornered.

    python scripts/danger_profile.py --policy policy/shipped/san_td3.pt --scenario dynamic8 --episodes 200

Prints the mean danger per step over all episodes and over those that succeed, the share of successes that
pass a near miss, the danger summed over an episode, and the mean danger at each of the last ten steps
before a crash. `--json` keeps every step's escape gap.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def profile(policy: str, scenario: str, episodes: int, seed: int) -> list[dict]:
    """Each episode's outcome and the gauge's escape gap at every step (before the step's command)."""
    import torch

    torch.set_num_threads(1)
    from policy.checkpoint import load_controller
    from policy.danger import DangerGauge
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario=scenario)
    controller = load_controller(policy)
    rows = []
    for index in range(episodes):
        obs, _info = env.reset(seed=seed + index)
        controller.reset()
        gauge = DangerGauge(env.scenario.obstacles.radius_m, env.world.walls)
        gaps = []
        while True:
            gaps.append(gauge.escape_gap(env.privileged_state()))
            obs, _reward, terminated, truncated, info = env.step(controller.act(obs))
            if terminated or truncated:
                break
        rows.append({"episode": index, "outcome": info["outcome"], "escape_gap_m": gaps})
    env.close()
    return rows


def summary(rows: list[dict], margin_m: float) -> dict:
    from policy.danger import danger_of

    def danger(row: dict) -> np.ndarray:
        return danger_of(row["escape_gap_m"], margin_m)

    wins = [row for row in rows if row["outcome"] == "success"]
    crashes = [row for row in rows if row["outcome"].startswith("collision")]
    last = [np.pad(danger(row), (10, 0))[-10:] for row in crashes]
    return {
        "episodes": len(rows), "success": len(wins) / max(len(rows), 1),
        "mean_danger_per_step": float(np.concatenate([danger(r) for r in rows]).mean()) if rows else None,
        "successes_mean_danger_per_step": float(np.mean([danger(r).mean() for r in wins])) if wins else None,
        "successes_with_a_near_miss": float(np.mean([danger(r).max() > 0 for r in wins])) if wins else None,
        "success_danger_sum": float(np.mean([danger(r).sum() for r in wins])) if wins else None,
        "crash_danger_sum": float(np.mean([danger(r).sum() for r in crashes])) if crashes else None,
        "crash_last_ten_steps": np.round(np.mean(last, axis=0), 2).tolist() if crashes else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="policy/shipped/san_td3.pt")
    parser.add_argument("--scenario", default="dynamic8")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="Write every episode's escape gaps here.")
    args = parser.parse_args()
    from policy.danger import DangerConfig

    rows = profile(args.policy, args.scenario, args.episodes, args.seed)
    result = summary(rows, DangerConfig().margin_m)
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"summary": result, "episodes": rows}))


if __name__ == "__main__":
    main()
