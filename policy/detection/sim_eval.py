"""The cone detector on MuJoCo-rendered frames, against ground truth and against the training-time emulation.

Frames come from the real simulator (`sim.env.CrowdNavEnv` and its `World`): for each scenario and seed the
episode's layout is drawn, then the robot is placed directly so the target sits at a chosen distance and bearing
inside the field of view, under a chosen lighting scale. Three kinds of frame:

- clear: the camera looks at the target from a spot with a free line of sight (what it sees is measured anyway);
- occluded: an obstacle or pedestrian of the layout is moved onto the line of sight, offset sideways so it
  hides part of the cone (from a sliver to all of it);
- empty: the target is outside the field of view, often with an obstacle or pedestrian in it, for precision.

Ground truth is the box of the target's *visible* pixels, from rays cast through every RGB pixel near the cone
from the rendered camera itself (so it lines up with the image exactly), and the visible fraction is visible
target pixels over the target's pixels with nothing else in the scene. The detector's target depth is read as on
the robot: `target_depth_from_box` on depth aligned to colour, through the D435 error model; the truth is the
cone surface's z-depth at the detector box's centre.

The same frames also go through `sim.detection_emulation.emulate_detection` exactly as `CrowdNavEnv` calls it in
training (80 x 48 depth camera, visible fraction from its label map, depth through
`full_resolution_target_depth`), so the two can be compared bin by bin: detection rate, box centre, depth, and
the observation features (u, v, w, h) the policy gets.

The summary is a plain dict of numbers (JSON-able) plus plain text table lines, for `sanav bench detection`.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np

from policy.detection.base import Detection, Detector, box_iou
from policy.detection.cone import ConeDetector
from policy.detection.target_depth import target_depth_from_box
from robot.platform import CAMERA_FORWARD_M, FOOTPRINT_RADIUS_M
from sim.d435 import D435Config, apply_depth_model
from sim.detection_emulation import (
    DETECTOR_CAMERA,
    EmulatedDetection,
    full_resolution_target_depth,
    project_target_box,
)
from sim.env import CrowdNavEnv
from sim.layout import TARGET_BASE_RADIUS_M
from sim.world import LABEL_TARGET, World

DEFAULT_SCENARIOS = ("static4", "dynamic12", "crossing8", "room_crossing", "room_toward")
DISTANCE_EDGES_M = (0.3, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
VISIBILITY_EDGES = (0.0, 0.25, 0.5, 0.75, 1.0001)
LIGHT_SCALES = (0.4, 0.7, 1.0, 1.3, 1.6)
NEAR_RANGE_M = 4.0
"""The issue's recall target holds for a target within this distance and more than half visible."""
MOSTLY_VISIBLE = 0.5
IGNORE_BELOW_VISIBLE = 0.25
"""Targets less visible than this are "don't care" for precision (see `summarise`)."""
RECALL_TARGET = 0.95
PRECISION_TARGET = 0.98


@dataclass(frozen=True)
class SimEvalConfig:
    """Which frames to render. The full set (~560 frames) takes 40-60 s on one core, `quick()` (~50) about 6 s;
    rendering a 640x480 frame costs 50-90 ms of that."""

    scenarios: tuple[str, ...] = DEFAULT_SCENARIOS
    seeds: tuple[int, ...] = (0, 1, 2, 3)
    distance_edges_m: tuple[float, ...] = DISTANCE_EDGES_M
    clear_per_bin: int = 3
    """Clear frames per distance bin, per scenario and seed."""
    occluded_per_seed: int = 8
    """Occluded frames per scenario and seed, at 0.8-4 m (an occluder needs room between camera and cone)."""
    empty_per_seed: int = 4
    light_scales: tuple[float, ...] = LIGHT_SCALES
    width: int = 640
    height: int = 480
    iou_threshold: float = 0.5
    max_bearing_fraction: float = 0.85
    """Bearings are drawn within this fraction of the half HFOV, so the cone is (mostly) inside the frame."""
    rng_seed: int = 7

    @classmethod
    def quick(cls) -> SimEvalConfig:
        """A small fixed set for tests: every scenario, one seed, each distance bin once."""
        return cls(seeds=(0,), clear_per_bin=1, occluded_per_seed=2, empty_per_seed=2)


