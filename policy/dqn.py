"""The `--algo dqn-san` ablation (paper 6.5): the same encoder with SAN, a discrete action set, double DQN.

Actions: 5 linear speeds x 7 turn rates = 35 actions (ours; the paper does not give its set):
v in {0, 0.1375, 0.275, 0.4125, 0.55} m/s (evenly over [0, 0.55]) and w in {-1.5, -1, -0.5, 0, 0.5, 1, 1.5}
rad/s (evenly over [-1.5, 1.5]), so the set spans the continuous agent's box, corners included, and
contains "stop" and "straight ahead". Index = v_index * 7 + w_index.

Learning, readable top to bottom: y = n-step reward sum + discount * Q_target(s', argmax_a Q_online(s', a))
(double DQN: the online net picks, the target net evaluates), Huber loss on Q_online(s, a), one optimiser
for encoder + Q head (so the TD loss trains the CNN and the SAN, as in SAN-TD3), and a soft target update
by tau every step (SB3's DQN offers the same; it avoids the periodic jumps of a hard copy).

The replay buffer is the TD3 one and stores raw (v, w); `update` maps them back to the nearest index, which
is exact for actions this agent chose.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from policy.networks import Encoder, NetworkConfig, QHead, obs_to_tensors
from policy.san import attention_to_history
from policy.td3 import batch_to_tensors, frozen_copy, soft_update
from robot.platform import V_MAX_MPS, V_MIN_MPS, W_MAX_RADPS

V_LEVELS = np.linspace(V_MIN_MPS, V_MAX_MPS, 5, dtype=np.float32)
W_LEVELS = np.linspace(-W_MAX_RADPS, W_MAX_RADPS, 7, dtype=np.float32)
DISCRETE_ACTIONS = np.stack(np.meshgrid(V_LEVELS, W_LEVELS, indexing="ij"), axis=-1).reshape(-1, 2)
"""(35, 2) raw [v m/s, w rad/s]; row v_index * 7 + w_index."""


@dataclass(frozen=True)
class DQNConfig:
    """Double-DQN constants (ours; gamma, n-step and tau match the TD3 agent so the ablation compares like
    with like)."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    gamma: float = 0.99
    n_step: int = 3
    tau: float = 0.005
    lr: float = 3e-4
    seed: int = 0


def action_indices(actions: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Raw (N, 2) actions -> index of the nearest discrete action (distance in units of each half-range)."""
    actions = torch.as_tensor(actions, dtype=torch.float32)
    table = torch.as_tensor(DISCRETE_ACTIONS, device=actions.device)
    scale = torch.tensor([(V_MAX_MPS - V_MIN_MPS) / 2.0, W_MAX_RADPS], device=actions.device)
    distance = (((actions[:, None, :] - table[None]) / scale) ** 2).sum(dim=-1)
    return distance.argmin(dim=1)


class DQNAgent:
    """Encoder (CNN + SAN) + Q head over `DISCRETE_ACTIONS`, with target copies (module docstring)."""

    def __init__(self, config: DQNConfig = DQNConfig(), device: torch.device | str = "cpu"):
        self.config = config
        self.device = torch.device(device)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.encoder = Encoder(config.network).to(self.device)
            n_actions = len(DISCRETE_ACTIONS)
            self.q_head = QHead(self.encoder.out_features, config.network.hidden, n_actions).to(self.device)
        self.encoder_target = frozen_copy(self.encoder)
        self.q_head_target = frozen_copy(self.q_head)
        self.optimizer = torch.optim.Adam(
            [*self.encoder.parameters(), *self.q_head.parameters()], lr=config.lr, fused=True
        )
        self.explore_rng = np.random.default_rng(config.seed + 1)
        self.updates = 0

    def q_values(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Q of every discrete action for one obs (35,) or a batch (N, 35)."""
        with torch.inference_mode():
            q = self.q_head(self.encoder(obs_to_tensors(obs, self.device))).cpu().numpy()
        return q[0] if np.ndim(obs["depth"]) == 2 else q

    def update(self, batch: Mapping[str, object]) -> dict[str, float]:
        """One double-DQN step on a replay-buffer sample."""
        data = batch_to_tensors(batch, self.device)
        taken = action_indices(data["action"])

        with torch.no_grad():
            best_next = self.q_head(self.encoder(data["next_obs"])).argmax(dim=1, keepdim=True)
            next_q = self.q_head_target(self.encoder_target(data["next_obs"])).gather(1, best_next).squeeze(1)
            target_q = data["reward"] + data["discount"] * next_q

        q = self.q_head(self.encoder(data["obs"])).gather(1, taken[:, None]).squeeze(1)
        loss = F.smooth_l1_loss(q, target_q)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        soft_update(self.encoder_target, self.encoder, self.config.tau)
        soft_update(self.q_head_target, self.q_head, self.config.tau)
        return {"q_loss": loss.item(), "q": q.mean().item(), "target_q": target_q.mean().item()}

    def act(
        self, obs: Mapping[str, np.ndarray], epsilon: float = 0.0, return_attention: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray | None]:
        """Raw action(s) for one obs (-> (2,)) or a batch (-> (N, 2)): greedy, or uniform with prob `epsilon`.

        Same call shape as `TD3Agent.act`; the exploration argument is epsilon here instead of noise_std.
        """
        single = np.ndim(obs["depth"]) == 2
        with torch.inference_mode():
            tensors = obs_to_tensors(obs, self.device)
            features, weights = self.encoder(tensors, return_attention=True)
            index = self.q_head(features).argmax(dim=1).cpu().numpy()
            if weights is not None:
                weights = attention_to_history(weights, tensors["history_mask"]).cpu().numpy()
        if epsilon > 0.0:
            explore = self.explore_rng.random(len(index)) < epsilon
            index = np.where(explore, self.explore_rng.integers(0, len(DISCRETE_ACTIONS), len(index)), index)
        action = DISCRETE_ACTIONS[index]
        attention = weights
        if single:
            action = action[0]
            attention = None if attention is None else attention[0]
        return (action, attention) if return_attention else action

    def state_dict(self) -> dict[str, object]:
        """Networks, targets, optimiser, update count, exploration RNG and config."""
        return {
            "config": dataclasses.asdict(self.config),
            "encoder": self.encoder.state_dict(),
            "q_head": self.q_head.state_dict(),
            "encoder_target": self.encoder_target.state_dict(),
            "q_head_target": self.q_head_target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
            "explore_rng": self.explore_rng.bit_generator.state,
        }

    def load_state_dict(self, state: Mapping[str, object]) -> None:
        """Restore `state_dict()`; refuses a checkpoint built for other networks."""
        mine = dataclasses.asdict(self.config)["network"]
        if state["config"]["network"] != mine:
            raise ValueError(
                f"checkpoint networks {state['config']['network']} differ from this agent's {mine}"
            )
        for name in ("encoder", "q_head", "encoder_target", "q_head_target"):
            getattr(self, name).load_state_dict(state[name])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
        self.explore_rng.bit_generator.state = state["explore_rng"]
