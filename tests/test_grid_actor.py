"""A student whose actor picks among the teacher's candidate commands (`sanav distill --grid-actions`)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch

from policy.checkpoint import CheckpointError, load_agent, save_policy
from policy.distill import DistillConfig, Distiller, soft_grid_target
from policy.export import compare_with_torch, export_onnx
from policy.networks import ActionScaler, command_grid, obs_to_tensors
from policy.teacher import PrivilegedTeacher
from policy.trainer import TrainConfig, make_agent
from sim.observation import ObservationSpec


def _grid_config(**changes) -> DistillConfig:
    base = DistillConfig(scenarios=("static4",), rounds=1, steps_per_round=120, updates_per_round=2, batch_size=32,
                         capacity=1000, eval_episodes=1, eval_scenario="static4", num_threads=1, grid_actions=True,
                         ego_sectors=36, target_memory=True, depth_memory=True)
    return dataclasses.replace(base, **changes)


def _train_and_compare_picks(distiller: Distiller, batch, labels: torch.Tensor) -> tuple[float, float, float, float]:
    """The share of `batch` where the student picks the teacher's command before and after 151 updates, and
    the first and last update's loss."""
    def agreement() -> float:
        with torch.no_grad():
            picks = distiller.agent.actor.logits(distiller.agent.encoder(obs_to_tensors(batch.obs))).argmax(dim=-1)
        return float((picks == labels).float().mean())

    before = agreement()
    loss_first = distiller.train(1)
    loss_later = distiller.train(150)
    return before, loss_first, loss_later, agreement()


def test_the_grid_is_the_teachers_candidate_commands_in_its_order() -> None:
    teacher = PrivilegedTeacher(0.05, np.zeros((0, 5)))
    raw = ActionScaler().to_raw(command_grid(teacher.config.v_samples, teacher.config.w_samples)).numpy()
    np.testing.assert_allclose(raw, teacher.candidates, atol=1e-6)


def test_a_grid_student_learns_the_teachers_picks_and_acts_only_with_them(tmp_path) -> None:
    torch.manual_seed(0)
    distiller = Distiller(_grid_config(), tmp_path / "a")
    distiller.collect(200, beta=1.0)
    actor, data = distiller.agent.actor, distiller.data
    assert actor.grid == (6, 13) and actor.commands.shape == (78, 2)
    batch = data.sample(np.random.default_rng(1), 64)
    labels = actor.nearest_command(distiller.scaler.to_normalised(torch.as_tensor(batch.label)))
    np.testing.assert_allclose(actor.commands[labels].numpy(),  # every teacher label is a grid command
                               distiller.scaler.to_normalised(torch.as_tensor(batch.label)).numpy(), atol=1e-5)

    before, loss_first, loss_later, after = _train_and_compare_picks(distiller, batch, labels)
    assert loss_later < loss_first and loss_first > 3.0, "cross-entropy over 78 commands starts near ln 78"
    assert after > max(0.6, before + 0.3)
    teacher_commands = PrivilegedTeacher(0.05, np.zeros((0, 5))).candidates
    acts = distiller.agent.act(batch.obs)
    assert acts.shape == (64, 2)
    assert np.abs(acts[:, None, :] - teacher_commands[None]).sum(-1).min(-1).max() < 1e-5, "only grid commands"

    save_policy(tmp_path / "grid.pt", "san-td3", distiller.agent)
    _algo, loaded = load_agent(tmp_path / "grid.pt")
    assert loaded.actor.grid == (6, 13)
    np.testing.assert_array_equal(loaded.act(batch.obs), acts)


