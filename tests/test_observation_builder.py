"""The robot-side observation builder against the simulator: same detections and actions, same observation.

The env is the reference (the policy was trained on its observations); the builder gets only what the robot
has - each frame's detection and the action applied before it - and must reproduce the env's target,
histories and mask bit for bit, across history wrap-around and episode resets.
"""

from __future__ import annotations

import numpy as np
import pytest

from policy.observation_builder import ObservationBuilder, TargetReading, clip_action, policy_depth
from policy.scripted import ScriptedController
from sim.d435 import D435Config
from sim.env import CrowdNavEnv
from sim.observation import HISTORY_LEN, PROFILE_BINS, PROFILE_MAX_M, ObservationSpec, depth_profile

HISTORY_KEYS = ("target", "target_history", "action_history", "history_mask", "depth_history", "target_memory")


def reading_of(env: CrowdNavEnv) -> TargetReading:
    """What the robot's detector would hand over for the env's current frame."""
    det = env._last_detection
    return TargetReading(det.detected, det.u, det.v, det.width_fraction, det.height_fraction, det.depth_m)


def test_builder_reproduces_the_env_observations_exactly() -> None:
    env = CrowdNavEnv(scenario="static4")
    builder = ObservationBuilder()
    controller = ScriptedController()
    rng = np.random.default_rng(5)
    steps = visible = episodes = 0
    for seed in (11, 12):
        obs, _ = env.reset(seed=seed)
        builder.reset()
        episodes += 1
        for step in range(45):  # past the 20-row history, so rows roll over
            built = builder.observe(obs["depth"], reading_of(env))
            for key in HISTORY_KEYS:
                np.testing.assert_array_equal(built[key], obs[key], err_msg=f"seed {seed} step {step}: {key}")
                assert built[key].dtype == obs[key].dtype
            assert built["depth"] is obs["depth"]
            visible += int(obs["target"][0] > 0.5)
            steps += 1
            # Mostly the scripted driver (the cone stays in view), sometimes a random or out-of-range action.
            action = controller.act(obs) if rng.random() < 0.7 else rng.uniform([-0.2, -2.0], [0.8, 2.0])
            applied = builder.record_action(action)
            np.testing.assert_array_equal(applied, clip_action(action))
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    assert episodes == 2 and steps > 60
    assert 0 < visible < steps, "the check needs frames with and without the target"
    env.close()


def test_builder_history_rules() -> None:
    builder = ObservationBuilder(history_len=4)
    depth = np.zeros((48, 80), np.float32)
    first = builder.observe(depth, TargetReading(True, 0.5, -0.25, 0.1, 0.2, 1.5))
    assert first["history_mask"].tolist() == [0, 0, 0, 1]
    np.testing.assert_array_equal(first["target"], np.float32([1, 0.5, -0.25, 0.1, 0.2, 1, 1.5]))
    assert first["action_history"].tolist() == [[0, 0]] * 4, "the first frame pairs with a zero action"
    builder.record_action(np.array([0.3, 0.7]))
    second = builder.observe(depth, TargetReading(True, 0.1, 0.0, 0.1, 0.2, None))
    assert second["target"][5] == 0.0 and second["target"][6] == 0.0, "no depth -> depth_valid 0, depth 0"
    np.testing.assert_allclose(second["action_history"][-1], [0.3, 0.7])
    np.testing.assert_allclose(second["target_history"][-2:], [[0.5, -0.25, 1.0], [0.1, 0.0, 1.0]])
    builder.record_action(np.array([np.nan, 1.0]))
    third = builder.observe(depth, TargetReading.missing())
    assert third["target"].tolist() == [0.0] * 7
    assert third["action_history"][-1].tolist() == [0.0, 0.0], "a NaN action is recorded as zeros, as the env does"
    assert third["target_history"][-1].tolist() == [0.0, 0.0, 0.0]
    for _ in range(3):
        builder.observe(depth, TargetReading.missing())
    assert builder.observation(depth, TargetReading.missing())["history_mask"].tolist() == [1, 1, 1, 1]
    builder.reset()
    assert builder.steps == 0 and builder.observe(depth, TargetReading.missing())["history_mask"].sum() == 1
    with pytest.raises(ValueError):
        ObservationBuilder(history_len=0)
    assert ObservationBuilder().history_len == HISTORY_LEN


