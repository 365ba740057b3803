"""Physics, sensors and rules with numbers you can check by hand."""

import math

import numpy as np
import pytest

from robot.platform import CAMERA_FORWARD_M, FOOTPRINT_RADIUS_M, AccelerationLimits
from sim.d435 import D435Config, apply_depth_model
from sim.env import CrowdNavEnv
from sim.layout import Layout
from sim.scenarios import Obstacles, Scenario
from sim.world import World


def _time_to_cover(distance: float, v_max: float, accel: float) -> float:
    """Time to travel `distance` from rest with a trapezoidal speed profile."""
    ramp_t = v_max / accel
    ramp_d = 0.5 * accel * ramp_t**2
    if distance <= ramp_d:
        return math.sqrt(2 * distance / accel)
    return ramp_t + (distance - ramp_d) / v_max


def test_driving_at_a_cylinder_collides_when_geometry_predicts():
    scenario = Scenario(
        name="one_cylinder",
        obstacles=Obstacles(count=1, radius_m=0.05, height_m=0.24),
        robot_start=(-1.0, 0.0, 0.0),
        target=(-1.0, 2.0),
    )
    env = CrowdNavEnv(scenario=scenario, depth_backend="mujoco")
    env.reset(seed=0)
    env.world.reset(Layout(np.array([-1.0, 0.0]), 0.0, np.array([-1.0, 2.0]), np.array([[0.0, 0.0]])))
    env._motion.pos = np.array([[0.0, 0.0]])
    env._gaps = env.world.gaps()
    assert env._gaps.obstacle == pytest.approx(1.0 - 0.05 - FOOTPRINT_RADIUS_M)
    travel = env._gaps.obstacle - 0.06
    predicted = _time_to_cover(travel, 0.55, AccelerationLimits().linear_mps2)
    for _ in range(100):
        _obs, _r, terminated, _truncated, info = env.step(np.array([0.55, 0.0]))
        if terminated:
            break
    assert info["outcome"] == "collision_obstacle"
    # The rule is checked once per 0.1 s control step; the velocity actuator lags one physics step.
    assert predicted <= info["elapsed_s"] <= predicted + 0.1 + 0.03
    assert 0.0 < info["obstacle_gap_m"] <= 0.06


def test_contacts_are_physical_robot_cannot_push_through_a_wall():
    scenario = Scenario(name="wall", robot_start=(2.0, 0.0, 0.0), target=(-2.0, 0.0))
    world = World(scenario)
    world.reset(Layout(np.array([2.0, 0.0]), 0.0, np.array([-2.0, 0.0]), np.zeros((0, 2))))
    for _ in range(30):
        world.step(np.array([0.55, 0.0]), np.zeros((0, 2)))
    assert world.robot_pose[0] < 2.5 - FOOTPRINT_RADIUS_M + 0.01
    assert world.gaps().wall > -0.01


def test_turning_in_place_reaches_commanded_rate():
    scenario = Scenario(name="spin", robot_start=(0.0, 0.0, 0.0), target=(2.0, 0.0))
    world = World(scenario)
    world.reset(Layout(np.zeros(2), 0.0, np.array([2.0, 0.0]), np.zeros((0, 2))))
    for _ in range(10):
        world.step(np.array([0.0, 1.0]), np.zeros((0, 2)))
    assert world.robot_twist[2] == pytest.approx(1.0, abs=0.01)
    assert np.hypot(*world.robot_pose[:2]) < 1e-3


