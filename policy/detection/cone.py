"""A weight-free detector for an orange traffic cone: colour segmentation, then shape checks.

Colour alone is not enough: a brown box or dark skin has an orange hue and saturation, and an overexposed cone
drifts towards yellow. So the colour gate is deliberately generous (hue and saturation, almost any brightness,
which is what makes it robust to lighting) and the shape does the discriminating: a cone seen from the side is
a triangle or trapezoid, narrower at the top, filling about half to three quarters of its box, with straight
flanks. Balls (no taper, round flanks), boxes (fill near 1), people and clothing (tall, untapered or wider at
the top) fail these checks.

A white reflective band splits a real cone's mask into stacked pieces; pieces that sit above one another and get
narrower upwards are merged before the shape checks, and the shape is judged on their convex hull.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from policy.detection.base import Detection


@dataclass(frozen=True)
class ConeDetectorConfig:
    """Thresholds of the cone detector. Hue is OpenCV's (degrees / 2, 0..179); S and V are 0..255.

    Cone orange (1.0, 0.4, 0.0) has hue 12; pure red is 0 and yellow 30, so [4, 22] keeps reds and yellows out
    while allowing for an overexposed cone (clipping pushes it towards yellow) and a warm one.
    """

    hue_min: int = 4
    hue_max: int = 22
    sat_min: int = 130
    val_min: int = 40
    blur_ksize: int = 3
    """Box blur before thresholding, so sensor noise on dark pixels does not scatter the hue; 0 or 1 disables."""
    min_area_px: int = 30
    min_height_px: int = 6
    min_part_area_px: int = 4
    """Smallest piece that may join a cone split by a white band (the tip above a band can be tiny)."""
    max_band_gap: float = 0.5
    """Largest vertical gap between stacked pieces, as a fraction of their combined height."""
    max_taper: float = 0.8
    """Mean width of the top third over that of the bottom third: triangle 0.2, circle or box 1.0."""
    min_fill: float = 0.35
    max_fill: float = 0.85
    """Convex-hull area over box area: triangle 0.5, truncated cone ~0.6, disc 0.79, box 1.0."""
    min_solidity: float = 0.6
    """Mask area over convex-hull area; a band takes a slice out of the mask, so this is loose."""
    min_aspect: float = 0.6
    max_aspect: float = 4.0
    """Box height over width."""
    max_flank_residual: float = 0.08
    """RMS deviation of the hull's row widths from a straight line, over the widest row: straight flanks."""
    min_score: float = 0.0
    max_candidates: int = 24
    """Only the largest colour blobs get the shape checks, which bounds the time on cluttered frames."""
    max_detections: int = 5
    class_name: str = "cone"
    class_id: int = 0


@dataclass(frozen=True)
class ShapeReport:
    """Shape measurements of one candidate, kept so a test or a tuning session can see why it passed or failed."""

    taper: float
    fill: float
    solidity: float
    aspect: float
    flank_residual: float
    score: float
    accepted: bool


class ConeDetector:
    """Detects orange traffic cones in RGB frames; needs no model file."""

    def __init__(self, config: ConeDetectorConfig | None = None) -> None:
        self.config = config or ConeDetectorConfig()
        c = self.config
        self._lower = np.array([c.hue_min, c.sat_min, c.val_min], np.uint8)
        self._upper = np.array([c.hue_max, 255, 255], np.uint8)
        self._kernel = np.ones((3, 3), np.uint8)

    def colour_mask(self, rgb: np.ndarray) -> np.ndarray:
        """Binary mask (uint8 0/255) of cone-coloured pixels after a light clean-up."""
        c = self.config
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an H x W x 3 uint8 RGB image, got shape {rgb.shape} dtype {rgb.dtype}")
        src = cv2.blur(rgb, (c.blur_ksize, c.blur_ksize)) if c.blur_ksize > 1 else rgb
        hsv = cv2.cvtColor(src, cv2.COLOR_RGB2HSV)
        mask = cv2.inRange(hsv, self._lower, self._upper)
        return cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        height, width = rgb.shape[:2]
        found = self.detect_boxes(rgb)
        dets = [
            Detection.from_box(box, width, height, self.config.class_id, self.config.class_name, score)
            for box, score in found
        ]
        return dets

    def detect_boxes(self, rgb: np.ndarray) -> list[tuple[tuple[float, float, float, float], float]]:
        """(box_xyxy, score) pairs, best first."""
        c = self.config
        mask = self.colour_mask(rgb)
        n_labels, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n_labels <= 1:
            return []
        areas = stats[1:, cv2.CC_STAT_AREA]
        parts = np.flatnonzero(areas >= c.min_part_area_px) + 1
        if parts.size == 0:
            return []
        parts = parts[np.argsort(-stats[parts, cv2.CC_STAT_AREA], kind="stable")][: c.max_candidates]
        boxes = {int(i): _stat_box(stats[i]) for i in parts}
        used: set[int] = set()
        results: list[tuple[tuple[float, float, float, float], float]] = []
        for base in boxes:
            if base in used:
                continue
            group = self._stack_above(base, boxes, used)
            report, box = self._judge(labels, stats, group)
            if not report.accepted and len(group) > 1:
                group = [base]
                report, box = self._judge(labels, stats, group)
            if report.accepted and report.score >= c.min_score:
                used.update(group)
                results.append((box, report.score))
        results.sort(key=lambda r: -r[1])
        return results[: c.max_detections]

    def _stack_above(self, base: int, boxes: dict[int, tuple[int, int, int, int]], used: set[int]) -> list[int]:
        """The base piece plus the pieces stacked on it (a cone cut by white bands), bottom to top."""
        group = [base]
        top = base
        while True:
            tx0, ty0, tx1, ty1 = boxes[top]
            best, best_gap = -1, None
            for other, (ox0, oy0, ox1, oy1) in boxes.items():
                if other in used or other in group:
                    continue
                gap = ty0 - oy1
                if gap < -1:
                    continue
                bx0, _, bx1, by1 = boxes[base]
                height = by1 - oy0
                centre = 0.5 * (ox0 + ox1)
                narrower = (ox1 - ox0) <= 1.15 * (tx1 - tx0) + 2
                if gap <= self.config.max_band_gap * height and tx0 <= centre <= tx1 and narrower:
                    if best_gap is None or gap < best_gap:
                        best, best_gap = other, gap
            if best < 0:
                return group
            group.append(best)
            top = best

    def _judge(
        self, labels: np.ndarray, stats: np.ndarray, group: list[int]
    ) -> tuple[ShapeReport, tuple[float, float, float, float]]:
        c = self.config
        x0 = int(min(stats[i, cv2.CC_STAT_LEFT] for i in group))
        y0 = int(min(stats[i, cv2.CC_STAT_TOP] for i in group))
        x1 = int(max(stats[i, cv2.CC_STAT_LEFT] + stats[i, cv2.CC_STAT_WIDTH] for i in group))
        y1 = int(max(stats[i, cv2.CC_STAT_TOP] + stats[i, cv2.CC_STAT_HEIGHT] for i in group))
        box = (float(x0), float(y0), float(x1), float(y1))
        mask_area = int(sum(stats[i, cv2.CC_STAT_AREA] for i in group))
        w, h = x1 - x0, y1 - y0
        if mask_area < c.min_area_px or h < c.min_height_px:
            return _REJECT, box
        roi = labels[y0:y1, x0:x1]
        piece = (roi == group[0]) if len(group) == 1 else np.isin(roi, group)
        report = measure_shape(piece.view(np.uint8), mask_area, c)
        return report, box


