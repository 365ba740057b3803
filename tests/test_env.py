"""The Gymnasium env: API conformance, seeds, vector envs, and what info reports."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim
from sim.env import CrowdNavEnv
from sim.observation import HIST_VISIBLE


def _rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    frames = [obs]
    rewards = []
    for a in actions:
        obs, r, term, trunc, _info = env.step(a)
        frames.append(obs)
        rewards.append(r)
        if term or trunc:
            break
    return frames, rewards


def test_registered_and_env_checker_passes():
    env = gym.make(sim.ENV_ID, scenario="dynamic4")
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_same_seed_and_actions_give_the_same_episode():
    actions = np.random.default_rng(0).uniform([0, -1.5], [0.55, 1.5], (60, 2)).astype(np.float32)
    env_a, env_b = CrowdNavEnv(scenario="dynamic8"), CrowdNavEnv(scenario="dynamic8")
    frames_a, rewards_a = _rollout(env_a, 7, actions)
    frames_b, rewards_b = _rollout(env_b, 7, actions)
    assert rewards_a == rewards_b
    for fa, fb in zip(frames_a, frames_b, strict=True):
        for key in fa:
            np.testing.assert_array_equal(fa[key], fb[key])
    frames_c, _ = _rollout(env_a, 8, actions)
    assert not np.array_equal(frames_a[0]["depth"], frames_c[0]["depth"])


def test_advance_then_complete_step_is_step():
    # The stack's sim world splits each step around its camera frame; the episode must stay the same.
    stepped, split = CrowdNavEnv(scenario="dynamic4"), CrowdNavEnv(scenario="dynamic4")
    stepped.reset(seed=11)
    split.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(400):
        action = np.array([rng.uniform(0.0, 0.5), rng.uniform(-1.0, 1.0)], np.float32)
        want = stepped.step(action)
        outcome = split.advance(action)
        assert split.step_pending and (outcome.value if outcome else None) == want[4].get("outcome")
        with pytest.raises(RuntimeError, match="complete_step"):
            split.advance(action)
        got = split.complete_step()
        assert not split.step_pending
        for key in want[0]:
            np.testing.assert_array_equal(got[0][key], want[0][key])
        assert got[1:4] == want[1:4]
        np.testing.assert_array_equal(split.world.obstacle_xy, stepped.world.obstacle_xy)
        if want[2] or want[3]:
            break
    assert outcome is not None
    with pytest.raises(RuntimeError, match="call reset"):
        split.advance(action)
    with pytest.raises(RuntimeError, match="without advance"):
        split.complete_step()


def test_sync_and_async_vector_envs():
    for cls in (gym.vector.SyncVectorEnv, gym.vector.AsyncVectorEnv):
        envs = cls([lambda: gym.make(sim.ENV_ID, scenario="dynamic4") for _ in range(2)])
        obs, _ = envs.reset(seed=[1, 2])
        assert obs["depth"].shape == (2, 48, 80)
        for _ in range(3):
            obs, rewards, term, trunc, _info = envs.step(np.array([[0.3, 0.1], [0.2, -0.1]], np.float32))
        assert rewards.shape == (2,) and obs["target_history"].shape == (2, 20, 3)
        envs.close()


def test_info_reports_reward_terms_outcome_and_gaps():
    env = CrowdNavEnv(scenario="static4")
    obs, info = env.reset(seed=3)
    assert obs["history_mask"].sum() == 1.0, "only the current row is valid at the start"
    for key in ("target_gap_m", "obstacle_gap_m", "wall_gap_m"):
        assert key in info
    total_steps = 0
    while True:
        obs, reward, term, trunc, info = env.step(np.array([0.0, 1.0], np.float32))
        total_steps += 1
        terms = info["reward_terms"]
        assert set(terms) == {"step", "distance", "camera_view", "target_position", "obstacle_distance",
                              "collision_risk", "terminal"}
        assert np.isclose(reward, sum(terms.values()))
        if term or trunc:
            break
    assert info["outcome"] in ("timeout", "collision_obstacle", "collision_wall", "success")
    if info["outcome"] == "timeout":
        assert trunc and not term and total_steps == 300
    assert obs["history_mask"].sum() == 20
    np.testing.assert_allclose(obs["action_history"][-1], [0.0, 1.0])
    assert set(np.unique(obs["target_history"][:, HIST_VISIBLE])) <= {0.0, 1.0}
    assert "episode_stats" in info and info["episode_stats"]["time_s"] == total_steps * 0.1


def test_nan_action_fails_safe():
    env = CrowdNavEnv(scenario="static4")
    env.reset(seed=0)
    before = env.world.robot_pose
    env.step(np.array([np.nan, np.inf], np.float32))
    assert np.allclose(env.world.robot_pose, before, atol=1e-6)


def test_curriculum_obstacle_count():
    env = CrowdNavEnv(scenario="dynamic12")
    env.set_obstacle_count(3)
    env.reset(seed=0)
    assert env.world.obstacle_xy.shape == (3, 2)
    env.reset(seed=0, options={"obstacle_count": 12})
    assert env.world.obstacle_xy.shape == (12, 2)


def test_prism_and_mujoco_backends_agree_in_the_env():
    env = CrowdNavEnv(scenario="dynamic12")
    camera = env.camera.noiseless()
    rng = np.random.default_rng(5)
    for seed in range(4):
        env.reset(seed=seed)
        for _ in range(5):
            env.step(rng.uniform([0, -1.5], [0.55, 1.5]).astype(np.float32))
        d_prism, l_prism, v_prism = env.world.depth_frame(camera, "prism")
        d_mj, l_mj, v_mj = env.world.depth_frame(camera, "mujoco")
        off_cone = (l_mj != 4) & (l_prism != 4)
        np.testing.assert_allclose(d_prism[off_cone], d_mj[off_cone], atol=1e-5)
        assert np.mean(l_prism == l_mj) > 0.998
        assert abs(v_prism - v_mj) < 0.2
