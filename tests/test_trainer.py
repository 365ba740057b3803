"""The trainer: resume restores everything; the ablations train and evaluate through the same harness."""

import dataclasses
import pickle

import numpy as np
import pytest
import torch

from policy.evaluation import evaluate
from policy.trainer import TrainConfig, Trainer, load_train_config, plot_learning_curve


def _config(**overrides) -> TrainConfig:
    base = {"scenario": "easy_ahead", "total_steps": 260, "learning_starts": 120, "updates_per_step": 0.5,
            "batch_size": 32, "eval_every_episodes": 2, "eval_episodes": 1, "checkpoint_every_steps": 10_000,
            "buffer_capacity": 5_000, "num_threads": 1}
    base.update(overrides)
    return TrainConfig(**base)


def _flat(state) -> dict:
    out = {}
    for name, value in state.items():
        if isinstance(value, dict):
            for k, v in _flat(value).items():
                out[f"{name}.{k}"] = v
        else:
            out[name] = value
    return out


def _same(a, b) -> bool:
    if torch.is_tensor(a):
        return torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def test_resume_restores_networks_optimisers_rng_and_counters(tmp_path):
    trainer = Trainer(_config(), tmp_path)
    trainer.run(progress=False)
    saved_agent = _flat(trainer.agent.state_dict())
    saved_state = pickle.dumps(trainer.state)
    resumed = Trainer(_config(total_steps=300), tmp_path, resume=True)
    for key, value in _flat(resumed.agent.state_dict()).items():
        assert _same(value, saved_agent[key]), key
    assert pickle.dumps(resumed.state) == saved_state
    assert len(resumed.buffer) == len(trainer.buffer)
    assert resumed.rng.bit_generator.state == trainer.rng.bit_generator.state
    result = resumed.run(progress=False)
    assert result["env_steps"] == 300 and result["updates"] > trainer.state.updates
    assert (tmp_path / "learning_curve.png").stat().st_size > 5_000
    assert plot_learning_curve(tmp_path, tmp_path / "again.png") is not None


def test_resume_after_a_kill_that_followed_an_interim_checkpoint(tmp_path):
    trainer = Trainer(_config(total_steps=130), tmp_path)
    trainer.run(progress=False)
    # An interim checkpoint lands mid-episode: the buffer it saves holds an episode still open. A kill after it
    # leaves exactly that on disk.
    obs, _ = trainer.env.reset(seed=7)
    for _ in range(3):
        action = trainer.env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = trainer.env.step(action)
        trainer.buffer.add(obs, action, reward, terminated, truncated, next_obs)
        obs = next_obs
    assert trainer.buffer.open_episode[0]
    trainer.save(with_buffer=True)
    resumed = Trainer(_config(total_steps=200), tmp_path, resume=True)
    assert not resumed.buffer.open_episode[0]
    assert resumed.run(progress=False)["env_steps"] == 200


def test_an_interrupt_saves_a_checkpoint_that_resumes(tmp_path):
    trainer = Trainer(_config(total_steps=10_000), tmp_path)
    real_step, calls = trainer.env.step, []

    def step_then_interrupt(action):
        calls.append(1)
        if len(calls) == 150:
            raise KeyboardInterrupt  # Ctrl-C, or SIGTERM through the CLI's handler
        return real_step(action)

    trainer.env.step = step_then_interrupt  # type: ignore[method-assign]
    result = trainer.run(progress=False)
    assert result["stopped_by"] == "interrupted" and result["env_steps"] == 149
    resumed = Trainer(_config(total_steps=200), tmp_path, resume=True)
    assert resumed.state.env_steps == 149 and len(resumed.buffer) == len(trainer.buffer)
    assert resumed.run(progress=False)["env_steps"] == 200


def test_resume_refuses_another_algorithm(tmp_path):
    Trainer(_config(total_steps=130), tmp_path).run(progress=False)
    with pytest.raises(ValueError, match="algo is 'san-td3'"):
        Trainer(_config(algo="td3"), tmp_path, resume=True)


@pytest.mark.parametrize("algo", ["td3", "dqn-san"])
def test_ablations_train_and_evaluate(tmp_path, algo):
    trainer = Trainer(_config(algo=algo), tmp_path)
    result = trainer.run(progress=False)
    assert result["updates"] > 0
    results = evaluate("easy_ahead", str(tmp_path / "policy.pt"), 2, seed=5, workers=1)
    assert len(results) == 2 and all(r.outcome for r in results)


