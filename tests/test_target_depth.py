"""Target depth from a box: median of valid pixels in the centre region; None, never 0 m, when there are none."""

from __future__ import annotations

import math

import numpy as np
import pytest

from policy.detection.bench import bench_target_depth
from policy.detection.target_depth import D435_MAX_Z_M, D435_MIN_Z_M, scale_box_xyxy, target_depth_from_box


def _depth(h: int = 48, w: int = 80, value: float = 3.0) -> np.ndarray:
    return np.full((h, w), value, np.float32)


def test_uniform_depth_is_returned():
    assert target_depth_from_box(_depth(value=2.5), (30, 10, 50, 40)) == pytest.approx(2.5)


def test_holes_and_below_min_z_are_not_depth():
    depth = _depth(value=2.0)
    region = depth[20:30, 35:45]
    region[::2] = 0.0  # holes
    region[1::4] = 0.1  # nearer than MinZ: the D435 reports garbage or nothing there
    assert target_depth_from_box(depth, (35, 20, 45, 30), centre_fraction=1.0) == pytest.approx(2.0)


def test_nan_and_beyond_max_z_are_not_depth():
    depth = _depth(value=1.5)
    depth[20:25, 35:45] = np.nan
    depth[25:30, 35:40] = 50.0
    assert target_depth_from_box(depth, (35, 20, 45, 30), centre_fraction=1.0, max_z=10.0) == pytest.approx(
        1.5
    )


@pytest.mark.parametrize("fill", [0.0, 0.05, np.nan, 99.0])
def test_no_valid_depth_is_none_not_zero(fill):
    depth = _depth(value=fill)
    assert target_depth_from_box(depth, (10, 10, 30, 30)) is None


def test_min_z_default_is_the_d435s():
    depth = _depth(value=0.16)
    assert target_depth_from_box(depth, (10, 10, 30, 30)) is None
    depth[:] = 0.18
    assert target_depth_from_box(depth, (10, 10, 30, 30)) == pytest.approx(0.18)
    assert pytest.approx(0.17) == D435_MIN_Z_M


def test_median_is_robust_to_a_minority_of_outliers():
    rng = np.random.default_rng(0)
    depth = _depth(h=480, w=640, value=7.0)  # far wall behind the cone
    depth[200:340, 280:360] = 2.0 + rng.normal(0, 0.01, (140, 80)).astype(np.float32)
    # A quarter of the centre region is wall seen through a gap (or noise spikes).
    depth[255:270, 308:332] = 7.0
    z = target_depth_from_box(depth, (280, 200, 360, 340))
    assert z == pytest.approx(2.0, abs=0.02)


def test_centre_region_of_a_triangle_box_stays_on_the_triangle():
    """The cone's flanks leave background in the box's corners; the centre 30 % must not see it."""
    h, w = 140, 80
    depth = np.full((h, w), 6.0, np.float32)
    for row in range(h):
        half = 0.5 * w * row / h
        depth[row, int(round(w / 2 - half)) : int(round(w / 2 + half))] = 1.2
    assert target_depth_from_box(depth, (0, 0, w, h)) == pytest.approx(1.2)
    # The whole box would be dominated by background.
    assert target_depth_from_box(depth, (0, 0, w, h), centre_fraction=1.0) == pytest.approx(6.0)


def test_even_count_median_is_the_mean_of_the_middle_pair():
    depth = _depth(value=0.0)
    depth[10, 10:14] = [1.0, 2.0, 3.0, 10.0]
    assert target_depth_from_box(depth, (10, 10, 14, 11), centre_fraction=1.0) == pytest.approx(2.5)


def test_large_region_uses_the_same_median():
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 5.0, (480, 640)).astype(np.float32)
    for box in [
        (100, 100, 400, 400),
        (100, 100, 401, 400),
    ]:  # odd and even counts above the sort/partition cut
        x0, y0, x1, y1 = box
        expected = float(np.median(depth[y0:y1, x0:x1]))
        assert target_depth_from_box(depth, box, centre_fraction=1.0, max_z=10.0) == pytest.approx(expected)


@pytest.mark.parametrize(
    ("box", "pixel"),
    [
        ((40.0, 24.0, 41.0, 25.0), (24, 40)),  # exactly one pixel
        ((40.2, 24.3, 40.6, 24.9), (24, 40)),  # sub-pixel, inside one pixel
        ((0.0, 0.0, 0.4, 0.4), (0, 0)),  # tiny, at the image corner
        ((79.5, 47.5, 80.0, 48.0), (47, 79)),  # tiny, at the opposite corner
    ],
)
def test_tiny_boxes_read_the_pixel_holding_their_centre(box, pixel):
    depth = np.arange(48 * 80, dtype=np.float32).reshape(48, 80) / 1000.0 + 0.5
    assert target_depth_from_box(depth, box, max_z=100.0) == pytest.approx(float(depth[pixel]))