def test_policy_depth_from_a_full_frame_matches_the_training_camera() -> None:
    """A 640x480 frame (colour HFOV) pooled for the policy sees what the 80x48 training camera sees."""
    env = CrowdNavEnv(scenario="static4")
    env.reset(seed=3)
    small, _, _ = env.world.depth_frame(D435Config(), "prism")
    full, _, _ = env.world.depth_frame(D435Config(width=640, height=480), "prism")
    small = np.where(np.isfinite(small) & (small <= 8.0) & (small >= 0.17), small, 0.0)
    pooled = policy_depth(np.where(np.isfinite(full), full, 0.0))
    assert pooled.shape == (48, 80) and pooled.dtype == np.float32
    assert ((pooled > 0) == (small > 0)).mean() > 0.97, "holes (sky beyond the walls) in the same places"
    both = (pooled > 0) & (small > 0)
    relative = np.abs(pooled[both] - small[both]) / small[both]
    # Min-pooling reads the nearest return of an 8x8 block, the small camera its centre ray: close, not equal.
    assert np.median(relative) < 0.03 and np.mean(relative < 0.1) > 0.9, np.median(relative)
    # Without the crop to the training aspect the rows would not line up (the floor would move up the image).
    uncropped = np.minimum.reduceat(np.minimum.reduceat(np.where(full > 0, full, np.inf), np.arange(48) * 10, 0),
                                    np.arange(80) * 8, 1)
    valid = np.isfinite(uncropped) & (small > 0)
    assert np.median(np.abs(uncropped[valid] - small[valid]) / small[valid]) > 2 * np.median(relative)
    env.close()


def test_policy_depth_bands_pads_and_validates() -> None:
    frame = np.full((300, 800), 3.0, np.float32)  # wider than 5:3 -> padded with holes top and bottom
    frame[:, :10] = 0.1  # nearer than MinZ: a hole, not an obstacle
    frame[:, -10:] = 12.0  # beyond the range: a hole
    frame[150, 400] = np.nan
    out = policy_depth(frame)
    assert out.shape == (48, 80)
    assert np.all(out[:, 0] == 0.0) and np.all(out[:, -1] == 0.0)
    assert np.all(out[0] == 0.0) and np.all(out[-1] == 0.0), "rows outside the frame's view are holes"
    assert np.all(out[20:28, 1:-1] == 3.0)
    assert policy_depth(frame, ObservationSpec(depth_height=24, depth_width=40)).shape == (24, 40)
    with pytest.raises(ValueError):
        policy_depth(np.zeros((4, 4, 3)))


def test_depth_profile_sees_obstacles_on_the_horizon_and_never_the_floor() -> None:
    depth = np.zeros((48, 80), np.float32)
    depth[40:] = 0.5  # the floor in front of the robot, far below the band
    depth[22:26, 30:35] = 1.2  # an obstacle across the horizon in columns 30-34 -> sectors 6
    profile = depth_profile(depth)
    assert profile.shape == (PROFILE_BINS,) and profile.dtype == np.float32
    assert profile[6] == pytest.approx(1.0 - 1.2 / PROFILE_MAX_M)
    assert np.all(np.delete(profile, 6) == 0.0), "holes and the floor read as nothing near"
    depth[23, 79] = 9.0  # beyond the cut: nothing near
    assert depth_profile(depth)[15] == 0.0


def test_depth_history_rolls_with_the_other_histories() -> None:
    builder = ObservationBuilder()
    near = np.zeros((48, 80), np.float32)
    near[22:26, :] = 0.6
    for step in range(HISTORY_LEN + 3):
        obs = builder.observe(near if step == 0 else np.zeros((48, 80), np.float32), TargetReading.missing())
        if step == 0:
            assert np.all(obs["depth_history"][:-1] == 0.0) and np.all(obs["depth_history"][-1] == pytest.approx(0.8))
        builder.record_action(np.zeros(2))
    assert np.all(obs["depth_history"] == 0.0), "the near profile rolled out after 20 steps"
    builder.reset()
    assert np.all(builder.observation(near, TargetReading.missing())["depth_history"] == 0.0)
