"""SAN-TD3: what each part of an update trains, target maths, smoothing, action bounds, checkpoints."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from policy.networks import ActionScaler, Encoder, NetworkConfig, TwinCritic, obs_to_tensors
from policy.td3 import (
    ACTION_HIGH,
    ACTION_LOW,
    TD3Agent,
    TD3Config,
    batch_to_tensors,
    bench_td3_updates,
    soft_update,
    synthetic_buffer,
)
from sim.observation import ObservationSpec, observation_space


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """One intra-op thread: on a shared 2-core machine a second OpenMP thread mostly waits for a busy core."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def buffer():
    return synthetic_buffer(steps=300, seed=1)


def snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {name: p.detach().clone() for name, p in module.named_parameters()}


def changed(before: dict[str, torch.Tensor], module: torch.nn.Module) -> set[str]:
    return {name for name, p in module.named_parameters() if not torch.equal(before[name], p.detach())}


def sampled_obs(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    space = observation_space(ObservationSpec())
    space.seed(seed)
    samples = [space.sample() for _ in range(n)]
    return {key: np.stack([s[key] for s in samples]) for key in samples[0]}


def test_critic_update_trains_critic_cnn_and_san_not_the_actor(buffer) -> None:
    agent = TD3Agent()
    critic, encoder, actor = snapshot(agent.critic), snapshot(agent.encoder), snapshot(agent.actor)
    stats = agent.update(buffer.sample(32))  # update 1 of policy_delay 2: critic only
    assert "actor_loss" not in stats and np.isfinite(stats["critic_loss"])
    assert changed(critic, agent.critic) == set(critic)
    moved = changed(encoder, agent.encoder)
    assert any(name.startswith("cnn.") for name in moved)
    assert any(name.startswith("san.") for name in moved)
    assert moved == set(encoder)  # every CNN and SAN parameter gets the critic's gradient
    assert not changed(actor, agent.actor)


def test_actor_update_changes_only_the_actor(buffer) -> None:
    agent = TD3Agent()
    data = batch_to_tensors(buffer.sample(32))
    features = agent.encoder(data["obs"])
    encoder, critic, actor = snapshot(agent.encoder), snapshot(agent.critic), snapshot(agent.actor)
    stats = agent.actor_update(features.detach())
    assert np.isfinite(stats["actor_loss"])
    assert changed(actor, agent.actor) == set(actor)
    assert not changed(encoder, agent.encoder)
    assert not changed(critic, agent.critic)
    assert all(p.grad is None for p in agent.encoder.parameters())
    assert all(p.grad is None for p in agent.critic.parameters())


def test_delayed_actor_and_targets(buffer) -> None:
    agent = TD3Agent(TD3Config(policy_delay=2))
    actor_target = snapshot(agent.actor_target)
    agent.update(buffer.sample(16))
    assert not changed(actor_target, agent.actor_target)
    encoder_target_before = snapshot(agent.encoder_target)
    stats = agent.update(buffer.sample(16))
    assert "actor_loss" in stats
    tau = agent.config.tau
    for name, p in agent.encoder_target.named_parameters():
        online = dict(agent.encoder.named_parameters())[name].detach()
        torch.testing.assert_close(p, (1 - tau) * encoder_target_before[name] + tau * online)


def test_fine_tuning_switches_hold_the_encoder_and_the_actor(buffer) -> None:
    """train_encoder=False: only the critic heads learn (encoder and its target untouched); with
    train_actor=False as well (critic warm-up) the delayed step moves the critics' targets, nothing else."""
    agent = TD3Agent(TD3Config(policy_delay=1))
    encoder, encoder_target, actor = snapshot(agent.encoder), snapshot(agent.encoder_target), snapshot(agent.actor)
    critic, critic_target = snapshot(agent.critic), snapshot(agent.critic_target)
    stats = agent.update(buffer.sample(32), train_encoder=False, train_actor=False)
    assert "actor_loss" not in stats
    assert changed(critic, agent.critic) == set(critic) and changed(critic_target, agent.critic_target)
    assert not changed(encoder, agent.encoder) and not changed(encoder_target, agent.encoder_target)
    assert not changed(actor, agent.actor)
    assert all(p.grad is None for p in agent.encoder.parameters())
    stats = agent.update(buffer.sample(32), train_encoder=False)
    assert "actor_loss" in stats and changed(actor, agent.actor) == set(actor)
    assert not changed(encoder, agent.encoder) and not changed(encoder_target, agent.encoder_target)


def test_anchored_actor_loss_is_normalised_q_plus_the_pull_to_the_anchor(buffer) -> None:
    """Hand-computed: -Q1 / mean|Q1| + w * MSE(actor, anchor); the anchor itself never moves."""
    agent = TD3Agent()
    start = TD3Agent(TD3Config(seed=7))
    agent.set_anchor(start.actor, 0.5)
    features = agent.encoder(batch_to_tensors(buffer.sample(16))["obs"]).detach()
    with torch.no_grad():
        action = agent.actor(features)
        q = agent.critic.q1(features, action)
        expected = -q.mean() / q.abs().mean() + 0.5 * ((action - start.actor(features)) ** 2).mean()
    anchor_before = snapshot(agent.anchor)
    stats = agent.actor_update(features)
    assert stats["actor_loss"] == pytest.approx(float(expected), rel=1e-5)
    assert not changed(anchor_before, agent.anchor)
    assert all(not p.requires_grad for p in agent.anchor.parameters())


def test_soft_update_math() -> None:
    target, online = TwinCritic(4, 8), TwinCritic(4, 8)
    before = snapshot(target)
    soft_update(target, online, 0.25)
    for name, p in target.named_parameters():
        expected = 0.75 * before[name] + 0.25 * dict(online.named_parameters())[name].detach()
        torch.testing.assert_close(p, expected)


def test_target_policy_smoothing_noise_is_clipped() -> None:
    agent = TD3Agent(TD3Config(policy_noise=10.0, noise_clip=0.5))
    features = torch.randn(4096, agent.encoder.out_features)
    with torch.no_grad():
        clean = agent.actor_target(features)
        smoothed = agent.smoothed_target_action(features)
    offset = (smoothed - clean).abs()
    inside = smoothed.abs() < 1.0 - 1e-6  # where the [-1, 1] clamp did not act, offset = the clipped noise
    assert offset.max() <= 0.5 + 1e-6
    at_clip = (offset[inside] - 0.5).abs() < 1e-5
    assert at_clip.float().mean() > 0.9  # N(0, 10) is beyond +-0.5 about 96% of the time
    assert smoothed.min() >= -1.0 and smoothed.max() <= 1.0


def test_terminal_target_is_the_reward_alone(buffer) -> None:
    agent = TD3Agent()
    batch = buffer.sample(16)
    batch["discount"] = np.zeros(16, np.float32)
    stats = agent.update(batch)
    assert stats["target_q"] == pytest.approx(float(batch["reward"].mean()), rel=1e-5, abs=1e-6)


def test_actions_always_within_bounds() -> None:
    agent = TD3Agent()
    obs = sampled_obs(64)
    for noise in (0.0, 0.3, 5.0):
        actions = agent.act(obs, noise)
        assert actions.shape == (64, 2) and actions.dtype == np.float32
        assert (actions >= ACTION_LOW).all() and (actions <= ACTION_HIGH).all()
    single = agent.act({key: value[0] for key, value in obs.items()}, 5.0)
    assert single.shape == (2,)
    assert ACTION_LOW[0] <= single[0] <= ACTION_HIGH[0] and ACTION_LOW[1] <= single[1] <= ACTION_HIGH[1]
    # Saturated actors still map to the exact bounds.
    scaler = ActionScaler()
    raw = scaler.to_raw(torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    torch.testing.assert_close(raw, torch.tensor([[0.0, -1.5], [0.55, 1.5]]))


def test_act_returns_attention_for_the_dashboard() -> None:
    agent = TD3Agent()
    obs = sampled_obs(1)
    obs = {key: value[0] for key, value in obs.items()}
    obs["history_mask"][:] = 1.0
    obs["history_mask"][:5] = 0.0
    action, attention = agent.act(obs, 0.0, return_attention=True)
    assert action.shape == (2,) and attention.shape == (20,)
    assert (attention[:5] == 0).all() and (attention[5:] > 0).all()
    no_san = TD3Agent(TD3Config(network=NetworkConfig(use_san=False)))
    assert no_san.act(obs, 0.0, return_attention=True)[1] is None


def test_state_dict_round_trip_gives_identical_actions_and_updates(buffer) -> None:
    agent = TD3Agent()
    for _ in range(3):
        agent.update(buffer.sample(16))
    blob = io.BytesIO()
    torch.save(agent.state_dict(), blob)
    blob.seek(0)
    restored = TD3Agent(TD3Config(seed=123))  # different init: everything must come from the checkpoint
    restored.load_state_dict(torch.load(blob, weights_only=True))
    obs = sampled_obs(8)
    np.testing.assert_array_equal(restored.act(obs), agent.act(obs))
    assert restored.updates == agent.updates == 3
    batch = buffer.sample(16)
    assert restored.update(batch) == agent.update(batch)  # optimiser moments and noise RNG restored too
    for name in ("encoder_target", "actor_target", "critic_target"):
        for a, b in zip(getattr(agent, name).parameters(), getattr(restored, name).parameters(), strict=True):
            assert torch.equal(a, b)


def test_checkpoint_for_other_networks_is_refused() -> None:
    state = TD3Agent(TD3Config(network=NetworkConfig(use_san=False))).state_dict()
    with pytest.raises(ValueError, match="differ"):
        TD3Agent().load_state_dict(state)


def test_td3_ablation_without_san_drops_the_histories(buffer) -> None:
    agent = TD3Agent(TD3Config(network=NetworkConfig(use_san=False)))
    assert agent.encoder.san is None
    assert agent.encoder.out_features == agent.encoder.cnn.out_features + 7
    batch = buffer.sample(16)
    for key in ("target_history", "action_history", "history_mask"):
        del batch["obs"][key], batch["next_obs"][key]
    assert np.isfinite(agent.update(batch)["critic_loss"])


def test_encoder_reads_float_metres_and_buffer_uint8_alike() -> None:
    encoder = Encoder(NetworkConfig())
    obs = sampled_obs(3)
    obs["depth"] = np.round(obs["depth"] * (255 / 8.0)) * (8.0 / 255)  # exactly representable in uint8
    quantised = dict(obs, depth=np.rint(obs["depth"] * (255 / 8.0)).astype(np.uint8))
    with torch.no_grad():
        torch.testing.assert_close(
            encoder(obs_to_tensors(obs)), encoder(obs_to_tensors(quantised)), rtol=1e-5, atol=1e-5
        )


def test_bench_runs() -> None:
    result = bench_td3_updates(batch_size=32, n_updates=3, warmup=1, buffer_steps=200, num_threads=None)
    assert result["updates_per_s"] > 0


def test_q1_is_the_first_of_the_twin_critics() -> None:
    critic = TwinCritic(10, 16)
    features, action = torch.randn(7, 10), torch.rand(7, 2) * 2 - 1
    torch.testing.assert_close(critic.q1(features, action), critic(features, action)[0])
