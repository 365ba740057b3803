"""A weight-free detector for an orange traffic cone: colour segmentation, then shape checks.

Colour alone is not enough: a brown box or dark skin has an orange hue and saturation, and an overexposed cone
drifts towards yellow. So the colour gate is deliberately generous (hue and saturation, almost any brightness,
which is what makes it robust to lighting) and the shape does the discriminating: a cone seen from the side is
a triangle or trapezoid, narrower at the top, filling about half to three quarters of its box, with straight
flanks. Balls (no taper, round flanks), boxes (fill near 1), people and clothing (tall, untapered or wider at
the top) fail these checks.

A white reflective band splits a real cone's mask into stacked pieces; pieces that sit above one another and get
narrower upwards are merged before the shape checks, and the shape is judged on their convex hull.

Found on MuJoCo-rendered frames (`policy.detection.sim_eval`): a near cone cut by the image's side edge, or one
whose lower corner is hidden behind an obstacle's or a person's edge, has one vertical side that bows the width
profile like a ball's; such blobs are judged on their free flank alone. An occluder across a cone's middle
leaves its tip as a separate accepted piece, which is folded back into the cone below it. And the 1-2 px tip
that blur and opening erase is grown back into the box from the unblurred pixels.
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
    hue_max_overexposed: int = 27
    """Hysteresis: an overexposed side of the cone clips towards yellow, so a blob may extend up to this hue as
    long as `min_core_fraction` of it is inside [hue_min, hue_max]; a yellow object has no such core."""
    min_core_fraction: float = 0.3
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
    max_bulge: float = 0.08
    """Straight flanks: how far the hull's width at mid-height exceeds the mean of its widths at 10 % and 90 %
    height, over the latter. A cone ~0, a ball with its lower half hidden (a dome) ~0.15. A pixel-quantisation
    allowance of 1.5 px is added, so tiny blobs are not rejected for rounding."""
    tip_rows: int = 6
    """How many rows above a cone's blob its box may grow into the unblurred colour mask: the blur and the
    opening erase the 1-2 px wide tip (3 px of a 25 px cone at 5 m in MuJoCo frames); 0 disables."""
    merge_tips: bool = True
    """Join a small cone-shaped piece just above a cone's top to it: an occluder across the cone's middle
    leaves its tip as a separate piece. It cannot be a second cone: seen from a camera lower than the cone's
    tip, that tip is above the horizon while anything standing on the floor has its base below it."""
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
    bulge: float
    score: float
    accepted: bool


class ConeDetector:
    """Detects orange traffic cones in RGB frames; needs no model file."""

    def __init__(self, config: ConeDetectorConfig | None = None) -> None:
        self.config = config or ConeDetectorConfig()
        c = self.config
        self._lower = np.array([c.hue_min, c.sat_min, c.val_min], np.uint8)
        self._upper_core = np.array([c.hue_max, 255, 255], np.uint8)
        self._upper_loose = np.array([max(c.hue_max, c.hue_max_overexposed), 255, 255], np.uint8)
        self._kernel = np.ones((3, 3), np.uint8)

    def colour_masks(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(loose, core) masks (uint8 0/255): cone-ish colour including overexposed orange, and strict orange."""
        c = self.config
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(
                f"expected an H x W x 3 uint8 RGB image, got shape {rgb.shape} dtype {rgb.dtype}"
            )
        src = cv2.blur(rgb, (c.blur_ksize, c.blur_ksize)) if c.blur_ksize > 1 else rgb
        hsv = cv2.cvtColor(src, cv2.COLOR_RGB2HSV)
        loose = cv2.morphologyEx(
            cv2.inRange(hsv, self._lower, self._upper_loose), cv2.MORPH_OPEN, self._kernel
        )
        core = cv2.inRange(hsv, self._lower, self._upper_core)
        return loose, core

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
        found = [(box, r.score) for box, r in self.candidates(rgb) if r.accepted and r.score >= c.min_score]
        if c.merge_tips:
            found = _merge_tips(found)
        found.sort(key=lambda f: -f[1])
        return found[: c.max_detections]

    def candidates(self, rgb: np.ndarray) -> list[tuple[tuple[float, float, float, float], ShapeReport]]:
        """Every colour blob (or stack of band pieces) that got the shape checks, with its measurements.

        For tuning on real or rendered frames: it shows which check a missed cone failed.
        """
        c = self.config
        loose, core = self.colour_masks(rgb)
        image_width = rgb.shape[1]
        # Contours rather than connected-component labelling: 10x cheaper on a full frame, and a filled
        # external contour also closes specular holes inside the cone.
        contours, _ = cv2.findContours(loose, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        rects = [cv2.boundingRect(cnt) for cnt in contours]
        biggest = sorted(
            (i for i, r in enumerate(rects) if r[2] * r[3] >= c.min_part_area_px),
            key=lambda i: -rects[i][2] * rects[i][3],
        )[: c.max_candidates]
        pieces = [_piece(contours[i], rects[i], core) for i in biggest]
        pieces = [
            p for p in pieces if p.area >= c.min_part_area_px and p.core_fraction >= c.min_core_fraction
        ]
        pieces.sort(key=lambda p: -p.area)
        used: set[int] = set()
        out: list[tuple[tuple[float, float, float, float], ShapeReport]] = []
        for base in range(len(pieces)):
            if base in used:
                continue
            group = self._stack_above(base, pieces, used)
            box, report = self._judge([pieces[i] for i in group], image_width)
            if not report.accepted and len(group) > 1:
                group = [base]
                box, report = self._judge([pieces[base]], image_width)
            if report.accepted:
                used.update(group)
                box = self._extend_tip(rgb, loose, box)
            out.append((box, report))
        return out

    def _stack_above(self, base: int, pieces: list[_Piece], used: set[int]) -> list[int]:
        """The base piece plus the pieces stacked on it (a cone cut by white bands), bottom to top.

        A piece joins when it sits just above the current top, on the same axis, is widest at its own bottom
        (a cone section, not a ball) and continues the flanks: its bottom is about as wide as the top below it.
        """
        group = [base]
        top = pieces[base]
        while True:
            best, best_gap = -1, 0
            for other, piece in enumerate(pieces):
                if other in used or other in group:
                    continue
                gap = top.y0 - piece.y1
                if gap < -1 or gap > self.config.max_band_gap * ((top.y1 - top.y0) + (piece.y1 - piece.y0)):
                    continue
                if abs(piece.cx - top.cx) > 0.2 * (top.x1 - top.x0) + 2:
                    continue
                if piece.bottom_width < 0.8 * (piece.x1 - piece.x0):
                    continue
                if not 0.5 * top.top_width - 2 <= piece.bottom_width <= 1.1 * top.top_width + 2:
                    continue
                if best < 0 or gap < best_gap:
                    best, best_gap = other, gap
            if best < 0:
                return group
            group.append(best)
            top = pieces[best]

    def _extend_tip(
        self, rgb: np.ndarray, loose: np.ndarray, box: tuple[float, float, float, float]
    ) -> tuple[float, float, float, float]:
        """The box with its top moved up over the thin tip that blur and opening took off the mask.

        Walks up from the box's top row through the colour mask of the unblurred pixels, one row at a time,
        while a row has pixels touching (8-connected) those of the row below and is no wider than it: a tip
        narrows, so an orange thing standing above the cone cannot pull the box up.
        """
        rows = self.config.tip_rows
        x0, y0, x1, _y1 = (int(v) for v in box)
        if rows <= 0 or y0 <= 0:
            return box
        top = max(0, y0 - rows)
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb[top:y0, x0:x1]), cv2.COLOR_RGB2HSV)
        raw = cv2.inRange(hsv, self._lower, self._upper_loose) > 0
        below = loose[y0, x0:x1] > 0
        new_top = y0
        for r in range(raw.shape[0] - 1, -1, -1):
            reach = below.copy()
            reach[1:] |= below[:-1]
            reach[:-1] |= below[1:]
            row = raw[r] & reach
            count = int(np.count_nonzero(row))
            if count == 0 or count > np.count_nonzero(below):
                break
            below = row
            new_top = top + r
        return (box[0], float(new_top), box[2], box[3])

    def _judge(
        self, group: list[_Piece], image_width: int
    ) -> tuple[tuple[float, float, float, float], ShapeReport]:
        c = self.config
        x0 = min(p.x0 for p in group)
        y0 = min(p.y0 for p in group)
        x1 = max(p.x1 for p in group)
        y1 = max(p.y1 for p in group)
        box = (float(x0), float(y0), float(x1), float(y1))
        mask_area = sum(p.area for p in group)
        if mask_area < c.min_area_px or y1 - y0 < c.min_height_px:
            return box, _REJECT
        points = group[0].contour if len(group) == 1 else np.concatenate([p.contour for p in group])
        hull = cv2.convexHull(points) - np.array([x0, y0], np.int32)
        return box, measure_shape(
            hull, x1 - x0, y1 - y0, mask_area, c, cut_left=x0 <= 0, cut_right=x1 >= image_width
        )


