"""Emulated target detection for training: what a detector would report, from geometry, with its errors.

Rendering RGB and running a detector every training step would cost tens of ms; instead the cone's box is
projected from its true pose, its visibility comes from the depth renderer's label map (how many of the
cone's pixels are not hidden behind something), and a detector's errors are added: centre and size jitter,
random drop-outs that grow with occlusion and distance, nothing beyond the detector's range. The target
depth is then read as the robot reads it: the box's centre region at the D435's full depth resolution (a
few rays, not a whole frame), through the D435 error model, then `target_depth_from_box`, the function the
robot uses, so holes, noise and MinZ behave as on the robot.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from policy.detection.target_depth import target_depth_from_box
from sim.d435 import D435Config, apply_depth_model
from sim.layout import TARGET_BASE_RADIUS_M, TARGET_HEIGHT_M

_RING = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)


@dataclass(frozen=True)
class DetectionEmulation:
    """Error model of the detector (ours; set all to 0 for a perfect detector)."""

    max_range_m: float = 10.0
    min_visible_fraction: float = 0.25
    dropout: float = 0.02
    dropout_per_occlusion: float = 0.15
    """Extra drop-out probability at full occlusion (scaled by the hidden fraction)."""
    centre_jitter: float = 0.0016
    """Standard deviation of the box centre, as a fraction of the image width (1 px at 640; the cone
    detector's measured centre error on MuJoCo frames is 0.5-1.1 px)."""
    size_jitter: float = 0.05
    """Relative standard deviation of the box size."""

    def perfect(self) -> DetectionEmulation:
        return DetectionEmulation(self.max_range_m, self.min_visible_fraction, 0.0, 0.0, 0.0, 0.0)


@dataclass
class EmulatedDetection:
    """One frame's detection; `box_px` is in the depth image's pixels (x0, y0, x1, y1)."""

    detected: bool
    in_view: bool
    visible_fraction: float
    box_px: tuple[float, float, float, float]
    u: float
    v: float
    width_fraction: float
    height_fraction: float
    depth_m: float | None

    @staticmethod
    def missing(in_view: bool = False, visible_fraction: float = 0.0) -> EmulatedDetection:
        return EmulatedDetection(False, in_view, visible_fraction, (0.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.0, None)


def project_target_box(
    target_xy: np.ndarray, cam_xyz: np.ndarray, cam_yaw: float, camera: D435Config
) -> tuple[float, float, float, float] | None:
    """The cone's bounding box in image pixels, clipped to the image; None when it is out of view."""
    c, s = math.cos(cam_yaw), math.sin(cam_yaw)
    px = np.concatenate([target_xy[0] + TARGET_BASE_RADIUS_M * np.cos(_RING), [target_xy[0]]])
    py = np.concatenate([target_xy[1] + TARGET_BASE_RADIUS_M * np.sin(_RING), [target_xy[1]]])
    pz = np.concatenate([np.zeros(len(_RING)), [TARGET_HEIGHT_M]])
    dx, dy, dz = px - cam_xyz[0], py - cam_xyz[1], pz - cam_xyz[2]
    forward = c * dx + s * dy
    right = s * dx - c * dy
    down = -dz
    front = forward > 0.02
    if not front.any():
        return None
    if not front.all():
        # Part of the cone is beside/behind the camera: it fills the image edge on its side.
        forward = np.where(front, forward, 0.02)
    x = camera.fx * right / forward + camera.cx
    y = camera.fy * down / forward + camera.cy
    x0, x1 = float(x.min()), float(x.max())
    y0, y1 = float(y.min()), float(y.max())
    x0, x1 = max(x0, 0.0), min(x1, float(camera.width))
    y0, y1 = max(y0, 0.0), min(y1, float(camera.height))
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


DETECTOR_CAMERA = D435Config(width=640, height=480)
"""The colour stream the detector runs on: boxes, u, v, w and h are in its pixels, as on the robot."""
FULL_RESOLUTION = D435Config(width=848, height=480)
"""The D435 depth stream the robot reads the target depth from (aligned to colour)."""


def convert_box(box: tuple[float, float, float, float], src: D435Config, dst: D435Config) -> tuple[float, ...]:
    """A box in `src` pixels expressed in `dst` pixels (same optical centre and HFOV, possibly other aspect)."""
    x0, y0, x1, y1 = box
    sx, sy = dst.fx / src.fx, dst.fy / src.fy
    return (
        (x0 - src.cx) * sx + dst.cx,
        (y0 - src.cy) * sy + dst.cy,
        (x1 - src.cx) * sx + dst.cx,
        (y1 - src.cy) * sy + dst.cy,
    )


def label_box(label: np.ndarray, target_label: int) -> tuple[float, float, float, float] | None:
    """Bounding box (pixels) of the pixels that see the target, or None."""
    rows = np.flatnonzero(np.any(label == target_label, axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(np.any(label[rows[0] : rows[-1] + 1] == target_label, axis=0))
    return float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1)


def emulate_detection(
    target_xy: np.ndarray,
    cam_xyz: np.ndarray,
    cam_yaw: float,
    visible_fraction: float,
    read_depth: Callable[[tuple[float, float, float, float]], float | None],
    model: DetectionEmulation,
    rng: np.random.Generator,
    visible_box: tuple[float, float, float, float] | None = None,
    camera: D435Config = DETECTOR_CAMERA,
) -> EmulatedDetection:
    """What the detector reports this frame, in `camera` pixels (the detector's colour image).

    `visible_box` (in `camera` pixels) bounds the target's unoccluded pixels: a real detector boxes only the
    visible part of a partly hidden cone, so the geometric box is cut to it. `read_depth(box_px)` gives the
    target depth at the box.
    """
    box = project_target_box(target_xy, cam_xyz, cam_yaw, camera)
    if box is None:
        return EmulatedDetection.missing()
    distance = float(np.hypot(target_xy[0] - cam_xyz[0], target_xy[1] - cam_xyz[1]))
    if distance > model.max_range_m or visible_fraction < model.min_visible_fraction:
        return EmulatedDetection.missing(True, visible_fraction)
    p_drop = model.dropout + model.dropout_per_occlusion * (1.0 - visible_fraction)
    noise = rng.standard_normal(3)
    if rng.random() < p_drop:
        return EmulatedDetection.missing(True, visible_fraction)
    x0, y0, x1, y1 = box
    if visible_box is not None and visible_fraction < 0.95:
        x0, y0 = max(x0, visible_box[0]), max(y0, visible_box[1])
        x1, y1 = min(x1, visible_box[2]), min(y1, visible_box[3])
        if x1 <= x0 or y1 <= y0:
            x0, y0, x1, y1 = box
    w, h = (x1 - x0), (y1 - y0)
    cx = 0.5 * (x0 + x1) + noise[0] * model.centre_jitter * camera.width
    cy = 0.5 * (y0 + y1) + noise[1] * model.centre_jitter * camera.width
    scale = max(0.5, 1.0 + noise[2] * model.size_jitter)
    w, h = w * scale, h * scale
    x0, x1 = max(cx - w / 2, 0.0), min(cx + w / 2, float(camera.width))
    y0, y1 = max(cy - h / 2, 0.0), min(cy + h / 2, float(camera.height))
    if x1 <= x0 or y1 <= y0:
        return EmulatedDetection.missing(True, visible_fraction)
    depth = read_depth((x0, y0, x1, y1))
    return EmulatedDetection(
        detected=True,
        in_view=True,
        visible_fraction=visible_fraction,
        box_px=(x0, y0, x1, y1),
        u=float(np.clip(2.0 * (0.5 * (x0 + x1)) / camera.width - 1.0, -1.0, 1.0)),
        v=float(np.clip(2.0 * (0.5 * (y0 + y1)) / camera.height - 1.0, -1.0, 1.0)),
        width_fraction=(x1 - x0) / camera.width,
        height_fraction=(y1 - y0) / camera.height,
        depth_m=depth,
    )


def full_resolution_target_depth(
    box_px: tuple[float, float, float, float],
    camera: D435Config,
    depth_rays: Callable[[np.ndarray, np.ndarray, float], np.ndarray],
    rng: np.random.Generator,
    centre_fraction: float = 0.3,
    max_samples: int = 7,
) -> float | None:
    """Target depth from the full-resolution pixels of the box's centre region (subsampled to at most 7x7).

    `box_px` is in `camera`'s pixels; `depth_rays(u, v, max_range)` casts the rays (normalised image
    coordinates) and returns clean z-depth.
    """
    full = FULL_RESOLUTION
    x0, y0, x1, y1 = convert_box(box_px, camera, full)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    half_w = max(0.5, 0.5 * centre_fraction * (x1 - x0))
    half_h = max(0.5, 0.5 * centre_fraction * (y1 - y0))
    cols = np.arange(max(int(cx - half_w), 0), min(int(np.ceil(cx + half_w)), full.width))
    rows = np.arange(max(int(cy - half_h), 0), min(int(np.ceil(cy + half_h)), full.height))
    if cols.size == 0 or rows.size == 0:
        return None
    cols = cols[np.linspace(0, cols.size - 1, min(cols.size, max_samples)).astype(int)]
    rows = rows[np.linspace(0, rows.size - 1, min(rows.size, max_samples)).astype(int)]
    u = (cols + 0.5 - full.cx) / full.fx
    v = (rows + 0.5 - full.cy) / full.fy
    patch = apply_depth_model(depth_rays(u, v, camera.max_z_m * 2.0), camera, rng)
    return target_depth_from_box(patch, (0, 0, patch.shape[1], patch.shape[0]), camera.min_z_m, camera.max_z_m, 1.0)
