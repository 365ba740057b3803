"""Encoder, actor and twin critics of SAN-TD3 (paper 4.1, 5.1), shared with the DQN ablation.

The encoder turns one observation dict into the feature vector the heads read:
[CNN(depth) | target vector (7, depth scaled to [0, 1]) | SAN(histories)]; with `use_san=False` (the
`--algo td3` ablation) the histories are dropped and the vector is [CNN | target]. The critic loss trains
the encoder (paper 5.1); the actor reads the same features detached, so its gradient never reaches the
CNN or the SAN.

Actions inside the networks are normalised to [-1, 1] per dimension (`ActionScaler`), so TD3's noise and
clip constants mean the same thing for v and w; the env and the buffer see raw m/s and rad/s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policy.cnn import CnnKind, make_depth_cnn, normalise_depth
from policy.command_clearance import FEATURES as CLEARANCE_FEATURES
from policy.command_clearance import clearance_features, command_arcs, gap_table
from policy.ego_memory import sector_bearings
from policy.san import SanConfig, SelfAttentionNetwork
from robot.platform import V_MAX_MPS, V_MIN_MPS, W_MAX_RADPS
from sim.observation import HISTORY_LEN, TARGET_DEPTH, TARGET_FEATURES, ObservationSpec

ACTION_DIM = 2
CLEARANCE_CONTEXT = 16
"""Size of the feature summary each command's clearance term reads."""
CLEARANCE_HIDDEN = 32
OBS_KEYS = ("depth", "target", "target_history", "action_history", "history_mask", "depth_history", "target_memory")


@dataclass(frozen=True)
class NetworkConfig:
    """What the networks are built for; a checkpoint stores it so a mismatch is caught by name."""

    cnn: CnnKind = "default"
    use_san: bool = True
    depth_hw: tuple[int, int] = (48, 80)
    depth_max_m: float = 8.0
    history_len: int = HISTORY_LEN
    hidden: int = 256
    san: SanConfig = field(default_factory=SanConfig)
    channels_last: bool = True
    action_grid: tuple[int, int] = (0, 0)
    """(v, w) samples: the actor scores this grid of commands, the privileged teacher's own, and acts with the
    best one (`Actor`); (0, 0): the TD3 actor's tanh output. A distilled student only: the pick has no gradient
    for TD3's actor update."""
    grid_without_stop: bool = False
    """A grid actor never acts with the standing stop (v = 0, w = 0), though it still scores it: the teacher's
    planner stops where every command that gains ground is rejected, and a student that copies that stop
    exactly sees itself stopped and stops again, for good (most of a grid student's room timeouts)."""
    command_clearance: bool = False
    """A grid actor also reads, command by command, how close each command would pass to what the robot
    remembers seeing (`policy.command_clearance`): the encoder appends those gaps to its features."""

    def __post_init__(self) -> None:
        if self.use_san and self.san.history_len != self.history_len:
            raise ValueError(f"san.history_len {self.san.history_len} != history_len {self.history_len}")
        if tuple(self.action_grid) != (0, 0) and min(self.action_grid) < 2:
            raise ValueError(f"action_grid {tuple(self.action_grid)}: at least 2 samples of v and of w, or (0, 0)")
        if self.grid_without_stop and tuple(self.action_grid) == (0, 0):
            raise ValueError("grid_without_stop leaves a command out of a grid actor's picks: it needs an action_grid")
        if self.command_clearance and (tuple(self.action_grid) == (0, 0) or not self.use_san
                                       or not self.san.depth_bins):
            raise ValueError("command_clearance scores a grid actor's commands against the remembered depth "
                             "profiles: it needs an action_grid and a SAN with depth_bins")

    @classmethod
    def from_spec(cls, spec: ObservationSpec, **overrides: object) -> NetworkConfig:
        """The config matching an observation spec (depth size, range, history length)."""
        base = {
            "depth_hw": (spec.depth_height, spec.depth_width),
            "depth_max_m": spec.depth_max_m,
            "history_len": spec.history_len,
            "san": SanConfig(history_len=spec.history_len),
        }
        base.update(overrides)
        return cls(**base)  # type: ignore[arg-type]