@dataclass
class FrameRecord:
    """Everything measured on one frame (boxes in RGB pixels, xyxy)."""

    scenario: str
    seed: int
    kind: str
    """'clear', 'occluded' or 'empty'."""
    distance_m: float
    bearing_deg: float
    light_scale: float
    visible_fraction: float
    gt_box: tuple[float, float, float, float] | None
    robot_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Base (x, y, yaw) the frame was taken from; with `occluder` it reproduces the frame."""
    occluder: tuple[int, float, float] | None = None
    """(obstacle index, x, y) of the obstacle moved onto the line of sight, for occluded frames."""
    detections: list[tuple[tuple[float, float, float, float], float]] = field(default_factory=list)
    matched_iou: float | None = None
    """IoU of the detection matched to the ground truth (None: no match at the IoU threshold)."""
    matched_box: tuple[float, float, float, float] | None = None
    false_positives: int = 0
    """Detections not matched to the target (all of them on a frame without the target)."""
    unmatched_on_target: int = 0
    """Of those, the ones overlapping the target's box: a fragment, a duplicate or a loose box, not a wrong
    object."""
    detector_depth_m: float | None = None
    true_depth_m: float | None = None
    detector_features: tuple[float, float, float, float] | None = None
    """(u, v, w, h) of the matched detection, as the policy would get them on the robot."""
    emulated_detected: bool = False
    emulated_visible_fraction: float = 0.0
    emulated_box_rgb: tuple[float, float, float, float] | None = None
    """The emulated box mapped from the training depth camera's pixels into the RGB image's."""
    emulated_depth_m: float | None = None
    emulated_true_depth_m: float | None = None
    emulated_clean_depth_m: float | None = None
    """The emulation's depth read on the unjittered projected box: its error is the systematic part."""
    emulated_clean_true_depth_m: float | None = None
    emulated_features: tuple[float, float, float, float] | None = None

    @property
    def detected(self) -> bool:
        return self.matched_iou is not None


# -- frame generation ---------------------------------------------------------------------------------------


@contextmanager
def lighting(model: mujoco.MjModel, scale: float) -> Iterator[None]:
    """Scale every light's diffuse and ambient colour and the headlight's, restoring them afterwards."""
    saved = (
        model.light_diffuse.copy(),
        model.light_ambient.copy(),
        model.vis.headlight.ambient.copy(),
        model.vis.headlight.diffuse.copy(),
    )
    try:
        model.light_diffuse[:] = saved[0] * scale
        model.light_ambient[:] = saved[1] * scale
        model.vis.headlight.ambient[:] = saved[2] * scale
        model.vis.headlight.diffuse[:] = saved[3] * scale
        yield
    finally:
        model.light_diffuse[:] = saved[0]
        model.light_ambient[:] = saved[1]
        model.vis.headlight.ambient[:] = saved[2]
        model.vis.headlight.diffuse[:] = saved[3]


def cast_pixels(
    world: World,
    camera: D435Config,
    window: tuple[int, int, int, int],
    groups: tuple[int, ...] = (0, 1, 2, 3),
) -> tuple[np.ndarray, np.ndarray]:
    """Clean z-depth (inf = no hit) and label map of the pixels `window` = (col0, row0, col1, row1) of `camera`.

    The rendered 'd435' camera sits at `World.camera_pose()`, so these rays hit what the RGB image shows.
    """
    col0, row0, col1, row1 = window
    u, v = camera.ray_grid()
    return world.raycast_grid(u[col0:col1], v[row0:row1], camera.max_z_m * 2.0, groups)


def ground_truth(world: World, camera: D435Config) -> tuple[tuple[float, float, float, float] | None, float]:
    """Box of the target's visible pixels (None when none is visible) and its visible fraction."""
    cam_xyz, cam_yaw = world.camera_pose()
    rough = project_target_box(world.target_xy, cam_xyz, cam_yaw, camera)
    if rough is None:
        return None, 0.0
    x0, y0, x1, y1 = rough
    margin_x = 0.1 * (x1 - x0) + 3
    margin_y = 0.1 * (y1 - y0) + 3
    window = (
        max(int(x0 - margin_x), 0),
        max(int(y0 - margin_y), 0),
        min(int(math.ceil(x1 + margin_x)), camera.width),
        min(int(math.ceil(y1 + margin_y)), camera.height),
    )
    _, label = cast_pixels(world, camera, window)
    _, alone = cast_pixels(world, camera, window, groups=(3,))
    visible = label == LABEL_TARGET
    n_alone = int(np.count_nonzero(alone == LABEL_TARGET))
    n_visible = int(np.count_nonzero(visible))
    if n_visible == 0:
        return None, 0.0
    rows = np.flatnonzero(visible.any(axis=1))
    cols = np.flatnonzero(visible.any(axis=0))
    box = (
        float(window[0] + cols[0]),
        float(window[1] + rows[0]),
        float(window[0] + cols[-1] + 1),
        float(window[1] + rows[-1] + 1),
    )
    return box, n_visible / max(n_alone, 1)


def detector_depth(
    world: World, camera: D435Config, box: Sequence[float], rng: np.random.Generator
) -> float | None:
    """Target depth from the box as the robot reads it: colour-aligned D435 depth, `target_depth_from_box`.

    Only the pixels `target_depth_from_box` looks at (plus a one-pixel rim, so the edge-hole model sees the
    neighbours) are cast, with the box shifted into that window by whole pixels, which leaves its region intact.
    """
    x0, y0, x1, y1 = (float(c) for c in box)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    half_w, half_h = 0.15 * (x1 - x0), 0.15 * (y1 - y0)
    col0 = max(math.floor(cx - half_w) - 1, 0)
    row0 = max(math.floor(cy - half_h) - 1, 0)
    col1 = min(max(math.ceil(cx + half_w), math.floor(cx) + 1) + 1, camera.width)
    row1 = min(max(math.ceil(cy + half_h), math.floor(cy) + 1) + 1, camera.height)
    if col1 <= col0 or row1 <= row0:
        return None
    clean, _ = cast_pixels(world, camera, (col0, row0, col1, row1))
    patch = apply_depth_model(clean, camera, rng)
    shifted = (x0 - col0, y0 - row0, x1 - col0, y1 - row0)
    return target_depth_from_box(patch, shifted, camera.min_z_m, camera.max_z_m)


