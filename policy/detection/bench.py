"""Timing of the detection path, for `sanav bench detection`, and the synthetic scenes it (and the tests) use.

Every function returns a plain dict of numbers so the CLI can print it or write it as JSON. The cone detector is
timed on one core (OpenCV's thread pool is pinned to 1 while timing), because on the robot the policy, the
safety supervisor and the drivers share a small CPU. The YOLO path is split into our pre-processing
(letterbox + tensor), the model itself and our post-processing (decode + NMS + mapping back), so a slow frame
can be blamed on the right part.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from policy.detection.cone import ConeDetector
from policy.detection.target_depth import target_depth_from_box
from policy.detection.yolo import YoloOnnxDetector, letterbox, postprocess, to_input_tensor

CONE_ORANGE_RGB = (235, 95, 15)
"""A safety cone under indoor light; the simulator's rgba (1.0, 0.4, 0.0) is (255, 102, 0), the same hue."""
DISTRACTOR_COLOURS_RGB = {
    "ball": (240, 110, 20),  # orange-ish, round
    "box": (240, 100, 10),  # orange-ish, square
    "red_triangle": (210, 25, 25),
    "yellow_triangle": (240, 215, 20),
    "skin_blob": (198, 134, 66),  # hue and saturation inside the cone's colour gate: only shape rejects it
    "brown_box": (139, 69, 19),  # likewise
}
DISTRACTORS = tuple(DISTRACTOR_COLOURS_RGB)


@dataclass(frozen=True)
class SyntheticScene:
    """A painted frame and where its cone is (None when there is none)."""

    rgb: np.ndarray
    cone_box: tuple[float, float, float, float] | None
    """Box of the whole drawn cone, occluded parts included (xyxy, exclusive right/bottom edge)."""
    visible_cone_box: tuple[float, float, float, float] | None
    """Box of the cone pixels left visible after occlusion."""


def synthetic_scene(
    rng: np.random.Generator,
    width: int = 640,
    height: int = 480,
    cone_box: Sequence[float] | None = (280, 200, 360, 340),
    cone_top_ratio: float = 0.2,
    cone_rgb: Sequence[int] = CONE_ORANGE_RGB,
    white_band: bool = False,
    brightness: float = 1.0,
    illumination_gradient: float = 0.0,
    noise_sigma: float = 0.0,
    occlusion: float = 0.0,
    distractors: Sequence[str] = (),
) -> SyntheticScene:
    """Paint a grey room with an orange cone (a trapezoid, optionally with a white band) and distractors.

    - `cone_box`: x0, y0, x1, y1 of the cone's base/top extent, or None for no cone.
    - `brightness` multiplies the whole frame (exposure), `illumination_gradient` adds a left-to-right ramp of
      +-that fraction, and the cone gets its own side-to-side shading as a lit cylinder would.
    - `occlusion`: fraction of the cone's width hidden by a grey post in front of its lower right.
    - `distractors`: names from `DISTRACTORS`, placed in free cells of a 4 x 3 grid, away from the cone.
    """
    img = np.empty((height, width, 3), np.float32)
    horizon = int(0.45 * height)
    img[:horizon] = (200, 200, 196)  # wall
    img[horizon:] = (120, 120, 124)  # floor
    img[horizon:] *= np.linspace(0.85, 1.1, height - horizon, dtype=np.float32)[:, None, None]
    # A dark grey cylinder and a white door as colourless clutter.
    cv2.rectangle(
        img, (int(0.05 * width), int(0.2 * height)), (int(0.1 * width), int(0.8 * height)), (60, 60, 62), -1
    )
    cv2.rectangle(
        img, (int(0.85 * width), int(0.05 * height)), (int(0.95 * width), horizon), (245, 245, 245), -1
    )

    cells_taken: set[tuple[int, int]] = set()
    box_drawn = visible = None
    if cone_box is not None:
        x0, y0, x1, y1 = (float(v) for v in cone_box)
        cone_mask = np.zeros((height, width), np.uint8)
        xc, top_half = 0.5 * (x0 + x1), 0.5 * cone_top_ratio * (x1 - x0)
        poly = np.array([[x0, y1 - 1], [x1 - 1, y1 - 1], [xc + top_half, y0], [xc - top_half, y0]])
        cv2.fillPoly(cone_mask, [np.round(poly).astype(np.int32)], 1)
        ys, xs = np.nonzero(cone_mask)
        box_drawn = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
        shade = 0.72 + 0.45 * np.clip((np.arange(width) - x0) / max(x1 - x0, 1.0), 0, 1)
        colour = np.asarray(cone_rgb, np.float32)[None, :] * shade[xs, None]
        img[ys, xs] = colour
        if white_band:
            band = (ys >= y0 + 0.4 * (y1 - y0)) & (ys < y0 + 0.55 * (y1 - y0))
            img[ys[band], xs[band]] = 235.0
        vis = cone_mask.astype(bool)
        if occlusion > 0:
            ox0 = int(round(x1 - occlusion * (x1 - x0)))
            oy0 = int(round(y0 + 0.45 * (y1 - y0)))
            img[oy0 : int(y1) + 4, ox0 : int(x1) + 4] = (110, 110, 110)
            vis[oy0 : int(y1) + 4, ox0 : int(x1) + 4] = False
        vy, vx = np.nonzero(vis)
        visible = (float(vx.min()), float(vy.min()), float(vx.max() + 1), float(vy.max() + 1))
        cells_taken = _cells_overlapping((x0 - 20, y0 - 20, x1 + 20, y1 + 20), width, height)

    free = [(r, c) for r in range(3) for c in range(4) if (r, c) not in cells_taken]
    rng.shuffle(free)
    if len(distractors) > len(free):
        raise ValueError(f"{len(distractors)} distractors do not fit in {len(free)} free cells")
    for name, (row, col) in zip(distractors, free, strict=False):
        _paint_distractor(img, name, row, col, rng)

    if illumination_gradient:
        img *= np.linspace(1 - illumination_gradient, 1 + illumination_gradient, width, dtype=np.float32)[
            None, :, None
        ]
    img *= brightness
    if noise_sigma:
        img += rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
    rgb = np.clip(img, 0, 255).astype(np.uint8)
    return SyntheticScene(rgb, box_drawn, visible)


