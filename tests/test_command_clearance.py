"""Per-command gaps to the remembered depth points (`policy.command_clearance`, `--command-clearance`)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch
from static4_scenes import cylinder_ahead_states

from policy.checkpoint import load_agent, save_policy
from policy.command_clearance import (
    BERTH_GROWTH_MPS,
    CAP_M,
    CELL_M,
    FLOOR_M,
    command_arcs,
    command_gaps,
    gap_table,
)
from policy.distill import DistillConfig, Distiller, grow_command_clearance
from policy.export import compare_with_torch, export_onnx
from policy.networks import ActionScaler, NetworkConfig, command_grid, obs_to_tensors
from policy.teacher import PrivilegedTeacher
from policy.trainer import TrainConfig, make_agent
from robot.platform import FOOTPRINT_RADIUS_M
from sim.env import CrowdNavEnv
from sim.layout import TARGET_BASE_RADIUS_M
from sim.observation import ObservationSpec

COMMANDS = ActionScaler().to_raw(command_grid(6, 13))


def _brute_force_gaps(points: np.ndarray, arcs: np.ndarray, times: np.ndarray, short: int) -> np.ndarray:
    """(N, 2) points -> (K, 2) gaps in metres, every arc sample against every point."""
    distance = np.linalg.norm(arcs[:, :, None, :] - points[None, None], axis=-1).min(-1)
    gap = distance - FOOTPRINT_RADIUS_M - BERTH_GROWTH_MPS * times
    return np.clip(np.stack((gap[:, :short].min(-1), gap.min(-1)), -1), FLOOR_M, CAP_M)


def _true_gaps(env: CrowdNavEnv, arcs: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(K,) each command's gap over the whole horizon to the true cylinders, target base and walls, with the
    same growing berth."""
    state = env.privileged_state()
    x, y, yaw = state["robot_pose"]
    c, s = np.cos(yaw), np.sin(yaw)
    world = np.stack((x + c * arcs[..., 0] - s * arcs[..., 1], y + s * arcs[..., 0] + c * arcs[..., 1]), -1)
    centres = np.vstack((state["obstacle_xy"], state["target_xy"][None]))
    radii = np.append(np.full(len(state["obstacle_xy"]), env.world.obstacle_radius), TARGET_BASE_RADIUS_M)
    nearest = (np.linalg.norm(world[:, :, None] - centres[None, None], axis=-1) - radii).min(-1)
    for x0, y0, x1, y1, _h in env.world.walls:
        dx = np.maximum(np.maximum(x0 - world[..., 0], world[..., 0] - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - world[..., 1], world[..., 1] - y1), 0.0)
        nearest = np.minimum(nearest, np.hypot(dx, dy))
    return np.clip((nearest - FOOTPRINT_RADIUS_M - BERTH_GROWTH_MPS * times).min(-1), FLOOR_M, CAP_M)


def _grown_student(seed: int = 3):
    student = make_agent(TrainConfig(algo="san-td3", seed=seed, ego_sectors=36, target_memory=True),
                         ObservationSpec(), action_grid=(6, 13), grid_without_stop=True)
    return student, *grow_command_clearance(student)


def test_the_arcs_are_the_teachers_rollouts() -> None:
    arcs, times = command_arcs(COMMANDS)
    teacher = PrivilegedTeacher(0.05, np.zeros((0, 5)))
    assert arcs.shape == (78, 8, 2) and times[-1] == pytest.approx(teacher.config.horizon_s)
    rollout = teacher._rollout(np.zeros(3))  # (K, T, 2) at the teacher's 0.1 s: every second sample is ours
    np.testing.assert_allclose(arcs.numpy(), rollout[:, 1::2], atol=2e-3)
    stop = int(np.flatnonzero((COMMANDS.abs().sum(-1) == 0).numpy())[0])
    np.testing.assert_allclose(arcs[stop].numpy(), 0.0)


def test_the_table_gives_what_every_point_against_every_arc_sample_gives() -> None:
    arcs, times = command_arcs(COMMANDS)
    table = gap_table(arcs, times)
    rng = np.random.default_rng(0)
    for _ in range(20):
        points = np.stack((rng.uniform(-0.5, 2.5, 12), rng.uniform(-1.5, 1.5, 12)), -1).astype(np.float32)
        present = rng.random(12) < 0.8
        got = command_gaps(torch.as_tensor(points)[None], torch.as_tensor(present, dtype=torch.float32)[None],
                           table).reshape(78, 2).numpy() * CAP_M
        want = _brute_force_gaps(points[present], arcs.numpy(), times.numpy(), short=3)
        # A point is read at its 4 cm cell's centre: at most half a diagonal off.
        assert np.abs(got - want).max() <= CELL_M * np.sqrt(0.5) + 1e-5
    nothing = command_gaps(torch.zeros(1, 4, 2), torch.zeros(1, 4), table)
    assert torch.all(nothing == 1.0), "absent points leave every command at the cap"
    far = command_gaps(torch.tensor([[[5.0, 0.0], [0.0, -3.0]]]), torch.ones(1, 2), table)
    assert torch.all(far == 1.0), "a point outside the table's area is out of every command's reach"