@pytest.mark.parametrize("backend", ["mujoco", "prism"])
def test_depth_of_a_known_wall(backend):
    # Facing the east wall (inner face at x = 2.5) from x = 0.5: z-depth at the image centre rows is
    # 2.5 - (0.5 + camera offset) for every pixel that sees the wall.
    scenario = Scenario(name="wall", robot_start=(0.5, 0.0, 0.0), target=(-2.0, 0.0))
    env = CrowdNavEnv(scenario=scenario, depth_backend=backend)
    try:
        env.reset(seed=0)
    except NotImplementedError:
        pytest.skip(f"{backend} backend not available")
    expected = 2.5 - (0.5 + CAMERA_FORWARD_M)
    camera = D435Config().noiseless()
    clean, label, _ = env.world.depth_frame(camera, backend)
    rows = slice(camera.height // 2 - 4, camera.height // 2 + 4)
    assert np.all(label[rows] == 2)
    np.testing.assert_allclose(clean[rows], expected, atol=1e-9)
    exact = apply_depth_model(clean, camera, np.random.default_rng(0))
    np.testing.assert_allclose(exact[rows], expected, atol=1e-6)
    noisy_cfg = D435Config(edge_hole_probability=0.0)
    noisy = apply_depth_model(clean, noisy_cfg, np.random.default_rng(0))[rows]
    sigma = noisy_cfg.noise_per_m2 * expected**2
    assert abs(float(noisy.mean()) - expected) < 4 * sigma / math.sqrt(noisy.size)
    assert float(noisy.std()) == pytest.approx(sigma, rel=0.15)


def test_depth_model_min_z_range_and_holes():
    cfg = D435Config(noise_per_m2=0.0, edge_hole_probability=1.0)
    z = np.full((4, 6), 2.0)
    z[:, 3:] = 5.0  # a depth edge between columns 2 and 3
    z[0, 0] = 0.1  # nearer than MinZ
    z[1, 0] = np.inf  # nothing hit
    z[2, 0] = 9.0  # beyond max range
    out = apply_depth_model(z, cfg, np.random.default_rng(0))
    assert out[0, 0] == 0.0 and out[1, 0] == 0.0 and out[2, 0] == 0.0
    assert np.all(out[:, 3] == 0.0), "the far side of the edge is occluded -> hole"
    assert np.all(out[:, 2] == 2.0), "the near side keeps its depth"
    assert out.dtype == np.float32


def test_ultrasonic_reads_the_gap_ahead_and_reports_no_echo():
    scenario = Scenario(name="wall", robot_start=(1.5, 0.0, 0.0), target=(-2.0, 0.0))
    world = World(scenario)
    world.reset(Layout(np.array([1.5, 0.0]), 0.0, np.array([-2.0, 0.0]), np.zeros((0, 2))))
    gap = 2.5 - 1.5 - FOOTPRINT_RADIUS_M
    assert world.ultrasonic_range(None) == pytest.approx(gap, abs=1e-6)
    big = Scenario(name="hall", arena_x_m=20.0, arena_y_m=20.0, robot_start=(0.0, 0.0, 0.0), target=(-5.0, 0.0))
    world = World(big)
    world.reset(Layout(np.zeros(2), 0.0, np.array([-5.0, 0.0]), np.zeros((0, 2))))
    assert world.ultrasonic_range(None) is None, "nothing within 4 m -> explicit no echo"


def test_odometry_wheel_speeds_match_kinematics():
    scenario = Scenario(name="drive", robot_start=(0.0, 0.0, 0.0), target=(2.0, 0.0))
    world = World(scenario)
    world.reset(Layout(np.zeros(2), 0.0, np.array([2.0, 0.0]), np.zeros((0, 2))))
    for _ in range(10):
        world.step(np.array([0.3, 0.5]), np.zeros((0, 2)))
    left, right = world.wheel_speeds(None)
    r, b = 0.033, 0.160
    assert (left + right) * r / 2 == pytest.approx(0.3, abs=0.01)
    assert (right - left) * r / b == pytest.approx(0.5, abs=0.01)


def test_env_odometry_drifts_but_tracks_ground_truth():
    env = CrowdNavEnv(scenario=Scenario(name="open", robot_start=(-2.0, 0.0, 0.0), target=(2.3, 2.3)))
    env.reset(seed=0)
    for _ in range(30):
        _obs, _r, terminated, truncated, info = env.step(np.array([0.4, 0.3], np.float32))
        if terminated or truncated:
            break
    error = np.hypot(*(info["odometry_pose"][:2] - info["robot_pose"][:2]))
    travelled = 0.4 * 30 * 0.1
    assert 0.0 < error < 0.05 * travelled, "2 % wheel noise: well under 5 % of the distance"


@pytest.mark.parametrize(
    ("latency_s", "expected_v"),
    [(0.0, [0.15, 0.30]), (0.04, [0.09, 0.24]), (0.1, [0.0, 0.15]), (0.14, [0.0, 0.09])],
)
def test_actuation_latency_in_physics_steps(latency_s, expected_v):
    """From rest, commanding 0.5 m/s: the base ramps at 1.5 m/s^2 (0.03 m/s per 0.02 s physics step) only once
    the latency has passed; 0.04 s holds the old (zero) command for the first two of five substeps."""
    from sim.world import WorldConfig

    env = CrowdNavEnv(scenario="empty", world=WorldConfig(actuation_latency_s=latency_s))
    env.reset(seed=0)
    speeds = []
    for _ in range(2):
        env.world.step(np.array([0.5, 0.0]), env.world.obstacle_xy)
        speeds.append(float(env.world.command[0]))
    np.testing.assert_allclose(speeds, expected_v, atol=1e-9)
