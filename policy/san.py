"""The self-attention network (paper 3.3): where was the target, and what did we do about it.

Each of the last 20 steps is one token of 5 numbers: the target's image-plane centre u, v and its
visibility (from `target_history`) and the action v, w taken (from `action_history`, scaled to [-1, 1]).
Tokens are embedded, given a sinusoidal position code ("how many steps ago"), and a learned summary token
is prepended. One pre-norm transformer block (multi-head self-attention + MLP) runs over the 21 tokens and
the summary token's output, projected to 128, is the SAN feature the paper feeds to TD3.

Padding: `history_mask` is 0 for rows before the episode began. Those rows are masked as keys, so no token
attends to them (their weight is exactly 0). The summary token itself is never masked, so at the first step
of an episode, when every history row is padding, each softmax still has one valid key and the output is
finite (the summary token attends only to itself).

`forward(..., return_attention=True)` also returns the attention weights, (B, heads, 21, 21) with the
summary token at index 0; `summary_attention(weights)` picks the row the dashboard draws: how much the
summary token looked at each of the 20 history steps, averaged over heads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from robot.platform import V_MAX_MPS, V_MIN_MPS, W_MAX_RADPS
from sim.observation import HISTORY_LEN, TARGET_HISTORY_FEATURES

SAN_OUT_FEATURES = 128
"""The paper's SAN feature size (paper 3.3, 4.1)."""
TOKEN_FEATURES = TARGET_HISTORY_FEATURES + 2


@dataclass(frozen=True)
class SanConfig:
    """SAN sizes (ours, except the 20 steps and the 128 outputs, which are the paper's)."""

    history_len: int = HISTORY_LEN
    model_dim: int = 64
    heads: int = 4
    out_features: int = SAN_OUT_FEATURES


def sinusoidal_positions(length: int, dim: int) -> torch.Tensor:
    """The transformer's fixed sine/cosine position code, (length, dim)."""
    position = torch.arange(length, dtype=torch.float32)[:, None]
    frequency = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10_000.0) / dim))
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(position * frequency)
    table[:, 1::2] = torch.cos(position * frequency[: dim // 2])
    return table


def normalise_actions(action_history: torch.Tensor) -> torch.Tensor:
    """Raw [v m/s, w rad/s] -> [-1, 1] each, so the tokens' numbers share one scale."""
    v = (action_history[..., 0] - V_MIN_MPS) * (2.0 / (V_MAX_MPS - V_MIN_MPS)) - 1.0
    w = action_history[..., 1] * (1.0 / W_MAX_RADPS)
    return torch.stack((v, w), dim=-1)


class SelfAttentionNetwork(nn.Module):
    """Multi-head self-attention over the last 20 (target position, action) pairs -> 128 features."""

    def __init__(self, config: SanConfig = SanConfig()):
        super().__init__()
        if config.model_dim % config.heads:
            raise ValueError("model_dim must be a multiple of heads")
        self.config = config
        dim = config.model_dim
        self.embed = nn.Linear(TOKEN_FEATURES, dim)
        self.summary_token = nn.Parameter(torch.zeros(1, 1, dim))
        nn.init.normal_(self.summary_token, std=0.02)
        # Position 0 is the summary token; history row i (oldest first) gets position 1 + i.
        self.register_buffer("positions", sinusoidal_positions(config.history_len + 1, dim), persistent=False)
        self.norm_attention = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.attention_out = nn.Linear(dim, dim)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        self.norm_out = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, config.out_features)
        self.out_features = config.out_features

    def forward(
        self,
        target_history: torch.Tensor,
        action_history: torch.Tensor,
        history_mask: torch.Tensor,
        return_attention: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """(B, T, 3) target rows, (B, T, 2) raw actions, (B, T) mask -> (B, 128) [, (B, heads, T+1, T+1)]."""
        batch, length, _ = target_history.shape
        heads = self.config.heads
        dim = self.config.model_dim
        tokens = torch.cat((target_history, normalise_actions(action_history)), dim=-1)
        # Zero the padded rows' content too, so whatever the env pads with never leaks in as a value.
        valid = history_mask > 0.5
        tokens = self.embed(tokens * valid[..., None])
        x = torch.cat((self.summary_token.expand(batch, 1, dim), tokens), dim=1) + self.positions[: length + 1]

        q, k, v = self.qkv(self.norm_attention(x)).view(batch, length + 1, 3, heads, dim // heads).unbind(2)
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (B, heads, T+1, head_dim)
        key_valid = torch.cat((valid.new_ones(batch, 1), valid), dim=1)  # the summary key is always valid
        scores = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(dim // heads))
        scores = scores.masked_fill(~key_valid[:, None, None, :], float("-inf"))
        weights = F.softmax(scores, dim=-1)
        attended = (weights @ v).transpose(1, 2).reshape(batch, length + 1, dim)
        x = x + self.attention_out(attended)
        x = x + self.mlp(self.norm_mlp(x))
        features = self.out(self.norm_out(x[:, 0]))
        if return_attention:
            return features, weights
        return features


def summary_attention(weights: torch.Tensor) -> torch.Tensor:
    """(B, heads, T+1, T+1) weights -> (B, T): the summary token's attention on each history row, head mean."""
    return weights[:, :, 0, 1:].mean(dim=1)