class ActionScaler:
    """Raw [v m/s, w rad/s] <-> normalised [-1, 1]^2 (affine per dimension)."""

    def __init__(
        self,
        low: tuple[float, float] = (V_MIN_MPS, -W_MAX_RADPS),
        high: tuple[float, float] = (V_MAX_MPS, W_MAX_RADPS),
        device: torch.device | str = "cpu",
    ):
        self.low = torch.tensor(low, dtype=torch.float32, device=device)
        self.high = torch.tensor(high, dtype=torch.float32, device=device)
        self.half_range = (self.high - self.low) / 2.0
        self.centre = (self.high + self.low) / 2.0

    def to_raw(self, normalised: torch.Tensor) -> torch.Tensor:
        return self.centre + normalised * self.half_range

    def to_normalised(self, raw: torch.Tensor) -> torch.Tensor:
        return (raw - self.centre) / self.half_range


def obs_to_tensors(
    obs: Mapping[str, np.ndarray | torch.Tensor], device: torch.device | str = "cpu"
) -> dict[str, torch.Tensor]:
    """Observation dict (numpy or torch, one obs or a batch) -> batched tensors, zero-copy where possible.

    Depth may be float metres (the env's) or uint8 (the replay buffer's quantisation): the encoder tells them
    apart by dtype (see `policy.cnn.normalise_depth`).
    """
    depth = torch.as_tensor(obs["depth"], device=device)
    single = depth.ndim == 2
    out: dict[str, torch.Tensor] = {}
    for key in OBS_KEYS:
        if key not in obs:
            continue
        value = torch.as_tensor(obs[key], device=device)
        if value.dtype == torch.float64:
            value = value.float()
        out[key] = value.unsqueeze(0) if single else value
    return out


class Encoder(nn.Module):
    """Observation -> features: [CNN(depth) | target | SAN(histories)] (module docstring)."""

    def __init__(self, config: NetworkConfig):
        super().__init__()
        self.config = config
        self.cnn = make_depth_cnn(config.cnn, config.depth_hw)
        self.san = SelfAttentionNetwork(config.san) if config.use_san else None
        self.out_features = (
            self.cnn.out_features + TARGET_FEATURES + (self.san.out_features if self.san else 0)
        )
        self.clearance_features = 0
        """The last this many features are the per-command gaps (`NetworkConfig.command_clearance`)."""
        if config.command_clearance:
            arcs, times = command_arcs(ActionScaler().to_raw(command_grid(*config.action_grid)))
            self.register_buffer("clearance_table", gap_table(arcs, times), persistent=False)
            self.register_buffer("clearance_tan_bearing", sector_bearings(config.san.depth_bins), persistent=False)
            self.clearance_features = len(arcs) * CLEARANCE_FEATURES
            self.out_features += self.clearance_features
        target_scale = torch.ones(TARGET_FEATURES)
        target_scale[TARGET_DEPTH] = 1.0 / config.depth_max_m
        self.register_buffer("target_scale", target_scale, persistent=False)
        if config.channels_last:
            self.cnn.to(memory_format=torch.channels_last)

    def forward(
        self, obs: Mapping[str, torch.Tensor], return_attention: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor | None]:
        """Batched obs tensors -> (B, out_features) [, SAN attention weights or None without SAN]."""
        depth01 = normalise_depth(obs["depth"], self.config.depth_max_m).unsqueeze(1)
        if self.config.channels_last:
            depth01 = depth01.contiguous(memory_format=torch.channels_last)
        parts = [self.cnn(depth01), obs["target"].float() * self.target_scale]
        attention = None
        if self.san is not None:
            san_out = self.san(
                obs["target_history"].float(),
                obs["action_history"].float(),
                obs["history_mask"].float(),
                return_attention=return_attention,
                depth_history=obs["depth_history"].float() if self.san.config.depth_bins else None,
                target_memory=obs["target_memory"].float() if self.san.config.target_memory else None,
            )
            if return_attention:
                san_out, attention = san_out
            parts.append(san_out)
        if self.clearance_features:
            steps = self.config.san.ego_steps
            valid = (obs["history_mask"] > 0.5).float()
            with torch.no_grad():  # a fixed computation on the inputs: nothing to learn, nothing to record
                parts.append(clearance_features(obs["depth_history"].float(), obs["action_history"].float(), valid,
                                                self.clearance_table, steps, self.clearance_tan_bearing))
        features = torch.cat(parts, dim=-1)
        if return_attention:
            return features, attention
        return features