def true_cone_depth(world: World, camera: D435Config, box: Sequence[float]) -> float | None:
    """Z-depth of the cone's surface through the box's centre pixel, with nothing else in the scene.

    When that ray misses the cone (a box drifted off it), the median z-depth of the cone's pixels in the box.
    """
    x0, y0, x1, y1 = (float(c) for c in box)
    col = min(max(int(0.5 * (x0 + x1)), 0), camera.width - 1)
    row = min(max(int(0.5 * (y0 + y1)), 0), camera.height - 1)
    depth, label = cast_pixels(world, camera, (col, row, col + 1, row + 1), groups=(3,))
    if label[0, 0] == LABEL_TARGET:
        return float(depth[0, 0])
    window = (
        max(int(x0), 0), max(int(y0), 0), min(int(math.ceil(x1)), camera.width), min(int(math.ceil(y1)), camera.height)
    )
    if window[2] <= window[0] or window[3] <= window[1]:
        return None
    depth, label = cast_pixels(world, camera, window, groups=(3,))
    on_cone = depth[label == LABEL_TARGET]
    return float(np.median(on_cone)) if on_cone.size else None


def map_box_between_cameras(
    box: Sequence[float], source: D435Config, target: D435Config
) -> tuple[float, float, float, float]:
    """A box in `source`'s pixels in `target`'s pixels, through normalised image coordinates (same optical axis).

    Not a plain rescale: the 80 x 48 training camera and the 640 x 480 RGB share the HFOV but not the VFOV.
    """
    x0, y0, x1, y1 = (float(c) for c in box)

    def mx(x: float) -> float:
        return (x - source.cx) / source.fx * target.fx + target.cx

    def my(y: float) -> float:
        return (y - source.cy) / source.fy * target.fy + target.cy

    return mx(x0), my(y0), mx(x1), my(y1)


@dataclass(frozen=True)
class CameraPose:
    """Where the camera is asked to be: optical centre on the floor plane, heading, and the target's distance
    and bearing (positive: target to the left) from it."""

    camera_xy: np.ndarray
    yaw: float
    distance_m: float
    bearing_rad: float


