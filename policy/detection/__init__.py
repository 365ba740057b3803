"""Target detection: one detector interface, a weight-free cone detector, a YOLO (ONNX) detector, target depth."""

from policy.detection.base import BoxXYXY, Detection, Detector, box_iou, evaluate_detector, select_target
from policy.detection.cone import ConeDetector, ConeDetectorConfig
from policy.detection.target_depth import scale_box_xyxy, target_depth_from_box
from policy.detection.yolo import YoloModelError, YoloOnnxDetector

__all__ = [
    "BoxXYXY",
    "ConeDetector",
    "ConeDetectorConfig",
    "Detection",
    "Detector",
    "YoloModelError",
    "YoloOnnxDetector",
    "box_iou",
    "evaluate_detector",
    "scale_box_xyxy",
    "select_target",
    "target_depth_from_box",
]
