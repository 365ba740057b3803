"""The self-attention network (paper 3.3): where was the target, and what did we do about it.

Each of the last 20 steps is one token of 5 numbers: the target's image-plane centre u, v and its
visibility (from `target_history`) and the action v, w taken (from `action_history`, scaled to [-1, 1]).
Tokens are embedded and given a sinusoidal position code ("how many steps ago"). One multi-head
self-attention layer (pre-norm, residual) lets every step attend to every other, which is the paper's
formula softmax(QK^T / sqrt(d)) V; its outputs are mean-pooled over the valid steps and projected to the
paper's 128 features. There is no feed-forward block after the attention: the paper describes none, and
on 2 CPU cores it cost a third of the SAN's time for a 5-number token.

With `depth_bins` (ours, the `depth_memory` variant) each token also carries that step's depth profile
(`obs["depth_history"]`, the horizon line of the depth frame in 16 sectors, `sim.observation.depth_profile`):
what the camera saw, so the SAN can remember an obstacle that has left the view while the robot passes it.
With `ego_sectors` as well, those profiles and the actions are turned into an egocentric map of the last
1.5 s (`policy.ego_memory`, no weights) whose embedding is added to the SAN's output.
The paper's token has none; `depth_bins = 0` is its network exactly.

Padding: `history_mask` is 0 for rows before the episode began. Their content is zeroed, they are masked
as keys with a large finite negative score (so every valid query gives them a weight of exactly 0.0 in
float32), and the pool skips them. At the first step of an episode every row is padding: the finite mask
then gives uniform weights instead of the NaN that -inf would, the pool is empty (0), and the output is the
same finite "no history yet" vector for every such observation.

`forward(..., return_attention=True)` also returns the attention weights, (B, heads, 20, 20), rows (queries)
summing to 1. `attention_to_history(weights, mask)` reduces them to what the dashboard draws: the attention
each of the 20 history rows receives, averaged over heads and valid queries (0 for padding).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from policy.ego_memory import EGO_STEPS, egocentric_memory, sector_bearings
from robot.platform import V_MAX_MPS, V_MIN_MPS, W_MAX_RADPS
from sim.observation import HISTORY_LEN, TARGET_HISTORY_FEATURES, TARGET_MEMORY_FEATURES

SAN_OUT_FEATURES = 128
"""The paper's SAN feature size (paper 3.3, 4.1)."""
TOKEN_FEATURES = TARGET_HISTORY_FEATURES + 2


MASKED_SCORE = -1e9
"""Score added to padded keys: exp() of it underflows to exactly 0, yet an all-padding row stays finite."""


@dataclass(frozen=True)
class SanConfig:
    """SAN sizes (ours, except the 20 steps and the 128 outputs, which are the paper's).

    32 dimensions in 2 heads carry 5 numbers per token comfortably. On 2 CPU cores the SAN's cost is the
    copies that split and merge heads, not arithmetic: 4 heads cost 1.3x and 64 dimensions 1.6x as much.
    """

    history_len: int = HISTORY_LEN
    model_dim: int = 32
    heads: int = 2
    out_features: int = SAN_OUT_FEATURES
    depth_bins: int = 0
    """Depth-profile sectors per token (0: the paper's 5-number token; `PROFILE_BINS` with a depth memory)."""
    ego_sectors: int = 0
    """Directions of the egocentric memory built from those profiles and the actions (`policy.ego_memory`);
    0: none. Needs `depth_bins`."""
    ego_steps: int = EGO_STEPS
    """Frames the egocentric memory remembers (at most `history_len`)."""
    ego_recency: bool = False
    """The egocentric memory also says how lately each direction was seen (`egocentric_memory(recency=True)`)."""
    ego_tracking: bool = False
    """The egocentric memory also carries each remembered obstacle forward by its tracked velocity
    (`egocentric_memory(tracking=True)`: a second map)."""
    ego_carve: bool = False
    """Points of the egocentric memory that a later frame saw through are left out (`egocentric_memory(carve=
    True)`): a walker's past places are not a wall."""
    ego_mirrored: bool = False
    """The shipped policy's egocentric map, with the sectors on the wrong side of the axis
    (`egocentric_memory(mirrored=True)`); a saved SAN with an egocentric memory and no such setting has it
    (`policy.checkpoint.network_config_from_dict`), so it acts as it was trained."""
    ego_hidden: int = 64
    target_memory: bool = False
    """Also read `obs["target_memory"]` (`sim.observation.TargetMemory`: where the target was last seen, in
    the present frame), through a branch added to the output like the egocentric memory's."""

    def __post_init__(self) -> None:
        if self.ego_sectors and not self.depth_bins:
            raise ValueError("ego_sectors needs depth_bins: the egocentric memory is built from the depth profiles")
        if not 0 < self.ego_steps <= self.history_len:
            raise ValueError(f"ego_steps must be in 1..history_len ({self.history_len}), got {self.ego_steps}")


