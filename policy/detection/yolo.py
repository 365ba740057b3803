"""YOLO detector for a user's ONNX model in the Ultralytics detect export layout.

The model's single output is 1 x (4 + classes) x N: for each of N candidates, the box centre x, y and width,
height in the letterboxed input's pixels, then one score per class (already sigmoided; there is no objectness
column). Everything around the model is ours and pure: letterboxing the frame into the model's square input,
decoding the candidates, the confidence filter, class-aware non-maximum suppression, class selection, and
mapping the boxes back to the original frame. The runtime shell (`YoloOnnxDetector`) only loads the model,
checks its layout and runs it with onnxruntime (preferred) or OpenCV DNN.
"""

from __future__ import annotations

import ast
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from policy.detection.base import Detection

ULTRALYTICS_LAYOUT = "1 x (4 + classes) x N (cx, cy, w, h in input pixels, then one score per class)"
LETTERBOX_PAD_VALUE = 114
"""Ultralytics pads with grey 114; the model was trained on that."""
_CLASS_OFFSET = 7680.0
"""Shift per class id that keeps boxes of different classes apart in one NMS pass (larger than any input)."""


class YoloModelError(ValueError):
    """The model file is missing, is not ONNX, or does not have the layout we decode. The message names the file."""


@dataclass(frozen=True)
class Letterbox:
    """How a frame was placed in the model input: x_input = x_frame * scale_x + pad_left (same for y)."""

    scale_x: float
    scale_y: float
    pad_left: int
    pad_top: int
    input_width: int
    input_height: int


def letterbox(
    image: np.ndarray, input_size_wh: tuple[int, int] = (640, 640), pad_value: int = LETTERBOX_PAD_VALUE
) -> tuple[np.ndarray, Letterbox]:
    """Resize keeping the aspect ratio and pad to the model's input size, centred, as Ultralytics does."""
    in_w, in_h = input_size_wh
    h, w = image.shape[:2]
    ratio = min(in_w / w, in_h / h)
    new_w, new_h = int(round(w * ratio)), int(round(h * ratio))
    resized = (
        image
        if (new_w, new_h) == (w, h)
        else cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    )
    left = int(round((in_w - new_w) / 2 - 0.1))
    top = int(round((in_h - new_h) / 2 - 0.1))
    right = in_w - new_w - left
    bottom = in_h - new_h - top
    if left or top or right or bottom:
        fill = (pad_value,) * (image.shape[2] if image.ndim == 3 else 1)
        resized = cv2.copyMakeBorder(resized, top, bottom, left, right, cv2.BORDER_CONSTANT, value=fill)
    return resized, Letterbox(new_w / w, new_h / h, left, top, in_w, in_h)


def to_input_tensor(letterboxed_rgb: np.ndarray, dtype: type = np.float32) -> np.ndarray:
    """H x W x 3 uint8 RGB -> 1 x 3 x H x W in [0, 1], the Ultralytics input convention."""
    chw = np.ascontiguousarray(letterboxed_rgb.transpose(2, 0, 1))[None]
    return np.multiply(chw, np.float32(1.0 / 255.0), dtype=np.float32).astype(dtype, copy=False)


def check_output_layout(shape: Sequence[int | str | None], num_classes: int | None = None) -> int:
    """Number of classes implied by an output shape; ValueError (saying what is wrong) if it is not 1 x (4+nc) x N.

    Dimensions that are not known ints (dynamic axes) are accepted and checked again on the real output.
    """
    dims = list(shape)
    if len(dims) != 3:
        raise ValueError(f"output has rank {len(dims)} (shape {dims}); expected {ULTRALYTICS_LAYOUT}")
    batch, channels, candidates = dims
    if isinstance(batch, int) and batch != 1:
        raise ValueError(f"output batch is {batch} (shape {dims}); expected {ULTRALYTICS_LAYOUT}")
    if not isinstance(channels, int):
        if num_classes is None:
            raise ValueError(
                f"output channel count is not fixed (shape {dims}); expected {ULTRALYTICS_LAYOUT}"
            )
        return num_classes
    if num_classes is not None:
        if channels == 4 + num_classes:
            return num_classes
        if candidates == 4 + num_classes:
            raise ValueError(
                f"output shape {dims} looks transposed (1 x N x (4 + classes)); expected {ULTRALYTICS_LAYOUT}"
            )
        raise ValueError(
            f"output shape {dims} does not fit {num_classes} classes (needs {4 + num_classes} channels); "
            f"expected {ULTRALYTICS_LAYOUT}"
        )
    if channels < 5:
        raise ValueError(f"output shape {dims} has no class scores; expected {ULTRALYTICS_LAYOUT}")
    if isinstance(candidates, int) and candidates < channels:
        raise ValueError(
            f"output shape {dims} has fewer candidates than channels, so it looks transposed "
            f"(1 x N x (4 + classes)) or is not a detect head; expected {ULTRALYTICS_LAYOUT} "
            "(pass class_names if the model really has that few candidates)"
        )
    return channels - 4


