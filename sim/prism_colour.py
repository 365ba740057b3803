"""A colour image painted from the analytic depth renderer's labels: the sim camera's fast colour path.

Why: MuJoCo's renderer on this machine's software OpenGL takes 40-60 ms per 640x480 frame, and in the
simulated stack that time sits between the frame's stamp (the world state it shows) and the policy, i.e. in
the frame-to-base latency budget of 25 ms. The analytic renderer (`sim.prism_depth`) already knows, for every
pixel, the surface hit, its depth and which cylinder it is; the colour follows from that: the scene's own
material colours (the same ones the MuJoCo model uses), lit like MuJoCo's default headlight plus the top
light, so the cone detector sees the hue and saturation it sees on MuJoCo frames. It costs a few ms.

MuJoCo stays the reference and the source of the dashboard's top view: `World.render_rgb(backend="mujoco")`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from sim.prism_depth import CameraRays, DepthFrame, PrismScene

FLOOR_TILES_RGB = (np.array((0.55, 0.55, 0.55)), np.array((0.5, 0.5, 0.5)))
FLOOR_TILE_M = 0.5
WALL_RGB = (0.85, 0.85, 0.82)
TARGET_RGB = (1.0, 0.4, 0.0)
SKY_TOP_RGB, SKY_BOTTOM_RGB = np.array((0.75, 0.8, 0.88)), np.array((0.95, 0.95, 0.95))
LEVELS = 64
"""Shade levels of the lookup table (banding under 0.5 % of full scale; hue and saturation are exact)."""
AMBIENT, HEADLIGHT, TOP_LIGHT = 0.35, 0.5, 0.6
"""The model's <headlight ambient diffuse> and its overhead light's diffuse (sim/world.py)."""


class ColourPainter:
    """Per-camera constants of the colour path (sky, floor light, ray lengths); build once per camera."""

    def __init__(self, rays: CameraRays) -> None:
        self.rays = rays
        h, w = rays.height, rays.width
        self.u = rays.u.astype(np.float32)
        norm = np.sqrt(rays.dd[None, :] + rays.v2[:, None]).astype(np.float32)
        self.inv_norm = 1.0 / norm
        # Floor normal (0, 0, 1): the headlight meets it at the ray's downward slope, the top light head-on.
        self.floor_shade = np.minimum(AMBIENT + HEADLIGHT * rays.v[:, None] * self.inv_norm + TOP_LIGHT, 1.0)
        self.floor_shade = self.floor_shade.astype(np.float32)
        # The sky's "shade level" is its row: its LUT entries hold the gradient from top to bottom.
        self.sky_level = np.broadcast_to(np.round(np.linspace(0.0, LEVELS - 1, h))[:, None], (h, w)).astype(np.uint16)
        self.floor_top = int(np.searchsorted(rays.v, 0.0, side="right"))
        """First row whose rays go down (the only rows that can see the floor)."""
        self._lut_key: bytes | None = None
        self._lut = np.zeros(0, np.uint32)

    def lut(self, palette: np.ndarray) -> np.ndarray:
        """(classes * LEVELS,) packed RGBA: class k at shade level l is palette[k] * l / (LEVELS - 1)."""
        key = palette.tobytes()
        if key != self._lut_key:
            level = np.linspace(0.0, 1.0, LEVELS)[None, :, None]
            rgb = palette[:, None, :] * level
            rgb[0] = SKY_TOP_RGB + (SKY_BOTTOM_RGB - SKY_TOP_RGB) * level[0]
            rgba = np.concatenate([np.round(rgb * 255.0), np.full(rgb.shape[:2] + (1,), 255.0)], axis=-1)
            self._lut = np.ascontiguousarray(rgba.astype(np.uint8)).view(np.uint32).reshape(-1)
            self._lut_key = key
        return self._lut

    def paint(
        self,
        scene: PrismScene,
        frame: DepthFrame,
        cam_xyz: np.ndarray,
        cam_yaw: float,
        obstacle_rgb: np.ndarray,
        labels: tuple[int, int, int, int],
    ) -> np.ndarray:
        """(H, W, 3) uint8 colour image of `frame` (rendered `with_index` from this camera and pose).

        obstacle_rgb (P, 3): cylinder i gets row i % P; labels: (floor, wall, obstacle, target)."""
        floor_label, wall_label, obstacle_label, target_label = labels
        label, index = frame.label, frame.cylinder_index
        h, w = label.shape
        cos_yaw, sin_yaw = math.cos(cam_yaw), math.sin(cam_yaw)
        # World direction of every column's rays (unnormalised, horizontal part): forward + u * right.
        dir_x = cos_yaw + self.rays.u * sin_yaw
        dir_y = sin_yaw - self.rays.u * cos_yaw
        cam_x, cam_y = float(cam_xyz[0]), float(cam_xyz[1])

        # Classes: 0 sky, 1/2 floor tiles, 3 wall, 4 target, 5 + i obstacle colour i.
        palette = np.vstack([SKY_TOP_RGB, *FLOOR_TILES_RGB, WALL_RGB, TARGET_RGB, obstacle_rgb])
        cls = np.zeros((h, w), np.uint8)
        shade = np.full((h, w), AMBIENT + HEADLIGHT * 0.85, np.float32)
        floor = label == floor_label
        if self.floor_top < h:
            # The floor is only below the horizon; its tiles from the hit point (x, y) = cam + t * dir.
            rows = slice(self.floor_top, h)
            t = np.where(floor[rows], frame.depth[rows], 0.0).astype(np.float32)
            ix = np.floor((cam_x + t * dir_x.astype(np.float32)) * (1 / FLOOR_TILE_M)).astype(np.int32)
            iy = np.floor((cam_y + t * dir_y.astype(np.float32)) * (1 / FLOOR_TILE_M)).astype(np.int32)
            np.copyto(cls[rows], ((ix + iy) & 1).astype(np.uint8) + np.uint8(1), where=floor[rows])
            np.copyto(shade[rows], self.floor_shade[rows], where=floor[rows])
        cls[label == wall_label] = 3
        n_cyl = len(scene.cyl_xy)
        if index is not None and n_cyl:
            # Only the obstacles' pixels (a fraction of the frame): whole-frame passes here were a third of
            # the painting's time.
            pixels = np.flatnonzero((label == obstacle_label) & (index >= 0))
            which = index.reshape(-1)[pixels].astype(np.intp)
            cls.reshape(-1)[pixels] = (which % len(obstacle_rgb)).astype(np.uint8) + np.uint8(5)
            # Every pixel of a column that meets cylinder i meets it at the same point (vertical faces), so
            # the Lambert term from the head-on light is an (cylinders x columns) table.
            table = self._cylinder_facing(scene, cam_x, cam_y, dir_x, dir_y)
            lit = table[which * w + pixels % w]
            shade.reshape(-1)[pixels] = AMBIENT + HEADLIGHT * lit
        target = label == target_label
        if scene.cone is not None and frame.target_pixels_visible:
            rows = np.flatnonzero(target.any(axis=1))
            cols = np.flatnonzero(target.any(axis=0))
            block = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
            mask = target[block]
            cls[block][mask] = 4
            cone = scene.cone
            slope = cone.radius / math.hypot(cone.radius, cone.height)
            t = np.where(mask, frame.depth[block], 0.0)  # only the cone's pixels; others may be inf
            dx, dy = dir_x[block[1]][None, :], dir_y[block[1]][None, :]
            nx, ny = cam_x + t * dx - cone.base_xy[0], cam_y + t * dy - cone.base_xy[1]
            facing = -(nx * dx + ny * dy) / np.maximum(np.hypot(nx, ny), 1e-6) * self.inv_norm[block]
            cone_shade = AMBIENT + HEADLIGHT * math.sqrt(1 - slope * slope) * np.clip(facing, 0.0, 1.0) + TOP_LIGHT * slope
            np.copyto(shade[block], np.minimum(cone_shade, 1.0).astype(np.float32), where=mask)
        # One table lookup per pixel: (class, shade quantised to LEVELS) -> packed RGBA.
        level = (shade * np.float32(LEVELS - 1) + np.float32(0.5)).astype(np.uint16)
        np.copyto(level, self.sky_level, where=cls == 0)
        packed = np.take(self.lut(palette), cls.astype(np.uint16) * np.uint16(LEVELS) + level)
        rgba = packed.view(np.uint8).reshape(h, w, 4)
        return cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)

    def _cylinder_facing(self, scene: PrismScene, cam_x: float, cam_y: float, dir_x: np.ndarray,
                         dir_y: np.ndarray) -> np.ndarray:
        """(cylinders x columns) cosine between the outward normal where each column's ray enters each
        cylinder and the ray back to the camera (0 where it misses)."""
        cx = scene.cyl_xy[:, 0:1] - cam_x
        cy = scene.cyl_xy[:, 1:2] - cam_y
        r = scene.cyl_radius[:, None]
        dd = self.rays.dd[None, :]
        b = cx * dir_x[None, :] + cy * dir_y[None, :]
        disc = b * b - dd * (cx * cx + cy * cy - r * r)
        t = (b - np.sqrt(np.maximum(disc, 0.0))) / dd
        nx = (t * dir_x[None, :] - cx) / r
        ny = (t * dir_y[None, :] - cy) / r
        facing = -(nx * dir_x[None, :] + ny * dir_y[None, :]) / np.sqrt(dd)
        return np.where(disc > 0.0, np.clip(facing, 0.0, 1.0), 0.0).astype(np.float32).reshape(-1)
