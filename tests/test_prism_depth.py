"""The analytic prism renderer against mj_multiRay on the same scene (the cone as a 64-facet mesh)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.prism_depth import (
    LIVE_RAYS,
    TRAIN_RAYS,
    CameraRays,
    MujocoReference,
    PrismScene,
    TargetCone,
    arena_walls,
    bench_prism_depth,
    random_camera_poses,
    render_depth,
    standard_scene,
)

FLOOR, WALL, OBSTACLE, PEDESTRIAN, TARGET = 1, 2, 3, 4, 5
MAX_RANGE = 8.0
TRAIN = CameraRays.pinhole(**TRAIN_RAYS)


def assert_matches_reference(scene, reference, cam, yaw, rays=TRAIN, max_range=MAX_RANGE):
    """Depth within 1e-6 m and equal labels off the cone; on it 2 mm and a few silhouette pixels."""
    frame = render_depth(scene, cam, yaw, rays, max_range, with_index=True)
    ref_depth, ref_label = reference.render(cam, yaw, rays, max_range)
    assert frame.depth.dtype == np.float32 and frame.depth.shape == (rays.height, rays.width)
    assert frame.label.dtype == np.int8 and frame.depth.flags.c_contiguous and frame.label.flags.c_contiguous
    assert not np.isnan(frame.depth).any()
    cone = scene.cone.label if scene.cone is not None else -1
    off_cone = (frame.label != cone) & (ref_label != cone)
    np.testing.assert_array_equal(frame.label[off_cone], ref_label[off_cone])
    assert np.array_equal(np.isinf(frame.depth[off_cone]), np.isinf(ref_depth[off_cone]))
    hit = off_cone & np.isfinite(ref_depth)
    np.testing.assert_allclose(frame.depth[hit], ref_depth[hit], rtol=0, atol=1e-6)
    both_cone = (frame.label == cone) & (ref_label == cone)
    np.testing.assert_allclose(frame.depth[both_cone], ref_depth[both_cone], rtol=0, atol=2e-3)
    silhouette = np.count_nonzero((frame.label == cone) != (ref_label == cone))
    slack = max(3, 0.05 * np.count_nonzero(ref_label == cone))
    assert silhouette <= slack, f"{silhouette} cone pixels disagree"
    # The optional cylinder index marks exactly the cylinder pixels, and the right cylinders.
    index = frame.cylinder_index
    is_cyl = index >= 0
    if len(scene.cyl_label):
        np.testing.assert_array_equal(scene.cyl_label[index[is_cyl]], frame.label[is_cyl])
        if not set(scene.cyl_label) & set(scene.box_label):
            np.testing.assert_array_equal(is_cyl, np.isin(frame.label, scene.cyl_label))
    assert frame.target_pixels_visible == np.count_nonzero(frame.label == cone)
    assert frame.target_pixels_visible <= frame.target_pixels_unoccluded
    return frame, ref_depth, ref_label


def random_scene(rng: np.random.Generator, with_cone: bool = True, floor: bool = True, low: bool = True):
    """Cylinders of all sizes and thin walls; with low, some lower than the 0.2 m camera, so their caps show
    (without, a 0.2 m camera is below every top: the renderer's fast path)."""
    n = int(rng.integers(3, 9))
    lowest = 0.1 if low else 0.24
    box_min, box_max = arena_walls(6.0, 5.0, 1.0)
    inner = [(-1.5, 1.0), (1.0, -2.0)]  # two free-standing thin walls inside
    box_min = np.vstack((box_min, inner))
    box_max = np.vstack((box_max, [(0.0, 1.1), (1.1, -0.8)]))
    return PrismScene(
        cyl_xy=rng.uniform((-2.7, -2.2), (2.7, 2.2), (n, 2)),
        cyl_radius=rng.uniform(0.04, 0.35, n),
        cyl_height=rng.choice([lowest, 0.24, 0.5, 1.7], n),
        cyl_label=rng.choice([OBSTACLE, PEDESTRIAN], n),
        box_min=box_min,
        box_max=box_max,
        box_height=np.concatenate((rng.choice([0.5, 1.0], 4), rng.uniform(lowest + 0.05, 0.8, 2))),
        box_label=np.full(6, WALL),
        cone=TargetCone(rng.uniform((-2.0, -1.8), (2.0, 1.8)), 0.1, 0.3, TARGET) if with_cone else None,
        floor_label=FLOOR if floor else None,
    )


def clear_poses(scene, rng, count, heights):
    """Poses clear of everything at the given camera heights (including above low prisms)."""
    poses = []
    for cam, yaw in random_camera_poses(scene, rng, 4 * count):
        inside_box = np.any(
            np.all((cam[:2] > scene.box_min - 0.05) & (cam[:2] < scene.box_max + 0.05), axis=1)
        )
        near_cone = np.hypot(*(cam[:2] - scene.cone.base_xy)) < 0.2 if scene.cone is not None else False
        if not inside_box and not near_cone:
            poses.append((np.array((cam[0], cam[1], heights[len(poses) % len(heights)])), yaw))
        if len(poses) == count:
            break
    return poses


@pytest.mark.parametrize("seed", range(6))
def test_random_scenes_match_mj_multiray(seed):
    rng = np.random.default_rng(seed)
    scene = random_scene(rng, floor=seed != 5, low=seed % 2 == 1)
    reference = MujocoReference(scene)
    # Low (the training camera, below every top), and high enough to see the tops of the low prisms.
    for cam, yaw in clear_poses(scene, rng, 8, heights=(0.2, 0.2, 0.35, 0.9, 1.3)):
        assert_matches_reference(scene, reference, cam, yaw)


def test_moving_obstacles_are_updated_in_place():
    rng = np.random.default_rng(11)
    scene = standard_scene("dynamic12", rng)
    reference = MujocoReference(scene)
    for step in range(5):
        scene.cyl_xy += rng.normal(0.0, 0.05, scene.cyl_xy.shape)
        reference.sync()
        for cam, yaw in random_camera_poses(scene, rng, 3):
            assert_matches_reference(scene, reference, cam, yaw + step)


def wall_scene(cylinders=()):
    box_min, box_max = arena_walls(5.0, 5.0, 0.5)
    cyl = np.array(cylinders, dtype=float).reshape(-1, 4)  # x, y, r, h
    return PrismScene(
        cyl_xy=cyl[:, :2],
        cyl_radius=cyl[:, 2],
        cyl_height=cyl[:, 3],
        cyl_label=np.full(len(cyl), OBSTACLE),
        box_min=box_min,
        box_max=box_max,
        box_height=np.full(4, 0.5),
        box_label=np.full(4, WALL),
        cone=TargetCone(np.array((-1.0, 1.0)), 0.1, 0.3, TARGET),
    )


def test_wall_from_ten_centimetres():
    scene = wall_scene()
    reference = MujocoReference(scene)
    cam = np.array((2.45 - 0.1, 0.3, 0.2))  # 0.1 m from the east wall's inner face
    frame, ref_depth, _ = assert_matches_reference(scene, reference, cam, 0.0)
    centre = frame.depth[:, TRAIN.width // 2 - 1 : TRAIN.width // 2 + 1]
    wall_rows = frame.label[:, TRAIN.width // 2] == WALL
    np.testing.assert_allclose(centre[wall_rows], 0.1, atol=1e-6)  # z-depth: the same on every row
    for yaw in (0.3, -0.7, 1.2):  # obliquely, so a corner and two walls show
        assert_matches_reference(scene, reference, cam, yaw)


def test_cylinder_nearer_than_ten_centimetres():
    scene = wall_scene([(0.0, 0.0, 0.05, 0.24), (0.8, 0.3, 0.2, 1.7)])
    reference = MujocoReference(scene)
    cam = np.array((-0.12, 0.01, 0.2))  # 7 cm from the surface of the first cylinder
    frame, _, _ = assert_matches_reference(scene, reference, cam, 0.0)
    assert frame.depth.min() == pytest.approx(0.07, abs=2e-3)
    for yaw in (0.15, -0.2, math.pi / 2):
        assert_matches_reference(scene, reference, cam, yaw)


def test_pedestrian_cannot_be_seen_over_but_short_cylinders_can():
    # A pedestrian 1 m ahead hides the wall and the cone behind it in every row of its columns; a short
    # cylinder on the other side is passed over by the upward rays, which see the wall behind.
    scene = wall_scene([(1.0, 0.0, 0.2, 1.7), (1.0, 1.0, 0.05, 0.24)])
    scene.cone = TargetCone(np.array((2.0, 0.0)), 0.1, 0.3, TARGET)
    reference = MujocoReference(scene)
    cam = np.array((0.0, 0.0, 0.2))
    frame, _, _ = assert_matches_reference(scene, reference, cam, 0.0)
    centre_columns = frame.label[:, TRAIN.width // 2 - 2 : TRAIN.width // 2 + 2]
    assert set(np.unique(centre_columns)) <= {PEDESTRIAN, OBSTACLE, FLOOR}
    assert np.all(frame.label[0, TRAIN.width // 2 - 2 : TRAIN.width // 2 + 2] == OBSTACLE)  # the pedestrian
    assert frame.target_pixels_visible == 0 and frame.target_pixels_unoccluded > 0
    # Look at the short cylinder: rays over it see the wall behind, rays under its floor line the floor.
    yaw = math.atan2(1.0, 1.0)
    frame, _, _ = assert_matches_reference(scene, reference, cam, yaw)
    column = frame.label[:, TRAIN.width // 2]
    first, last = np.flatnonzero(column == OBSTACLE)[[0, -1]]
    assert column[first - 1] == WALL and column[last + 1] == FLOOR and TRAIN.v[first] < 0


def test_target_fraction_counts_hidden_pixels():
    only_cone = PrismScene(cone=TargetCone(np.array((1.5, 0.0)), 0.1, 0.3, TARGET))
    alone = render_depth(only_cone, (0.0, 0.0, 0.2), 0.0, TRAIN, MAX_RANGE)
    assert alone.target_pixels_visible == alone.target_pixels_unoccluded > 20
    half_hidden = PrismScene(
        cyl_xy=[(1.0, -0.05)],
        cyl_radius=[0.05],
        cyl_height=[1.7],
        cyl_label=[PEDESTRIAN],
        cone=only_cone.cone,
    )
    frame = render_depth(half_hidden, (0.0, 0.0, 0.2), 0.0, TRAIN, MAX_RANGE)
    assert frame.target_pixels_unoccluded == alone.target_pixels_unoccluded
    assert 0 < frame.target_pixels_visible < frame.target_pixels_unoccluded
    reference = MujocoReference(half_hidden)
    _, _, ref_label = assert_matches_reference(half_hidden, reference, np.array((0.0, 0.0, 0.2)), 0.0)
    assert abs(np.count_nonzero(ref_label == TARGET) - frame.target_pixels_visible) <= 3


def test_empty_scenes_and_zero_counts():
    rays = CameraRays.pinhole(9, 7, 5.0, 5.0, 4.5, 3.5)  # odd sizes: a centre column and a row with v = 0
    nothing = PrismScene(floor_label=None)
    frame = render_depth(nothing, (0.0, 0.0, 0.2), 0.0, rays, MAX_RANGE, with_index=True)
    assert np.all(np.isinf(frame.depth)) and np.all(frame.label == 0) and np.all(frame.cylinder_index == -1)
    assert frame.target_pixels_visible == frame.target_pixels_unoccluded == 0
    floor_only = PrismScene(cyl_xy=np.zeros((0, 2)), cyl_radius=np.zeros(0), cyl_height=np.zeros(0))
    reference = MujocoReference(floor_only)
    for yaw in (0.0, math.pi / 2, -math.pi, 2.0):
        frame, ref_depth, _ = assert_matches_reference(floor_only, reference, (0.3, -0.2, 0.2), yaw, rays)
        floor_rows = rays.v >= 0.2 / MAX_RANGE
        assert np.all(frame.label[floor_rows] == FLOOR) and np.all(frame.label[~floor_rows] == 0)
    walls_only = wall_scene()
    walls_only.cone = None
    reference = MujocoReference(walls_only)
    for yaw in (0.0, math.pi / 2, math.pi, -math.pi / 2):  # axis-aligned rays: zero slab directions
        assert_matches_reference(walls_only, reference, (0.0, 0.0, 0.2), yaw, rays)


def test_no_nan_under_degenerate_views():
    rng = np.random.default_rng(5)
    scene = random_scene(rng)
    rays = CameraRays.pinhole(9, 7, 5.0, 5.0, 4.5, 3.5)
    for cam, yaw in clear_poses(scene, rng, 20, heights=(0.2, 0.3, 1.2)):
        for angle in (yaw, 0.0, math.pi / 2, math.pi, -math.pi / 2):
            frame = render_depth(scene, cam, angle, rays, MAX_RANGE, with_index=True)
            assert not np.isnan(frame.depth).any()
            assert np.all((frame.depth > 0) | np.isinf(frame.depth))
            assert np.all(np.isinf(frame.depth) == (frame.label == 0))
    # Camera right above a low box and a low cylinder: it sees their tops from t = 0.
    low = PrismScene(
        cyl_xy=[(0.0, 0.0)], cyl_radius=[0.3], cyl_height=[0.1], cyl_label=[OBSTACLE],
        box_min=[(2.0, -1.0)], box_max=[(3.0, 1.0)], box_height=[0.1], box_label=[WALL],
    )  # fmt: skip
    for cam in ((0.05, 0.0, 0.2), (2.5, 0.0, 0.3)):
        reference = MujocoReference(low)
        for yaw in (0.0, 2.0, -2.5):
            assert_matches_reference(low, reference, cam, yaw)


def test_a_camera_inside_a_prism_sees_it_at_zero_and_does_not_fail():
    # A walker that steps into the robot in the last control period of a collision can enclose the camera,
    # and the env still renders that terminal frame (it once raised inside a PPO rollout).
    scene = PrismScene(
        cyl_xy=[(0.0, 0.0), (1.0, 0.3), (-1.0, -1.0)], cyl_radius=[0.2, 0.05, 0.3], cyl_height=[1.7, 0.24, 0.1],
        cyl_label=[PEDESTRIAN, OBSTACLE, OBSTACLE], box_min=[(2.0, -1.0)], box_max=[(3.0, 1.0)],
        box_height=[1.0], box_label=[WALL], floor_label=FLOOR,
    )  # fmt: skip
    inside = {(0.1, 0.0, 0.2): PEDESTRIAN, (2.5, 0.0, 0.2): WALL, (-1.1, -1.0, 0.2): OBSTACLE}
    for cam, enclosing in inside.items():
        for yaw in (0.0, 1.0, 3.0):
            frame = render_depth(scene, np.array(cam), yaw, TRAIN, MAX_RANGE, with_index=True)
            assert frame.depth.shape == (TRAIN.height, TRAIN.width) and not np.isnan(frame.depth).any()
            if enclosing != OBSTACLE:  # inside a tall prism: it fills the view, at no range
                assert np.all(frame.label == enclosing) and np.all(frame.depth == 0.0)
            else:  # over a low cylinder's top, not inside the prism: as MuJoCo renders it
                assert_matches_reference(scene, MujocoReference(scene), np.array(cam), yaw)


def test_uneven_ray_grid_uses_the_given_rays():
    rng = np.random.default_rng(3)
    scene = random_scene(rng)
    u = np.sort(rng.uniform(-0.7, 0.7, 50))
    v = np.sort(rng.uniform(-0.45, 0.45, 30))
    rays = CameraRays(u, v)
    reference = MujocoReference(scene)
    for cam, yaw in clear_poses(scene, rng, 6, heights=(0.2, 0.9)):
        assert_matches_reference(scene, reference, cam, yaw, rays)


def test_live_resolution_matches():
    rng = np.random.default_rng(8)
    scene = standard_scene("room", rng)
    reference = MujocoReference(scene)
    rays = CameraRays.pinhole(**LIVE_RAYS)
    for cam, yaw in random_camera_poses(scene, rng, 2):
        assert_matches_reference(scene, reference, cam, yaw, rays)


def test_bench_reports_both_renderers():
    results = bench_prism_depth(frames=60)
    assert set(results) == {
        "dynamic12_48x80", "dynamic12_48x80_facing_target", "dynamic12_848x480", "room_48x80", "room_848x480"
    }  # fmt: skip
    for row in results.values():
        assert row["prism_ms"] > 0 and row["multiray_ms"] > 0
        assert row["speedup"] > 1.0  # ours must beat the reference it replaces


def test_cone_seen_from_above_its_apex():
    # A camera above the apex and near the axis is inside the cone's upper nappe (the other root branch);
    # a tall image (v up to 6) lets its rays reach down onto the cone.
    scene = PrismScene(
        cyl_xy=[(1.2, 0.4)], cyl_radius=[0.1], cyl_height=[0.24], cyl_label=[OBSTACLE],
        cone=TargetCone(np.array((0.5, 0.0)), 0.1, 0.3, TARGET),
    )  # fmt: skip
    rays = CameraRays.pinhole(40, 60, 10.0, 5.0, 20.0, 30.0)
    reference = MujocoReference(scene)
    poses = (
        ((0.47, 0.0, 0.45), 0.0),
        ((0.35, 0.0, 0.9), 0.1),
        ((0.52, -0.03, 0.45), 1.0),
        ((0.5, 0.0, 0.5), 0.3),
    )
    for cam, yaw in poses:
        frame, _, ref_label = assert_matches_reference(scene, reference, np.array(cam), yaw, rays)
        assert np.count_nonzero(ref_label == TARGET) > 20


def test_caps_seen_from_above_take_the_sorted_path_unless_footprints_overlap(monkeypatch):
    import sim.prism_depth as prism_depth

    calls = []
    general = prism_depth._paint_general
    monkeypatch.setattr(prism_depth, "_paint_general", lambda *a: calls.append(1) or general(*a))
    disjoint = PrismScene(
        cyl_xy=[(1.0, 0.2), (2.0, -0.3), (1.5, 0.0)], cyl_radius=[0.1, 0.3, 0.05], cyl_height=[0.1, 0.3, 1.7],
        cyl_label=[OBSTACLE, OBSTACLE, PEDESTRIAN], box_min=[(2.8, -1.0)], box_max=[(2.9, 1.0)],
        box_height=[0.2], box_label=[WALL],
    )  # fmt: skip
    cam = np.array((0.0, 0.0, 0.45))
    for yaw in (0.0, 0.2, -0.25):
        frame, _, _ = assert_matches_reference(disjoint, MujocoReference(disjoint), cam, yaw)
        assert FLOOR in frame.label[:, TRAIN.width // 2] and WALL in frame.label
    assert not calls
    # A low cylinder half inside a taller low box: its cap can lie behind the box's side along a ray.
    overlapping = PrismScene(
        cyl_xy=[(1.0, 0.0)], cyl_radius=[0.2], cyl_height=[0.1], cyl_label=[OBSTACLE],
        box_min=[(1.1, -0.5)], box_max=[(1.4, 0.5)], box_height=[0.3], box_label=[WALL],
    )  # fmt: skip
    assert_matches_reference(overlapping, MujocoReference(overlapping), cam, 0.0)
    assert calls