def test_two_by_two_box_centred_on_a_corner_reads_its_four_pixels():
    """Its centre straddles four pixels, so all four are 'the centre'."""
    depth = np.arange(48 * 80, dtype=np.float32).reshape(48, 80) / 1000.0 + 0.5
    expected = float(np.median(depth[24:26, 40:42]))
    assert target_depth_from_box(depth, (40.0, 24.0, 42.0, 26.0), max_z=100.0) == pytest.approx(expected)


def test_one_pixel_hole_is_none():
    depth = _depth()
    depth[24, 40] = 0.0
    assert target_depth_from_box(depth, (40.0, 24.0, 41.0, 25.0)) is None


def test_two_pixel_box_ignores_its_hole():
    depth = _depth(value=2.0)
    depth[24, 40] = 0.0
    assert target_depth_from_box(depth, (40.0, 24.0, 42.0, 25.0), centre_fraction=1.0) == pytest.approx(2.0)


def test_boxes_partly_outside_are_clipped_and_wholly_outside_are_none():
    depth = _depth(value=4.0)
    assert target_depth_from_box(depth, (-10, -10, 4, 4), centre_fraction=1.0) == pytest.approx(4.0)
    assert target_depth_from_box(depth, (100, 10, 120, 20)) is None
    assert target_depth_from_box(depth, (-20, 10, -5, 20)) is None


def test_numpy_box_gives_the_same_answer():
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.2, 6.0, (48, 80)).astype(np.float32)
    box = (12.3, 8.7, 30.1, 29.9)
    assert target_depth_from_box(depth, np.array(box)) == target_depth_from_box(depth, box)


def test_scaled_box_from_rgb_to_sim_depth():
    """The simulator's flow: a box in 640 x 480 RGB pixels, scaled to its 80 x 48 depth image."""
    depth = _depth(value=6.0)
    depth[20:30, 35:45] = 1.7  # the cone in depth pixels
    rgb_box = (280.0, 200.0, 360.0, 300.0)
    box = scale_box_xyxy(rgb_box, (640, 480), (80, 48))
    assert box == pytest.approx((35.0, 20.0, 45.0, 30.0))
    assert target_depth_from_box(depth, box) == pytest.approx(1.7)


def _centre_slices(box: tuple[float, float, float, float]) -> tuple[slice, slice]:
    """The centre region (30 % of the box, at least the centre pixel) as the module documents it."""
    x0, y0, x1, y1 = box
    cx, cy, half_w, half_h = 0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.15 * (x1 - x0), 0.15 * (y1 - y0)
    rows = slice(max(math.floor(cy - half_h), 0), max(math.ceil(cy + half_h), math.floor(cy) + 1))
    cols = slice(max(math.floor(cx - half_w), 0), max(math.ceil(cx + half_w), math.floor(cx) + 1))
    return rows, cols


def test_sim_step_path_reads_only_the_centre_and_skips_numpy_median(monkeypatch):
    """The per-step cost rests on two choices: touch only the centre region, and never call np.median.

    The cost itself is a benchmark figure (`sanav bench detection` reports `target_depth`), never a test
    assertion on a shared machine; this test pins the choices that keep it low, deterministically.
    """
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.0, 6.0, (48, 80)).astype(np.float32)
    boxes = [
        (30.0, 20.0, 38.0, 32.0),
        (40.2, 24.1, 41.0, 25.0),
        (10.0, 5.0, 12.0, 7.0),
        (0.0, 0.0, 80.0, 48.0),
    ]
    reference = []
    for box in boxes:
        region = depth[_centre_slices(box)]
        reference.append(float(np.median(region[(region >= D435_MIN_Z_M) & (region <= D435_MAX_Z_M)])))

    def forbidden(*_args, **_kwargs):
        raise AssertionError("np.median / np.percentile on the per-step path")

    for name in ("median", "nanmedian", "percentile", "nanpercentile", "quantile"):
        monkeypatch.setattr(np, name, forbidden)
    for box, want in zip(boxes, reference, strict=True):
        centre = _centre_slices(box)
        # Valid depth everywhere outside the centre, so any read outside it would move the answer.
        changed_outside = np.full_like(depth, 0.5)
        changed_outside[centre] = depth[centre]
        assert target_depth_from_box(depth, box) == pytest.approx(want), box
        assert target_depth_from_box(changed_outside, box) == pytest.approx(want), box


def test_bench_reports_microseconds():
    result = bench_target_depth(repeats=200)
    assert set(result) == {
        "sim_48x80_box_8x12_median_us",
        "sim_48x80_box_1px_median_us",
        "cam_480x640_box_80x140_median_us",
    }
    assert all(math.isfinite(v) and v > 0 for v in result.values())