_REJECT = ShapeReport(0.0, 0.0, 0.0, 0.0, 1.0, 0.0, False)


def measure_shape(piece: np.ndarray, mask_area: int, config: ConeDetectorConfig) -> ShapeReport:
    """Shape checks on a tight binary mask (uint8, nonzero = object) of one candidate."""
    c = config
    h, w = piece.shape
    contours, _ = cv2.findContours(piece, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    hull = cv2.convexHull(np.concatenate(contours))
    filled = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(filled, hull, 1)
    widths = np.count_nonzero(filled, axis=1).astype(np.float64)
    hull_area = float(widths.sum())
    third = max(1, h // 3)
    top_width = widths[:third].mean()
    bottom_width = widths[-third:].mean()
    taper = top_width / bottom_width if bottom_width > 0 else 1.0
    fill = hull_area / (w * h)
    solidity = mask_area / hull_area if hull_area > 0 else 0.0
    aspect = h / w
    rows = np.arange(h, dtype=np.float64)
    slope, intercept = np.polyfit(rows, widths, 1) if h >= 3 else (0.0, widths.mean())
    residual = float(np.sqrt(np.mean((widths - (slope * rows + intercept)) ** 2)) / max(widths.max(), 1.0))
    accepted = (
        taper <= c.max_taper
        and c.min_fill <= fill <= c.max_fill
        and solidity >= c.min_solidity
        and c.min_aspect <= aspect <= c.max_aspect
        and residual <= c.max_flank_residual
    )
    # Each term is 1 for a textbook cone and falls to 0 at its threshold.
    taper_s = _ramp(c.max_taper - taper, 0.0, c.max_taper - 0.4)
    fill_s = min(_ramp(fill - c.min_fill, 0.0, 0.1), _ramp(c.max_fill - fill, 0.0, 0.1))
    solidity_s = _ramp(solidity - c.min_solidity, 0.0, 0.9 - c.min_solidity)
    flank_s = _ramp(c.max_flank_residual - residual, 0.0, 0.5 * c.max_flank_residual)
    size_s = _ramp(float(mask_area), 0.0, 4.0 * c.min_area_px)
    score = 0.25 * (taper_s + fill_s + solidity_s + flank_s) * (0.5 + 0.5 * size_s)
    return ShapeReport(
        taper=float(taper),
        fill=float(fill),
        solidity=float(solidity),
        aspect=float(aspect),
        flank_residual=residual,
        score=float(np.clip(score, 0.0, 1.0)) if accepted else 0.0,
        accepted=bool(accepted),
    )


def _ramp(x: float, lo: float, span: float) -> float:
    """0 at x <= lo, 1 at x >= lo + span, linear between."""
    if span <= 0:
        return 1.0 if x >= lo else 0.0
    return float(min(1.0, max(0.0, (x - lo) / span)))


def _stat_box(stat: np.ndarray) -> tuple[int, int, int, int]:
    x, y, w, h = (int(v) for v in stat[:4])
    return (x, y, x + w, y + h)
