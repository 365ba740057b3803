"""SAN-TD3 (paper 3.4, 5.1): TD3 whose critic loss also trains the depth CNN and the SAN.

Read top to bottom, like CleanRL's td3_continuous_action.py:

1. Target: next features from the *target* encoder (one forward, shared by the target actor and the
   target critics), target action = target actor + clipped Gaussian noise (target-policy smoothing, in
   normalised action units), y = n-step reward sum + discount * min(Q1', Q2'). The replay buffer gives
   the n-step sum and the discount (gamma^k, or 0 after a terminal step; timeouts bootstrap).
2. Critic: Q1, Q2 on the online encoder's features of the batch; loss = MSE(Q1, y) + MSE(Q2, y). One
   optimiser holds the encoder (CNN + SAN) and both critics, so this loss trains all of them (paper 5.1).
3. Every `policy_delay` updates: actor loss = -Q1(f, actor(f)) with f the features of step 2 *detached*,
   so only the actor's head learns from it; then all targets (encoder, actor, critics) move by tau.

Reusing step 2's features for the actor saves an encoder forward per actor update; they predate this
update's critic step by one optimiser step, which the critic heads were just fitted to, so the actor's
gradient is the one it would get from the pre-step encoder.

Actions: the networks work in [-1, 1]^2; `act` returns raw [v m/s, w rad/s] inside the action bounds.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from policy.networks import ActionScaler, Actor, Encoder, NetworkConfig, TwinCritic, obs_to_tensors
from policy.replay_buffer import ReplayBuffer
from policy.san import attention_to_history
from robot.platform import V_MAX_MPS, V_MIN_MPS, W_MAX_RADPS
from sim.observation import PROFILE_BINS, ObservationSpec

ACTION_LOW = np.array([V_MIN_MPS, -W_MAX_RADPS], np.float32)
ACTION_HIGH = np.array([V_MAX_MPS, W_MAX_RADPS], np.float32)


def act_on(encoder, actor, scaler: ActionScaler, obs: Mapping[str, np.ndarray], device: torch.device,
           return_attention: bool = False, perturb=None):
    """`TD3Agent.act`'s work for any encoder and actor pair (a student's, an ensemble's): obs to tensors, the
    normalised action (after `perturb`, exploration noise, when given), clipped to the bounds and raw, with
    the attention per history row when asked; one observation dict gives (2,), a batch (N, 2)."""
    tensors = obs_to_tensors(obs, device)
    single = np.ndim(obs["depth"]) == 2
    with torch.inference_mode():
        features, weights = encoder(tensors, return_attention=True)
        action = actor(features)
        if perturb is not None:
            action = perturb(action)
        raw = scaler.to_raw(action.clamp(-1.0, 1.0)).cpu().numpy()
        if weights is not None:
            weights = attention_to_history(weights, tensors["history_mask"]).cpu().numpy()
    raw = np.clip(raw, ACTION_LOW, ACTION_HIGH)
    attention = weights
    if single:
        raw = raw[0]
        attention = None if attention is None else attention[0]
    return (raw, attention) if return_attention else raw


@dataclass(frozen=True)
class TD3Config:
    """TD3's constants: the TD3 paper's / CleanRL's defaults (also the baseline [13]'s), ours where noted."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    gamma: float = 0.99
    """Used by the replay buffer to build the n-step discount; `update` applies the batch's discount."""
    n_step: int = 3
    """Ours (design 5): the paper uses 1-step TD3."""
    tau: float = 0.005
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_delay: int = 2
    critic_lr: float = 3e-4
    """Learning rate of the critics *and* the encoder (CNN + SAN), which the critic loss trains."""
    actor_lr: float = 3e-4
    seed: int = 0