class FrameSource:
    """Places the robot of one scenario's episode so the camera sees the target as asked, and renders."""

    def __init__(
        self,
        env: CrowdNavEnv,
        rgb_camera: D435Config,
        rng: np.random.Generator,
        max_bearing_fraction: float = 0.85,
    ) -> None:
        self.env = env
        self.world = env.world
        self.rgb_camera = rgb_camera
        self.rng = rng
        self.half_fov = math.radians(rgb_camera.hfov_deg) / 2.0
        self.max_bearing = max_bearing_fraction * self.half_fov

    # -- placement --------------------------------------------------------------------------------------
    def _base_is_free(self, base_xy: np.ndarray) -> bool:
        scenario = self.world.scenario
        hx, hy = scenario.half_extent
        margin = FOOTPRINT_RADIUS_M + 0.05
        if abs(base_xy[0]) > hx - margin or abs(base_xy[1]) > hy - margin:
            return False
        for x0, y0, x1, y1, _h in scenario.walls:
            if x0 - margin <= base_xy[0] <= x1 + margin and y0 - margin <= base_xy[1] <= y1 + margin:
                return False
        w = self.world
        if w.active_obstacles:
            gap = np.hypot(*(w.obstacle_xy - base_xy).T) - w.obstacle_radius - margin
            if gap.min() < 0:
                return False
        return float(np.hypot(*(w.target_xy - base_xy))) > TARGET_BASE_RADIUS_M + margin

    def _line_is_clear(self, start: np.ndarray, end: np.ndarray) -> bool:
        """No obstacle circle or wall box crosses the floor segment start-end (sampled every 2 cm)."""
        w = self.world
        n = max(int(np.hypot(*(end - start)) / 0.02), 2)
        pts = start + np.linspace(0.0, 1.0, n)[:, None] * (end - start)
        pts = pts[(np.hypot(*(pts - end).T) > TARGET_BASE_RADIUS_M)]
        if w.active_obstacles:
            d = np.hypot(pts[:, None, 0] - w.obstacle_xy[None, :, 0], pts[:, None, 1] - w.obstacle_xy[None, :, 1])
            if (d < w.obstacle_radius + 0.02).any():
                return False
        for x0, y0, x1, y1, _h in w.scenario.walls:
            inside = (pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
            if inside.any():
                return False
        return True

    def _pose_looking_at_target(self, distance: float, bearing: float, clear: bool) -> CameraPose | None:
        target = self.world.target_xy
        for _ in range(200):
            phi = self.rng.uniform(-math.pi, math.pi)
            cam = target + distance * np.array([math.cos(phi), math.sin(phi)])
            heading_to_target = math.atan2(target[1] - cam[1], target[0] - cam[0])
            yaw = heading_to_target - bearing
            base = cam - CAMERA_FORWARD_M * np.array([math.cos(yaw), math.sin(yaw)])
            if not self._base_is_free(base):
                continue
            if clear and not self._line_is_clear(cam, target):
                continue
            return CameraPose(cam, yaw, distance, bearing)
        return None

    def place(self, pose: CameraPose) -> None:
        base = pose.camera_xy - CAMERA_FORWARD_M * np.array([math.cos(pose.yaw), math.sin(pose.yaw)])
        w = self.world
        w.data.qpos[w.qpos_adr] = [base[0], base[1], pose.yaw]
        mujoco.mj_forward(w.model, w.data)

    def move_obstacle(self, index: int, xy: np.ndarray) -> None:
        w = self.world
        w.obstacle_xy[index] = xy
        w.data.mocap_pos[w.obstacle_mocap[index], :2] = xy
        mujoco.mj_forward(w.model, w.data)

    # -- frames -------------------------------------------------------------------------------------------
    def clear_pose(self, distance: float) -> CameraPose | None:
        bearing = self.rng.uniform(-1.0, 1.0) * self.max_bearing
        return self._pose_looking_at_target(distance, bearing, clear=True)

    def occluded_pose(self, distance: float) -> tuple[CameraPose, int, np.ndarray] | None:
        """A pose looking at the target and the obstacle to move onto its line of sight (index, where)."""
        w = self.world
        if not w.active_obstacles:
            return None
        radius = w.obstacle_radius
        if distance < radius * 2 + 0.45:
            return None
        bearing = self.rng.uniform(-1.0, 1.0) * self.max_bearing
        pose = self._pose_looking_at_target(distance, bearing, clear=False)
        if pose is None:
            return None
        target = w.target_xy
        axis = (target - pose.camera_xy) / distance
        normal = np.array([-axis[1], axis[0]])
        # The occluder's centre from the camera, keeping it clear of the robot's body and the cone.
        along = self.rng.uniform(radius + 0.15, distance - radius - TARGET_BASE_RADIUS_M - 0.05)
        # Angular offset: from half covered by the occluder to just touching the cone's edge, either side.
        occluder_angle = math.asin(min(radius / along, 0.99))
        cone_angle = math.asin(min(TARGET_BASE_RADIUS_M / distance, 0.99))
        offset_angle = occluder_angle + cone_angle * self.rng.uniform(-1.0, 1.0)
        lateral = along * math.tan(offset_angle) * self.rng.choice([-1.0, 1.0])
        index = int(self.rng.integers(w.active_obstacles))
        return pose, index, pose.camera_xy + along * axis + lateral * normal

    def empty_pose(self) -> CameraPose | None:
        """A pose with the target well outside the FOV, facing an obstacle when there is one (half the time)."""
        w = self.world
        for _ in range(200):
            cam = w.target_xy + self.rng.uniform(0.5, 4.0) * _unit(self.rng.uniform(-math.pi, math.pi))
            if w.active_obstacles and self.rng.random() < 0.5:
                aim = w.obstacle_xy[int(self.rng.integers(w.active_obstacles))]
                yaw = math.atan2(aim[1] - cam[1], aim[0] - cam[0]) + self.rng.uniform(-0.3, 0.3)
            else:
                yaw = self.rng.uniform(-math.pi, math.pi)
            to_target = math.atan2(w.target_xy[1] - cam[1], w.target_xy[0] - cam[0])
            if abs(_wrap(to_target - yaw)) < self.half_fov + math.radians(15):
                continue
            base = cam - CAMERA_FORWARD_M * _unit(yaw)
            if self._base_is_free(base):
                distance = float(np.hypot(*(w.target_xy - cam)))
                return CameraPose(cam, yaw, distance, _wrap(to_target - yaw))
        return None


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


# -- one frame ----------------------------------------------------------------------------------------------


def measure_frame(
    source: FrameSource,
    detector: Detector,
    kind: str,
    pose: CameraPose,
    light_scale: float,
    iou_threshold: float,
    rng: np.random.Generator,
    seed: int = -1,
) -> FrameRecord:
    """Render the placed frame, run the detector and the training emulation on it, and compare with truth."""
    env, world, rgb_cam = source.env, source.world, source.rgb_camera
    source.place(pose)
    with lighting(world.model, light_scale):
        rgb = world.render_rgb(rgb_cam.width, rgb_cam.height)
    gt_box, visible = ground_truth(world, rgb_cam)
    record = FrameRecord(
        scenario=world.scenario.name,
        seed=seed,
        kind=kind,
        distance_m=pose.distance_m,
        bearing_deg=math.degrees(pose.bearing_rad),
        light_scale=light_scale,
        visible_fraction=visible,
        gt_box=gt_box,
        robot_pose=tuple(float(c) for c in world.robot_pose),  # type: ignore[arg-type]
    )
    dets = detector.detect(rgb)
    record.detections = [(d.box_xyxy, d.score) for d in dets]
    matched: Detection | None = None
    if gt_box is not None and dets:
        best_iou, best = max(((box_iou(gt_box, d.box_xyxy), d) for d in dets), key=lambda t: t[0])
        if best_iou >= iou_threshold:
            matched, record.matched_iou, record.matched_box = best, best_iou, best.box_xyxy
    unmatched = [d for d in dets if d is not matched]
    record.false_positives = len(unmatched)
    if gt_box is not None:
        record.unmatched_on_target = sum(box_iou(gt_box, d.box_xyxy) > 0.0 for d in unmatched)
    if matched is not None:
        record.detector_features = (matched.u, matched.v, matched.w, matched.h)
        record.detector_depth_m = detector_depth(world, rgb_cam, matched.box_xyxy, rng)
        record.true_depth_m = true_cone_depth(world, rgb_cam, matched.box_xyxy)
    _emulate(record, env, rgb_cam, rng)
    return record


def _emulate(record: FrameRecord, env: CrowdNavEnv, rgb_cam: D435Config, rng: np.random.Generator) -> None:
    """The training-time emulated detection on this frame, called exactly as `CrowdNavEnv._sense` calls it."""
    world, camera = env.world, DETECTOR_CAMERA
    _, label, visible_fraction = world.depth_frame(env.camera, env.depth_backend)
    cam_xyz, cam_yaw = world.camera_pose()

    def read_depth(box_px: tuple[float, float, float, float]) -> float | None:
        return full_resolution_target_depth(box_px, camera, world.depth_rays, rng)

    emulated: EmulatedDetection = env.emulate_detection(label, visible_fraction, rng)
    record.emulated_visible_fraction = visible_fraction
    record.emulated_detected = emulated.detected
    if emulated.detected:
        box_rgb = map_box_between_cameras(emulated.box_px, camera, rgb_cam)
        record.emulated_box_rgb = box_rgb
        record.emulated_depth_m = emulated.depth_m
        record.emulated_true_depth_m = true_cone_depth(world, rgb_cam, box_rgb)
        record.emulated_features = (emulated.u, emulated.v, emulated.width_fraction, emulated.height_fraction)
    clean_box = project_target_box(world.target_xy, cam_xyz, cam_yaw, camera)
    if clean_box is not None and record.gt_box is not None:
        record.emulated_clean_depth_m = read_depth(clean_box)
        record.emulated_clean_true_depth_m = true_cone_depth(
            world, rgb_cam, map_box_between_cameras(clean_box, camera, rgb_cam)
        )


# -- the frame set ------------------------------------------------------------------------------------------


def generate_records(
    config: SimEvalConfig,
    detector: Detector,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[list[FrameRecord], int]:
    """Render and measure the whole frame set; returns the records and how many asked-for frames had no pose."""
    rgb_cam = D435Config(width=config.width, height=config.height)
    edges = config.distance_edges_m
    per_seed = len(edges) - 1
    per_seed = per_seed * config.clear_per_bin + config.occluded_per_seed + config.empty_per_seed
    total = per_seed * len(config.seeds) * len(config.scenarios)
    records: list[FrameRecord] = []
    skipped = 0
    done = 0
    for s_index, scenario in enumerate(config.scenarios):
        env = CrowdNavEnv(scenario)
        try:
            for seed in config.seeds:
                env.reset(seed=seed)
                rng = np.random.default_rng([config.rng_seed, s_index, seed])
                source = FrameSource(env, rgb_cam, rng, config.max_bearing_fraction)
                plan = _frame_plan(config, source, rng)
                for frame_index, (kind, make_pose) in enumerate(plan):
                    # Sensor noise and the emulation's draws get their own stream, so the frame set does not
                    # depend on what the detector found on earlier frames.
                    noise = np.random.default_rng([config.rng_seed, s_index, seed, frame_index, 1])
                    made = make_pose()
                    done += 1
                    if made is None:
                        skipped += 1
                        continue
                    light = config.light_scales[len(records) % len(config.light_scales)]
                    if kind == "occluded":
                        pose, index, where = made
                        before = env.world.obstacle_xy[index].copy()
                        source.move_obstacle(index, where)
                        try:
                            record = measure_frame(
                                source, detector, kind, pose, light, config.iou_threshold, noise, seed
                            )
                        finally:
                            source.move_obstacle(index, before)
                        record.occluder = (index, float(where[0]), float(where[1]))
                    else:
                        record = measure_frame(
                            source, detector, kind, made, light, config.iou_threshold, noise, seed
                        )
                    records.append(record)
                    if progress is not None:
                        progress(done, total)
        finally:
            env.close()
    return records, skipped


def _frame_plan(config: SimEvalConfig, source: FrameSource, rng: np.random.Generator) -> list[tuple[str, Callable]]:
    edges = config.distance_edges_m
    plan: list[tuple[str, Callable]] = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        for _ in range(config.clear_per_bin):
            d = float(rng.uniform(lo, hi))
            plan.append(("clear", lambda d=d: source.clear_pose(d)))
    for _ in range(config.occluded_per_seed):
        d = float(rng.uniform(0.8, NEAR_RANGE_M))
        plan.append(("occluded", lambda d=d: source.occluded_pose(d)))
    for _ in range(config.empty_per_seed):
        plan.append(("empty", source.empty_pose))
    return plan


# -- summary ------------------------------------------------------------------------------------------------


def _mean(values: Sequence[float] | np.ndarray) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def _ratio(num: int, den: int) -> float:
    return num / den if den else float("nan")


def _centre(box: Sequence[float]) -> tuple[float, float]:
    return 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])


