"""The self-attention network (paper 3.3): where was the target, and what did we do about it.

Each of the last 20 steps is one token of 5 numbers: the target's image-plane centre u, v and its
visibility (from `target_history`) and the action v, w taken (from `action_history`, scaled to [-1, 1]).
Tokens are embedded, given a sinusoidal position code ("how many steps ago"), and a learned summary token
is prepended. One multi-head self-attention layer (pre-norm, residual) over all 21 tokens lets every step
attend to every other, which is the paper's formula softmax(QK^T / sqrt(d)) V; its outputs are
mean-pooled over the valid tokens (the summary token included) and projected to the paper's 128
features. Mean pooling (rather than reading the summary token alone) is what makes the history tokens'
attention to each other count: with one layer, a summary-token readout would only ever use the summary
token's own attention row. There is no feed-forward block after the attention: the paper describes none,
and on 2 CPU cores it cost a third of the SAN's time for a 5-number token.

Padding: `history_mask` is 0 for rows before the episode began. Those rows are masked as keys, so no token
attends to them (their weight is exactly 0), their content is zeroed, and the pool skips them. The summary
token is never masked, so at the first step of an episode, when every history row is padding, each softmax
still has one valid key and the output is finite.

`forward(..., return_attention=True)` also returns the attention weights, (B, heads, 21, 21) with the
summary token at index 0 (computed explicitly; without the flag the fused `scaled_dot_product_attention`
runs instead, same numbers). `attention_to_history(weights, mask)` reduces them to what the dashboard
draws: the share of attention each of the 20 history rows receives, averaged over heads and valid queries.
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
    """SAN sizes (ours, except the 20 steps and the 128 outputs, which are the paper's).

    32 dimensions carry 5 numbers per token comfortably and keep the SAN's share of a TD3 update on
    2 CPU cores small (64 dimensions cost about 1.6x as much).
    """

    history_len: int = HISTORY_LEN
    model_dim: int = 32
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
        valid = history_mask > 0.5
        token_valid = torch.cat((valid.new_ones(batch, 1), valid), dim=1)  # the summary token is always valid
        tokens = torch.cat((target_history, normalise_actions(action_history)), dim=-1)
        # Zero the padded rows' content too, so whatever the env pads with never leaks in as a value.
        tokens = self.embed(tokens * valid[..., None])
        x = torch.cat((self.summary_token.expand(batch, 1, dim), tokens), dim=1) + self.positions[: length + 1]

        q, k, v = self.qkv(self.norm_attention(x)).view(batch, length + 1, 3, heads, dim // heads).unbind(2)
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (B, heads, T+1, head_dim)
        key_mask = token_valid[:, None, None, :]
        weights = None
        if return_attention:
            scores = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(dim // heads))
            weights = F.softmax(scores.masked_fill(~key_mask, float("-inf")), dim=-1)
            attended = weights @ v
        else:
            attended = F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask)
        x = x + self.attention_out(attended.transpose(1, 2).reshape(batch, length + 1, dim))
        pool = token_valid.to(x.dtype)[..., None]
        pooled = (x * pool).sum(dim=1) / pool.sum(dim=1)
        features = self.out(self.norm_out(pooled))
        if return_attention:
            return features, weights
        return features


def attention_to_history(weights: torch.Tensor, history_mask: torch.Tensor) -> torch.Tensor:
    """(B, heads, T+1, T+1) weights -> (B, T): attention each history row receives, mean over heads and the
    valid queries (the summary token included). Padded rows get 0; the rest of each query's unit of
    attention went to the summary token."""
    query_valid = torch.cat((history_mask.new_ones(history_mask.shape[0], 1), (history_mask > 0.5).to(weights.dtype)), 1)
    per_query = weights.mean(dim=1)[:, :, 1:]  # (B, T+1 queries, T keys)
    return (per_query * query_valid[..., None]).sum(dim=1) / query_valid.sum(dim=1, keepdim=True)
