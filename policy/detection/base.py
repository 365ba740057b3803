"""What every target detector hands to the policy: boxes with class, score and image-plane position.

The policy's observation (`sim.observation`) wants the target's centre as u, v in [-1, 1] with the image
centre at 0 and its box size as fractions of the image; `Detection` carries both the pixel box (for the depth
look-up and for drawing) and those normalised numbers, so the simulator's emulated detections and the real
detectors produce the same thing.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

BoxXYXY = tuple[float, float, float, float]
"""x_min, y_min, x_max, y_max in pixels; pixel i covers [i, i + 1), so a one-pixel box at (3, 4) is (3, 4, 4, 5)."""


@dataclass(frozen=True)
class Detection:
    """One detected object.

    u grows to the right and v grows downwards (image convention), both -1 at the image edge, 0 at the centre.
    """

    box_xyxy: BoxXYXY
    class_id: int
    class_name: str
    score: float
    u: float
    v: float
    w: float
    h: float

    @classmethod
    def from_box(
        cls,
        box_xyxy: Sequence[float],
        image_width: int,
        image_height: int,
        class_id: int = 0,
        class_name: str = "cone",
        score: float = 1.0,
    ) -> Detection:
        """Build a detection from a pixel box, deriving the normalised centre and size from the image size."""
        x0, y0, x1, y1 = (float(c) for c in box_xyxy)
        u = (x0 + x1) / image_width - 1.0
        v = (y0 + y1) / image_height - 1.0
        return cls(
            box_xyxy=(x0, y0, x1, y1),
            class_id=int(class_id),
            class_name=class_name,
            score=float(score),
            u=float(np.clip(u, -1.0, 1.0)),
            v=float(np.clip(v, -1.0, 1.0)),
            w=float(np.clip((x1 - x0) / image_width, 0.0, 1.0)),
            h=float(np.clip((y1 - y0) / image_height, 0.0, 1.0)),
        )

    @property
    def area_px(self) -> float:
        x0, y0, x1, y1 = self.box_xyxy
        return max(0.0, x1 - x0) * max(0.0, y1 - y0)


@runtime_checkable
class Detector(Protocol):
    """An RGB frame (H x W x 3 uint8, RGB order - not OpenCV's BGR) in, detections out."""

    def detect(self, rgb: np.ndarray) -> list[Detection]: ...


def select_target(
    detections: Iterable[Detection],
    class_names: Iterable[str] | None = None,
    min_score: float = 0.0,
) -> Detection | None:
    """The one detection the policy should follow, or None when nothing qualifies.

    Highest score wins; among equal scores the larger box wins, since the nearer target is the one to drive to.
    `class_names` restricts the choice (a YOLO model may detect people as well as cones).
    """
    wanted = None if class_names is None else set(class_names)
    best: Detection | None = None
    for det in detections:
        if det.score < min_score or (wanted is not None and det.class_name not in wanted):
            continue
        if best is None or (det.score, det.area_px) > (best.score, best.area_px):
            best = det
    return best


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """Intersection over union of two xyxy boxes; 0 when either is empty."""
    ix = min(a[2], b[2]) - max(a[0], b[0])
    iy = min(a[3], b[3]) - max(a[1], b[1])
    if ix <= 0 or iy <= 0:
        return 0.0
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def evaluate_detector(
    detector: Detector,
    frames: Iterable[np.ndarray],
    gt_boxes: Iterable[Sequence[Sequence[float]] | Sequence[float] | None],
    iou_threshold: float = 0.5,
) -> dict[str, float]:
    """Precision, recall and mean IoU of a detector on frames with ground-truth boxes.

    `gt_boxes` has one entry per frame: None (no target in view), one xyxy box, or a list of boxes. Each
    ground-truth box is matched greedily to the unmatched detection with the highest IoU; a match needs
    IoU >= `iou_threshold`. Mean IoU is over the matched pairs (NaN when there are none).
    """
    true_pos = false_pos = false_neg = 0
    ious: list[float] = []
    n_frames = 0
    for frame, gt in zip(frames, gt_boxes, strict=True):
        n_frames += 1
        gts = _as_box_list(gt)
        dets = [d.box_xyxy for d in detector.detect(frame)]
        unmatched = list(range(len(dets)))
        for g in gts:
            scored = [(box_iou(g, dets[i]), i) for i in unmatched]
            best_iou, best_i = max(scored, default=(0.0, -1))
            if best_iou >= iou_threshold:
                true_pos += 1
                ious.append(best_iou)
                unmatched.remove(best_i)
            else:
                false_neg += 1
        false_pos += len(unmatched)
    n_det = true_pos + false_pos
    n_gt = true_pos + false_neg
    return {
        "frames": float(n_frames),
        "true_positives": float(true_pos),
        "false_positives": float(false_pos),
        "false_negatives": float(false_neg),
        "precision": true_pos / n_det if n_det else float("nan"),
        "recall": true_pos / n_gt if n_gt else float("nan"),
        "mean_iou": float(np.mean(ious)) if ious else float("nan"),
    }


def _as_box_list(gt: Sequence[Sequence[float]] | Sequence[float] | None) -> list[Sequence[float]]:
    if gt is None:
        return []
    arr = np.asarray(gt, dtype=float)
    if arr.size == 0:
        return []
    if arr.ndim == 1:
        return [arr.tolist()]
    return [row.tolist() for row in arr]
