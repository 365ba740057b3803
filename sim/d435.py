"""The Intel RealSense D435 as the simulator sees it: intrinsics and the depth error model.

Numbers from the D435 datasheet: colour HFOV 69.4 deg (the paper's "70 deg"); depth aligned to colour uses
the colour intrinsics; MinZ about 0.17 m at 848x480 (0.28 m at 1280x720); the camera reports 0 for "no data"
(nearer than MinZ, beyond range, holes). Depth RMS error grows with Z^2 (stereo: dZ = Z^2 * subpixel /
(f * baseline)); holes appear at depth edges, where one of the stereo imagers is occluded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_FRAME_WIDTH, MAX_FRAME_HEIGHT = 1280, 960
"""The largest colour frame the simulated camera renders (MuJoCo's offscreen framebuffer)."""


def parse_frame_size(text: str) -> tuple[int, int]:
    """"WxH" (e.g. "424x240") as (width, height) within 16..1280 x 16..960; ValueError says what is wrong."""
    try:
        width, height = (int(n) for n in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"frame size {text!r}: expected WxH, e.g. 424x240") from None
    check_frame_size(width, height)
    return width, height


def check_frame_size(width: int, height: int) -> None:
    if not (16 <= width <= MAX_FRAME_WIDTH and 16 <= height <= MAX_FRAME_HEIGHT):
        raise ValueError(f"camera size {width}x{height}: 16..{MAX_FRAME_WIDTH} x 16..{MAX_FRAME_HEIGHT} "
                         "(MuJoCo's framebuffer)")


@dataclass(frozen=True)
class D435Config:
    """Depth camera model; every effect can be switched off (noise 0, hole probability 0)."""

    width: int = 80
    height: int = 48
    hfov_deg: float = 69.4
    min_z_m: float = 0.17
    max_z_m: float = 8.0
    noise_per_m2: float = 0.004
    """Depth noise sigma = noise_per_m2 * Z^2 (0.004 -> 1.6 cm at 2 m, 6.4 cm at 4 m)."""
    edge_hole_probability: float = 0.3
    """Chance that a pixel on a depth edge reads 0."""
    edge_jump_m: float = 0.25
    """A neighbour this much farther marks a depth edge (the far side is the occluded one)."""

    @property
    def fx(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        return self.fx

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.cy / self.fy))

    def noiseless(self) -> D435Config:
        return D435Config(
            width=self.width,
            height=self.height,
            hfov_deg=self.hfov_deg,
            min_z_m=self.min_z_m,
            max_z_m=self.max_z_m,
            noise_per_m2=0.0,
            edge_hole_probability=0.0,
            edge_jump_m=self.edge_jump_m,
        )

    def ray_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalised image coordinates u (W,) and v (H,) of pixel centres: ray (u, v, 1) in camera frame."""
        u = (np.arange(self.width) + 0.5 - self.cx) / self.fx
        v = (np.arange(self.height) + 0.5 - self.cy) / self.fy
        return u, v


_NOISE_POOL = np.random.default_rng(0x5A4E).standard_normal(1 << 20, dtype=np.float32)
"""Standard-normal samples drawn once; each frame reads a window at a random offset (drawing 3,840 fresh
normals per frame costs more than the rest of the depth model together)."""


def _normal_window(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    size = int(np.prod(shape))
    if size > _NOISE_POOL.size // 2:
        return rng.standard_normal(shape, dtype=np.float32)
    offset = int(rng.integers(0, _NOISE_POOL.size - size))
    return _NOISE_POOL[offset : offset + size].reshape(shape)


def apply_depth_model(clean_z: np.ndarray, config: D435Config, rng: np.random.Generator) -> np.ndarray:
    """The depth the camera would report for a true z-depth image (inf where nothing is hit).

    Returns float32 metres with 0 for no data, exactly as the D435 does, so the policy learns on the same
    encoding it will see on the robot.
    """
    far = np.float32(config.max_z_m * 2.0)
    clean = np.minimum(clean_z, far, dtype=np.float32)  # "nothing hit" becomes a far wall
    z = clean.copy()
    if config.noise_per_m2 > 0.0:
        noise = _normal_window(rng, z.shape) * np.float32(config.noise_per_m2)
        noise *= clean
        noise *= clean
        z += noise
    if config.edge_hole_probability > 0.0:
        jump = clean[:, 1:] - clean[:, :-1]
        edge = np.zeros(z.shape, dtype=bool)
        # The far side of a jump is occluded from one imager: mark it.
        edge[:, 1:] |= jump > config.edge_jump_m
        edge[:, :-1] |= jump < -config.edge_jump_m
        rows, cols = np.nonzero(edge)
        if rows.size:
            holes = rng.random(rows.size) < config.edge_hole_probability
            z[rows[holes], cols[holes]] = 0.0
    z[(z < config.min_z_m) | (z > config.max_z_m)] = 0.0
    return z