def sinusoidal_positions(length: int, dim: int) -> torch.Tensor:
    """The transformer's fixed sine/cosine position code, (length, dim)."""
    position = torch.arange(length, dtype=torch.float32)[:, None]
    frequency = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10_000.0) / dim))
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(position * frequency)
    table[:, 1::2] = torch.cos(position * frequency[: dim // 2])
    return table


class SelfAttentionNetwork(nn.Module):
    """Multi-head self-attention over the last 20 (target position, action) pairs -> 128 features."""

    def __init__(self, config: SanConfig = SanConfig()):
        super().__init__()
        if config.model_dim % config.heads:
            raise ValueError("model_dim must be a multiple of heads")
        self.config = config
        dim = config.model_dim
        # Token = [u, v, visible, v m/s, w rad/s]; the actions are scaled to [-1, 1] by one multiply-add.
        v_span = V_MAX_MPS - V_MIN_MPS
        self.register_buffer(
            "token_scale", torch.tensor([1.0, 1.0, 1.0, 2.0 / v_span, 1.0 / W_MAX_RADPS]), persistent=False
        )
        self.register_buffer(
            "token_offset",
            torch.tensor([0.0, 0.0, 0.0, -1.0 - 2.0 * V_MIN_MPS / v_span, 0.0]),
            persistent=False,
        )
        self.embed = nn.Linear(TOKEN_FEATURES, dim)
        # The depth memory's own embedding (no bias: open space, profile 0, adds nothing), added to the
        # token's; a module of its own so a student grown from one without it can start it at zero and
        # train it faster than the rest (`policy.distill.grow_depth_memory`).
        self.embed_profile = nn.Linear(config.depth_bins, dim, bias=False) if config.depth_bins else None
        self.register_buffer("positions", sinusoidal_positions(config.history_len, dim), persistent=False)
        self.norm_attention = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.attention_out = nn.Linear(dim, dim)
        self.norm_out = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, config.out_features)
        self.out_features = config.out_features
        # The egocentric memory's branch, added to the output (no bias: an empty map adds nothing), so a student
        # grown from one without it starts with `ego_out` at zero and acts as it did.
        ego_inputs = config.ego_sectors * (1 + int(config.ego_recency) + int(config.ego_tracking))
        self.ego_embed = (nn.Sequential(nn.Linear(ego_inputs, config.ego_hidden), nn.ReLU())
                          if config.ego_sectors else None)
        self.ego_out = nn.Linear(config.ego_hidden, config.out_features, bias=False) if config.ego_sectors else None
        if config.ego_sectors:
            self.register_buffer("ego_tan_bearing", sector_bearings(config.depth_bins), persistent=False)
        # The target memory's branch, built the same way (its output layer grows from zero).
        self.memory_embed = (nn.Sequential(nn.Linear(TARGET_MEMORY_FEATURES, config.ego_hidden), nn.ReLU())
                             if config.target_memory else None)
        self.memory_out = (nn.Linear(config.ego_hidden, config.out_features, bias=False)
                           if config.target_memory else None)

    def forward(
        self,
        target_history: torch.Tensor,
        action_history: torch.Tensor,
        history_mask: torch.Tensor,
        return_attention: bool = False,
        depth_history: torch.Tensor | None = None,
        target_memory: torch.Tensor | None = None,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """(B, T, 3) target rows, (B, T, 2) raw actions, (B, T) mask [, (B, T, depth_bins) profiles]
        [, (B, 4) target memory] -> (B, 128) [, (B, heads, T, T)]."""
        batch, length, _ = target_history.shape
        heads = self.config.heads
        dim = self.config.model_dim
        head_dim = dim // heads
        valid = (history_mask > 0.5).to(target_history.dtype)
        tokens = torch.cat((target_history, action_history), dim=-1)
        # Zero the padded rows' content, so whatever the env pads with never leaks in as a value.
        tokens = torch.addcmul(self.token_offset, tokens, self.token_scale) * valid[..., None]
        x = self.embed(tokens) + self.positions[:length]
        if self.embed_profile is not None:
            if depth_history is None:
                raise ValueError("this SAN has a depth memory: the observation needs 'depth_history'")
            x = x + self.embed_profile(depth_history * valid[..., None])

        qkv = self.qkv(self.norm_attention(x)).view(batch, length, 3, heads, head_dim)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).reshape(3, batch * heads, length, head_dim).unbind(0)
        key_score = ((1.0 - valid) * MASKED_SCORE).repeat_interleave(heads, dim=0)[:, None, :]
        scores = torch.baddbmm(key_score, q, k.transpose(1, 2), alpha=1.0 / math.sqrt(head_dim))
        weights = torch.softmax(scores, dim=-1)  # (B * heads, T queries, T keys)
        attended = torch.bmm(weights, v).view(batch, heads, length, head_dim).transpose(1, 2)
        x = x + self.attention_out(attended.reshape(batch, length, dim))

        pool = valid / valid.sum(dim=1, keepdim=True).clamp_min(1.0)
        pooled = torch.bmm(pool[:, None, :], x).squeeze(1)
        features = self.out(self.norm_out(pooled))
        if self.ego_embed is not None:
            ego = egocentric_memory(depth_history, action_history, valid, self.config.ego_sectors,
                                    self.config.ego_steps, self.ego_tan_bearing, recency=self.config.ego_recency,
                                    mirrored=self.config.ego_mirrored, tracking=self.config.ego_tracking,
                                    carve=self.config.ego_carve)
            features = features + self.ego_out(self.ego_embed(ego))
        if self.memory_embed is not None:
            if target_memory is None:
                raise ValueError("this SAN has a target memory: the observation needs 'target_memory'")
            features = features + self.memory_out(self.memory_embed(target_memory))
        if return_attention:
            return features, weights.view(batch, heads, length, length)
        return features


def attention_to_history(weights: torch.Tensor, history_mask: torch.Tensor) -> torch.Tensor:
    """(B, heads, T, T) weights -> (B, T): the attention each history row receives, averaged over heads and
    over the valid queries; 0 for padding rows (and for every row when the whole history is padding)."""
    valid = (history_mask > 0.5).to(weights.dtype)
    per_query = weights.mean(dim=1)  # (B, T queries, T keys)
    received = (per_query * valid[:, :, None]).sum(dim=1) / valid.sum(dim=1, keepdim=True).clamp_min(1.0)
    return received * valid
