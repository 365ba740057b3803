"""The cone detector on MuJoCo-rendered frames (`policy.detection.sim_eval`), with the real simulator and renderer.

The quick frame set (every scenario, one seed, ~50 frames) must meet the issue's targets: recall >= 0.95 for a
target within 4 m and more than half visible, precision >= 0.98. The other tests check that the evaluation
measures what it says (ground truth lines up with the image, occluded frames are occluded, the frame set does
not depend on the detector) and pin the detector behaviour MuJoCo frames needed: a near cone cut by the image
edge or by an occluder's edge, a tip split off by an occluder, and the thin tip at range.
"""

from __future__ import annotations

import json
import math

import cv2
import mujoco
import numpy as np
import pytest

from policy.detection.base import Detection, box_iou
from policy.detection.bench import DISTRACTOR_COLOURS_RGB
from policy.detection.cone import ConeDetector
from policy.detection.sim_eval import (
    PRECISION_TARGET,
    RECALL_TARGET,
    CameraPose,
    FrameSource,
    SimEvalConfig,
    ground_truth,
    lighting,
    map_box_between_cameras,
    run_sim_detection_eval,
)
from sim.d435 import D435Config
from sim.detection_emulation import project_target_box
from sim.env import CrowdNavEnv

RGB = D435Config(width=640, height=480)


@pytest.fixture(scope="module")
def quick() -> dict:
    return run_sim_detection_eval(quick=True, include_frames=True)


def test_quick_set_meets_the_issue_targets(quick):
    o = quick["overall"]
    assert o["near_mostly_visible_frames"] >= 20  # the recall target is measured on enough frames
    assert o["frames_without_target"] >= 5
    assert o["recall_near_mostly_visible"] >= RECALL_TARGET, quick["table"]
    assert o["precision"] >= PRECISION_TARGET, quick["table"]
    assert o["false_positives_background"] == 0  # nothing but the cone is ever taken for a cone
    assert o["mean_iou"] >= 0.85
    assert o["depth_mae_m"] <= 0.03 and o["depth_valid"] == 1.0


def test_every_distance_bin_and_scenario_is_covered(quick):
    assert list(quick["by_distance"]) == ["0.3-1 m", "1-2 m", "2-3 m", "3-4 m", "4-5 m", "5-6 m"]
    assert set(quick["by_scenario"]) == set(SimEvalConfig().scenarios)
    assert set(quick["by_light"]) == {"x0.4", "x0.7", "x1", "x1.3", "x1.6"}
    for stats in quick["by_distance"].values():
        assert stats["frames"] >= 3


def test_summary_is_json_and_table_names_the_targets(quick):
    text = json.dumps({k: v for k, v in quick.items() if k != "frames"})
    assert "recall_near_mostly_visible" in text
    table = "\n".join(quick["table"])
    assert "precision" in table and "within 4 m" in table and "Emulation" in table
    f = quick["emulation_features"]
    assert f["frames"] > 10 and all(math.isfinite(f[k]) for k in ("u_mae", "v_mae", "w_mae", "h_mae"))


def test_ground_truth_box_lines_up_with_the_cone_geometry(quick):
    """Unoccluded, fully inside the frame: the visible-pixel box is the projected cone's box."""
    checked = 0
    for frame in quick["frames"]:
        if frame["kind"] != "clear" or frame["visible_fraction"] < 0.99 or frame["distance_m"] < 1.0:
            continue
        env = CrowdNavEnv(frame["scenario"])
        env.reset(seed=frame["seed"])
        world = env.world
        world.data.qpos[world.qpos_adr] = frame["robot_pose"]
        mujoco.mj_forward(world.model, world.data)
        cam_xyz, cam_yaw = world.camera_pose()
        projected = project_target_box(world.target_xy, cam_xyz, cam_yaw, RGB)
        box, visible = ground_truth(world, RGB)
        env.close()
        assert box is not None and projected is not None
        assert box_iou(box, projected) >= 0.8, (box, projected)
        assert tuple(box) == tuple(frame["gt_box"]) and visible == pytest.approx(frame["visible_fraction"])
        checked += 1
        if checked == 3:
            break
    assert checked == 3


def test_occluded_frames_span_slightly_to_mostly_hidden(quick):
    occluded = [f["visible_fraction"] for f in quick["frames"] if f["kind"] == "occluded"]
    assert len(occluded) >= 8
    assert min(occluded) < 0.5 < max(occluded)
    assert all(f["gt_box"] is None for f in quick["frames"] if f["kind"] == "empty")


def test_frame_set_does_not_depend_on_the_detector():
    class Blind:
        def detect(self, rgb: np.ndarray) -> list[Detection]:
            return []

    config = SimEvalConfig(scenarios=("static4",), seeds=(1,), clear_per_bin=1, occluded_per_seed=1, empty_per_seed=1)
    seeing = run_sim_detection_eval(config=config, include_frames=True)
    blind = run_sim_detection_eval(config=config, detector=Blind(), include_frames=True)
    assert [f["robot_pose"] for f in seeing["frames"]] == [f["robot_pose"] for f in blind["frames"]]
    assert [f["gt_box"] for f in seeing["frames"]] == [f["gt_box"] for f in blind["frames"]]
    assert blind["overall"]["recall"] == 0.0 and seeing["overall"]["recall"] > 0.5


def test_lighting_scales_the_render_and_is_restored():
    env = CrowdNavEnv("static4")
    env.reset(seed=0)
    world = env.world
    before = world.model.light_diffuse.copy(), world.model.vis.headlight.ambient.copy()
    means = {}
    for scale in (0.4, 1.6):
        with lighting(world.model, scale):
            means[scale] = float(world.render_rgb(160, 120).mean())
    env.close()
    assert means[0.4] < 0.8 * means[1.6]
    assert np.array_equal(world.model.light_diffuse, before[0])
    assert np.array_equal(world.model.vis.headlight.ambient, before[1])


