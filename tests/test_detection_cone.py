"""Weight-free cone detector on synthetic frames: lighting, noise, white band, occlusion, and distractors.

Every frame is painted with OpenCV (`policy.detection.bench.synthetic_scene`): a grey room, an orange cone
(trapezoid) and distractors chosen to be hard: orange-ish balls and boxes, and skin and brown, whose hue and
saturation pass the colour gate so only the shape checks can reject them.
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest

from policy.detection import (
    ConeDetector,
    ConeDetectorConfig,
    Detection,
    Detector,
    evaluate_detector,
    select_target,
)
from policy.detection.base import box_iou
from policy.detection.bench import DISTRACTOR_COLOURS_RGB, DISTRACTORS, bench_cone_detector, synthetic_scene

SIM_CONE_RGB = (255, 102, 0)  # MuJoCo rgba (1.0, 0.4, 0.0)


@pytest.fixture(scope="module")
def detector() -> ConeDetector:
    return ConeDetector()


def _only_detection(detector: ConeDetector, rgb: np.ndarray) -> Detection:
    dets = detector.detect(rgb)
    assert len(dets) == 1, f"expected exactly one cone, got {[(d.box_xyxy, round(d.score, 2)) for d in dets]}"
    return dets[0]


def test_cone_detector_is_a_detector(detector):
    assert isinstance(detector, Detector)


@pytest.mark.parametrize("brightness", [0.4, 0.7, 1.0, 1.3, 1.6])
@pytest.mark.parametrize("white_band", [False, True])
def test_finds_the_cone_under_lighting_noise_band_and_occlusion(detector, brightness, white_band):
    rng = np.random.default_rng(int(brightness * 10) + 100 * white_band)
    boxes = [(280, 200, 360, 340), (60, 250, 110, 330), (470, 120, 600, 350)]
    for box, noise, gradient, occlusion, top in itertools.product(
        boxes, [0.0, 8.0], [0.0, 0.2], [0.0, 0.1], [0.0, 0.25]
    ):
        scene = synthetic_scene(
            rng,
            cone_box=box,
            cone_top_ratio=top,
            white_band=white_band,
            brightness=brightness,
            illumination_gradient=gradient,
            noise_sigma=noise,
            occlusion=occlusion,
            distractors=DISTRACTORS[:4],
        )
        det = _only_detection(detector, scene.rgb)
        iou = box_iou(det.box_xyxy, scene.cone_box)
        assert iou >= 0.8, f"box {box} noise {noise} gradient {gradient} occlusion {occlusion}: IoU {iou:.2f}"
        assert 0.0 < det.score <= 1.0


@pytest.mark.parametrize("height_px", [16, 30, 60, 120, 240])
def test_simulator_orange_at_many_sizes(detector, height_px):
    rng = np.random.default_rng(height_px)
    w = 0.6 * height_px
    box = (320 - w / 2, 300 - height_px / 2, 320 + w / 2, 300 + height_px / 2)
    scene = synthetic_scene(rng, cone_box=box, cone_rgb=SIM_CONE_RGB, noise_sigma=3.0)
    det = _only_detection(detector, scene.rgb)
    assert box_iou(det.box_xyxy, scene.cone_box) >= 0.8


def test_white_band_pieces_are_merged_into_one_cone(detector):
    """Without merging, the band would leave the tip and the base as two boxes (or only the base)."""
    scene = synthetic_scene(np.random.default_rng(0), cone_box=(280, 120, 360, 340), white_band=True)
    loose, _ = detector.colour_masks(scene.rgb)
    n_pieces = cv2.connectedComponents(loose)[0] - 1
    assert n_pieces == 2  # the band really splits the colour mask
    det = _only_detection(detector, scene.rgb)
    assert det.box_xyxy[1] <= scene.cone_box[1] + 3  # the tip is part of the box
    assert box_iou(det.box_xyxy, scene.cone_box) >= 0.9


def test_detection_position_is_normalised(detector):
    scene = synthetic_scene(np.random.default_rng(1), cone_box=(300, 170, 340, 310))  # centred on (320, 240)
    det = _only_detection(detector, scene.rgb)
    assert det.u == pytest.approx(0.0, abs=0.02) and det.v == pytest.approx(0.0, abs=0.03)
    assert det.w == pytest.approx(40 / 640, abs=0.01) and det.h == pytest.approx(140 / 480, abs=0.01)
    right = synthetic_scene(np.random.default_rng(1), cone_box=(560, 300, 620, 420))
    det = _only_detection(detector, right.rgb)
    assert det.u > 0.7 and det.v > 0.2  # right of and below the centre


@pytest.mark.parametrize("name", DISTRACTORS)
@pytest.mark.parametrize("brightness", [0.4, 1.0, 1.6])
def test_no_detection_on_each_distractor(detector, name, brightness):
    rng = np.random.default_rng(hash((name, brightness)) % 2**32)
    for noise in (0.0, 8.0):
        scene = synthetic_scene(
            rng, cone_box=None, distractors=[name] * 3, brightness=brightness, noise_sigma=noise
        )
        assert detector.detect(scene.rgb) == []


def test_no_detection_on_cluttered_distractor_only_frames(detector):
    rng = np.random.default_rng(5)
    for _ in range(40):
        scene = synthetic_scene(
            rng,
            cone_box=None,
            distractors=list(rng.permutation(DISTRACTORS)) + ["ball", "brown_box"],
            brightness=float(rng.uniform(0.4, 1.6)),
            illumination_gradient=float(rng.uniform(0.0, 0.3)),
            noise_sigma=float(rng.uniform(0.0, 10.0)),
        )
        assert detector.detect(scene.rgb) == []


@pytest.mark.parametrize("name", ["skin_blob", "brown_box", "ball", "box"])
def test_colour_alone_would_accept_the_hard_distractors(detector, name):
    """These pass the colour gate, so it is the shape checks that reject them (guards the tests above)."""
    scene = synthetic_scene(np.random.default_rng(2), cone_box=None, distractors=[name])
    _, core = detector.colour_masks(scene.rgb)
    assert np.count_nonzero(core) > 500
    assert detector.detect(scene.rgb) == []
    assert [r.accepted for _, r in detector.candidates(scene.rgb)] == [False]


def _blank() -> np.ndarray:
    return np.full((480, 640, 3), 120, np.uint8)


@pytest.mark.parametrize("radius", [20, 40, 80])
def test_half_hidden_ball_is_not_a_cone(detector, radius):
    """A ball behind a box shows a dome: tapered, but with round flanks."""
    img = _blank()
    cv2.ellipse(img, (320, 300), (radius, radius), 0, 180, 360, DISTRACTOR_COLOURS_RGB["ball"], -1)
    assert detector.detect(img) == []


def test_inverted_triangle_and_tall_orange_rectangle_are_not_cones(detector):
    inverted = _blank()
    cv2.fillPoly(inverted, [np.array([[280, 200], [360, 200], [320, 330]], np.int32)], SIM_CONE_RGB)
    person = _blank()  # orange clothing on a pedestrian: tall, untapered
    cv2.rectangle(person, (300, 60), (350, 420), SIM_CONE_RGB, -1)
    assert detector.detect(inverted) == [] and detector.detect(person) == []


def test_red_and_yellow_stay_out_of_the_colour_gate(detector):
    for name in ("red_triangle", "yellow_triangle"):
        for brightness in (0.4, 1.6):
            scene = synthetic_scene(
                np.random.default_rng(3), cone_box=None, distractors=[name], brightness=brightness
            )
            loose, core = detector.colour_masks(scene.rgb)
            assert np.count_nonzero(core) == 0, name


def test_overexposed_side_still_belongs_to_the_cone(detector):
    """Clipping turns the lit side yellowish; hysteresis keeps it with the orange core."""
    rng = np.random.default_rng(4)
    scene = synthetic_scene(
        rng, cone_box=(280, 150, 380, 330), cone_rgb=(250, 120, 30), brightness=1.6, illumination_gradient=0.3
    )
    strict = ConeDetector(ConeDetectorConfig(hue_max_overexposed=22))
    hysteresis_iou = box_iou(_only_detection(detector, scene.rgb).box_xyxy, scene.cone_box)
    strict_iou = max((box_iou(d.box_xyxy, scene.cone_box) for d in strict.detect(scene.rgb)), default=0.0)
    assert hysteresis_iou >= 0.9 and strict_iou < 0.8


def test_wrong_input_is_refused(detector):
    with pytest.raises(ValueError, match="H x W x 3 uint8 RGB"):
        detector.detect(np.zeros((480, 640), np.uint8))
    with pytest.raises(ValueError, match="H x W x 3 uint8 RGB"):
        detector.detect(np.zeros((480, 640, 3), np.float32))


def test_select_target_prefers_score_then_size():
    small = Detection.from_box((0, 0, 10, 10), 640, 480, score=0.9)
    large = Detection.from_box((0, 0, 50, 50), 640, 480, score=0.9)
    better = Detection.from_box((0, 0, 5, 5), 640, 480, score=0.95)
    person = Detection.from_box((0, 0, 90, 90), 640, 480, class_name="person", score=0.99)
    assert select_target([small, large]) is large
    assert select_target([small, large, better]) is better
    assert select_target([small, person], class_names=["cone"]) is small
    assert select_target([small], min_score=0.95) is None
    assert select_target([]) is None


def test_evaluate_detector_counts(detector):
    rng = np.random.default_rng(6)
    frames, gts = [], []
    for box in [(280, 200, 360, 340), (60, 250, 110, 330)]:
        scene = synthetic_scene(rng, cone_box=box, distractors=["ball", "brown_box"])
        frames.append(scene.rgb)
        gts.append(scene.cone_box)
    frames.append(synthetic_scene(rng, cone_box=None, distractors=["box"]).rgb)
    gts.append(None)
    # A frame whose "cone" is yellow: the detector misses it, which must show up as recall < 1.
    frames.append(synthetic_scene(rng, cone_box=(300, 200, 360, 330), cone_rgb=(240, 215, 20)).rgb)
    gts.append((300, 200, 360, 330))
    result = evaluate_detector(detector, frames, gts)
    assert result["frames"] == 4 and result["true_positives"] == 2 and result["false_positives"] == 0
    assert result["false_negatives"] == 1
    assert result["precision"] == 1.0 and result["recall"] == pytest.approx(2 / 3)
    assert result["mean_iou"] >= 0.8


def test_latency_benchmark_runs_and_finds_the_cone():
    # Timings are measured by `sanav bench detection`, not asserted here (the machine is shared).
    result = bench_cone_detector(640, 480, repeats=5, warmup=1, threads=1)
    assert result["detections"] == 1
    assert result["median_ms"] > 0.0
