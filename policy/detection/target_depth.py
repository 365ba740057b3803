"""The target's distance from its box: a median over the valid depth pixels of the box's centre region.

The paper reads the single depth pixel at the box centre. One pixel is fragile on a D435 (holes at edges,
speckle) and on a cone's thin top, so we take the median over a small centre region instead: the central
30 % of a triangle's box lies wholly on the triangle, so background behind the cone's flanks stays out.
Zeros (holes), NaNs and readings below MinZ or above the range are not depth; when none is left the answer
is None, never 0 m, so the policy cannot mistake "no data" for "touching".

The simulator calls this every step on its 48 x 80 depth image with the box scaled down, so the code avoids
numpy's heavier helpers (np.median costs ~15 us by itself) and handles boxes of one or two pixels or less.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

D435_MIN_Z_M = 0.17
"""D435 minimum depth at 848 x 480 (about 0.175 m); readings nearer than this are not trusted."""
D435_MAX_Z_M = 10.0
"""Beyond about 10 m the D435's depth is noise."""


def target_depth_from_box(
    depth_m: np.ndarray,
    box_xyxy: Sequence[float],
    min_z: float = D435_MIN_Z_M,
    max_z: float = D435_MAX_Z_M,
    centre_fraction: float = 0.3,
) -> float | None:
    """Median valid depth (metres) in the centre region of `box_xyxy`, or None when there is none.

    `box_xyxy` is in the depth image's pixels (pixel i spans [i, i + 1)). The region is `centre_fraction` of
    the box's width and height around its centre, but never less than the one pixel holding the centre, so
    tiny and sub-pixel boxes still get a reading. Boxes wholly outside the image give None.
    """
    height, width = depth_m.shape[:2]
    # Plain Python floats: math on numpy scalars would cost more than the whole look-up.
    x0, y0, x1, y1 = box_xyxy.tolist() if isinstance(box_xyxy, np.ndarray) else (float(v) for v in box_xyxy)
    cx = 0.5 * (x0 + x1)
    cy = 0.5 * (y0 + y1)
    half_w = 0.5 * centre_fraction * (x1 - x0)
    half_h = 0.5 * centre_fraction * (y1 - y0)
    col0 = math.floor(cx - half_w)
    row0 = math.floor(cy - half_h)
    # The pixel holding the centre is always included, hence the max with floor(c) + 1.
    col1 = max(math.ceil(cx + half_w), math.floor(cx) + 1)
    row1 = max(math.ceil(cy + half_h), math.floor(cy) + 1)
    col0 = max(col0, 0)
    row0 = max(row0, 0)
    col1 = min(col1, width)
    row1 = min(row1, height)
    if col1 <= col0 or row1 <= row0:
        return None
    region = depth_m[row0:row1, col0:col1]
    if region.size == 1:
        z = float(region.flat[0])
        return z if min_z <= z <= max_z else None
    values = region.ravel()
    # NaN fails both comparisons, so it drops out with the holes.
    valid = values[(values >= min_z) & (values <= max_z)]
    n = valid.size
    if n == 0:
        return None
    if n > 64:
        mid = n // 2
        if n % 2:
            return float(np.partition(valid, mid)[mid])
        part = np.partition(valid, (mid - 1, mid))
        return float(0.5 * (part[mid - 1] + part[mid]))
    ordered = np.sort(valid)
    mid = n // 2
    if n % 2:
        return float(ordered[mid])
    return float(0.5 * (ordered[mid - 1] + ordered[mid]))


def scale_box_xyxy(
    box_xyxy: Sequence[float], from_size_wh: tuple[int, int], to_size_wh: tuple[int, int]
) -> tuple[float, float, float, float]:
    """Map a box between two images of the same view at different resolutions (e.g. 640x480 RGB -> 80x48 depth)."""
    sx = to_size_wh[0] / from_size_wh[0]
    sy = to_size_wh[1] / from_size_wh[1]
    x0, y0, x1, y1 = box_xyxy
    return (x0 * sx, y0 * sy, x1 * sx, y1 * sy)