def _merge_tips(
    found: list[tuple[tuple[float, float, float, float], float]],
) -> list[tuple[tuple[float, float, float, float], float]]:
    """Accepted boxes with every tip piece (smaller, narrower, ending at most half the body's height above
    its top and near it sideways) folded into the body below it; the body keeps its score."""
    by_area = sorted(found, key=lambda f: (f[0][2] - f[0][0]) * (f[0][3] - f[0][1]))
    merged: list[list] = [[list(box), score, True] for box, score in by_area]
    for i, tip in enumerate(merged):
        tx0, ty0, tx1, ty1 = tip[0]
        for body in reversed(merged[i + 1 :]):
            if not body[2]:
                continue
            bx0, by0, bx1, by1 = body[0]
            bw, bh = bx1 - bx0, by1 - by0
            above = ty1 <= by0 + 2 and by0 - ty1 <= 0.5 * bh
            smaller = (ty1 - ty0) < bh and (tx1 - tx0) < bw
            beside = bx0 - 0.5 * bw <= 0.5 * (tx0 + tx1) <= bx1 + 0.5 * bw
            if above and smaller and beside:
                body[0] = [min(bx0, tx0), min(by0, ty0), max(bx1, tx1), max(by1, ty1)]
                tip[2] = False
                break
    return [(tuple(box), score) for box, score, keep in merged if keep]  # type: ignore[misc]


