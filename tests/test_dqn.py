"""The DQN + SAN ablation: its action set, the double-DQN target, what an update trains, acting, checkpoints."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from policy.dqn import DISCRETE_ACTIONS, DQNAgent, DQNConfig, action_indices
from policy.networks import NetworkConfig
from policy.td3 import ACTION_HIGH, ACTION_LOW, batch_to_tensors, synthetic_buffer


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """One intra-op thread: on a shared 2-core machine a second OpenMP thread mostly waits for a busy core."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def buffer():
    buffer = synthetic_buffer(steps=300, seed=2)
    # Store actions from the discrete set, as a DQN agent's own experience would be.
    stored = buffer.action.reshape(-1, 2)
    stored[:] = DISCRETE_ACTIONS[np.random.default_rng(0).integers(0, len(DISCRETE_ACTIONS), len(stored))]
    return buffer


def snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {name: p.detach().clone() for name, p in module.named_parameters()}


def test_discrete_action_set_spans_the_box() -> None:
    assert DISCRETE_ACTIONS.shape == (35, 2)
    assert len({tuple(a) for a in DISCRETE_ACTIONS.tolist()}) == 35
    np.testing.assert_array_equal(DISCRETE_ACTIONS.min(axis=0), ACTION_LOW)
    np.testing.assert_array_equal(DISCRETE_ACTIONS.max(axis=0), ACTION_HIGH)
    assert np.all(np.isclose(DISCRETE_ACTIONS, [0.0, 0.0]), axis=1).any()  # stop
    assert np.all(np.isclose(DISCRETE_ACTIONS, [0.55, 0.0]), axis=1).any()  # full speed straight ahead
    np.testing.assert_array_equal(action_indices(DISCRETE_ACTIONS).numpy(), np.arange(35))
    assert action_indices(np.array([[0.30, 0.4]], np.float32)).item() == 2 * 7 + 4  # nearest: (0.275, 0.5)


def test_double_dqn_target_by_hand(buffer) -> None:
    """y = r + discount * Q_target(s', argmax_a Q_online(s', a)), not the max of Q_target."""
    agent = DQNAgent()
    noise = torch.Generator().manual_seed(0)
    with torch.no_grad():  # the target head now disagrees with the online head everywhere
        for p in agent.q_head_target.parameters():
            p.add_(torch.randn(p.shape, generator=noise) * 0.5)
    batch = buffer.sample(32)
    data = batch_to_tensors(batch)
    with torch.no_grad():
        best = agent.q_head(agent.encoder(data["next_obs"])).argmax(1, keepdim=True)
        target_values = agent.q_head_target(agent.encoder_target(data["next_obs"]))
    double = data["reward"] + data["discount"] * target_values.gather(1, best).squeeze(1)
    vanilla = data["reward"] + data["discount"] * target_values.max(1).values
    assert abs(float(double.mean()) - float(vanilla.mean())) > 1e-3
    assert agent.update(batch)["target_q"] == pytest.approx(float(double.mean()), rel=1e-5, abs=1e-6)


def test_update_trains_q_head_cnn_and_san_and_moves_targets(buffer) -> None:
    agent = DQNAgent()
    encoder, head = snapshot(agent.encoder), snapshot(agent.q_head)
    encoder_target = snapshot(agent.encoder_target)
    stats = agent.update(buffer.sample(32))
    assert np.isfinite(stats["q_loss"])
    moved = {n for n, p in agent.encoder.named_parameters() if not torch.equal(encoder[n], p.detach())}
    assert any(n.startswith("cnn.") for n in moved) and any(n.startswith("san.") for n in moved)
    assert all(not torch.equal(head[n], p.detach()) for n, p in agent.q_head.named_parameters())
    tau = agent.config.tau
    online = dict(agent.encoder.named_parameters())
    for name, p in agent.encoder_target.named_parameters():
        torch.testing.assert_close(p, (1 - tau) * encoder_target[name] + tau * online[name].detach())


def test_act_picks_from_the_set_greedy_or_epsilon(buffer) -> None:
    agent = DQNAgent()
    obs = buffer.sample(64, augment=False)["obs"]
    greedy = agent.act(obs)
    assert greedy.shape == (64, 2)
    assert set(action_indices(greedy).tolist()) <= set(range(35))
    np.testing.assert_array_equal(greedy, DISCRETE_ACTIONS[agent.q_values(obs).argmax(axis=1)])
    random_actions = agent.act(obs, 1.0)
    assert len({tuple(a) for a in random_actions.tolist()}) > 10
    single, attention = agent.act({k: v[0] for k, v in obs.items()}, 0.0, return_attention=True)
    assert single.shape == (2,) and attention.shape == (20,)


def test_state_dict_round_trip(buffer) -> None:
    agent = DQNAgent()
    for _ in range(2):
        agent.update(buffer.sample(16))
    blob = io.BytesIO()
    torch.save(agent.state_dict(), blob)
    blob.seek(0)
    restored = DQNAgent(DQNConfig(seed=7))
    restored.load_state_dict(torch.load(blob, weights_only=True))
    obs = buffer.sample(8, augment=False)["obs"]
    np.testing.assert_array_equal(restored.q_values(obs), agent.q_values(obs))
    np.testing.assert_array_equal(restored.act(obs, 0.5), agent.act(obs, 0.5))
    batch = buffer.sample(16)
    assert restored.update(batch) == agent.update(batch)


def test_dqn_without_san_also_works(buffer) -> None:
    agent = DQNAgent(DQNConfig(network=NetworkConfig(use_san=False)))
    assert agent.encoder.san is None
    assert np.isfinite(agent.update(buffer.sample(8))["q_loss"])
