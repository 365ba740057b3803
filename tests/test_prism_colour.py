"""The analytic colour path (sim/prism_colour.py) against MuJoCo's renderer, through the cone detector."""

from __future__ import annotations

import os

import numpy as np
import pytest

from policy.detection.cone import ConeDetector
from sim.d435 import D435Config
from sim.env import CrowdNavEnv
from sim.world_node import SimWorldOptions

CAMERA = D435Config(width=640, height=480)


def frames(scenario: str, seeds: range):
    env = CrowdNavEnv(scenario=scenario)
    rng = np.random.default_rng(0)
    for seed in seeds:
        env.reset(seed=seed)
        for _ in range(int(rng.integers(0, 15))):
            _obs, _r, terminated, truncated, _info = env.step(np.array([0.3, rng.uniform(-1, 1)], np.float32))
            if terminated or truncated:
                break
        yield env.world


@pytest.mark.parametrize(("scenario", "size"), [("static4", (640, 480)), ("dynamic8", (640, 480)),
                                              ("room_crossing", (640, 480)), ("static4", (424, 240)),
                                              ("dynamic8", (424, 240))])
def test_detector_sees_the_same_cone_in_both_renderers(scenario: str, size: tuple[int, int]) -> None:
    """At the size the detector was tuned at, and at the sim profile's 424x240."""
    width, height = size
    camera = D435Config(width=width, height=height)
    clearly_in_view_px = 200 * width * height / (640 * 480)
    detector = ConeDetector()
    compared = 0
    for world in frames(scenario, range(12)):
        reference = detector.detect(world.render_rgb(width, height))
        painted = detector.detect(world.render_rgb(width, height, backend="prism"))
        _depth, label, visible = world.depth_frame(camera, "prism")
        if visible > 0.5 and np.count_nonzero(label == 4) > clearly_in_view_px:  # both must find it
            assert reference and painted
        if reference and painted:
            np.testing.assert_allclose(painted[0].box_xyxy, reference[0].box_xyxy, atol=3.0)
            compared += 1
        else:
            assert not reference and not painted or visible < 0.5 or np.count_nonzero(label == 4) < clearly_in_view_px
    assert compared >= 3


def test_the_sim_profile_renders_a_d435_mode_the_policy_takes() -> None:
    """424x240 is the D435's 16:9 mode at half the real profile's 848x480: the same aspect and HFOV as the robot."""
    from policy.pipeline_eval import sim_profile_camera
    from robot.runtime import load_profile

    camera = sim_profile_camera()
    real = load_profile("real").node_options("realsense")
    assert (camera.width, camera.height) == (424, 240)
    assert 2 * camera.width == real["width"] and 2 * camera.height == real["height"]


def test_sim_bench_times_the_camera_frame_paced_and_back_to_back() -> None:
    from sim.bench import _camera_frame_ms

    world = next(frames("static4", range(1)))
    timing = _camera_frame_ms(world, 424, 240, frames=2, period_s=0.01)
    assert set(timing) == {"back_to_back", "paced_10hz"} and all(v > 0.0 for v in timing.values())


def test_one_render_gives_colour_and_the_exact_depth() -> None:
    world = next(frames("dynamic12", range(1)))
    rgb, depth, label, visible = world.camera_frames(CAMERA)
    ref_depth, ref_label, ref_visible = world.depth_frame(CAMERA, "prism")
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(depth, ref_depth)
    np.testing.assert_array_equal(label, ref_label)
    assert visible == ref_visible
    np.testing.assert_array_equal(rgb, world.render_rgb(640, 480, backend="prism"))


def test_cone_pixels_keep_the_cone_colour() -> None:
    """Shading scales brightness only: every target pixel stays orange (R > G > B, hue of (1, 0.4, 0))."""
    for world in frames("static4", range(8)):
        rgb, _depth, label, _visible = world.camera_frames(CAMERA)
        cone = rgb[label == 4].astype(float)
        if len(cone):
            assert np.all(cone[:, 0] > cone[:, 1]) and np.all(cone[:, 2] <= 2)
            np.testing.assert_allclose(cone[:, 1] / cone[:, 0], 0.4, atol=0.03)


def test_unknown_backends_are_refused() -> None:
    world = next(frames("static4", range(1)))
    with pytest.raises(ValueError, match="colour backend"):
        world.render_rgb(64, 48, backend="vulkan")
    with pytest.raises(ValueError, match="d435 camera only"):
        world.render_rgb(64, 48, camera="top", backend="prism")
    with pytest.raises(ValueError, match="colour_backend"):
        SimWorldOptions(colour_backend="vulkan")


def test_bench_sim_command_prints_every_measure() -> None:
    """`sanav bench sim` end to end at a small size: rates and the camera frame's two costs in its table."""
    from typer.testing import CliRunner

    from robot.cli import app

    cores = os.sched_getaffinity(0)
    result = CliRunner().invoke(app, ["bench", "sim", "--runs", "1", "--steps", "20", "--scenario", "static4"])
    assert result.exit_code == 0, result.output
    assert os.sched_getaffinity(0) == cores, "the benchmark pins itself to one core only while it measures"
    for measure in ("env_steps_per_s (prism depth)", "rgb_frames_per_s (640x480, prism)",
                    "sim_camera_frame_ms (424x240)"):
        assert measure in result.output


def test_a_placed_render_world_draws_what_a_reset_one_draws() -> None:
    # The sim camera's own world is placed at each snapshot (no physics reset); its frames must not change.
    from sim.layout import Layout
    from sim.world import World

    env = CrowdNavEnv(scenario="dynamic8")
    env.reset(seed=4)
    placed, reset = World(env.scenario, max_obstacles=env.world.max_obstacles), None
    camera = D435Config(width=212, height=120)
    rng = np.random.default_rng(1)
    for step in range(25):
        world = env.world
        layout = Layout(world.robot_pose[:2].copy(), float(world.robot_pose[2]), world.target_xy,
                        world.obstacle_xy[: world.active_obstacles])
        placed.place(layout)
        reset = reset or World(env.scenario, max_obstacles=env.world.max_obstacles)
        reset.reset(layout)
        a, b = placed.camera_geometry(camera), reset.camera_geometry(camera)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(placed.paint_colour(camera, a), reset.paint_colour(camera, b))
        if step == 10:
            env.set_obstacle_count(3)
            env.reset(seed=5)  # a new count: the placed world's analytic scene follows it
        else:
            *_, terminated, truncated, _info = env.step(np.array([rng.uniform(0.0, 0.4), rng.uniform(-1.0, 1.0)],
                                                                  np.float32))
            if terminated or truncated:
                env.reset(seed=6 + step)
    placed.close()
    reset.close()
