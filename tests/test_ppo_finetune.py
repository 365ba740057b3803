"""PPO fine-tuning of a distilled grid student (`sanav finetune`, policy/ppo_finetune.py)."""

from __future__ import annotations

import csv
import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from policy.checkpoint import SHIPPED_POLICY, load_agent, save_policy
from policy.ppo_finetune import CRITIC_STATE, PpoConfig, PpoFinetuner, critic_state, gae, kl_from_anchor
from policy.trainer import TrainConfig, make_agent
from safety.rules import Outcome
from sim.env import CrowdNavEnv
from sim.reward import RewardConfig, RewardInputs, reward_terms


def _tiny(**changes) -> PpoConfig:
    base = PpoConfig(init_from=str(SHIPPED_POLICY), slots=("dynamic8", "static4"), rollout_steps=6, epochs=1,
                     minibatch=6, iterations=2, critic_warmup_iterations=1, eval_every=0, num_threads=1, lr=1e-3)
    return dataclasses.replace(base, **changes)


def _weights(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def test_gae_matches_a_hand_computed_two_step_episode_and_stops_at_its_end() -> None:
    rewards = np.array([[1.0], [2.0], [0.5]], np.float32)
    values = np.array([[0.5], [1.0], [0.2]], np.float32)
    dones = np.array([[0.0], [1.0], [0.0]], np.float32)  # the first episode ends after step 1
    advantages = gae(rewards, values, dones, last_value=np.array([0.4], np.float32), gamma=0.9, lam=0.8)
    delta2 = 0.5 + 0.9 * 0.4 - 0.2
    delta1 = 2.0 - 1.0  # no bootstrap across the episode's end
    delta0 = 1.0 + 0.9 * 1.0 - 0.5
    np.testing.assert_allclose(advantages[:, 0], [delta0 + 0.9 * 0.8 * delta1, delta1, delta2], rtol=1e-6)


def test_the_kl_pull_is_kl_from_the_anchor_and_leaves_the_masked_stop_out() -> None:
    masked = -2e9  # the stop's log-probability under pick_bias / temperature, in both policies
    anchor = torch.log(torch.tensor([[0.5, 0.5, 1e-45]])).clamp(min=masked)
    anchor[0, 2] = masked
    student = torch.log(torch.tensor([[0.9, 0.1, 1e-45]]))
    student[0, 2] = masked - 7.0
    expected = 0.5 * math.log(0.5 / 0.9) + 0.5 * math.log(0.5 / 0.1)  # KL(anchor || student), not the reverse
    assert kl_from_anchor(anchor, student).item() == pytest.approx(expected, rel=1e-5)
    assert kl_from_anchor(student, anchor).item() != pytest.approx(expected, rel=1e-2)
    assert kl_from_anchor(anchor, anchor).item() == 0.0


def test_the_critic_state_is_the_true_target_and_nearest_obstacles_in_the_robot_frame() -> None:
    env = CrowdNavEnv(scenario="dynamic8")
    _obs, info = env.reset(seed=3)
    state = critic_state(env, elapsed_s=6.0)
    assert state.shape == (CRITIC_STATE,)
    x, y, yaw = info["robot_pose"]
    to_target = info["target_xy"] - (x, y)
    ahead = math.cos(yaw) * to_target[0] + math.sin(yaw) * to_target[1]
    left = -math.sin(yaw) * to_target[0] + math.cos(yaw) * to_target[1]
    np.testing.assert_allclose(state[:3] * 5, [ahead, left, math.hypot(*to_target)], atol=1e-4)
    assert state[5] == pytest.approx(0.2)
    obstacles = state[8:].reshape(-1, 5)
    present = obstacles[obstacles[:, 4] == 1.0]
    assert len(present) == 8
    ranges = np.hypot(present[:, 0], present[:, 1]) * 3
    assert np.all(np.diff(ranges) >= 0)  # nearest first
    true_ranges = np.sort(np.hypot(*(env.world.obstacle_xy - (x, y)).T))
    np.testing.assert_allclose(ranges, true_ranges, atol=1e-4)
    env.step(np.array([0.3, 1.0], np.float32))
    turning = critic_state(env, elapsed_s=0.1)
    v, _lateral, w = env.world.robot_twist
    assert turning[3] == pytest.approx(v) and turning[4] == pytest.approx(w) and abs(w) > 0.05  # v and the yaw rate


def test_warmup_fits_only_the_critic_then_the_student_moves_and_every_iteration_is_logged(tmp_path) -> None:
    tuner = PpoFinetuner(_tiny(iterations=1), tmp_path / "run")
    encoder_before, actor_before = _weights(tuner.agent.encoder), _weights(tuner.agent.actor)
    critic_before = _weights(tuner.critic)
    tuner.run()
    assert all(torch.equal(a, b) for a, b in zip(encoder_before, _weights(tuner.agent.encoder), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(actor_before, _weights(tuner.agent.actor), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(critic_before, _weights(tuner.critic), strict=True))

    tuner = PpoFinetuner(_tiny(iterations=2), tmp_path / "run", resume=True)
    tuner.run()
    assert not all(torch.equal(a, b) for a, b in zip(actor_before, _weights(tuner.agent.actor), strict=True))
    rows = list(csv.DictReader((tmp_path / "run" / "ppo_log.csv").open()))
    assert [r["iteration"] for r in rows] == ["1", "2"]
    assert math.isnan(float(rows[0]["kl_anchor"])) and float(rows[1]["kl_anchor"]) >= 0.0
    assert float(rows[1]["entropy"]) > 0.0
    # The saved policy is the moved student, and it still acts with grid commands only, never the stop.
    _algo, saved = load_agent(tmp_path / "run" / "policy.pt")
    assert all(torch.equal(a, b) for a, b in zip(_weights(tuner.agent.actor), _weights(saved.actor), strict=True))
    env = CrowdNavEnv(scenario="static4")
    obs, _ = env.reset(seed=0)
    command = saved.act(obs)
    assert np.any(np.abs(command) > 1e-6)
    assert np.min(np.abs(saved.scaler.to_raw(saved.actor.commands).numpy() - command).sum(-1)) < 1e-5


def test_the_kl_pull_stays_zero_while_the_student_is_its_anchor(tmp_path) -> None:
    tuner = PpoFinetuner(_tiny(lr=0.0, critic_warmup_iterations=0, iterations=1), tmp_path / "run")
    tuner.run()
    row = next(csv.DictReader((tmp_path / "run" / "ppo_log.csv").open()))
    assert float(row["kl_anchor"]) == pytest.approx(0.0, abs=1e-6)
    assert float(row["approx_kl"]) == pytest.approx(0.0, abs=1e-6)


def test_a_resumed_run_goes_on_from_its_iteration_and_refuses_other_settings_or_another_anchor(tmp_path) -> None:
    PpoFinetuner(_tiny(iterations=1), tmp_path / "run").run()
    resumed = PpoFinetuner(_tiny(iterations=2), tmp_path / "run", resume=True)
    assert resumed.iteration == 1
    _algo, saved = load_agent(tmp_path / "run" / "policy.pt")
    assert all(torch.equal(a, b) for a, b in zip(_weights(saved.actor), _weights(resumed.agent.actor), strict=True))
    assert resumed.run()["iterations_done"] == 2
    with pytest.raises(ValueError, match="temperature"):
        PpoFinetuner(_tiny(iterations=3, temperature=1.0), tmp_path / "run", resume=True)
    with pytest.raises(ValueError, match="no ppo_checkpoint.pt"):
        PpoFinetuner(_tiny(), tmp_path / "empty", resume=True)
    anchor = tmp_path / "anchor.pt"
    anchor.write_bytes(SHIPPED_POLICY.read_bytes())
    PpoFinetuner(_tiny(init_from=str(anchor), iterations=1), tmp_path / "moved").run()
    _algo, other = load_agent(anchor)
    with torch.no_grad():
        next(other.actor.parameters()).add_(0.01)
    save_policy(anchor, "san-td3", other)
    with pytest.raises(ValueError, match="changed since"):
        PpoFinetuner(_tiny(init_from=str(anchor), iterations=2), tmp_path / "moved", resume=True)


def test_a_regression_student_or_a_bad_setting_is_refused_by_name(tmp_path) -> None:
    env = CrowdNavEnv(scenario="static4")
    agent = make_agent(TrainConfig(algo="san-td3"), env.spec_obs)
    save_policy(tmp_path / "regression.pt", "san-td3", agent)
    with pytest.raises(ValueError, match="grid student"):
        PpoFinetuner(_tiny(init_from=str(tmp_path / "regression.pt")), tmp_path / "run")
    with pytest.raises(ValueError, match="temperature"):
        _tiny(temperature=0.0)
    with pytest.raises(ValueError, match="rollout_steps"):
        _tiny(rollout_steps=0)


def test_the_cli_names_a_missing_policy_and_an_unknown_scenario(tmp_path) -> None:
    for args, expected in ((["--init-from", str(tmp_path / "none.pt")], "no such file"),
                           (["--slots", "dynamic8,nowhere"], "nowhere"),
                           (["--danger-weight", "-1"], "danger_weight")):
        proc = subprocess.run([sys.executable, "-m", "robot.cli", "finetune", "--run-dir", str(tmp_path / "r"), *args],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and expected in proc.stderr, proc.stderr


def test_the_progress_reward_keeps_only_the_step_progress_and_terminal_terms(tmp_path) -> None:
    tuner = PpoFinetuner(_tiny(reward="progress", iterations=1), tmp_path / "run")
    env = tuner.envs[0]
    env.reset(seed=1)
    for _ in range(5):
        _obs, reward, _term, _trunc, info = env.step(np.array([0.3, 0.2], np.float32))
        terms = info["reward_terms"]
        assert terms["camera_view"] == terms["target_position"] == terms["collision_risk"] == 0.0
        assert terms["obstacle_distance"] == 0.0
        assert reward == pytest.approx(terms["step"] + terms["distance"] + terms["terminal"])
    with pytest.raises(ValueError, match="reward"):
        _tiny(reward="dense")


def test_a_collision_reward_replaces_the_crash_term_alone_and_must_be_a_penalty(tmp_path) -> None:
    tuner = PpoFinetuner(_tiny(reward="progress", collision_reward=-60.0, iterations=1), tmp_path / "run")
    used = tuner.envs[0].reward_config
    assert used.collision == -60.0 and used.success == RewardConfig().success
    assert used.risk_gain == used.centre_gain == 0.0  # the progress reward's cuts still hold
    crash = RewardInputs(target_gap_m=2.0, previous_target_gap_m=2.0, clearance_m=0.0, previous_clearance_m=0.0,
                         target_detected=False, target_u=0.0, obstacle_depth_m=np.zeros(0),
                         outcome=Outcome.COLLISION_OBSTACLE)
    assert reward_terms(crash, used)["terminal"] == -60.0
    assert PpoFinetuner(_tiny(iterations=1), tmp_path / "plain").envs[0].reward_config == RewardConfig()
    with pytest.raises(ValueError, match="collision_reward"):
        _tiny(collision_reward=5.0)


def test_two_worker_processes_step_every_slot_and_join_in_worker_order(tmp_path) -> None:
    config = _tiny(slots=("dynamic8", "static4", "dynamic12"), workers=2, critic_warmup_iterations=0, iterations=1)
    tuner = PpoFinetuner(config, tmp_path / "run")
    try:
        buffer, _outcomes = tuner.collect()
    finally:
        tuner.close()
    assert buffer["action"].shape == (6, 3) and buffer["obs"]["depth"].shape[:2] == (6, 3)
    assert np.all(np.isfinite(buffer["advantage"]))
    # Worker 0 steps slots 0 and 2 (dynamic8, dynamic12), worker 1 slot 1 (static4): the critic's state says
    # how many obstacles each column's env has.
    present = buffer["state"][0, :, 8:].reshape(3, -1, 5)[:, :, 4].sum(axis=1)
    np.testing.assert_array_equal(present, [8, 12, 4])
    with pytest.raises(ValueError, match="workers"):
        _tiny(workers=3, slots=("static4", "dynamic4"))


def test_the_danger_weight_takes_the_gauge_off_each_step_s_reward_and_nothing_else(tmp_path) -> None:
    slots = ("crossing12", "dynamic12")  # walkers cut across: near misses and crashes within 40 steps
    plain = PpoFinetuner(_tiny(iterations=1, rollout_steps=40, slots=slots), tmp_path / "plain")
    shaped = PpoFinetuner(_tiny(iterations=1, rollout_steps=40, slots=slots, danger_weight=2.0), tmp_path / "shaped")
    a, _ = plain.collect()
    b, _ = shaped.collect()
    # Same seed, same student: the same commands in the same episodes; only the rewards differ.
    np.testing.assert_array_equal(a["action"], b["action"])
    assert np.all((b["danger"] >= 0.0) & (b["danger"] <= 1.0)) and not a["danger"].any()
    assert (b["danger"] == 1.0).any() and (b["danger"] == 0.0).any()
    np.testing.assert_allclose(b["reward"], a["reward"] - 2.0 * b["danger"] * shaped.config.reward_scale, atol=1e-6)
    with pytest.raises(ValueError, match="danger_weight"):
        _tiny(danger_weight=-1.0)