def _centre_distance(a: Sequence[float], b: Sequence[float]) -> float:
    (ax, ay), (bx, by) = _centre(a), _centre(b)
    return float(math.hypot(ax - bx, ay - by))


def _errors(pairs: Sequence[tuple[float | None, float | None]]) -> np.ndarray:
    """measured - true over the pairs where both exist."""
    return np.array([m - t for m, t in pairs if m is not None and t is not None], dtype=float)


def _group_stats(records: Sequence[FrameRecord]) -> dict[str, float]:
    """Detector and emulation numbers over a group of frames with the target in view."""
    with_gt = [r for r in records if r.gt_box is not None]
    hits = [r for r in with_gt if r.detected]
    emu = [r for r in with_gt if r.emulated_detected]
    both = [r for r in hits if r.emulated_detected]
    depth_err = _errors([(r.detector_depth_m, r.true_depth_m) for r in hits])
    emu_err = _errors([(r.emulated_depth_m, r.emulated_true_depth_m) for r in emu])
    clean_err = _errors([(r.emulated_clean_depth_m, r.emulated_clean_true_depth_m) for r in with_gt])
    emu_vs_det = _errors([(r.emulated_depth_m, r.detector_depth_m) for r in both])
    return {
        "frames": float(len(with_gt)),
        "recall": _ratio(len(hits), len(with_gt)),
        "mean_iou": _mean([r.matched_iou for r in hits if r.matched_iou is not None]),
        "depth_valid": _ratio(len(depth_err), len(hits)),
        "depth_mae_m": _mean(np.abs(depth_err)),
        "depth_bias_m": _mean(depth_err),
        "detector_centre_error_px": _mean([_centre_distance(r.matched_box, r.gt_box) for r in hits]),  # type: ignore[arg-type]
        "emulated_rate": _ratio(len(emu), len(with_gt)),
        "emulated_centre_error_px": _mean([_centre_distance(r.emulated_box_rgb, r.gt_box) for r in emu]),  # type: ignore[arg-type]
        "centre_diff_px": _mean([_centre_distance(r.matched_box, r.emulated_box_rgb) for r in both]),  # type: ignore[arg-type]
        "emulated_depth_valid": _ratio(len(emu_err), len(emu)),
        "emulated_depth_mae_m": _mean(np.abs(emu_err)),
        "emulated_depth_bias_m": _mean(emu_err),
        "emulated_clean_depth_mae_m": _mean(np.abs(clean_err)),
        "depth_diff_m": _mean(np.abs(emu_vs_det)),
        "emulated_visible_fraction_diff": _mean(
            [abs(r.emulated_visible_fraction - r.visible_fraction) for r in with_gt]
        ),
    }


