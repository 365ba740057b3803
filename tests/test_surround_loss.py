"""The auxiliary surroundings loss of distillation (`sanav distill --surround-weight`)."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from policy.checkpoint import load_agent
from policy.distill import DATASET_FILE, DistillConfig, Distiller, mirror_samples
from policy.ego_memory import EGO_SECTORS, surround_nearness
from policy.teacher import PrivilegedTeacher, TeacherConfig
from robot.platform import CONTROL_PERIOD_S


def _config(**changes) -> DistillConfig:
    base = DistillConfig(scenarios=("dynamic4",), rounds=1, steps_per_round=150, updates_per_round=2, batch_size=32,
                         capacity=1000, eval_episodes=1, eval_scenario="dynamic4", num_threads=1,
                         fov_aware_teacher=True, ego_sectors=36, target_memory=True, depth_memory=True,
                         surround_weight=1.0)
    return dataclasses.replace(base, **changes)


def test_surround_nearness_puts_each_obstacle_in_its_direction_at_its_surface() -> None:
    pose = np.array([1.0, 2.0, math.pi / 2])  # facing +y
    obstacles = np.array([[1.0, 3.05],  # 1 m ahead (surface), sector 0
                          [0.0, 2.0],  # to the left, 0.95 m to the surface: sector 9
                          [1.3, 1.4],  # behind, on the right, 0.62 m to the surface
                          [1.0, 7.0]])  # ahead but beyond 3 m: nothing
    out = surround_nearness(pose, obstacles, 0.05)
    assert out.shape == (EGO_SECTORS,)
    assert out[0] == pytest.approx(1.0 - 1.0 / 3.0)
    assert out[9] == pytest.approx(1.0 - 0.95 / 3.0)
    behind_right = math.degrees(math.atan2(-0.6, 0.3)) - 90.0  # bearing from the heading
    sector = round((behind_right % 360.0) / 10.0) % EGO_SECTORS
    assert out[sector] == pytest.approx(1.0 - (math.hypot(0.3, 0.6) - 0.05) / 3.0)
    assert np.count_nonzero(out) == 3
    # The nearest of two in one direction; none at all is an empty map.
    two = surround_nearness(pose, np.array([[1.0, 3.05], [1.0, 4.05]]), 0.05)
    assert two[0] == pytest.approx(1.0 - 1.0 / 3.0) and np.count_nonzero(two) == 1
    assert not surround_nearness(pose, np.zeros((0, 2)), 0.05).any()


def test_the_teacher_remembers_what_it_planned_with_without_advancing_its_clock() -> None:
    teacher = PrivilegedTeacher(0.05, np.zeros((0, 5)), TeacherConfig(fov_deg=60.0, memory_s=0.25))
    state = {"robot_pose": np.zeros(3), "obstacle_xy": np.array([[1.0, 0.0], [-1.0, 0.0]])}
    assert not teacher.remembered_obstacles(2).any()  # nothing planned yet
    for tick in range(5):
        usable = teacher.visible_obstacles(state)
        np.testing.assert_array_equal(teacher.remembered_obstacles(2), usable)
        np.testing.assert_array_equal(teacher.remembered_obstacles(2), usable)  # asking twice changes nothing
        if tick == 0:
            state["robot_pose"] = np.array([0.0, 0.0, math.pi / 2])  # the one ahead leaves the view
    assert teacher._clock_s == pytest.approx(5 * CONTROL_PERIOD_S)
    assert not teacher.remembered_obstacles(2).any(), "forgotten after memory_s"
    full = PrivilegedTeacher(0.05, np.zeros((0, 5)))
    assert full.remembered_obstacles(3).all()


def test_the_surround_readout_learns_and_stays_out_of_the_policy(tmp_path) -> None:
    torch.manual_seed(0)
    distiller = Distiller(_config(), tmp_path / "a")
    distiller.collect(300, beta=1.0)
    surround = distiller.data.arrays["surround"][:distiller.data.size]
    assert len(surround) >= 300 and surround.shape[1] == EGO_SECTORS  # collect ends its last episode
    assert surround.any(), "the teacher plans round obstacles it saw"
    distiller.train(1)
    first = distiller.surround_mse
    distiller.train(200)
    assert distiller.surround_mse < 0.5 * first
    # Mirrored rows see the surroundings mirrored: sector k is sector -k.
    batch = distiller.data.sample(np.random.default_rng(0), 8)
    before = batch.surround.copy()
    mirror_samples(batch.obs, batch.label, np.ones(8, bool), surround=batch.surround)
    np.testing.assert_array_equal(batch.surround[:, 1], before[:, -1])
    np.testing.assert_array_equal(batch.surround[:, 0], before[:, 0])

    # A whole round: the log has the readout's error, the policy file has only the student, and a resumed run
    # gets the readout back.
    run = tmp_path / "b"
    Distiller(_config(), run).run()
    assert "surround_mse" in (run / "distill_log.csv").read_text().splitlines()[0]
    plain = Distiller(_config(surround_weight=0.0), tmp_path / "plain")
    _algo, agent = load_agent(run / "policy.pt")
    assert set(agent.state_dict()) == set(plain.agent.state_dict())
    resumed = Distiller(_config(rounds=2), run, resume=True)
    saved = torch.load(run / "distill_checkpoint.pt", map_location="cpu", weights_only=False)["distill"]
    for name, value in resumed.surround_head.state_dict().items():
        torch.testing.assert_close(value, saved["surround_head"][name])


def test_a_dataset_without_surroundings_is_refused_and_a_bad_weight_too(tmp_path) -> None:
    with pytest.raises(ValueError, match="surround_weight must be >= 0"):
        _config(surround_weight=-1.0)
    Distiller(_config(surround_weight=0.0), tmp_path / "plain").run()
    with pytest.raises(ValueError, match="collected without --surround-weight"):
        Distiller(_config(dataset_from=str(tmp_path / "plain" / DATASET_FILE)), tmp_path / "b")
    cli = subprocess.run([sys.executable, "-m", "robot.cli", "distill", "--run-dir", str(tmp_path / "c"),
                          "--surround-weight", "-0.5"], capture_output=True, text=True)
    assert cli.returncode == 2 and "surround_weight must be >= 0" in cli.stderr and "Traceback" not in cli.stderr