def test_td3_trains_a_depth_memory_san_from_the_buffer_and_resumes(tmp_path):
    trainer = Trainer(_config(depth_memory=True), tmp_path)
    result = trainer.run(progress=False)
    assert result["updates"] > 0 and trainer.agent.encoder.san.config.depth_bins == 16
    batch = trainer.buffer.sample(8)
    assert batch["obs"]["depth_history"].shape == (8, 20, 16) and batch["obs"]["depth_history"].max() > 0.0
    resumed = Trainer(_config(depth_memory=True, total_steps=300), tmp_path, resume=True)
    assert resumed.agent.encoder.san.config.depth_bins == 16
    with pytest.raises(ValueError, match="no SAN"):
        _config(algo="td3", depth_memory=True)


def test_hours_budget_stops_cleanly(tmp_path):
    result = Trainer(_config(total_steps=10**9, hours=5 / 3600), tmp_path).run(progress=False)
    assert result["stopped_by"] == "hours"
    assert (tmp_path / "checkpoint.pt").is_file()


def test_config_file_unknown_key_is_refused(tmp_path):
    path = tmp_path / "train.toml"
    path.write_text("scenario = 'static4'\nlearnig_rate = 3\n")
    with pytest.raises(ValueError, match="unknown key 'learnig_rate'"):
        load_train_config(path)
    path.write_text("scenario = 'static4'\nalgo = 'ppo'\n")
    with pytest.raises(ValueError, match="algo 'ppo'"):
        load_train_config(path)
    assert dataclasses.asdict(load_train_config(None, seed=4))["seed"] == 4


def test_init_from_a_policy_copies_encoder_and_actor(tmp_path):
    from policy.checkpoint import load_agent, save_policy
    from policy.trainer import make_agent
    from sim.observation import ObservationSpec

    source = make_agent(TrainConfig(seed=42), ObservationSpec())
    path = tmp_path / "student.pt"
    save_policy(path, "san-td3", source)
    trainer = Trainer(_config(total_steps=10, init_from=str(path)), tmp_path / "run")
    for name in ("encoder", "actor", "encoder_target", "actor_target"):
        mine = getattr(trainer.agent, name).state_dict()
        theirs = getattr(source, name.removesuffix("_target")).state_dict()
        assert all(torch.equal(mine[k], theirs[k]) for k in mine), name
    assert load_agent(path)[0] == "san-td3"


def test_fine_tune_acts_with_the_policy_and_warms_the_critic_up(tmp_path):
    """With init_from there is no random-action phase, and during the critic warm-up the encoder and actor
    stay the student's; after it (freeze_encoder) the actor learns and the encoder still does not."""
    from policy.checkpoint import save_policy
    from policy.trainer import make_agent
    from sim.observation import ObservationSpec

    source = make_agent(TrainConfig(seed=42), ObservationSpec())
    path = tmp_path / "student.pt"
    save_policy(path, "san-td3", source)
    config = _config(total_steps=80, init_from=str(path), learning_starts=40, critic_warmup_updates=10,
                     freeze_encoder=True, updates_per_step=1.0, exploration_noise=0.0)
    trainer = Trainer(config, tmp_path / "run")
    obs, _ = trainer.env.reset(seed=0)
    np.testing.assert_allclose(trainer._act(obs), source.act(obs), atol=1e-6)  # the student, not uniform noise
    trainer.run(progress=False)
    assert trainer.state.updates >= 20
    encoder, actor = trainer.agent.encoder.state_dict(), trainer.agent.actor.state_dict()
    assert all(torch.equal(encoder[k], v) for k, v in source.encoder.state_dict().items())
    assert any(not torch.equal(actor[k], v) for k, v in source.actor.state_dict().items())
    with pytest.raises(ValueError, match="TD3 options"):
        load_train_config(None, algo="dqn-san", freeze_encoder=True)
    with pytest.raises(ValueError, match="init_from"):
        load_train_config(None, anchor_weight=1.0)
    anchored = Trainer(_config(total_steps=10, init_from=str(path), anchor_weight=1.0), tmp_path / "anchored")
    assert anchored.agent.anchor is not None and anchored.agent.anchor_weight == 1.0
    reference = source.actor.state_dict()
    assert all(torch.equal(v, reference[k]) for k, v in anchored.agent.anchor.state_dict().items())