def test_the_gaps_from_real_frames_match_the_true_obstacles() -> None:
    """static4 frames with a cylinder ahead in view: the gaps read off the robot's own memory agree with
    the gaps to the true cylinders, and driving straight at it is worse than turning away."""
    torch.set_num_threads(1)
    _student, grown, _new = _grown_student()
    arcs, times = command_arcs(COMMANDS)
    straight = int(np.flatnonzero(((COMMANDS[:, 0] == COMMANDS[:, 0].max()) & (COMMANDS[:, 1] == 0)).numpy())[0])
    env = CrowdNavEnv(scenario="static4")
    checked = 0
    for obs, _local, _i in cylinder_ahead_states(env, max_distance_m=1.0, max_bearing_deg=15):
        with torch.no_grad():
            features = grown.encoder(obs_to_tensors(obs))[0, -grown.encoder.clearance_features:]
        gaps = features.reshape(78, 2).numpy() * CAP_M
        true = _true_gaps(env, arcs.numpy(), times.numpy())
        # The forward commands the cylinder ahead bounds: what else is near may be out of view.
        forward = ((COMMANDS[:, 0] >= 0.3) & (COMMANDS[:, 1].abs() <= 0.5)).numpy()
        near = forward & (true < 0.2)
        assert near.sum() >= 6 and near[straight]
        # A profile sector is its nearest depth at its centre column's bearing (up to 2 degrees off, 4 cm
        # at 1 m), so the memory errs a few cm on the near side, never far on the far one.
        error = gaps[near, 1] - true[near]
        assert np.median(np.abs(error)) < 0.06 and np.abs(error).max() < 0.1
        assert error.max() < CELL_M
        assert gaps[straight, 1] < gaps[:, 1].max() - 0.2, "turning away keeps more room"
        checked += 1
        if checked == 3:
            break
    assert checked == 3


def test_a_grown_student_acts_as_before_and_its_head_learns(tmp_path) -> None:
    torch.set_num_threads(1)
    student, grown, new = _grown_student()
    assert new == {"clearance_context.0.weight", "clearance_context.0.bias", "clearance_head.0.weight",
                   "clearance_head.0.bias", "clearance_head.2.weight", "clearance_head.2.bias"}
    assert grown.encoder.out_features == student.encoder.out_features + 78 * 2
    env = CrowdNavEnv(scenario="dynamic4")
    obs, _ = env.reset(seed=1)
    for _ in range(15):
        action = student.act(obs)
        np.testing.assert_array_equal(grown.act(obs), action)
        obs, _r, _t, _tr, _i = env.step(action)
    save_policy(tmp_path / "student.pt", "san-td3", student)
    config = DistillConfig(scenarios=("static4",), rounds=1, steps_per_round=60, updates_per_round=3, batch_size=16,
                           capacity=500, eval_episodes=1, eval_scenario="static4", num_threads=1, grid_actions=True,
                           grid_without_stop=True, ego_sectors=36, target_memory=True, depth_memory=True,
                           command_clearance=True, init_from=str(tmp_path / "student.pt"))
    distiller = Distiller(config, tmp_path / "run")
    assert {f"actor.{name}" for name in new} <= set(distiller.grown)
    head = distiller.agent.actor.clearance_head[-1].weight
    assert torch.all(head == 0)
    distiller.collect(60, beta=1.0)
    distiller.train(3)
    assert torch.any(head != 0), "the grown head is trained"
    save_policy(tmp_path / "grown.pt", "san-td3", distiller.agent)
    _algo, loaded = load_agent(tmp_path / "grown.pt")
    assert loaded.encoder.config.command_clearance
    np.testing.assert_array_equal(loaded.act(obs), distiller.agent.act(obs))
    # A student that reads the gaps cannot be continued without them.
    with pytest.raises(ValueError, match="continue it with --command-clearance"):
        Distiller(dataclasses.replace(config, command_clearance=False, init_from=str(tmp_path / "grown.pt")),
                  tmp_path / "run2")


def test_a_clearance_student_exports_and_agrees_with_torch(tmp_path) -> None:
    torch.set_num_threads(1)
    _student, grown, _new = _grown_student(seed=5)
    with torch.no_grad():  # spread the scores and wake the head, so a wrong gap or pick in the graph shows
        grown.actor.net[-1].weight.normal_(0.0, 1.0)
        grown.actor.clearance_head[-1].weight.normal_(0.0, 3.0)
    path = tmp_path / "clearance.pt"
    save_policy(path, "san-td3", grown)
    assert compare_with_torch(path, export_onnx(path, tmp_path / "clearance.onnx")) < 1e-4


def test_command_clearance_is_refused_where_it_has_nothing_to_read(tmp_path) -> None:
    with pytest.raises(ValueError, match="needs an action_grid"):
        NetworkConfig(command_clearance=True)
    with pytest.raises(ValueError, match="it needs grid_actions"):
        DistillConfig(command_clearance=True, ego_sectors=36, depth_memory=True)
    with pytest.raises(ValueError, match="it needs the depth memory"):
        DistillConfig(command_clearance=True, grid_actions=True)
    proc = subprocess.run([sys.executable, "-m", "robot.cli", "distill", "--command-clearance",
                           "--run-dir", str(tmp_path / "run")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "it needs grid_actions" in proc.stderr and "Traceback" not in proc.stderr
