"""Grid students joined into one policy that acts on their mean command scores (`sanav ensemble`)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from policy.checkpoint import CheckpointError, load_agent, save_policy
from policy.distill import DistillConfig, Distiller
from policy.ensemble import ALGO, make_ensemble
from policy.evaluation import make_controller, run_episode
from policy.export import compare_with_torch, export_onnx
from policy.networks import obs_to_tensors
from policy.service import load_runner
from policy.trainer import TrainConfig, Trainer, make_agent
from sim.env import CrowdNavEnv
from sim.observation import ObservationSpec


def _student(tmp_path, seed: int, **changes):
    """A grid student with both memories and spread scores (so members disagree), saved as `s{seed}.pt`."""
    config = dict(algo="san-td3", seed=seed, ego_sectors=36, target_memory=True)
    agent = make_agent(TrainConfig(**{**config, **changes}), ObservationSpec(), action_grid=(6, 13),
                       grid_without_stop=True)
    with torch.no_grad():
        agent.actor.net[-1].weight.normal_(0.0, 1.0)
    path = tmp_path / f"s{seed}.pt"
    save_policy(path, "san-td3", agent)
    return path, agent


def _observations(steps: int = 12) -> dict[str, np.ndarray]:
    """A batch of real static4 observations (MuJoCo frames, the memories filled by driving)."""
    env = CrowdNavEnv(scenario="static4")
    obs, _ = env.reset(seed=3)
    rows = []
    for k in range(steps):
        rows.append(obs)
        obs, *_ = env.step(np.array([0.3, 0.6 if k % 4 < 2 else -0.6], np.float32))
    env.close()
    return {key: np.stack([row[key] for row in rows]) for key in rows[0]}


def test_an_ensemble_acts_on_its_members_mean_log_probability(tmp_path) -> None:
    torch.set_num_threads(1)
    (path_a, a), (path_b, b) = _student(tmp_path, 1), _student(tmp_path, 2)
    out = tmp_path / "ens.pt"
    made = make_ensemble([str(path_a), str(path_b)], str(out))
    assert made.size == 2
    algo, ensemble = load_agent(out)
    assert algo == ALGO and ensemble.config.network == a.config.network
    obs = _observations()
    tensors = obs_to_tensors(obs)
    with torch.no_grad():
        log_probs = [torch.log_softmax(m.actor.logits(m.encoder(tensors)), dim=-1) for m in (a, b)]
        mean = (log_probs[0] + log_probs[1]) / 2
        expected = a.scaler.to_raw(a.actor.commands[(mean + a.actor.pick_bias).argmax(dim=-1)]).numpy()
        picks_a, picks_b = (lp.argmax(dim=-1) for lp in log_probs)
    assert (picks_a != picks_b).any(), "the members must disagree somewhere for the test to tell"
    acts = ensemble.act(obs)
    np.testing.assert_allclose(acts, expected, atol=1e-6)
    # Where both members agree, so does the ensemble.
    agree = (picks_a == picks_b).numpy()
    np.testing.assert_allclose(acts[agree], a.act(obs)[agree], atol=1e-6)
    # One observation, with the SAN's attention for the dashboard: one weight per history row.
    single = {key: value[5] for key, value in obs.items()}
    action, attention = ensemble.act(single, return_attention=True)
    np.testing.assert_allclose(action, expected[5], atol=1e-6)
    assert attention.shape == (obs["history_mask"].shape[1],) and np.isfinite(attention).all()
    # An ensemble of one student twice is that student.
    make_ensemble([str(path_a), str(path_a)], str(tmp_path / "twice.pt"))
    np.testing.assert_allclose(load_agent(tmp_path / "twice.pt")[1].act(obs), a.act(obs), atol=1e-6)


def test_an_ensemble_exports_runs_in_the_service_and_drives_an_episode(tmp_path) -> None:
    torch.set_num_threads(1)
    paths = [str(_student(tmp_path, seed)[0]) for seed in (3, 4, 5)]
    out = tmp_path / "ens.pt"
    make_ensemble(paths, str(out))
    assert compare_with_torch(out, export_onnx(out, tmp_path / "ens.onnx")) < 1e-4
    obs = _observations(4)
    _algo, ensemble = load_agent(out)
    single = {key: value[3] for key, value in obs.items()}
    for inference in ("onnxruntime", "torch"):
        action, attention = load_runner(str(out), inference=inference).act(single)
        np.testing.assert_allclose(action, ensemble.act(single), atol=1e-5)
        assert attention is not None
    env = CrowdNavEnv(scenario="static4")
    result = run_episode(env, make_controller(str(out)), 0, 0)
    env.close()
    assert result.outcome in ("success", "collision_obstacle", "collision_wall", "timeout")


def test_unlike_members_and_training_an_ensemble_are_refused(tmp_path) -> None:
    path_a, _ = _student(tmp_path, 1)
    with pytest.raises(CheckpointError, match="at least 2 members"):
        make_ensemble([str(path_a)], str(tmp_path / "one.pt"))
    regressor = make_agent(TrainConfig(algo="san-td3", seed=1, ego_sectors=36, target_memory=True), ObservationSpec())
    save_policy(tmp_path / "regressor.pt", "san-td3", regressor)
    with pytest.raises(CheckpointError, match="member 1: not a grid student"):
        make_ensemble([str(path_a), str(tmp_path / "regressor.pt")], str(tmp_path / "bad.pt"))
    path_other, _ = _student(tmp_path, 2, target_memory=False)
    with pytest.raises(CheckpointError, match="member 1's network differs from member 0's: san.target_memory"):
        make_ensemble([str(path_a), str(path_other)], str(tmp_path / "bad.pt"))
    dqn = make_agent(TrainConfig(algo="dqn-san", seed=1), ObservationSpec())
    save_policy(tmp_path / "dqn.pt", "dqn-san", dqn)
    with pytest.raises(CheckpointError, match="a dqn-san policy"):
        make_ensemble([str(path_a), str(tmp_path / "dqn.pt")], str(tmp_path / "bad.pt"))
    assert not (tmp_path / "bad.pt").exists()

    made = tmp_path / "ens.pt"
    make_ensemble([str(path_a), str(_student(tmp_path, 3)[0])], str(made))
    config = DistillConfig(scenarios=("static4",), rounds=1, steps_per_round=20, updates_per_round=1,
                           capacity=100, eval_episodes=1, eval_scenario="static4", grid_actions=True,
                           grid_without_stop=True, ego_sectors=36, target_memory=True, depth_memory=True,
                           init_from=str(made))
    with pytest.raises(ValueError, match="an ensemble is not trained further"):
        Distiller(config, tmp_path / "distill")
    with pytest.raises(CheckpointError, match="action_grid"):  # a grid head does not fit TD3's actor
        Trainer(TrainConfig(algo="san-td3", init_from=str(made), ego_sectors=36, target_memory=True,
                            total_steps=10), tmp_path / "train")
    with pytest.raises(ValueError, match="acts deterministically"):
        load_agent(made)[1].act(_observations(1), noise_std=0.1)


def test_the_ensemble_command_writes_a_policy_and_refuses_bad_members_in_one_line(tmp_path) -> None:
    paths = [str(_student(tmp_path, seed)[0]) for seed in (1, 2)]
    out = tmp_path / "ens.pt"
    proc = subprocess.run([sys.executable, "-m", "robot.cli", "ensemble", *paths, "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "2 members" in " ".join(proc.stdout.split()) and load_agent(out)[0] == ALGO
    proc = subprocess.run([sys.executable, "-m", "robot.cli", "ensemble", paths[0], str(tmp_path / "absent.pt"),
                           "--out", str(tmp_path / "bad.pt")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "no such file" in proc.stderr and "Traceback" not in proc.stderr