def mlp(in_features: int, hidden: int, out_features: int) -> nn.Sequential:
    """Two hidden ReLU layers, the TD3 paper's head shape."""
    return nn.Sequential(
        nn.Linear(in_features, hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, out_features),
    )


def command_grid(v_samples: int, w_samples: int) -> torch.Tensor:
    """The privileged teacher's candidate commands (`PrivilegedTeacher`: v over [0, V_MAX], w over
    [-W_MAX, W_MAX], v major), normalised: (v_samples * w_samples, 2)."""
    v = torch.linspace(0.0, V_MAX_MPS, v_samples)
    w = torch.linspace(-W_MAX_RADPS, W_MAX_RADPS, w_samples)
    raw = torch.stack(torch.meshgrid(v, w, indexing="ij"), dim=-1).reshape(-1, ACTION_DIM)
    return ActionScaler().to_normalised(raw)


class Actor(nn.Module):
    """Features -> normalised action in [-1, 1]^2; `ActionScaler.to_raw` gives m/s and rad/s.

    By default the TD3 actor's tanh output. With a `grid` the head scores the teacher's candidate commands
    and acts with the best: where the teacher turns left past an obstacle in some states and right in others
    that look alike to the student, regression learns their average, straight on into it; a pick among
    commands is one of them."""

    def __init__(self, in_features: int, hidden: int, grid: tuple[int, int] = (0, 0), without_stop: bool = False,
                 clearance_features: int = 0):
        super().__init__()
        self.grid = tuple(grid)
        self.clearance_features = clearance_features
        """The features' last block: per-command gaps (`Encoder.clearance_features`), read by `clearance_head`."""
        base = in_features - clearance_features
        if self.grid == (0, 0):
            if clearance_features:
                raise ValueError("clearance_features score a grid's commands: the actor needs a grid")
            self.net = mlp(in_features, hidden, ACTION_DIM)
        else:
            self.register_buffer("commands", command_grid(*self.grid))
            self.command_count = len(self.commands)
            self.net = mlp(base, hidden, self.command_count)
            if clearance_features:
                if clearance_features % self.command_count:
                    raise ValueError(f"clearance_features {clearance_features}: not a whole number per command")
                # Each command's score gains a term from its own gaps, its (v, w) and a summary of the rest
                # of the features, one small network shared by all 78; its last layer starts at zero, so a
                # student grown into it acts as before (`policy.distill.grow_command_clearance`).
                self.clearance_context = nn.Sequential(nn.Linear(base, CLEARANCE_CONTEXT), nn.ReLU())
                per_command = clearance_features // self.command_count + ACTION_DIM + CLEARANCE_CONTEXT
                self.clearance_head = nn.Sequential(nn.Linear(per_command, CLEARANCE_HIDDEN), nn.ReLU(),
                                                    nn.Linear(CLEARANCE_HIDDEN, 1))
                nn.init.zeros_(self.clearance_head[-1].weight)
                nn.init.zeros_(self.clearance_head[-1].bias)
            # Added to the scores before the pick (`NetworkConfig.grid_without_stop`); not in the state dict,
            # so a grid student saved before it loads as it was.
            pick_bias = torch.zeros(self.command_count)
            if without_stop:
                pick_bias[self.nearest_command(ActionScaler().to_normalised(torch.zeros(1, ACTION_DIM)))] = -1e9
            self.register_buffer("pick_bias", pick_bias, persistent=False)

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        """A grid actor's score of every command, (B, v_samples * w_samples)."""
        if not self.clearance_features:
            return self.net(features)
        base = features[:, : features.shape[1] - self.clearance_features]
        count = self.command_count
        gaps = features[:, base.shape[1]:].reshape(-1, count, self.clearance_features // count)
        context = self.clearance_context(base)[:, None, :].expand(-1, count, -1)
        commands = self.commands[None].expand(gaps.shape[0], -1, -1)
        return self.net(base) + self.clearance_head(torch.cat((gaps, commands, context), dim=-1)).squeeze(-1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if self.grid == (0, 0):
            return torch.tanh(self.net(features))
        return self.commands[(self.logits(features) + self.pick_bias).argmax(dim=-1)]

    def nearest_command(self, normalised: torch.Tensor) -> torch.Tensor:
        """Index of the grid command nearest each normalised action (B, 2): a teacher label's class."""
        return torch.cdist(normalised, self.commands).argmin(dim=-1)


class TwinCritic(nn.Module):
    """Both of TD3's Q heads in one module, evaluated in one pass.

    The first layer of both heads is one Linear (same input); the later layers are batched matrix products
    over a leading "which critic" dimension. That halves the number of small kernels per update, which
    is what a batch of 128 on 2 CPU cores is bound by. `forward` returns (2, B).
    """

    def __init__(self, in_features: int, hidden: int, n_critics: int = 2):
        super().__init__()
        self.n_critics = n_critics
        self.hidden = hidden
        self.first = nn.Linear(in_features + ACTION_DIM, n_critics * hidden)
        self.w2 = nn.Parameter(torch.empty(n_critics, hidden, hidden))
        self.b2 = nn.Parameter(torch.empty(n_critics, 1, hidden))
        self.w3 = nn.Parameter(torch.empty(n_critics, hidden, 1))
        self.b3 = nn.Parameter(torch.empty(n_critics, 1, 1))
        # Same init as nn.Linear: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases.
        bound = 1.0 / math.sqrt(hidden)
        for p in (self.w2, self.b2, self.w3, self.b3):
            nn.init.uniform_(p, -bound, bound)
        with torch.no_grad():  # each critic's first layer initialised like its own nn.Linear
            for i in range(n_critics):
                fresh = nn.Linear(in_features + ACTION_DIM, hidden)
                self.first.weight[i * hidden : (i + 1) * hidden] = fresh.weight
                self.first.bias[i * hidden : (i + 1) * hidden] = fresh.bias

    def forward(self, features: torch.Tensor, action_normalised: torch.Tensor) -> torch.Tensor:
        """(B, F) features, (B, 2) normalised actions -> (n_critics, B) Q values."""
        batch = features.shape[0]
        h = F.relu(self.first(torch.cat((features, action_normalised), dim=-1)))
        h = h.view(batch, self.n_critics, self.hidden).transpose(0, 1)  # (n, B, hidden)
        h = F.relu(torch.baddbmm(self.b2, h, self.w2))
        return torch.baddbmm(self.b3, h, self.w3).squeeze(-1)

    def q1(self, features: torch.Tensor, action_normalised: torch.Tensor) -> torch.Tensor:
        """(B,) the first critic alone (what TD3's actor loss uses), at half the cost of both."""
        hidden = self.hidden
        x = torch.cat((features, action_normalised), dim=-1)
        h = F.relu(F.linear(x, self.first.weight[:hidden], self.first.bias[:hidden]))
        h = F.relu(torch.addmm(self.b2[0], h, self.w2[0]))
        return torch.addmm(self.b3[0], h, self.w3[0]).squeeze(-1)


class QHead(nn.Module):
    """Features -> one Q value per discrete action (the DQN ablation)."""

    def __init__(self, in_features: int, hidden: int, n_actions: int):
        super().__init__()
        self.net = mlp(in_features, hidden, n_actions)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)
