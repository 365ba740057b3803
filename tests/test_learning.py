"""A real learning test: SAN-TD3 trained for under 3 minutes beats its untrained self on fixed seeds."""

import numpy as np
import pytest
import torch

from policy.checkpoint import AgentController, load_agent
from policy.evaluation import run_episode
from policy.trainer import TrainConfig, Trainer, make_agent
from sim.env import CrowdNavEnv

SEEDS = range(50_000, 50_040)


def success_rate(agent) -> float:
    env = CrowdNavEnv(scenario="easy_ahead")
    outcomes = [run_episode(env, AgentController(agent), i, seed).outcome for i, seed in enumerate(SEEDS)]
    return float(np.mean([o == "success" for o in outcomes]))


@pytest.mark.slow
def test_td3_san_learns_to_reach_a_target_ahead(tmp_path):
    config = TrainConfig(
        scenario="easy_ahead", algo="san-td3", seed=1, total_steps=20_000, hours=2.4 / 60, learning_starts=400,
        updates_per_step=1.0, eval_every_episodes=3, eval_episodes=8, curriculum=False, save_buffer=False,
        num_threads=1, checkpoint_every_steps=10_000_000,
    )
    torch.manual_seed(0)
    untrained = success_rate(make_agent(config, CrowdNavEnv(scenario="easy_ahead").spec_obs))
    trainer = Trainer(config, tmp_path)
    result = trainer.run(progress=False)
    # The trainer keeps the policy that did best on its own evaluation seeds (10,000+); judge that one on
    # held-out seeds, as a user would ship it.
    _algo, best = load_agent(tmp_path / "best_policy.pt")
    trained = success_rate(best)
    print(f"untrained {untrained:.2f} -> trained {trained:.2f} after {result}")
    assert result["updates"] > 500
    assert trained >= 0.6 and trained >= untrained + 0.2, (untrained, trained)