def summarise(records: Sequence[FrameRecord], config: SimEvalConfig, skipped: int = 0) -> dict:
    """Precision, recall, IoU and depth error overall and by bin, and the detector-vs-emulation comparison.

    Precision follows the usual benchmark rule for barely visible objects (KITTI's "don't care"): a target
    less than `IGNORE_BELOW_VISIBLE` visible (the emulation's own cut-off, below which training never sees a
    detection) neither earns a true positive nor makes the detections on it false; `precision_strict` counts
    every detection that is not matched at the IoU threshold as false.
    """
    with_gt = [r for r in records if r.gt_box is not None]
    tp = sum(r.detected for r in records)
    fp_all = sum(r.false_positives for r in records)
    hard = [r for r in with_gt if r.visible_fraction < IGNORE_BELOW_VISIBLE]
    ignored = sum(len(r.detections) for r in hard)
    tp_counted = tp - sum(r.detected for r in hard)
    fp_background = sum(r.false_positives - r.unmatched_on_target for r in records)
    fp_on_target = sum(r.unmatched_on_target for r in records if r.visible_fraction >= IGNORE_BELOW_VISIBLE)
    target_set = [r for r in with_gt if r.distance_m <= NEAR_RANGE_M and r.visible_fraction > MOSTLY_VISIBLE]
    overall: dict = {
        "frames": len(records),
        "frames_with_target": len(with_gt),
        "frames_without_target": len(records) - len(with_gt),
        "skipped_poses": skipped,
        "true_positives": tp,
        "false_negatives": len(with_gt) - tp,
        "false_positives": fp_all,
        "false_positives_background": fp_background,
        "false_positives_on_target": fp_on_target,
        "ignored_detections": ignored,
        "precision": _ratio(tp_counted, tp_counted + fp_background + fp_on_target),
        "precision_strict": _ratio(tp, tp + fp_all),
        "recall": _ratio(tp, len(with_gt)),
        "recall_near_mostly_visible": _ratio(sum(r.detected for r in target_set), len(target_set)),
        "near_mostly_visible_frames": len(target_set),
        "emulated_false_positives": 0,
    }
    overall.update({k: v for k, v in _group_stats(records).items() if k not in ("frames", "recall")})
    overall["meets_recall_target"] = bool(overall["recall_near_mostly_visible"] >= RECALL_TARGET)
    overall["meets_precision_target"] = bool(overall["precision"] >= PRECISION_TARGET)

    def grouped(key: Callable[[FrameRecord], str | None], order: Sequence[str]) -> dict[str, dict[str, float]]:
        members: dict[str, list[FrameRecord]] = {name: [] for name in order}
        for r in records:
            name = key(r)
            if name is not None:
                members.setdefault(name, []).append(r)
        out = {}
        for name, rs in members.items():
            if not rs:
                continue
            out[name] = _group_stats(rs)
            out[name]["all_frames"] = float(len(rs))
            out[name]["false_positives_background"] = float(
                sum(r.false_positives - r.unmatched_on_target for r in rs)
            )
        return out

    dist_edges = config.distance_edges_m
    dist_names = [f"{lo:g}-{hi:g} m" for lo, hi in zip(dist_edges[:-1], dist_edges[1:], strict=True)]
    vis_names = [
        f"{lo:.2f}-{min(hi, 1.0):.2f}" for lo, hi in zip(VISIBILITY_EDGES[:-1], VISIBILITY_EDGES[1:], strict=True)
    ]
    light_names = [f"x{s:g}" for s in config.light_scales]
    in_view = {id(r) for r in with_gt}
    return {
        "overall": overall,
        "by_distance": grouped(
            lambda r: _named_bin(dist_edges, r.distance_m, dist_names) if id(r) in in_view else None, dist_names
        ),
        "by_visibility": grouped(
            lambda r: _named_bin(VISIBILITY_EDGES, r.visible_fraction, vis_names) if id(r) in in_view else None,
            vis_names,
        ),
        "by_kind": grouped(lambda r: r.kind, ["clear", "occluded", "empty"]),
        "by_scenario": grouped(lambda r: r.scenario, list(config.scenarios)),
        "by_light": grouped(lambda r: f"x{r.light_scale:g}", light_names),
        "emulation_features": _feature_differences(with_gt),
        "targets": {"recall_near_mostly_visible": RECALL_TARGET, "precision": PRECISION_TARGET},
        "config": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()},
    }


