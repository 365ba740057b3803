"""The SAN: masking of padded history rows, the all-padding first step, the attention weights it exposes."""

from __future__ import annotations

import pytest
import torch

from policy.san import SAN_OUT_FEATURES, SanConfig, SelfAttentionNetwork, attention_to_history

T = 20


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """One intra-op thread: on a shared 2-core machine a second OpenMP thread mostly waits for a busy core."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _inputs(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    target_history = torch.rand(batch, T, 3, generator=g) * 2 - 1
    target_history[..., 2] = (target_history[..., 2] > 0).float()
    action_history = torch.stack(
        (torch.rand(batch, T, generator=g) * 0.55, torch.rand(batch, T, generator=g) * 3 - 1.5), dim=-1
    )
    mask = torch.ones(batch, T)
    for b in range(batch):
        mask[b, : b * 3] = 0.0  # sample b has 3b rows of padding (all padding from b = 7 on)
    return target_history, action_history, mask


def test_output_and_attention_shapes_rows_sum_to_one() -> None:
    san = SelfAttentionNetwork()
    heads = SanConfig().heads
    features, weights = san(*_inputs(9), return_attention=True)
    assert features.shape == (9, SAN_OUT_FEATURES)
    assert weights.shape == (9, heads, T, T)
    torch.testing.assert_close(weights.sum(dim=-1), torch.ones(9, heads, T))


def test_padded_rows_get_zero_attention() -> None:
    san = SelfAttentionNetwork()
    target_history, action_history, mask = _inputs(6)  # samples 0..5: 0..15 padded rows, never all
    _, weights = san(target_history, action_history, mask, return_attention=True)
    key_padded = (mask == 0)[:, None, None, :].expand_as(weights)
    assert key_padded.any()
    assert (weights[key_padded] == 0).all()  # exactly zero, from every query, in every head
    assert (weights[~key_padded] > 0).all()
    history = attention_to_history(weights, mask)
    assert history.shape == (6, T)
    assert (history[mask == 0] == 0).all()
    assert (history[mask == 1] > 0).all()
    torch.testing.assert_close(history.sum(dim=1), torch.ones(6))


def test_all_padding_history_gives_finite_output() -> None:
    san = SelfAttentionNetwork()
    target_history, action_history, _ = _inputs(3)
    mask = torch.zeros(3, T)
    features, weights = san(target_history, action_history, mask, return_attention=True)
    assert torch.isfinite(features).all() and torch.isfinite(weights).all()
    torch.testing.assert_close(weights.sum(dim=-1), torch.ones(3, SanConfig().heads, T))
    # With no history the content is gone entirely: every sample gets the same "no history yet" vector.
    torch.testing.assert_close(features, features[:1].expand(3, -1))
    assert (attention_to_history(weights, mask) == 0).all()
    features.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in san.parameters() if p.grad is not None)


def test_padding_content_is_ignored_and_valid_rows_matter() -> None:
    san = SelfAttentionNetwork()
    target_history, action_history, mask = _inputs(5)
    base = san(target_history, action_history, mask)
    scrambled_t, scrambled_a = target_history.clone(), action_history.clone()
    scrambled_t[mask == 0] = 7.0
    scrambled_a[mask == 0] = -3.0
    torch.testing.assert_close(san(scrambled_t, scrambled_a, mask), base)
    changed = target_history.clone()
    changed[:, -1, 0] += 0.5  # the newest row is valid in every sample
    assert (san(changed, action_history, mask) - base).abs().amax(dim=1).min() > 1e-4


def test_batch_samples_are_independent() -> None:
    san = SelfAttentionNetwork()
    inputs = _inputs(8)
    together = san(*inputs)
    alone = torch.cat([san(*(x[i : i + 1] for x in inputs)) for i in range(8)])
    torch.testing.assert_close(together, alone, rtol=1e-5, atol=1e-5)


def test_matches_a_reference_multi_head_attention() -> None:
    """The head split/merge is the standard one: compare with torch's MultiheadAttention on the same weights."""
    san = SelfAttentionNetwork()
    target_history, action_history, mask = _inputs(5)
    dim, heads = san.config.model_dim, san.config.heads
    reference = torch.nn.MultiheadAttention(dim, heads, batch_first=True)
    with torch.no_grad():
        reference.in_proj_weight.copy_(san.qkv.weight)
        reference.in_proj_bias.copy_(san.qkv.bias)
        reference.out_proj.weight.copy_(san.attention_out.weight)
        reference.out_proj.bias.copy_(san.attention_out.bias)
        valid = mask > 0.5
        tokens = torch.cat((target_history, action_history), dim=-1)
        tokens = (tokens * san.token_scale + san.token_offset) * valid[..., None]
        x = san.embed(tokens) + san.positions
        h = san.norm_attention(x)
        attended, ref_weights = reference(h, h, h, key_padding_mask=~valid, average_attn_weights=False)
        _, weights = san(target_history, action_history, mask, return_attention=True)
    torch.testing.assert_close(weights, ref_weights, rtol=1e-5, atol=1e-6)


def test_history_order_matters() -> None:
    """Positional encoding: the same rows in another order are a different history."""
    san = SelfAttentionNetwork()
    target_history, action_history, _ = _inputs(2)
    mask = torch.ones(2, T)
    base = san(target_history, action_history, mask)
    flipped = san(target_history.flip(1), action_history.flip(1), mask)
    assert (base - flipped).abs().max() > 1e-4


def test_depth_memory_tokens_read_the_profiles() -> None:
    san = SelfAttentionNetwork(SanConfig(depth_bins=16)).eval()
    target_history, action_history, mask = _inputs(4)
    profiles = torch.rand(4, T, 16, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a = san(target_history, action_history, mask, depth_history=profiles)
        b = san(target_history, action_history, mask, depth_history=profiles.flip(-1))
    assert a.shape == (4, SAN_OUT_FEATURES)
    assert not torch.allclose(a[:6], b[:6]), "another profile, other features"
    with pytest.raises(ValueError, match="depth_history"):
        san(target_history, action_history, mask)
    assert SelfAttentionNetwork(SanConfig()).embed_profile is None, "the paper's network is unchanged"