def decode_predictions(
    output: np.ndarray, conf_threshold: float = 0.25, class_ids: Iterable[int] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidates -> (boxes xyxy in input pixels, scores, class ids) above the confidence threshold.

    Each candidate takes its best class (as Ultralytics does); `class_ids` then keeps only those classes,
    so a box that is mostly 'person' is not re-labelled 'cone' on its second-best score.
    """
    preds = output[0] if output.ndim == 3 else output
    scores_all = preds[4:]
    best_class = scores_all.argmax(axis=0)
    best_score = scores_all[best_class, np.arange(preds.shape[1])]
    keep = best_score > conf_threshold
    if class_ids is not None:
        keep &= np.isin(best_class, np.fromiter(class_ids, dtype=np.int64))
    idx = np.flatnonzero(keep)
    cx, cy, bw, bh = (preds[i, idx].astype(np.float32) for i in range(4))
    boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
    return boxes, best_score[idx].astype(np.float32), best_class[idx].astype(np.int64)


def nms(
    boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.45, class_ids: np.ndarray | None = None
) -> np.ndarray:
    """Indices of the boxes greedy NMS keeps, best score first; class-aware when `class_ids` is given.

    A box is dropped when its IoU with a kept, higher-scoring box of the same class exceeds the threshold.
    """
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    b = boxes.astype(np.float64)
    if class_ids is not None:
        b = b + (class_ids.astype(np.float64) * _CLASS_OFFSET)[:, None]
    x0, y0, x1, y1 = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    areas = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    order = np.argsort(-scores, kind="stable")
    kept: list[int] = []
    while order.size:
        i = order[0]
        kept.append(int(i))
        rest = order[1:]
        iw = np.clip(np.minimum(x1[i], x1[rest]) - np.maximum(x0[i], x0[rest]), 0, None)
        ih = np.clip(np.minimum(y1[i], y1[rest]) - np.maximum(y0[i], y0[rest]), 0, None)
        inter = iw * ih
        union = areas[i] + areas[rest] - inter
        iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
        order = rest[iou <= iou_threshold]
    return np.asarray(kept, dtype=np.int64)


def unletterbox_boxes(boxes: np.ndarray, lb: Letterbox, image_wh: tuple[int, int]) -> np.ndarray:
    """Boxes from the model input's pixels back to the original frame's, clipped to the frame."""
    out = np.empty_like(boxes, dtype=np.float32)
    out[:, [0, 2]] = (boxes[:, [0, 2]] - lb.pad_left) / lb.scale_x
    out[:, [1, 3]] = (boxes[:, [1, 3]] - lb.pad_top) / lb.scale_y
    out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, image_wh[0])
    out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, image_wh[1])
    return out


def postprocess(
    output: np.ndarray,
    lb: Letterbox,
    image_wh: tuple[int, int],
    conf_threshold: float = 0.25,
    iou_threshold: float = 0.45,
    class_ids: Iterable[int] | None = None,
    max_detections: int = 300,
    agnostic: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw model output -> (boxes xyxy in frame pixels, scores, class ids), best first, after NMS."""
    boxes, scores, classes = decode_predictions(output, conf_threshold, class_ids)
    keep = nms(boxes, scores, iou_threshold, None if agnostic else classes)[:max_detections]
    return unletterbox_boxes(boxes[keep], lb, image_wh), scores[keep], classes[keep]


def parse_class_names(value: str | None) -> list[str] | None:
    """Ultralytics stores names in the ONNX metadata as a Python dict literal, e.g. "{0: 'person', 1: 'cone'}"."""
    if not value:
        return None
    try:
        parsed = ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return None
    if isinstance(parsed, dict):
        try:
            return [str(parsed[k]) for k in sorted(parsed, key=int)]
        except (TypeError, ValueError):
            return None
    if isinstance(parsed, list | tuple):
        return [str(n) for n in parsed]
    return None


@dataclass(frozen=True)
class ModelInfo:
    """What we learnt about a model file before running it."""

    input_name: str
    input_shape: list[int | str | None]
    input_is_half: bool
    output_name: str
    output_shape: list[int | str | None]
    metadata: dict[str, str]


def inspect_onnx(path: str | Path) -> ModelInfo:
    """Read a model's inputs, outputs and metadata without running it; YoloModelError naming the file if unusable."""
    import onnx

    path = Path(path)
    if not path.exists():
        raise YoloModelError(f"{path}: model file not found")
    if not path.is_file():
        raise YoloModelError(f"{path}: not a file")
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # protobuf raises its own DecodeError; anything here means "not ONNX"
        raise YoloModelError(f"{path}: not a valid ONNX model ({type(exc).__name__}: {exc})") from exc
    graph = model.graph
    initialisers = {init.name for init in graph.initializer}
    inputs = [i for i in graph.input if i.name not in initialisers]
    if not inputs or not graph.output or not graph.node:
        raise YoloModelError(f"{path}: not a valid ONNX model (no graph, inputs or outputs in the file)")
    metadata = {p.key: p.value for p in model.metadata_props}
    half = inputs[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT16
    return ModelInfo(
        input_name=inputs[0].name,
        input_shape=_dims(inputs[0]),
        input_is_half=half,
        output_name=graph.output[0].name,
        output_shape=_dims(graph.output[0]),
        metadata=metadata,
    )


def _dims(value_info: object) -> list[int | str | None]:
    dims: list[int | str | None] = []
    for d in value_info.type.tensor_type.shape.dim:  # type: ignore[attr-defined]
        if d.HasField("dim_value"):
            dims.append(int(d.dim_value))
        elif d.HasField("dim_param"):
            dims.append(str(d.dim_param))
        else:
            dims.append(None)
    return dims


class YoloOnnxDetector:
    """Runs an Ultralytics-layout ONNX detect model on RGB frames.

    Class names come from `class_names`, else the model's Ultralytics metadata, else "0", "1", ....
    `target_classes` (names or ids) keeps only those classes. After each `detect`, `last_timing_ms` holds the
    pre-processing, model and post-processing times, so the model's own cost can be told from ours.
    """

    def __init__(
        self,
        model_path: str | Path,
        class_names: Sequence[str] | None = None,
        target_classes: Iterable[str | int] | None = None,
        conf_threshold: float = 0.25,
        iou_threshold: float = 0.45,
        max_detections: int = 100,
        backend: Literal["onnxruntime", "opencv"] = "onnxruntime",
        input_size_wh: tuple[int, int] | None = None,
        num_threads: int | None = None,
    ) -> None:
        self.model_path = Path(model_path)
        self.conf_threshold = conf_threshold
        self.iou_threshold = iou_threshold
        self.max_detections = max_detections
        self.backend = backend
        info = inspect_onnx(self.model_path)
        self.info = info
        task = info.metadata.get("task")
        if task is not None and task != "detect":
            raise YoloModelError(
                f"{self.model_path}: Ultralytics task is '{task}'; expected a 'detect' model"
            )
        names = (
            list(class_names) if class_names is not None else parse_class_names(info.metadata.get("names"))
        )
        try:
            num_classes = check_output_layout(info.output_shape, None if names is None else len(names))
        except ValueError as exc:
            raise YoloModelError(f"{self.model_path}: output '{info.output_name}': {exc}") from exc
        self.class_names = names if names is not None else [str(i) for i in range(num_classes)]
        self.num_classes = num_classes
        self.input_size_wh = input_size_wh or self._input_size(info)
        self.class_ids = self._resolve_classes(target_classes)
        self._input_dtype = np.float16 if info.input_is_half else np.float32
        self.last_timing_ms: dict[str, float] = {}
        self._run = self._open_runtime(num_threads)

    def _input_size(self, info: ModelInfo) -> tuple[int, int]:
        shape = info.input_shape
        if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
            raise YoloModelError(
                f"{self.model_path}: input shape {shape}; expected 1 x 3 x H x W (RGB, NCHW)"
            )
        if isinstance(shape[2], int) and isinstance(shape[3], int):
            return (shape[3], shape[2])
        imgsz = info.metadata.get("imgsz")
        if imgsz:
            try:
                h, w = ast.literal_eval(imgsz)
                return (int(w), int(h))
            except (ValueError, SyntaxError, TypeError):
                pass
        return (640, 640)

    def _resolve_classes(self, target_classes: Iterable[str | int] | None) -> list[int] | None:
        if target_classes is None:
            return None
        ids: list[int] = []
        for c in target_classes:
            if isinstance(c, str):
                if c not in self.class_names:
                    raise ValueError(
                        f"{self.model_path}: class '{c}' not among the model's classes {self.class_names}"
                    )
                ids.append(self.class_names.index(c))
            else:
                if not 0 <= int(c) < self.num_classes:
                    raise ValueError(f"{self.model_path}: class id {c} outside 0..{self.num_classes - 1}")
                ids.append(int(c))
        return ids

    def _open_runtime(self, num_threads: int | None) -> Callable[[np.ndarray], np.ndarray]:
        """A function from input tensor to raw output, on the chosen runtime."""
        path = str(self.model_path)
        if self.backend == "onnxruntime":
            import onnxruntime as ort

            options = ort.SessionOptions()
            if num_threads is not None:
                options.intra_op_num_threads = num_threads
                options.inter_op_num_threads = 1
            try:
                session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
            except Exception as exc:
                raise YoloModelError(
                    f"{path}: onnxruntime cannot load it ({type(exc).__name__}: {exc})"
                ) from exc
            in_name, out_name = self.info.input_name, self.info.output_name
            return lambda tensor: session.run([out_name], {in_name: tensor})[0]
        if self.backend == "opencv":
            try:
                net = cv2.dnn.readNetFromONNX(path)
            except cv2.error as exc:
                raise YoloModelError(f"{path}: OpenCV DNN cannot load it ({exc})") from exc

            def run(tensor: np.ndarray) -> np.ndarray:
                net.setInput(tensor)
                return net.forward()

            return run
        raise ValueError(f"unknown backend '{self.backend}'; use 'onnxruntime' or 'opencv'")

    def infer_raw(self, rgb: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """Letterbox and run the model; the raw output with the letterbox that produced it."""
        t0 = time.perf_counter()
        boxed, lb = letterbox(rgb, self.input_size_wh)
        tensor = to_input_tensor(boxed, self._input_dtype)
        t1 = time.perf_counter()
        output = np.asarray(self._run(tensor), dtype=np.float32)
        t2 = time.perf_counter()
        self.last_timing_ms = {"pre_ms": 1e3 * (t1 - t0), "infer_ms": 1e3 * (t2 - t1)}
        return output, lb

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        height, width = rgb.shape[:2]
        output, lb = self.infer_raw(rgb)
        t2 = time.perf_counter()
        try:
            check_output_layout(output.shape, self.num_classes)
        except ValueError as exc:
            raise YoloModelError(f"{self.model_path}: output '{self.info.output_name}': {exc}") from exc
        boxes, scores, classes = postprocess(
            output,
            lb,
            (width, height),
            self.conf_threshold,
            self.iou_threshold,
            self.class_ids,
            self.max_detections,
        )
        dets = [
            Detection.from_box(box, width, height, int(cid), self.class_names[int(cid)], float(score))
            for box, score, cid in zip(boxes, scores, classes, strict=True)
        ]
        self.last_timing_ms["post_ms"] = 1e3 * (time.perf_counter() - t2)
        return dets