def _named_bin(edges: Sequence[float], value: float, names: Sequence[str]) -> str | None:
    for (lo, hi), name in zip(zip(edges[:-1], edges[1:], strict=True), names, strict=True):
        if lo <= value < hi:
            return name
    if math.isclose(value, edges[-1]):
        return names[-1]
    return None


def _feature_differences(with_gt: Sequence[FrameRecord]) -> dict[str, float]:
    """Mean (emulated - detector) and mean |difference| of the policy's target features u, v, w, h."""
    pairs = [
        (np.asarray(r.emulated_features), np.asarray(r.detector_features))
        for r in with_gt
        if r.emulated_features is not None and r.detector_features is not None
    ]
    out: dict[str, float] = {"frames": float(len(pairs))}
    if not pairs:
        return out
    emulated = np.stack([e for e, _ in pairs])
    robot = np.stack([d for _, d in pairs])
    diff = emulated - robot
    for i, name in enumerate(("u", "v", "w", "h")):
        out[f"{name}_bias"] = float(diff[:, i].mean())
        out[f"{name}_mae"] = float(np.abs(diff[:, i]).mean())
    # Least-squares slope through the origin: how much larger training's h is than the robot's.
    out["h_ratio"] = float((emulated[:, 3] @ robot[:, 3]) / max(float(robot[:, 3] @ robot[:, 3]), 1e-12))
    return out


# -- table --------------------------------------------------------------------------------------------------


def _fmt(value: float | None, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.{digits}f}"


_DETECTOR_COLUMNS = (
    ("n", "frames", 0, 5),
    ("recall", "recall", 2, 6),
    ("IoU", "mean_iou", 2, 5),
    ("ctr px", "detector_centre_error_px", 1, 6),
    ("z MAE m", "depth_mae_m", 3, 7),
    ("z bias m", "depth_bias_m", 3, 8),
    ("z valid", "depth_valid", 2, 7),
)
_EMULATION_COLUMNS = (
    ("n", "frames", 0, 5),
    ("det rate", "recall", 2, 8),
    ("emu rate", "emulated_rate", 2, 8),
    ("det ctr px", "detector_centre_error_px", 1, 10),
    ("emu ctr px", "emulated_centre_error_px", 1, 10),
    ("emu-det px", "centre_diff_px", 1, 10),
    ("det z MAE", "depth_mae_m", 3, 9),
    ("emu z MAE", "emulated_depth_mae_m", 3, 9),
    ("emu0 z MAE", "emulated_clean_depth_mae_m", 3, 10),
    ("|emu-det| z", "depth_diff_m", 3, 11),
    ("|dvis|", "emulated_visible_fraction_diff", 2, 6),
)