def soft_update(target: torch.nn.Module, online: torch.nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau online, for every parameter (one fused kernel per list)."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)
        for t_buf, o_buf in zip(target.buffers(), online.buffers(), strict=True):
            t_buf.copy_(o_buf)


def frozen_copy(module: torch.nn.Module) -> torch.nn.Module:
    """A target network: a deep copy that no optimiser or backward pass touches."""
    target = copy.deepcopy(module)
    target.requires_grad_(False)
    return target


def batch_to_tensors(batch: Mapping[str, object], device: torch.device | str = "cpu") -> dict[str, object]:
    """A replay-buffer sample (numpy) -> tensors on `device` (zero-copy on the CPU)."""
    out: dict[str, object] = {
        "obs": obs_to_tensors(batch["obs"], device),
        "next_obs": obs_to_tensors(batch["next_obs"], device),
    }
    for key in ("action", "reward", "discount"):
        out[key] = torch.as_tensor(batch[key], device=device).float()
    return out


class TD3Agent:
    """Encoder + actor + twin critics, their targets and optimisers (module docstring)."""

    def __init__(self, config: TD3Config = TD3Config(), device: torch.device | str = "cpu"):
        """`device` "cuda" is for the paper CNN; the default CNN is sized for the CPU."""
        self.config = config
        self.device = torch.device(device)
        with torch.random.fork_rng(devices=[]):  # seeded init without disturbing the caller's RNG
            torch.manual_seed(config.seed)
            self.encoder = Encoder(config.network).to(self.device)
            features = self.encoder.out_features
            self.actor = Actor(features, config.network.hidden, config.network.action_grid,
                               config.network.grid_without_stop, self.encoder.clearance_features).to(self.device)
            self.critic = TwinCritic(features, config.network.hidden).to(self.device)
        self.encoder_target = frozen_copy(self.encoder)
        self.actor_target = frozen_copy(self.actor)
        self.critic_target = frozen_copy(self.critic)
        self.critic_optimizer = torch.optim.Adam(
            [*self.encoder.parameters(), *self.critic.parameters()], lr=config.critic_lr, fused=True
        )
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, fused=True)
        self.scaler = ActionScaler(device=self.device)
        self.noise = torch.Generator(device=self.device).manual_seed(config.seed + 1)
        self.updates = 0
        self.anchor: Actor | None = None
        self.anchor_weight = 0.0

    def set_anchor(self, actor: Actor, weight: float) -> None:
        """Fine-tuning: the actor loss becomes -Q / mean|Q| + weight * MSE(actor, anchor) on the same features
        (TD3+BC's normalisation), so a critic that is still wrong somewhere cannot drag the actor far from the
        policy it started as (`anchor`, kept frozen)."""
        self.anchor = frozen_copy(actor)
        self.anchor_weight = float(weight)

    # ---------------------------------------------------------------- learning

    def _gaussian(self, shape: Iterable[int], std: float) -> torch.Tensor:
        return torch.randn(tuple(shape), generator=self.noise, device=self.device) * std

    def smoothed_target_action(self, next_features: torch.Tensor) -> torch.Tensor:
        """Target-policy smoothing: target actor + N(0, policy_noise) clipped to +-noise_clip, in [-1, 1]."""
        noise = self._gaussian((next_features.shape[0], 2), self.config.policy_noise)
        noise = noise.clamp(-self.config.noise_clip, self.config.noise_clip)
        return (self.actor_target(next_features) + noise).clamp(-1.0, 1.0)

    def update(self, batch: Mapping[str, object], train_encoder: bool = True, train_actor: bool = True) -> dict[str, float]:
        """One TD3 step on a replay-buffer sample; returns the losses (actor_loss only on delayed steps).

        Fine-tuning a policy that learned elsewhere (a distilled student) starts with fresh critics, whose
        early gradients would rewrite the encoder the actor reads: `train_encoder=False` keeps it (and its
        target) as it is, `train_actor=False` fits the critics alone (a critic warm-up)."""
        data = batch_to_tensors(batch, self.device)
        features, stats = self.critic_update(data, train_encoder)
        self.updates += 1
        if self.updates % self.config.policy_delay == 0:
            if train_actor:
                stats.update(self.actor_update(features.detach()))
                self.update_targets()
            else:
                soft_update(self.critic_target, self.critic, self.config.tau)
        return stats

    def critic_update(self, data: Mapping[str, object], train_encoder: bool = True) -> tuple[torch.Tensor, dict[str, float]]:
        """Steps 1-2: TD target from the target nets, then one optimiser step on encoder + twin critics
        (the critics alone with `train_encoder=False`: the encoder's parameters get no gradient, so Adam
        leaves them be)."""
        with torch.no_grad():
            next_features = self.encoder_target(data["next_obs"])
            next_action = self.smoothed_target_action(next_features)
            next_q = self.critic_target(next_features, next_action).min(dim=0).values
            target_q = data["reward"] + data["discount"] * next_q

        with torch.set_grad_enabled(train_encoder):
            features = self.encoder(data["obs"])
        q = self.critic(features, self.scaler.to_normalised(data["action"]))  # (2, B)
        critic_loss = F.mse_loss(q[0], target_q) + F.mse_loss(q[1], target_q)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        stats = {
            "critic_loss": critic_loss.item(),
            "q1": q[0].mean().item(),
            "target_q": target_q.mean().item(),
        }
        return features, stats

    def actor_update(self, features: torch.Tensor) -> dict[str, float]:
        """Step 3a: maximise Q1(f, actor(f)) over the actor head only; `features` come in detached."""
        if self.actor.grid != (0, 0):
            raise ValueError("a grid actor picks among commands, with no gradient for TD3's actor update; "
                             "it is trained by distillation (sanav distill --grid-actions)")
        action = self.actor(features)
        q = self.critic.q1(features, action)
        if self.anchor is None:
            actor_loss = -q.mean()
        else:
            with torch.no_grad():
                reference = self.anchor(features)
            scale = q.abs().mean().detach().clamp_min(1e-6)
            actor_loss = -q.mean() / scale + self.anchor_weight * F.mse_loss(action, reference)
        actor_params = list(self.actor.parameters())
        # Gradients for the actor only: the critic's parameters are not the actor loss's to change.
        grads = torch.autograd.grad(actor_loss, actor_params)
        for param, grad in zip(actor_params, grads, strict=True):
            param.grad = grad
        self.actor_optimizer.step()
        return {"actor_loss": actor_loss.item()}

    def update_targets(self) -> None:
        """Step 3b: every target network moves tau of the way to its online network."""
        soft_update(self.encoder_target, self.encoder, self.config.tau)
        soft_update(self.actor_target, self.actor, self.config.tau)
        soft_update(self.critic_target, self.critic, self.config.tau)

    # ---------------------------------------------------------------- acting

    def act(
        self, obs: Mapping[str, np.ndarray], noise_std: float = 0.0, return_attention: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray | None]:
        """Action(s) for one observation dict (-> (2,)) or a batch (-> (N, 2)), raw m/s and rad/s.

        `noise_std` is exploration noise in normalised units (0.1 = 10% of each half-range); the result is
        clipped to the action bounds. `return_attention` also returns the attention each of the 20 history rows
        receives in the SAN ((20,) or (N, 20), see `policy.san.attention_to_history`; None without SAN),
        for the dashboard.
        """
        perturb = None
        if noise_std > 0.0:
            def perturb(action: torch.Tensor) -> torch.Tensor:
                return action + self._gaussian(action.shape, noise_std)
        return act_on(self.encoder, self.actor, self.scaler, obs, self.device, return_attention, perturb)

    # ---------------------------------------------------------------- persistence

    def state_dict(self) -> dict[str, object]:
        """Everything needed to resume: networks, targets, optimisers, update count, noise RNG, config."""
        return {
            "config": dataclasses.asdict(self.config),
            "encoder": self.encoder.state_dict(),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "encoder_target": self.encoder_target.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "updates": self.updates,
            "noise_rng": self.noise.get_state(),
        }

    def load_state_dict(self, state: Mapping[str, object]) -> None:
        """Restore `state_dict()`; refuses a checkpoint built for other networks."""
        mine = dataclasses.asdict(self.config)["network"]
        if state["config"]["network"] != mine:
            raise ValueError(
                f"checkpoint networks {state['config']['network']} differ from this agent's {mine}"
            )
        for name in ("encoder", "actor", "critic", "encoder_target", "actor_target", "critic_target"):
            getattr(self, name).load_state_dict(state[name])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.updates = int(state["updates"])
        self.noise.set_state(state["noise_rng"])