def _cells_overlapping(box: Sequence[float], width: int, height: int) -> set[tuple[int, int]]:
    cw, ch = width / 4, height / 3
    return {
        (r, c)
        for r in range(3)
        for c in range(4)
        if box[0] < (c + 1) * cw and box[2] > c * cw and box[1] < (r + 1) * ch and box[3] > r * ch
    }


def _paint_distractor(img: np.ndarray, name: str, row: int, col: int, rng: np.random.Generator) -> None:
    height, width = img.shape[:2]
    cw, ch = width / 4, height / 3
    size = float(rng.uniform(0.45, 0.75)) * min(cw, ch)
    cx = (col + 0.5) * cw + rng.uniform(-0.1, 0.1) * cw
    cy = (row + 0.5) * ch + rng.uniform(-0.1, 0.1) * ch
    colour = DISTRACTOR_COLOURS_RGB[name]
    half = 0.5 * size
    if name == "ball":
        cv2.circle(img, (int(cx), int(cy)), int(half), colour, -1)
    elif name in ("box", "brown_box"):
        w = half if name == "box" else 0.8 * size
        cv2.rectangle(img, (int(cx - w), int(cy - half)), (int(cx + w), int(cy + half)), colour, -1)
    elif name in ("red_triangle", "yellow_triangle"):
        pts = np.array(
            [[cx - 0.6 * half, cy + half], [cx + 0.6 * half, cy + half], [cx, cy - half]], np.int32
        )
        cv2.fillPoly(img, [pts], colour)
    elif name == "skin_blob":
        cv2.ellipse(img, (int(cx), int(cy)), (int(0.7 * half), int(half)), 0, 0, 360, colour, -1)
    else:
        raise ValueError(f"unknown distractor '{name}'; choose from {DISTRACTORS}")


@contextmanager
def _opencv_threads(n: int):
    previous = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(previous)


def _time_ms(fn: Callable[[], object], repeats: int, warmup: int) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        out[i] = 1e3 * (time.perf_counter() - t0)
    return out


def _summary(prefix: str, times_ms: np.ndarray) -> dict[str, float]:
    return {
        f"{prefix}median_ms": float(np.median(times_ms)),
        f"{prefix}p90_ms": float(np.percentile(times_ms, 90)),
        f"{prefix}mean_ms": float(times_ms.mean()),
    }


def bench_cone_detector(
    width: int = 640, height: int = 480, repeats: int = 200, warmup: int = 20, threads: int = 1, seed: int = 0
) -> dict[str, float]:
    """Latency of `ConeDetector.detect` on a cluttered, noisy frame (cone with band plus all distractors)."""
    rng = np.random.default_rng(seed)
    sx, sy = width / 640, height / 480
    scene = synthetic_scene(
        rng,
        width,
        height,
        cone_box=(280 * sx, 200 * sy, 360 * sx, 340 * sy),
        white_band=True,
        illumination_gradient=0.2,
        noise_sigma=6.0,
        distractors=DISTRACTORS,
    )
    detector = ConeDetector()
    with _opencv_threads(threads):
        times = _time_ms(lambda: detector.detect(scene.rgb), repeats, warmup)
        n_found = len(detector.detect(scene.rgb))
    return {
        "width": float(width),
        "height": float(height),
        "threads": float(threads),
        "detections": float(n_found),
    } | (_summary("", times))