def _table(title: str, rows: dict[str, dict[str, float]], columns: Sequence[tuple], fp: bool) -> list[str]:
    head = f"{title:<14}" + "".join(f" {name:>{width}}" for name, _, _, width in columns)
    if fp:
        head += "  FP bg/frames"
    lines = [head]
    for name, stats in rows.items():
        if not fp and not stats["frames"]:
            continue
        line = f"{name:<14}" + "".join(
            f" {_fmt(stats[key], digits) if key != 'frames' else int(stats[key]):>{width}}"
            for _, key, digits, width in columns
        )
        if fp:
            line += f"  {int(stats['false_positives_background'])}/{int(stats['all_frames'])}"
        lines.append(line)
    return lines


def format_table(summary: dict) -> list[str]:
    """Plain text lines: the headline numbers against the targets, then one table per grouping."""
    o = summary["overall"]
    lines = [
        f"Cone detector on MuJoCo frames: {o['frames']} frames ({o['frames_with_target']} with the target in view, "
        f"{o['frames_without_target']} without; {o['skipped_poses']} asked-for poses not placeable)",
        f"  precision {_fmt(o['precision'], 3)} (target >= {PRECISION_TARGET}; strict {_fmt(o['precision_strict'], 3)})"
        f"  TP {o['true_positives']}  FP background {o['false_positives_background']}  FP on target "
        f"{o['false_positives_on_target']}  ignored (target < {IGNORE_BELOW_VISIBLE:g} visible) "
        f"{o['ignored_detections']}  FN {o['false_negatives']}",
        f"  recall within {NEAR_RANGE_M:g} m and > {MOSTLY_VISIBLE:g} visible {_fmt(o['recall_near_mostly_visible'], 3)}"
        f" of {o['near_mostly_visible_frames']} (target >= {RECALL_TARGET}); all in view {_fmt(o['recall'], 3)}",
        f"  mean IoU {_fmt(o['mean_iou'], 3)}  centre error {_fmt(o['detector_centre_error_px'], 1)} px  "
        f"depth MAE {_fmt(o['depth_mae_m'], 3)} m (bias {_fmt(o['depth_bias_m'], 3)} m, valid "
        f"{_fmt(o['depth_valid'], 2)})",
        f"  targets met: recall {'yes' if o['meets_recall_target'] else 'NO'}, "
        f"precision {'yes' if o['meets_precision_target'] else 'NO'}",
        "",
        "Detector (robot path: RGB 640x480 -> ConeDetector -> target_depth_from_box on colour-aligned D435 depth)",
    ]
    for title, key in (
        ("distance", "by_distance"),
        ("visible", "by_visibility"),
        ("frame kind", "by_kind"),
        ("scenario", "by_scenario"),
        ("lighting", "by_light"),
    ):
        lines += _table(title, summary[key], _DETECTOR_COLUMNS, fp=key in ("by_kind", "by_scenario", "by_light"))
    lines += [
        "",
        "Emulation (training path: emulate_detection on the 80x48 camera) vs detector, same frames; boxes in RGB px,",
        "emu0 = the emulation's depth read on its unjittered box, |dvis| = 80x48 vs full-res visible fraction",
    ]
    for title, key in (("distance", "by_distance"), ("visible", "by_visibility"), ("frame kind", "by_kind")):
        lines += _table(title, summary[key], _EMULATION_COLUMNS, fp=False)
    f = summary["emulation_features"]
    if f.get("frames"):
        lines += [
            f"Policy target features, emulated (training) - detector (robot), {int(f['frames'])} frames: "
            + "  ".join(f"{n} bias {_fmt(f[n + '_bias'], 3)} MAE {_fmt(f[n + '_mae'], 3)}" for n in "uvwh")
            + f"  (training h = {_fmt(f['h_ratio'], 2)} x robot h)",
        ]
    return lines


# -- entry point --------------------------------------------------------------------------------------------


def run_sim_detection_eval(
    quick: bool = False,
    config: SimEvalConfig | None = None,
    detector: Detector | None = None,
    progress: Callable[[int, int], None] | None = None,
    include_frames: bool = False,
) -> dict:
    """Render the frame set, evaluate `detector` (the cone detector by default) and the emulation on it.

    Returns the summary dict (see `summarise`) with 'table' (printable lines), 'seconds', and, when
    `include_frames`, 'frames': one dict per frame.
    """
    cfg = config or (SimEvalConfig.quick() if quick else SimEvalConfig())
    det = detector or ConeDetector()
    start = time.perf_counter()
    records, skipped = generate_records(cfg, det, progress)
    summary = summarise(records, cfg, skipped)
    summary["seconds"] = time.perf_counter() - start
    summary["table"] = format_table(summary)
    if include_frames:
        summary["frames"] = [asdict(r) for r in records]
    return summary