# -------------------------------------------------------------------- benchmarks


def synthetic_buffer(steps: int = 2000, seed: int = 0, network: NetworkConfig | None = None) -> ReplayBuffer:
    """A replay buffer filled with random observations (episodes of 100 steps), for benchmarks and tests."""
    network = network or NetworkConfig()
    spec = ObservationSpec(
        depth_height=network.depth_hw[0],
        depth_width=network.depth_hw[1],
        depth_max_m=network.depth_max_m,
        history_len=network.history_len,
    )
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(steps + steps // 50 + 10, spec, seed=seed)
    length = spec.history_len

    def observation(step: int) -> dict[str, np.ndarray]:
        mask = np.zeros(length, np.float32)
        mask[length - min(step + 1, length) :] = 1.0  # step t of an episode has t + 1 rows
        return {
            "depth": rng.uniform(0.0, spec.depth_max_m, (spec.depth_height, spec.depth_width)).astype(
                np.float32
            ),
            "target": rng.uniform(0.0, 1.0, 7).astype(np.float32),
            "target_history": rng.uniform(-1.0, 1.0, (length, 3)).astype(np.float32),
            "action_history": rng.uniform(-1.0, 1.0, (length, 2)).astype(np.float32),
            "history_mask": mask,
            "depth_history": rng.uniform(0.0, 1.0, (length, PROFILE_BINS)).astype(np.float32),
        }

    obs = observation(0)
    step = 0
    for _ in range(steps):
        step += 1
        next_obs = observation(step)
        truncated = step == 100
        buffer.add(
            obs,
            rng.uniform(ACTION_LOW, ACTION_HIGH).astype(np.float32),
            float(rng.normal()),
            bool(rng.random() < 0.01),
            truncated,
            next_obs,
        )
        if not buffer.open_episode[0]:
            step = 0
            next_obs = observation(0)
        obs = next_obs
    return buffer


def bench_td3_updates(
    batch_size: int = 128,
    n_updates: int = 60,
    warmup: int = 10,
    network: NetworkConfig | None = None,
    num_threads: int | None = 2,
    buffer_steps: int = 2000,
) -> dict[str, float]:
    """Updates per second at `batch_size`: update only (batches pre-sampled), and with sampling included.

    Reports the mean rate and the rate of the median update: the machine is shared, and the median is
    the one that other processes' bursts move least.
    """
    if num_threads:
        torch.set_num_threads(num_threads)
    network = network or NetworkConfig()
    buffer = synthetic_buffer(steps=buffer_steps, network=network)
    agent = TD3Agent(TD3Config(network=network))
    batches = [buffer.sample(batch_size) for _ in range(8)]
    for i in range(warmup):
        agent.update(batches[i % len(batches)])
    update_s = []
    for i in range(n_updates):
        start = time.perf_counter()
        agent.update(batches[i % len(batches)])
        update_s.append(time.perf_counter() - start)
    with_sampling_s = []
    for _ in range(n_updates):
        start = time.perf_counter()
        agent.update(buffer.sample(batch_size))
        with_sampling_s.append(time.perf_counter() - start)
    return {
        "batch_size": batch_size,
        "updates_per_s": n_updates / sum(update_s),
        "updates_per_s_median": 1.0 / float(np.median(update_s)),
        "updates_per_s_with_sampling": n_updates / sum(with_sampling_s),
        "ms_per_update_median": 1e3 * float(np.median(update_s)),
        "ms_per_update_min": 1e3 * float(np.min(update_s)),
    }


def bench_act_latency(
    n_calls: int = 300, network: NetworkConfig | None = None, num_threads: int | None = 2
) -> dict[str, float]:
    """Decision latency: one `act` on one observation dict, p50 and p99 in milliseconds."""
    if num_threads:
        torch.set_num_threads(num_threads)
    network = network or NetworkConfig()
    agent = TD3Agent(TD3Config(network=network))
    obs = synthetic_buffer(steps=50, network=network).sample(1, augment=False)["obs"]
    obs = {key: value[0] for key, value in obs.items()}
    obs["depth"] = obs["depth"].astype(np.float32) * (network.depth_max_m / 255.0)  # metres, as the env gives
    for _ in range(20):
        agent.act(obs)
    times = []
    for _ in range(n_calls):
        start = time.perf_counter()
        agent.act(obs)
        times.append(time.perf_counter() - start)
    times_ms = 1e3 * np.asarray(times)
    return {"p50_ms": float(np.percentile(times_ms, 50)), "p99_ms": float(np.percentile(times_ms, 99))}


if __name__ == "__main__":
    for threads in (1, 2):
        for size in (128, 256):
            result = bench_td3_updates(size, num_threads=threads)
            print(f"threads {threads} " + " ".join(f"{k}={v:.1f}" for k, v in result.items()), flush=True)
        latency = bench_act_latency(num_threads=threads)
        print(
            f"threads {threads} act latency p50 {latency['p50_ms']:.2f} ms p99 {latency['p99_ms']:.2f} ms",
            flush=True,
        )