def test_training_camera_boxes_map_into_rgb_pixels():
    """80x48 and 640x480 share the HFOV, not the VFOV: the image centre maps to the centre, edges in x to edges."""
    small = D435Config()
    assert map_box_between_cameras((0, 24, 80, 24), small, RGB) == pytest.approx((0, 240, 640, 240))
    x0, y0, x1, y1 = map_box_between_cameras((40, 0, 40, 48), small, RGB)
    assert y0 == pytest.approx(240 - 24 * RGB.fy / small.fy) and 0 < y0 < 240 - 180


# -- detector behaviour that MuJoCo frames needed ------------------------------------------------------------


@pytest.fixture(scope="module")
def room():
    env = CrowdNavEnv("room_crossing")
    env.reset(seed=0)
    world = env.world
    # Park the pedestrians, put the cone in the open middle of the room.
    for i in range(world.active_obstacles):
        world.obstacle_xy[i] = (1000.0 + 3 * i, 1000.0)
        world.data.mocap_pos[world.obstacle_mocap[i], :2] = world.obstacle_xy[i]
    world.target_xy[:] = (1.0, 0.0)
    world.data.mocap_pos[world.target_mocap] = (1.0, 0.0, 0.0)
    source = FrameSource(env, RGB, np.random.default_rng(0))
    yield source
    env.close()


def _look(source: FrameSource, distance: float, bearing_deg: float) -> tuple[np.ndarray, tuple]:
    target = source.world.target_xy
    bearing = math.radians(bearing_deg)
    camera = target - np.array([distance, 0.0])
    source.place(CameraPose(camera, -bearing, distance, bearing))
    box, _ = ground_truth(source.world, RGB)
    return source.world.render_rgb(RGB.width, RGB.height), box


def _best_iou(rgb: np.ndarray, box) -> float:
    return max((box_iou(d.box_xyxy, box) for d in ConeDetector().detect(rgb)), default=0.0)


@pytest.mark.parametrize("distance, bearing_deg", [(0.45, 29.0), (0.6, -29.0), (0.7, 29.0)])
def test_near_cone_cut_by_the_image_edge_is_found(room, distance, bearing_deg):
    rgb, box = _look(room, distance, bearing_deg)
    assert box[0] == 0.0 or box[2] == RGB.width  # really cut by the frame
    assert _best_iou(rgb, box) >= 0.9


@pytest.mark.parametrize("distance", [0.9, 1.2, 2.0])
def test_cone_with_a_corner_behind_a_pedestrian_edge_is_found(room, distance):
    """A pedestrian's edge hides the cone's lower left corner: its outline there runs straight down, which
    bows the widths like a ball's; the cone is about 0.87 visible and was missed before."""
    world = room.world
    _, box_clear = _look(room, distance, 0.0)
    # 0.6 m in front of the camera, radius 0.2 m: its edge's line of sight passes 4 cm left of the cone's axis.
    world.obstacle_xy[0] = (1.0 - distance + 0.6, 0.2 + 0.04 * 0.6 / distance)
    world.data.mocap_pos[world.obstacle_mocap[0], :2] = world.obstacle_xy[0]
    try:
        rgb, box = _look(room, distance, 0.0)
        _, visible = ground_truth(world, RGB)
    finally:
        world.obstacle_xy[0] = (1000.0, 1000.0)
        world.data.mocap_pos[world.obstacle_mocap[0], :2] = world.obstacle_xy[0]
    assert 0.8 < visible < 0.95 and box[0] > box_clear[0]
    assert _best_iou(rgb, box) >= 0.85


def test_tip_at_range_is_in_the_box(room):
    """Blur and opening erase the 1-2 px tip; the box is grown back over it (3 px of a 25 px cone at 5 m)."""
    rgb, box = _look(room, 5.0, 5.0)
    dets = ConeDetector().detect(rgb)
    assert len(dets) == 1
    assert abs(dets[0].box_xyxy[1] - box[1]) <= 1.0 and box_iou(dets[0].box_xyxy, box) >= 0.85


def test_tip_split_off_by_an_occluder_joins_its_cone():
    """A grey bar across a cone's middle, at a slant: the tip and the body are separate blobs, one cone."""
    img = np.full((480, 640, 3), 120, np.uint8)
    cv2.fillPoly(img, [np.array([[320, 150], [270, 330], [370, 330]], np.int32)], (255, 102, 0))
    cv2.fillPoly(img, [np.array([[250, 205], [390, 175], [390, 200], [250, 240]], np.int32)], (40, 40, 44))
    dets = ConeDetector().detect(img)
    assert len(dets) == 1
    assert dets[0].box_xyxy[1] <= 152 and dets[0].box_xyxy[3] >= 329


@pytest.mark.parametrize("radius", [30, 40, 80])
@pytest.mark.parametrize("centre_x", [0, 640, 320])
def test_dome_cut_at_the_edge_or_by_an_occluder_is_not_a_cone(radius, centre_x):
    """The relaxed checks for cut cones judge the free flank, which on a ball is round."""
    img = np.full((480, 640, 3), 120, np.uint8)
    cv2.ellipse(img, (centre_x, 300), (radius, radius), 0, 180, 360, DISTRACTOR_COLOURS_RGB["ball"], -1)
    if centre_x == 320:
        cv2.rectangle(img, (320, 0), (639, 479), (60, 60, 62), -1)  # a post hides the right half
    assert ConeDetector().detect(img) == []