def synthetic_yolo_output(
    rng: np.random.Generator,
    num_classes: int = 80,
    candidates: int = 8400,
    input_size: int = 640,
    objects: int = 5,
) -> np.ndarray:
    """A 1 x (4 + nc) x N output shaped like a real model's: low scores everywhere, clusters on a few objects."""
    out = np.zeros((1, 4 + num_classes, candidates), np.float32)
    out[0, 0:2] = rng.uniform(0, input_size, (2, candidates))
    out[0, 2:4] = rng.uniform(8, 0.3 * input_size, (2, candidates))
    out[0, 4:] = rng.uniform(0, 0.05, (num_classes, candidates))
    per_object = 30
    for k in range(objects):
        idx = rng.choice(candidates, per_object, replace=False)
        centre = rng.uniform(100, input_size - 100, 2)
        size = rng.uniform(30, 150, 2)
        out[0, 0:2, idx] = centre + rng.normal(0, 3, (per_object, 2))
        out[0, 2:4, idx] = size + rng.normal(0, 3, (per_object, 2))
        out[0, 4 + k % num_classes, idx] = rng.uniform(0.3, 0.95, per_object)
    return out


def bench_yolo_processing(
    model_path: str | Path | None = None,
    image_wh: tuple[int, int] = (640, 480),
    input_wh: tuple[int, int] = (640, 640),
    num_classes: int = 80,
    repeats: int = 50,
    warmup: int = 5,
    threads: int = 1,
    seed: int = 0,
) -> dict[str, float]:
    """Our pre- and post-processing around a YOLO model, and the model's own time when a model is given.

    Without a model the post-processing runs on a synthetic 1 x 84 x 8400 output (an 80-class, 640-input
    Ultralytics model's size) so the number is comparable to a real one.
    """
    rng = np.random.default_rng(seed)
    rgb = synthetic_scene(rng, *image_wh, noise_sigma=4.0).rgb
    result: dict[str, float] = {"image_width": float(image_wh[0]), "image_height": float(image_wh[1])}
    with _opencv_threads(threads):
        if model_path is None:
            lb = letterbox(rgb, input_wh)[1]
            output = synthetic_yolo_output(rng, num_classes, input_size=input_wh[0])
            pre = _time_ms(lambda: to_input_tensor(letterbox(rgb, input_wh)[0]), repeats, warmup)
            post = _time_ms(lambda: postprocess(output, lb, image_wh), repeats, warmup)
            result |= {"input_width": float(input_wh[0]), "input_height": float(input_wh[1])}
            result |= _summary("pre_", pre) | _summary("post_", post) | {"candidates": float(output.shape[2])}
            return result
        detector = YoloOnnxDetector(model_path, num_threads=threads)
        timings: dict[str, list[float]] = {"pre_ms": [], "infer_ms": [], "post_ms": []}
        for i in range(warmup + repeats):
            detector.detect(rgb)
            if i >= warmup:
                for key in timings:
                    timings[key].append(detector.last_timing_ms[key])
    result |= {
        "input_width": float(detector.input_size_wh[0]),
        "input_height": float(detector.input_size_wh[1]),
    }
    for key, values in timings.items():
        result |= _summary(key.removesuffix("ms"), np.asarray(values))
    return result


def bench_target_depth(repeats: int = 2000, seed: int = 0) -> dict[str, float]:
    """Microseconds per `target_depth_from_box` call: on the simulator's 48 x 80 depth and on a 480 x 640 one."""
    rng = np.random.default_rng(seed)
    small = rng.uniform(0.0, 6.0, (48, 80)).astype(np.float32)
    large = rng.uniform(0.0, 6.0, (480, 640)).astype(np.float32)
    cases = {
        "sim_48x80_box_8x12": (small, (30.0, 20.0, 38.0, 32.0)),
        "sim_48x80_box_1px": (small, (40.2, 24.1, 41.0, 25.0)),
        "cam_480x640_box_80x140": (large, (280.0, 200.0, 360.0, 340.0)),
    }
    result: dict[str, float] = {}
    for name, (depth, box) in cases.items():
        times = _time_ms(lambda d=depth, b=box: target_depth_from_box(d, b), repeats, 50)
        result[f"{name}_median_us"] = float(1e3 * np.median(times))
    return result


def run_detection_benchmarks(model_path: str | Path | None = None) -> dict[str, dict[str, float]]:
    """Everything `sanav bench detection` reports."""
    return {
        "cone_detector": bench_cone_detector(),
        "yolo_processing": bench_yolo_processing(model_path),
        "target_depth": bench_target_depth(),
    }