_REJECT = ShapeReport(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False)


def measure_shape(
    hull: np.ndarray,
    width: int,
    height: int,
    mask_area: int,
    config: ConeDetectorConfig,
    cut_left: bool = False,
    cut_right: bool = False,
) -> ShapeReport:
    """Shape checks on a candidate's convex hull (points relative to its box of `width` x `height`).

    `cut_left` / `cut_right`: the blob touches that edge of the image, so its outline there is the frame's
    edge, not a flank; straightness is then judged on the other flank alone (a near cone at the side of the
    view), and not at all when both sides are cut. The same happens when the outline's lower part runs
    straight down on one side only: the edge of an obstacle or a person in front of the cone.
    """
    c = config
    h, w = height, width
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
    width_top, width_mid, width_bottom = (_band_mean(widths, f) for f in (0.1, 0.5, 0.9))
    cut = cut_left or cut_right
    if not cut:
        bulge = (width_mid - 0.5 * (width_top + width_bottom)) / max(width_bottom, 1.0)
        if bulge > c.max_bulge + 1.5 / max(width_bottom, 1.0):
            # An occluder's edge in front of one flank leaves a vertical side: judge the other flank.
            cut_left, cut_right = _vertical_side(filled)
            cut = cut_left or cut_right
    if cut:
        bulge, base_width = _free_flank_bulge(filled, cut_left, cut_right)
        base_width = max(base_width, float(w))
        aspect = h / base_width
        # One flank is a tighter test than two (a cut cone measures < 0.01), and a small dome cut at its
        # middle looks like a half cone but for its rounded flank: the stricter bound keeps it out.
        max_bulge = 0.5 * c.max_bulge + 1.0 / base_width
    else:
        aspect = h / w
        max_bulge = c.max_bulge + 1.5 / max(width_bottom, 1.0)
    accepted = (
        taper <= c.max_taper
        and c.min_fill <= fill <= c.max_fill
        and solidity >= c.min_solidity
        and c.min_aspect <= aspect <= c.max_aspect
        and bulge <= max_bulge
    )
    # Each term is 1 for a textbook cone and falls to 0 at its threshold.
    taper_s = _ramp(c.max_taper - taper, 0.0, c.max_taper - 0.4)
    fill_s = min(_ramp(fill - c.min_fill, 0.0, 0.1), _ramp(c.max_fill - fill, 0.0, 0.1))
    solidity_s = _ramp(solidity - c.min_solidity, 0.0, 0.9 - c.min_solidity)
    flank_s = _ramp(max_bulge - bulge, 0.0, 0.5 * c.max_bulge)
    size_s = _ramp(float(mask_area), 0.0, 4.0 * c.min_area_px)
    score = 0.25 * (taper_s + fill_s + solidity_s + flank_s) * (0.5 + 0.5 * size_s)
    return ShapeReport(
        taper=float(taper),
        fill=float(fill),
        solidity=float(solidity),
        aspect=float(aspect),
        bulge=float(bulge),
        score=float(np.clip(score, 0.0, 1.0)) if accepted else 0.0,
        accepted=bool(accepted),
    )


