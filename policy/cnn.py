"""The depth CNN (paper 3.2) in two sizes, and the depth preprocessing both share.

- `paper`: the paper's network, exactly as described: a 1x720x1280 depth image, 8 blocks of
  [3x3 conv (padding 1) -> ReLU -> 2x2 max-pool], which floors 720x1280 down to 2x5, with the channel
  widths of `PAPER_CHANNELS` ending at the paper's 2048; then a fully connected layer from 2048*2*5 to the
  paper's 1024 features. The paper gives neither the intermediate widths nor the activation; ours double
  at every block (8 -> 2048, the usual VGG-style progression) and use ReLU. About 45 M parameters, so it
  trains on a GPU, not here.
- `default`: sized for training on 2 CPU cores at the 48x80 min-pooled depth the simulator serves. A 4x4
  stride-4 "patchify" first convolution cuts the pixel count by 16 at almost no cost, two small 3x3
  stride-2 convolutions follow (to 64 x 3 x 5, each cell about 14 x 14 degrees of the view), then a linear
  layer with LayerNorm to `DEFAULT_FEATURES`. The budget is a TD3 update at batch 128 under 25 ms (see
  `policy.td3.bench_td3_updates`); a stride-1 third conv (32 x 6 x 10) cost 1.5x as much.

Depth enters both as metres -> [0, 1] over `depth_max_m`, with holes (0 = no data) kept as 0. A hole is
therefore indistinguishable from "touching the lens"; the D435's MinZ (~0.17 m) means real depth never
gets that close, and the safety supervisor's ultrasonic covers the last centimetres.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import nn

CnnKind = Literal["default", "paper"]

PAPER_INPUT_HW = (720, 1280)
PAPER_CHANNELS = (16, 32, 64, 128, 256, 512, 1024, 2048)
"""Output channels of the paper CNN's 8 conv layers (ours: the paper fixes only the last, 2048)."""
PAPER_GRID_HW = (2, 5)
PAPER_FEATURES = 1024

DEFAULT_INPUT_HW = (48, 80)
DEFAULT_CHANNELS = (16, 32, 64)
"""Patchify conv 4x4/4 -> 16 ch at 12x20; 3x3/2 -> 32 ch at 6x10; 3x3/2 -> 64 ch at 3x5 (like the paper's 2x5)."""
DEFAULT_FEATURES = 192


def normalise_depth(depth_m: torch.Tensor, depth_max_m: float) -> torch.Tensor:
    """Metres -> [0, 1] by `depth_max_m`; holes (0) stay 0 and anything beyond the range saturates at 1.

    A uint8 tensor is taken to be the replay buffer's quantisation over [0, depth_max_m] (0..255), so the
    buffer's frames and the live float frames land on the same scale.
    """
    if depth_m.dtype == torch.uint8:
        return depth_m.float().mul_(1.0 / 255.0)
    depth = torch.nan_to_num(depth_m.float(), nan=0.0, posinf=0.0, neginf=0.0)
    return (depth * (1.0 / depth_max_m)).clamp_(0.0, 1.0)


def _block_starts(size_in: int, size_out: int) -> np.ndarray:
    """Start index of each of `size_out` non-overlapping blocks that tile `size_in` (as even as possible)."""
    if size_out > size_in:
        raise ValueError(f"cannot min-pool {size_in} pixels up to {size_out}")
    return (np.arange(size_out) * size_in) // size_out


