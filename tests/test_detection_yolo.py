"""YOLO (Ultralytics ONNX layout) detector: exact decoding through a real exported model, NMS, classes, errors.

The models are real ONNX files exported by torch from a module whose output is a constant table laid out as
Ultralytics exports it (1 x (4 + classes) x N: cx, cy, w, h in the letterboxed input's pixels, then the class
scores), so every decoded box is known in advance.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from policy.detection.base import select_target
from policy.detection.bench import bench_yolo_processing, synthetic_yolo_output
from policy.detection.yolo import (
    Letterbox,
    YoloModelError,
    YoloOnnxDetector,
    check_output_layout,
    decode_predictions,
    letterbox,
    nms,
    parse_class_names,
    postprocess,
    unletterbox_boxes,
)

NAMES = ["person", "cone", "chair"]
INPUT = 640
PAD_TOP = 80  # a 480 x 640 frame in a 640 x 640 letterbox: scale 1, 80 rows of padding above and below

# Candidates in frame pixels (x0, y0, x1, y1) with their per-class scores; the table shifts y by PAD_TOP.
CANDIDATES = [
    ((100, 150, 180, 310), (0.05, 0.90, 0.01)),  # 0 cone A
    ((104, 152, 184, 312), (0.02, 0.70, 0.00)),  # 1 duplicate of A, lower score: NMS removes it
    ((100, 150, 184, 310), (0.80, 0.10, 0.00)),  # 2 person overlapping A: kept, other class
    ((400, 100, 440, 180), (0.00, 0.60, 0.00)),  # 3 cone C
    ((275, 275, 325, 325), (0.10, 0.20, 0.05)),  # 4 below the confidence threshold
    ((500, 300, 600, 400), (0.00, 0.00, 0.55)),  # 5 chair D
    ((-20, -10, 60, 50), (0.50, 0.00, 0.00)),  # 6 person E, reaching into the padding: clipped to the frame
    ((0, 0, 0, 0), (0.00, 0.00, 0.00)),  # 7 nothing
]


def _table(candidates=CANDIDATES, pad_top: float = PAD_TOP) -> np.ndarray:
    table = np.zeros((4 + len(NAMES), len(candidates)), np.float32)
    for j, ((x0, y0, x1, y1), scores) in enumerate(candidates):
        table[0, j] = (x0 + x1) / 2
        table[1, j] = (y0 + y1) / 2 + pad_top
        table[2, j] = x1 - x0
        table[3, j] = y1 - y0
        table[4:, j] = scores
    return table


class ConstantHead(torch.nn.Module):
    """Returns a fixed 1 x C x N table whatever the image.

    The `0 * pixel` term only keeps the image an input of the exported graph (a static-shape trace would
    otherwise fold it away); it does not change the output.
    """

    def __init__(self, table: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("table", torch.as_tensor(table)[None])

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.table + 0.0 * images[:, :1, :1, 0]


class FlatHead(ConstantHead):
    """Like ConstantHead but without the batch axis: a C x N output, a layout we must refuse."""

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.table[0] + 0.0 * images[0, :1, :1, 0]


def export(path: Path, table: np.ndarray, names: list[str] | None = None, head: type = ConstantHead) -> Path:
    module = head(table)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation notice
        torch.onnx.export(
            module,
            (torch.zeros(1, 3, INPUT, INPUT),),
            str(path),
            dynamo=False,
            input_names=["images"],
            output_names=["output0"],
            opset_version=17,
        )
    if names is not None:
        model = onnx.load(str(path))
        for key, value in {
            "names": str(dict(enumerate(names))),
            "task": "detect",
            "imgsz": "[640, 640]",
        }.items():
            model.metadata_props.add(key=key, value=value)
        onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    return export(tmp_path_factory.mktemp("yolo") / "tiny.onnx", _table(), names=NAMES)


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)


def _boxes(dets):
    return np.array([d.box_xyxy for d in dets], np.float64)


def test_decodes_known_boxes_exactly_after_undoing_the_letterbox(model_path, frame):
    det = YoloOnnxDetector(model_path, class_names=NAMES)
    assert det.input_size_wh == (640, 640)
    dets = det.detect(frame)
    # Best first: A (cone .9), person over A (.8), C (cone .6), D (chair .55), E (person .5, clipped).
    expected = np.array(
        [
            [100, 150, 180, 310],
            [100, 150, 184, 310],
            [400, 100, 440, 180],
            [500, 300, 600, 400],
            [0, 0, 60, 50],
        ],
        np.float64,
    )
    np.testing.assert_allclose(_boxes(dets), expected, atol=1e-4)
    assert [d.class_name for d in dets] == ["cone", "person", "cone", "chair", "person"]
    assert [d.class_id for d in dets] == [1, 0, 1, 2, 0]
    np.testing.assert_allclose([d.score for d in dets], [0.9, 0.8, 0.6, 0.55, 0.5], atol=1e-6)
    a = dets[0]
    assert a.u == pytest.approx(140 / 320 - 1) and a.v == pytest.approx(230 / 240 - 1)
    assert a.w == pytest.approx(80 / 640) and a.h == pytest.approx(160 / 480)


def test_scaled_letterbox_maps_back_exactly(model_path):
    """A 240 x 320 frame is scaled x2 into the same input (80 rows of padding each side): y = (y_in - 80) / 2."""
    det = YoloOnnxDetector(model_path, class_names=NAMES, target_classes=["cone"])
    small = np.zeros((240, 320, 3), np.uint8)
    np.testing.assert_allclose(_boxes(det.detect(small)), [[50, 75, 90, 155], [200, 50, 220, 90]], atol=1e-4)


def test_nms_removes_the_overlapping_lower_score_duplicate(model_path, frame):
    dets = YoloOnnxDetector(model_path, class_names=NAMES).detect(frame)
    duplicate = np.array(CANDIDATES[1][0], np.float64)
    assert not any(np.allclose(b, duplicate) for b in _boxes(dets))
    # With NMS disabled (threshold 1) the duplicate is back: so it was NMS that removed it.
    loose = YoloOnnxDetector(model_path, class_names=NAMES, iou_threshold=1.0).detect(frame)
    assert any(np.allclose(b, duplicate) for b in _boxes(loose))


def test_class_selection(model_path, frame):
    cones = YoloOnnxDetector(model_path, class_names=NAMES, target_classes=["cone"]).detect(frame)
    np.testing.assert_allclose(_boxes(cones), [[100, 150, 180, 310], [400, 100, 440, 180]], atol=1e-4)
    by_id = YoloOnnxDetector(model_path, class_names=NAMES, target_classes=[2]).detect(frame)
    assert [d.class_name for d in by_id] == ["chair"]
    everything = YoloOnnxDetector(model_path, class_names=NAMES).detect(frame)
    assert select_target(everything, class_names=["cone"]).box_xyxy == pytest.approx((100, 150, 180, 310))
    with pytest.raises(ValueError, match="class 'bicycle' not among"):
        YoloOnnxDetector(model_path, class_names=NAMES, target_classes=["bicycle"])


def test_confidence_threshold(model_path, frame):
    dets = YoloOnnxDetector(model_path, class_names=NAMES, conf_threshold=0.15).detect(frame)
    assert any(np.allclose(b, [275, 275, 325, 325]) for b in _boxes(dets))  # candidate 4 (best score .2)
    strict = YoloOnnxDetector(model_path, class_names=NAMES, conf_threshold=0.7).detect(frame)
    assert [d.score for d in strict] == pytest.approx([0.9, 0.8])


def test_class_names_from_ultralytics_metadata(model_path, frame):
    det = YoloOnnxDetector(model_path)  # no class_names given: read from the file
    assert det.class_names == NAMES
    assert det.detect(frame)[0].class_name == "cone"


def test_opencv_dnn_backend_agrees(model_path, frame):
    ort_dets = YoloOnnxDetector(model_path, class_names=NAMES).detect(frame)
    cv_dets = YoloOnnxDetector(model_path, class_names=NAMES, backend="opencv").detect(frame)
    np.testing.assert_allclose(_boxes(cv_dets), _boxes(ort_dets), atol=1e-4)


def test_timings_are_recorded(model_path, frame):
    det = YoloOnnxDetector(model_path, class_names=NAMES)
    det.detect(frame)
    assert set(det.last_timing_ms) == {"pre_ms", "infer_ms", "post_ms"}
    assert all(v >= 0 for v in det.last_timing_ms.values())


# --- errors ------------------------------------------------------------------------------------------------


def test_missing_file_is_named(tmp_path):
    missing = tmp_path / "nowhere" / "best.onnx"
    with pytest.raises(YoloModelError) as err:
        YoloOnnxDetector(missing)
    assert str(missing) in str(err.value) and "not found" in str(err.value)


@pytest.mark.parametrize("content", [b"this is not a model\n", b"", bytes(range(256)) * 4])
def test_non_onnx_file_is_named(tmp_path, content):
    bogus = tmp_path / "weights.onnx"
    bogus.write_bytes(content)
    with pytest.raises(YoloModelError) as err:
        YoloOnnxDetector(bogus)
    assert str(bogus) in str(err.value) and "not a valid ONNX model" in str(err.value)


def test_transposed_output_is_rejected_with_the_expected_layout(tmp_path):
    path = export(tmp_path / "transposed.onnx", np.ascontiguousarray(_table().T))  # 1 x N x (4 + nc)
    with pytest.raises(YoloModelError) as err:
        YoloOnnxDetector(path, class_names=NAMES)
    message = str(err.value)
    assert str(path) in message and "1 x (4 + classes) x N" in message and "transposed" in message


def test_rank_two_output_is_rejected(tmp_path):
    path = export(tmp_path / "flat.onnx", _table(), head=FlatHead)
    with pytest.raises(YoloModelError) as err:
        YoloOnnxDetector(path, class_names=NAMES)
    message = str(err.value)
    assert str(path) in message and "rank 2" in message and "1 x (4 + classes) x N" in message


def test_class_count_mismatch_is_rejected(model_path):
    with pytest.raises(YoloModelError, match=r"does not fit 5 classes.*1 x \(4 \+ classes\) x N"):
        YoloOnnxDetector(model_path, class_names=NAMES + ["bus", "car"])


def test_wrong_task_is_rejected(tmp_path):
    path = export(tmp_path / "seg.onnx", _table())
    model = onnx.load(str(path))
    model.metadata_props.add(key="task", value="segment")
    onnx.save(model, str(path))
    with pytest.raises(YoloModelError, match="task is 'segment'"):
        YoloOnnxDetector(path, class_names=NAMES)


# --- pure functions ----------------------------------------------------------------------------------------


def test_letterbox_geometry_with_rounding():
    image = np.full((360, 500, 3), 7, np.uint8)
    boxed, lb = letterbox(image, (640, 640))
    assert boxed.shape == (640, 640, 3)
    # 500 -> 640 (x1.28), 360 -> 461 rows, 179 rows of padding: 89 above, 90 below.
    assert (lb.pad_left, lb.pad_top) == (0, 89)
    assert lb.scale_x == pytest.approx(640 / 500) and lb.scale_y == pytest.approx(461 / 360)
    assert (
        (boxed[:89] == 114).all() and (boxed[89 + 461 :] == 114).all() and (boxed[89 : 89 + 461] == 7).all()
    )
    frame_box = np.array([[50.0, 40.0, 250.0, 300.0]], np.float32)
    in_input = frame_box * [lb.scale_x, lb.scale_y, lb.scale_x, lb.scale_y] + [0, 89, 0, 89]
    np.testing.assert_allclose(unletterbox_boxes(in_input, lb, (500, 360)), frame_box, atol=1e-4)


def test_letterbox_of_a_portrait_frame_pads_the_sides():
    boxed, lb = letterbox(np.zeros((640, 480, 3), np.uint8), (640, 640))
    assert (lb.pad_left, lb.pad_top, lb.scale_x, lb.scale_y) == (80, 0, 1.0, 1.0)
    assert (boxed[:, :80] == 114).all() and (boxed[:, 80:560] == 0).all()


def test_decode_takes_the_best_class_before_class_selection():
    """A box that is mostly 'person' must not come back as a 'cone' on its second-best score."""
    table = _table([((10, 10, 50, 90), (0.9, 0.6, 0.0))], pad_top=0)[None]
    boxes, scores, classes = decode_predictions(table, 0.25, class_ids=[1])
    assert len(boxes) == 0
    boxes, scores, classes = decode_predictions(table, 0.25)
    np.testing.assert_allclose(boxes, [[10, 10, 50, 90]])
    assert classes.tolist() == [0] and scores.tolist() == pytest.approx([0.9])


def test_nms_is_class_aware_unless_agnostic():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [0, 0, 10, 10], [50, 50, 60, 60]], np.float32)
    scores = np.array([0.9, 0.8, 0.7, 0.6], np.float32)
    classes = np.array([0, 0, 1, 0])
    assert nms(boxes, scores, 0.45, classes).tolist() == [0, 2, 3]
    assert nms(boxes, scores, 0.45).tolist() == [0, 3]
    assert nms(boxes[:0], scores[:0], 0.45).tolist() == []


def test_postprocess_caps_the_number_of_detections():
    output = synthetic_yolo_output(np.random.default_rng(0), objects=5)
    lb = Letterbox(1.0, 1.0, 0, 80, 640, 640)
    boxes, scores, _ = postprocess(output, lb, (640, 480), max_detections=3)
    assert len(boxes) == 3 and (np.diff(scores) <= 0).all()
    assert (boxes[:, [0, 2]] >= 0).all() and (boxes[:, [0, 2]] <= 640).all()
    assert (boxes[:, [1, 3]] >= 0).all() and (boxes[:, [1, 3]] <= 480).all()


@pytest.mark.parametrize(
    ("shape", "nc", "fragment"),
    [
        ((1, 84, 8400), None, None),
        ((1, 84, 8400), 80, None),
        (("batch", 84, "anchors"), None, None),
        ((1, 8400, 84), None, "transposed"),
        ((1, 8400, 84), 80, "transposed"),
        ((1, 85, 8400), 80, "does not fit 80 classes"),
        ((2, 84, 8400), None, "batch is 2"),
        ((84, 8400), None, "rank 2"),
        ((1, 4, 8400), None, "no class scores"),
    ],
)
def test_check_output_layout(shape, nc, fragment):
    if fragment is None:
        assert check_output_layout(shape, nc) == 80
    else:
        with pytest.raises(ValueError, match=fragment):
            check_output_layout(shape, nc)


def test_parse_class_names():
    assert parse_class_names("{0: 'person', 1: 'cone'}") == ["person", "cone"]
    assert parse_class_names("{1: 'b', 0: 'a'}") == ["a", "b"]
    assert parse_class_names("['a', 'b']") == ["a", "b"]
    assert parse_class_names("not python") is None
    assert parse_class_names(None) is None


def test_bench_reports_pre_and_post(model_path):
    synthetic = bench_yolo_processing(repeats=5, warmup=1)
    assert synthetic["candidates"] == 8400
    assert synthetic["pre_median_ms"] > 0 and synthetic["post_median_ms"] > 0
    real = bench_yolo_processing(model_path, repeats=5, warmup=1)
    assert {"pre_median_ms", "infer_median_ms", "post_median_ms"} <= set(real)