def test_a_grid_student_is_refused_where_its_head_cannot_go(tmp_path) -> None:
    with pytest.raises(ValueError, match="use one or the other"):
        _grid_config(regret_weight=1.0)
    regressor = make_agent(TrainConfig(algo="san-td3", seed=1, ego_sectors=36, target_memory=True), ObservationSpec())
    save_policy(tmp_path / "regressor.pt", "san-td3", regressor)
    with pytest.raises(ValueError, match="actor grid of \\(0, 0\\) \\(grid_without_stop False\\), asked for a grid"):
        Distiller(_grid_config(init_from=str(tmp_path / "regressor.pt")), tmp_path / "b")
    grid = make_agent(TrainConfig(algo="san-td3", seed=1), ObservationSpec(), action_grid=(6, 13))
    save_policy(tmp_path / "grid.pt", "san-td3", grid)
    # `sanav train --init-from` loads with its own networks' config: a grid student does not fit a TD3 actor.
    with pytest.raises(CheckpointError, match="action_grid"):
        load_agent(tmp_path / "grid.pt", expect_network=make_agent(TrainConfig(algo="san-td3"), ObservationSpec())
                   .encoder.config)
    with pytest.raises(ValueError, match="no gradient for TD3's actor update"):
        grid.actor_update(torch.zeros(4, grid.actor.net[0].in_features))
    proc = subprocess.run([sys.executable, "-m", "robot.cli", "distill", "--grid-actions", "--regret-weight", "1",
                           "--run-dir", str(tmp_path / "run")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "use one or the other" in proc.stderr and "Traceback" not in proc.stderr


def test_a_grid_student_exports_and_agrees_with_torch(tmp_path) -> None:
    torch.set_num_threads(1)
    agent = make_agent(TrainConfig(algo="san-td3", seed=6, ego_sectors=36, target_memory=True), ObservationSpec(),
                       action_grid=(6, 13))
    with torch.no_grad():  # spread the scores, so the batch's picks differ and a wrong pick in the graph shows
        agent.actor.net[-1].weight.normal_(0.0, 1.0)
    path = tmp_path / "grid.pt"
    save_policy(path, "san-td3", agent)
    assert compare_with_torch(path, export_onnx(path, tmp_path / "grid.onnx")) < 1e-4


def test_a_grid_student_without_the_stop_never_stands_still_even_where_it_scores_the_stop_best(tmp_path) -> None:
    torch.set_num_threads(1)
    agent = make_agent(TrainConfig(algo="san-td3", seed=7, ego_sectors=36, target_memory=True), ObservationSpec(),
                       action_grid=(6, 13), grid_without_stop=True)
    actor = agent.actor
    stop = int(actor.nearest_command(ActionScaler().to_normalised(torch.zeros(1, 2))))
    np.testing.assert_allclose(ActionScaler().to_raw(actor.commands[stop]).numpy(), [0.0, 0.0], atol=1e-6)
    with torch.no_grad():  # the standing stop scores best of all, by far, for every input
        actor.net[-1].weight.normal_(0.0, 1.0)
        actor.net[-1].bias.zero_()
        actor.net[-1].bias[stop] = 1e3
    features = torch.randn(16, actor.net[0].in_features)
    assert (actor.logits(features).argmax(dim=-1) == stop).all(), "still scored: the loss trains it"
    picks = actor(features)
    assert not torch.isclose(picks, actor.commands[stop]).all(dim=-1).any()
    # The second best is what it does.
    scores = actor.logits(features).detach().clone()
    scores[:, stop] = -np.inf
    torch.testing.assert_close(picks, actor.commands[scores.argmax(dim=-1)])
    path = tmp_path / "nostop.pt"
    save_policy(path, "san-td3", agent)
    _algo, loaded = load_agent(path)
    assert loaded.encoder.config.grid_without_stop
    torch.testing.assert_close(loaded.actor(features), picks)
    assert compare_with_torch(path, export_onnx(path, tmp_path / "nostop.onnx")) < 1e-4
    # A grid student saved before the setting loads with the stop among its picks, as it was trained.
    plain = make_agent(TrainConfig(algo="san-td3", seed=7), ObservationSpec(), action_grid=(6, 13))
    save_policy(tmp_path / "plain.pt", "san-td3", plain)
    data = torch.load(tmp_path / "plain.pt", weights_only=False)
    del data["config"]["network"]["grid_without_stop"]
    torch.save(data, tmp_path / "old.pt")
    _algo, old = load_agent(tmp_path / "old.pt")
    assert not old.encoder.config.grid_without_stop and not old.actor.pick_bias.any()
    with pytest.raises(ValueError, match="needs grid_actions"):
        _grid_config(grid_actions=False, grid_without_stop=True)
    with pytest.raises(ValueError, match="needs an action_grid"):
        make_agent(TrainConfig(algo="san-td3"), ObservationSpec(), grid_without_stop=True)
    with pytest.raises(ValueError, match="grid_without_stop False"):
        Distiller(_grid_config(grid_without_stop=True, init_from=str(tmp_path / "plain.pt")), tmp_path / "b")


def test_the_soft_grid_target_follows_the_teachers_regret() -> None:
    regret = torch.full((2, 6, 13), 5.0)
    regret[0, 3, 4] = 0.0  # one pick, the rest far worse: the target is its one-hot, as without softening
    regret[1, 2, 6] = regret[1, 2, 7] = 0.0  # two commands equally good: half each
    regret[1, 2, 8] = 0.05  # one temperature worse: e times less likely
    soft = soft_grid_target(regret, 0.05)
    assert soft.shape == (2, 78)
    np.testing.assert_allclose(soft.sum(dim=-1).numpy(), 1.0, rtol=1e-6)
    assert int(soft[0].argmax()) == 3 * 13 + 4 and float(soft[0].max()) > 0.999
    pair = soft[1, [2 * 13 + 6, 2 * 13 + 7, 2 * 13 + 8]].numpy()
    np.testing.assert_allclose(pair[0], pair[1], rtol=1e-6)
    np.testing.assert_allclose(pair[0] / pair[2], np.e, rtol=1e-4)


def test_a_soft_target_student_collects_regret_and_learns_the_teachers_picks(tmp_path) -> None:
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="needs grid_actions"):
        _grid_config(grid_actions=False, grid_soft_temperature=0.05)
    with pytest.raises(ValueError, match=">= 0"):
        _grid_config(grid_soft_temperature=-1.0)
    distiller = Distiller(_grid_config(grid_soft_temperature=0.05), tmp_path / "soft")
    distiller.collect(200, beta=1.0)
    batch = distiller.data.sample(np.random.default_rng(1), 64)
    assert batch.regret is not None and batch.regret.shape == (64, 6, 13)
    actor = distiller.agent.actor
    labels = actor.nearest_command(distiller.scaler.to_normalised(torch.as_tensor(batch.label)))
    target = soft_grid_target(torch.as_tensor(batch.regret), 0.05)
    assert (target.argmax(dim=-1) == labels).float().mean() > 0.95, "the soft target's mode is the teacher's pick"

    before, loss_first, loss_later, after = _train_and_compare_picks(distiller, batch, labels)
    assert loss_later < loss_first
    assert after > max(0.5, before + 0.3)