def min_pool_depth(depth_hw: np.ndarray, out_hw: tuple[int, int],
                   valid_range: tuple[float, float] | None = None) -> np.ndarray:
    """Down-sample a depth image (metres) by taking the nearest valid return in each block.

    Min-pooling keeps thin obstacles that averaging would wash out, and treating holes (0, NaN, inf,
    negative) as "no data" rather than "distance 0" keeps the D435's invalid pixels from turning into
    phantom obstacles; a block with no valid pixel at all stays 0 (a hole) in the output. Blocks tile the
    input without overlap and need not be the same size, so 480x848 -> 48x80 works (10 x 10-11 pixels).
    `valid_range` (lo > 0, hi): readings outside it count as holes too (the sensor's MinZ and range).
    """
    depth = np.asarray(depth_hw, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"expected an (H, W) depth image, got shape {depth.shape}")
    # NaN and non-positive readings become +inf ("no data"); +inf stays, so a min over a block sees only
    # valid returns (one pass instead of isfinite, compare, where).
    if valid_range is None:
        work = np.where(depth > 0.0, depth, np.float32(np.inf))
    else:
        lo, hi = valid_range
        if not lo > 0.0:
            raise ValueError(f"valid_range starts at {lo}: it must exclude 0 (no data)")
        work = np.where((depth >= lo) & (depth <= hi), depth, np.float32(np.inf))
    (height, width), (out_h, out_w) = depth.shape, out_hw
    if out_h <= height and out_w <= width and height % out_h == 0 and width % out_w == 0:
        # Equal blocks (e.g. 384x640 -> 48x80): a reshape and one reduction, several times faster.
        # Rows first, then columns: two contiguous reductions (one over both axes at once is 6x slower).
        rows_min = work.reshape(out_h, height // out_h, width).min(axis=1)
        pooled = rows_min.reshape(out_h, out_w, width // out_w).min(axis=2)
        pooled[np.isinf(pooled)] = 0.0
        return pooled
    rows = _block_starts(depth.shape[0], out_hw[0])
    cols = _block_starts(depth.shape[1], out_hw[1])
    pooled = np.minimum.reduceat(np.minimum.reduceat(work, rows, axis=0), cols, axis=1)
    pooled[~np.isfinite(pooled)] = 0.0
    return pooled


class PaperDepthCnn(nn.Module):
    """The paper's 8-layer CNN: 1x720x1280 -> 2048x2x5 -> FC 1024 (see the module docstring)."""

    def __init__(
        self, input_hw: tuple[int, int] = PAPER_INPUT_HW, channels: tuple[int, ...] = PAPER_CHANNELS
    ):
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = 1
        height, width = input_hw
        for out_ch in channels:
            layers += [nn.Conv2d(in_ch, out_ch, 3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(2)]
            in_ch = out_ch
            height, width = height // 2, width // 2
        if height < 1 or width < 1:
            raise ValueError(f"input {input_hw} is too small for {len(channels)} 2x2 pools")
        self.conv = nn.Sequential(*layers)
        self.grid_chw = (in_ch, height, width)
        self.fc = nn.Sequential(
            nn.Flatten(), nn.Linear(in_ch * height * width, PAPER_FEATURES), nn.ReLU(inplace=True)
        )
        self.out_features = PAPER_FEATURES

    def forward(self, depth01: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) depth in [0, 1] -> (B, 1024)."""
        return self.fc(self.conv(depth01))


class DefaultDepthCnn(nn.Module):
    """CPU-sized CNN for 48x80 depth: patchify conv, two 3x3 convs, linear + LayerNorm (module docstring)."""

    def __init__(
        self,
        input_hw: tuple[int, int] = DEFAULT_INPUT_HW,
        channels: tuple[int, int, int] = DEFAULT_CHANNELS,
        out_features: int = DEFAULT_FEATURES,
    ):
        super().__init__()
        c1, c2, c3 = channels
        self.conv = nn.Sequential(
            nn.Conv2d(1, c1, kernel_size=4, stride=4),
            nn.ReLU(inplace=True),
            nn.Conv2d(c1, c2, kernel_size=3, stride=2, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c2, c3, kernel_size=3, stride=2, padding=1),
            nn.ReLU(inplace=True),
        )
        with torch.no_grad():
            grid = self.conv(torch.zeros(1, 1, *input_hw)).shape[1:]
        self.grid_chw = tuple(int(s) for s in grid)
        flat = int(np.prod(self.grid_chw))
        # LayerNorm keeps the critic-trained features on a fixed scale for the actor and the target nets.
        self.fc = nn.Sequential(nn.Linear(flat, out_features), nn.LayerNorm(out_features))
        self.out_features = out_features

    def forward(self, depth01: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) depth in [0, 1] -> (B, out_features)."""
        grid = self.conv(depth01)
        # Flatten in (H, W, C) order: a view of a channels_last grid, so neither the flatten nor its
        # gradient (which would come back NCHW and hit PyTorch's slow mixed-layout ReLU backward) copies.
        return self.fc(grid.permute(0, 2, 3, 1).flatten(1))


def make_depth_cnn(kind: CnnKind, input_hw: tuple[int, int]) -> nn.Module:
    """The CNN of one configuration for depth images of `input_hw`."""
    if kind == "paper":
        return PaperDepthCnn(input_hw)
    if kind == "default":
        return DefaultDepthCnn(input_hw)
    raise ValueError(f"unknown CNN configuration {kind!r} (expected 'default' or 'paper')")


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
