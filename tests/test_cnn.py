"""The depth CNN's two configurations, the depth preprocessing and the hole-aware min-pool."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy.cnn import (
    DEFAULT_FEATURES,
    PAPER_CHANNELS,
    DefaultDepthCnn,
    PaperDepthCnn,
    count_parameters,
    make_depth_cnn,
    min_pool_depth,
    normalise_depth,
)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """One intra-op thread: on a shared 2-core machine a second OpenMP thread mostly waits for a busy core."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_paper_cnn_shapes_and_parameter_count() -> None:
    cnn = PaperDepthCnn()
    depth = torch.rand(1, 1, 720, 1280)
    with torch.inference_mode():
        grid = cnn.conv(depth)
        features = cnn(depth)
    assert len([m for m in cnn.conv if isinstance(m, torch.nn.Conv2d)]) == 8
    assert all(m.kernel_size == (3, 3) for m in cnn.conv if isinstance(m, torch.nn.Conv2d))
    assert all(m.kernel_size == 2 for m in cnn.conv if isinstance(m, torch.nn.MaxPool2d))
    assert grid.shape == (1, 2048, 2, 5)
    assert features.shape == (1, 1024)
    # 8 convs (9 * c_in * c_out + c_out each) + FC (2048*2*5 -> 1024), with our channel widths.
    channels = (1, *PAPER_CHANNELS)
    expected = sum(9 * a * b + b for a, b in zip(channels[:-1], channels[1:], strict=True))
    expected += 2048 * 2 * 5 * 1024 + 1024
    n_params = count_parameters(cnn)
    print(f"paper CNN parameters: {n_params:,} (convs {count_parameters(cnn.conv):,})")
    assert n_params == expected == 46_141_056


def test_default_cnn_shapes() -> None:
    cnn = make_depth_cnn("default", (48, 80))
    assert isinstance(cnn, DefaultDepthCnn)
    assert cnn.grid_chw == (64, 3, 5)
    out = cnn(torch.rand(5, 1, 48, 80))
    assert out.shape == (5, DEFAULT_FEATURES)
    assert torch.isfinite(out).all()
    print(f"default CNN parameters: {count_parameters(cnn):,}")


def test_default_cnn_channels_last_matches_contiguous() -> None:
    cnn = DefaultDepthCnn()
    depth = torch.rand(4, 1, 48, 80)
    expected = cnn(depth)
    cnn.to(memory_format=torch.channels_last)
    got = cnn(depth.contiguous(memory_format=torch.channels_last))
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_unknown_cnn_kind_is_rejected() -> None:
    with pytest.raises(ValueError, match="unknown CNN"):
        make_depth_cnn("resnet", (48, 80))  # type: ignore[arg-type]


def test_normalise_depth_keeps_holes_and_saturates() -> None:
    depth = torch.tensor([[0.0, 2.0, 8.0, 12.0, float("nan")]])
    torch.testing.assert_close(normalise_depth(depth, 8.0), torch.tensor([[0.0, 0.25, 1.0, 1.0, 0.0]]))
    quantised = torch.tensor([[0, 51, 255]], dtype=torch.uint8)
    torch.testing.assert_close(normalise_depth(quantised, 8.0), torch.tensor([[0.0, 0.2, 1.0]]))


def _reference_min_pool(depth: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    rows = (np.arange(out_hw[0] + 1) * depth.shape[0]) // out_hw[0]
    cols = (np.arange(out_hw[1] + 1) * depth.shape[1]) // out_hw[1]
    out = np.zeros(out_hw, np.float32)
    for i in range(out_hw[0]):
        for j in range(out_hw[1]):
            block = depth[rows[i] : rows[i + 1], cols[j] : cols[j + 1]]
            valid = block[np.isfinite(block) & (block > 0)]
            out[i, j] = valid.min() if valid.size else 0.0
    return out


def test_min_pool_ignores_holes_and_keeps_all_hole_blocks_at_zero() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.2, 8.0, (480, 848)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0.0  # D435 holes
    depth[:10, :11] = 0.0  # a whole output block of holes
    depth[10:20, 0:10] = 5.0
    depth[12, 3] = 0.0  # a hole inside a valid block must not win the min
    depth[15, 4] = np.nan
    pooled = min_pool_depth(depth, (48, 80))
    assert pooled.shape == (48, 80)
    assert pooled[0, 0] == 0.0
    assert pooled[1, 0] == pytest.approx(5.0)
    np.testing.assert_array_equal(pooled, _reference_min_pool(depth, (48, 80)))
    assert (pooled[pooled > 0] >= 0.2).all()


def test_min_pool_keeps_a_thin_near_obstacle() -> None:
    depth = np.full((480, 848), 6.0, np.float32)
    depth[:, 400] = 0.5  # a one-pixel-wide pole
    pooled = min_pool_depth(depth, (48, 80))
    assert (pooled.min(axis=1) == 0.5).all()


def test_min_pool_fast_path_matches_the_block_definition():
    """Equal blocks take a reshape path; it must give exactly the per-block minimum of valid readings."""
    from policy.cnn import min_pool_depth

    rng = np.random.default_rng(3)
    depth = rng.uniform(0.1, 9.0, (96, 160)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0
    depth[rng.random(depth.shape) < 0.05] = np.nan
    depth[:2, :2] = 0.0  # one block with no valid reading at all
    for valid_range in (None, (0.17, 8.0)):
        pooled = min_pool_depth(depth, (48, 80), valid_range)
        lo, hi = valid_range or (1e-30, np.inf)
        expected = np.zeros((48, 80), np.float32)
        for r in range(48):
            for c in range(80):
                block = depth[2 * r : 2 * r + 2, 2 * c : 2 * c + 2]
                ok = block[(block >= lo) & (block <= hi)]
                expected[r, c] = ok.min() if ok.size else 0.0
        np.testing.assert_array_equal(pooled, expected)