def _vertical_side(filled: np.ndarray) -> tuple[bool, bool]:
    """(left, right): which side of the hull is a vertical line from 70 % to 95 % of its height while the other
    slopes (the lowest rows are left out: a near cone's base is an ellipse that curves them).

    Both False when neither or both are vertical (a box, a post): only a cone with one flank hidden behind an
    occluder's edge has exactly one.
    """
    rows = filled[filled.any(axis=1)]
    n = rows.shape[0]
    lo, hi = int(0.7 * n), int(round(0.95 * n))
    if hi - lo < 4:
        return False, False
    low = rows[lo:hi]
    left = np.argmax(low, axis=1)
    right = low.shape[1] - np.argmax(low[:, ::-1], axis=1)
    left_span, right_span = int(np.ptp(left)), int(np.ptp(right))
    left_vertical = left_span <= 1 and right_span >= 3
    right_vertical = right_span <= 1 and left_span >= 3
    return bool(left_vertical), bool(right_vertical)


_FLANK_RUN_PER_WIDTH = 0.35
"""A triangle's flank moves sideways by 0.35 of its base width between 10 % and 80 % of its height."""


def _free_flank_bulge(filled: np.ndarray, cut_left: bool, cut_right: bool) -> tuple[float, float]:
    """Bulge (as `measure_shape` defines it) of a blob cut on one side (by the image edge or an occluder), from
    its free flank alone, and the base width that flank implies (for the aspect check and rounding allowance).

    The flank's position at 10 %, 45 % and 80 % height: a straight flank has its 45 % point midway. The base's
    ellipse (a near cone seen from above) curves the lowest rows, hence 80 % rather than 90 %. The cut took the
    base width away, so it is recovered from the flank's sideways run; a ball's flank has almost no net run,
    which makes its bulge large. (0, 0) when both sides are cut.
    """
    if cut_left and cut_right:
        return 0.0, 0.0
    rows = filled.any(axis=1)
    if cut_left:  # the right flank is the free one: its x grows outwards
        edge = filled.shape[1] - np.argmax(filled[:, ::-1], axis=1).astype(np.float64)
        sign = 1.0
    else:
        edge = np.argmax(filled, axis=1).astype(np.float64)
        sign = -1.0
    edge = edge[rows]
    if edge.size == 0:
        return 0.0, 0.0
    top, mid, low = (_band_mean(edge, f) for f in (0.1, 0.45, 0.8))
    base_width = abs(low - top) / _FLANK_RUN_PER_WIDTH
    return 2.0 * sign * (mid - 0.5 * (top + low)) / max(base_width, 1.0), base_width


def _band_mean(widths: np.ndarray, fraction: float) -> float:
    """Mean row width over the rows within +-5 % of the height around `fraction` of it (at least one row)."""
    h = widths.size
    lo = min(h - 1, int(round((fraction - 0.05) * h)))
    hi = max(lo + 1, int(round((fraction + 0.05) * h)))
    return float(widths[lo:hi].mean())


def _ramp(x: float, lo: float, span: float) -> float:
    """0 at x <= lo, 1 at x >= lo + span, linear between."""
    if span <= 0:
        return 1.0 if x >= lo else 0.0
    return float(min(1.0, max(0.0, (x - lo) / span)))


@dataclass(frozen=True)
class _Piece:
    """One colour blob: outline, box, filled area, share of strict-orange pixels, and the mean width of its top
    and bottom sixth (what stacking band pieces needs)."""

    contour: np.ndarray
    x0: int
    y0: int
    x1: int
    y1: int
    area: int
    core_fraction: float
    top_width: float
    bottom_width: float

    @property
    def cx(self) -> float:
        return 0.5 * (self.x0 + self.x1)


def _piece(contour: np.ndarray, rect: tuple[int, int, int, int], core: np.ndarray) -> _Piece:
    x, y, w, h = rect
    filled = np.zeros((h, w), np.uint8)
    cv2.drawContours(filled, [contour], -1, 1, thickness=cv2.FILLED, offset=(-x, -y))
    inside = filled.view(bool)
    area = int(np.count_nonzero(inside))
    core_count = int(np.count_nonzero(core[y : y + h, x : x + w][inside]))
    rows = max(1, h // 6)
    top = np.count_nonzero(filled[:rows]) / rows
    bottom = np.count_nonzero(filled[h - rows :]) / rows
    return _Piece(contour, x, y, x + w, y + h, area, core_count / max(area, 1), float(top), float(bottom))