def test_a_target_memory_student_fine_tunes_on_the_memory_the_env_gave(tmp_path):
    """The replay buffer keeps each step's target memory, so TD3 trains a shipped-kind student on it."""
    from policy.checkpoint import load_agent, save_policy
    from policy.trainer import make_agent
    from sim.observation import ObservationSpec

    source = make_agent(TrainConfig(seed=7, ego_sectors=8, target_memory=True), ObservationSpec())
    assert source.encoder.san.config.target_memory and source.encoder.san.config.depth_bins > 0
    path = tmp_path / "student.pt"
    save_policy(path, "san-td3", source)
    with pytest.raises(ValueError, match="target_memory"):  # the student's network, not a plain one
        Trainer(_config(total_steps=10, init_from=str(path)), tmp_path / "plain")
    config = _config(total_steps=60, init_from=str(path), learning_starts=30, updates_per_step=1.0,
                     ego_sectors=8, target_memory=True, anchor_weight=1.0)
    trainer = Trainer(config, tmp_path / "run")
    trainer.run(progress=False)
    assert trainer.state.updates >= 20
    batch = trainer.buffer.sample(64)
    memory = batch["obs"]["target_memory"]
    assert memory.shape == (64, 4) and np.abs(memory).sum() > 0, "the env's target memory, not zeros"
    assert load_agent(tmp_path / "run" / "policy.pt")[1].encoder.san.config.target_memory
    with pytest.raises(ValueError, match="has no SAN"):
        TrainConfig(algo="td3", target_memory=True)


def test_extra_scenarios_are_mixed_in_and_leave_the_curriculum_window_alone(tmp_path):
    import csv

    config = _config(total_steps=400, extra_scenarios=("static4",), extra_fraction=0.5, curriculum_window=1000,
                     episode_timeout_s=3.0)
    trainer = Trainer(config, tmp_path / "run")
    trainer.run(progress=False)
    rows = list(csv.DictReader((tmp_path / "run" / "train_log.csv").open()))
    names = [row["scenario"] for row in rows]
    assert set(names) == {"easy_ahead", "static4"}, names
    assert len(trainer.state.recent) == names.count("easy_ahead")  # the window counts the curriculum's scenario
    with pytest.raises(ValueError, match="extra_fraction"):
        load_train_config(None, extra_fraction=0.3)
    with pytest.raises(ValueError, match="extra_fraction"):
        load_train_config(None, extra_scenarios=("static4",))


def test_plot_runs_draws_rl_and_distillation_logs(tmp_path):
    """The ablation figure reads both log kinds: a trainer's eval/train CSVs and a distiller's rounds."""
    from policy.trainer import plot_runs

    rl, dagger = tmp_path / "rl", tmp_path / "dagger"
    rl.mkdir()
    dagger.mkdir()
    (rl / "eval_log.csv").write_text("episode,env_steps,updates,success_rate,collision_rate,wall_clock_s\n"
                                     "100,5000,2000,0.2,0.8,600\n200,10000,4500,0.4,0.6,1200\n")
    (rl / "train_log.csv").write_text("episode,env_steps,return,outcome\n"
                                      + "".join(f"{i},{50 * i},1.0,{'success' if i % 2 else 'timeout'}\n"
                                                for i in range(40)))
    (dagger / "distill_log.csv").write_text("round,eval_success_dynamic12,wall_clock_s\n0,0.5,300\n1,0.7,600\n")
    out = plot_runs([("td3", rl), ("distilled", dagger)], tmp_path / "fig" / "runs.png")
    assert out.is_file() and out.stat().st_size > 10_000
    import matplotlib.image

    both = matplotlib.image.imread(out)
    alone = matplotlib.image.imread(plot_runs([("distilled", dagger)], tmp_path / "fig" / "alone.png"))
    assert alone.shape[1] < 0.7 * both.shape[1], "without an RL run the empty steps panel is left out"


def test_sanav_train_saves_on_sigterm(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    config = tmp_path / "small.toml"
    config.write_text("\n".join(['scenario = "easy_ahead"', "learning_starts = 100", "batch_size = 32",
                                 "buffer_capacity = 5000", "num_threads = 1", "eval_every_episodes = 1000"]))
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "robot.cli", "train", "--config", str(config), "--run-dir",
                             str(run_dir), "--steps", "1000000"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env={**os.environ, "COLUMNS": "200"})
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (run_dir / "train_log.csv").is_file():
        time.sleep(0.2)
    time.sleep(2.0)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert "interrupted" in out and (run_dir / "checkpoint.pt").is_file() and (run_dir / "policy.pt").is_file()
