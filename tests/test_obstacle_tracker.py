"""The obstacle tracker: blobs of the depth profiles paired frame to frame carry remembered obstacles forward."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from policy.ego_memory import (
    EGO_SECTORS,
    EGO_STEPS,
    egocentric_memory,
    frame_poses,
    remembered_points,
    sector_width_rad,
)
from policy.obstacle_tracker import blob_membership, track_forward
from policy.trainer import TrainConfig, make_agent
from robot.platform import CAMERA_FORWARD_M, CONTROL_PERIOD_S, AccelerationLimits
from sim.d435 import D435Config
from sim.env import CrowdNavEnv
from sim.observation import PROFILE_BINS, PROFILE_MAX_M, ObservationSpec

T = 20


def _profile_of(points_xy: list[tuple[float, float]], radius_m: float = 0.05) -> np.ndarray:
    """The 16-sector nearness profile a standing robot sees of cylinders at `points_xy` (robot frame).

    Each cylinder is sampled across its visible width, so a near one covers the sectors it spans."""
    profile = np.zeros(PROFILE_BINS, np.float32)
    focal = 40.0 / math.tan(math.radians(D435Config().hfov_deg) / 2.0)
    for x, y in points_xy:
        for offset in np.linspace(-radius_m, radius_m, 9):
            depth = x - CAMERA_FORWARD_M - radius_m * 0.5
            column = 40.0 - (y + offset) / depth * focal
            if 0.0 < depth < PROFILE_MAX_M and 0.0 <= column < 80.0:
                sector = int(column // (80 // PROFILE_BINS))
                profile[sector] = max(profile[sector], 1.0 - depth / PROFILE_MAX_M)
    return profile


def _walker(velocity: tuple[float, float], start: tuple[float, float], frames: int = T) -> torch.Tensor:
    """(1, frames, bins) profiles of one cylinder walking at `velocity` past a robot that stands still."""
    step_x, step_y = velocity[0] * CONTROL_PERIOD_S, velocity[1] * CONTROL_PERIOD_S
    rows = [_profile_of([(start[0] + step_x * k, start[1] + step_y * k)]) for k in range(frames)]
    return torch.as_tensor(np.stack(rows))[None]


def test_a_run_of_close_sectors_is_one_blob_and_a_range_jump_starts_another() -> None:
    range_m = torch.tensor([[1.0, 1.05, 1.1, 2.0, 2.0, 0.0, 1.0]])
    seen = torch.tensor([[1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0]])
    member = blob_membership(range_m, seen)
    assert member.argmax(-1).tolist() == [[0, 0, 0, 1, 1, 0, 2]]
    assert member[0, 5].sum() == 0, "an unseen sector is in no blob"


def test_a_crossing_cylinder_gets_its_velocity_and_its_old_points_go_forward() -> None:
    velocity = (0.0, -0.4)  # 1.5 m ahead, crossing from left to right
    profiles = _walker(velocity, (1.5, 0.4))
    actions, valid = torch.zeros(1, T, 2), torch.ones(1, T)
    x, y, range_m, seen = remembered_points(profiles, actions, valid, accel=AccelerationLimits())
    moved_x, moved_y, point_velocity = track_forward(x, y, range_m, seen, CONTROL_PERIOD_S,
                                                     sector_width_rad(PROFILE_BINS))
    mask = seen[0] > 0
    estimated = point_velocity[0][mask].mean(dim=0)
    assert float(estimated[1]) == pytest.approx(velocity[1], abs=0.1)
    assert abs(float(estimated[0])) < 0.1
    now_y = 0.4 + velocity[1] * (T - 1) * CONTROL_PERIOD_S
    # The oldest remembered frame (1.4 s ago) saw it 0.56 m to the left of where it is now; carried forward by
    # a velocity measured through 4.3 degree sectors (0.11 m steps at 1.5 m), it lands within 0.4 of that.
    oldest = seen[0, 0] > 0
    left_behind = float((y[0, 0][oldest] - now_y).abs().min())
    assert left_behind > 0.5
    assert float((moved_y[0, 0][oldest] - now_y).abs().min()) < 0.4 * left_behind
    # The present frame's points are where they were seen: they have no age.
    assert torch.equal(moved_y[0, -1], y[0, -1])


def test_a_wall_across_the_view_stands_still_while_the_robot_drives() -> None:
    # A wall 2.5 m ahead fills every sector; the robot drives at it for two seconds.
    actions, valid = torch.zeros(1, T, 2), torch.ones(1, T)
    actions[0, :, 0] = 0.3
    theta, pos_x, _pos_y = frame_poses(actions, valid, accel=AccelerationLimits())
    depth = 2.5 - CAMERA_FORWARD_M - pos_x[0]
    profiles = (1.0 - depth / PROFILE_MAX_M)[None, :, None].repeat(1, 1, PROFILE_BINS)
    x, y, range_m, seen = remembered_points(profiles, actions, valid, accel=AccelerationLimits())
    _mx, _my, point_velocity = track_forward(x, y, range_m, seen, CONTROL_PERIOD_S, sector_width_rad(PROFILE_BINS))
    assert torch.count_nonzero(point_velocity) == 0, "wider than a walker: it does not move"
    assert torch.equal(theta, torch.zeros_like(theta))


def test_dead_reckoning_under_the_acceleration_limits_follows_a_ramp_from_rest() -> None:
    actions, valid = torch.zeros(1, T, 2), torch.zeros(1, T)
    valid[0, 10:] = 1.0
    actions[0, 10:, 0] = 0.55  # from rest: 1.5 m/s^2 reaches 0.55 m/s after 0.37 s
    _theta, x_limited, _ = frame_poses(actions, valid, accel=AccelerationLimits())
    _theta, x_instant, _ = frame_poses(actions, valid)
    # Row 10's command moved the robot from frame 9 (at rest) to frame 10: ten periods of motion by frame 19.
    time_s = 10 * CONTROL_PERIOD_S
    ramp_s = 0.55 / 1.5
    expected = 0.55 * (time_s - ramp_s) + 0.5 * 0.55 * ramp_s - 0.5 * 1.5 * CONTROL_PERIOD_S**2
    assert float(x_limited[0, -1] - x_limited[0, 10]) == pytest.approx(expected, abs=0.005)
    assert float(x_instant[0, -1] - x_instant[0, 10]) == pytest.approx(0.55 * 9 * CONTROL_PERIOD_S, abs=1e-4)


def test_a_tracking_map_is_the_plain_map_then_the_carried_one() -> None:
    profiles = _walker((0.0, -0.4), (1.5, 0.4))
    actions, valid = torch.zeros(1, T, 2), torch.ones(1, T)
    both = egocentric_memory(profiles, actions, valid, tracking=True)
    assert both.shape == (1, 2 * EGO_SECTORS)
    # Standing still, the dead reckoning is the same with or without the limits: the first half is the plain map.
    assert torch.equal(both[:, :EGO_SECTORS], egocentric_memory(profiles, actions, valid))
    plain_sectors = set(torch.nonzero(both[0, :EGO_SECTORS]).flatten().tolist())
    carried_sectors = set(torch.nonzero(both[0, EGO_SECTORS:]).flatten().tolist())
    # Now at (1.5, -0.36): 13.5 degrees to the right, sector 35; the plain trail reaches back to the left.
    present = round(math.degrees(math.atan2(0.4 - 0.4 * (T - 1) * CONTROL_PERIOD_S, 1.5)) / 10.0) % EGO_SECTORS
    around_present = {(present + k) % EGO_SECTORS for k in (-1, 0, 1)}
    assert carried_sectors <= around_present, "the trail collapses onto where the walker is now"
    assert plain_sectors - around_present, "the plain map still holds where it was"


def test_on_the_simulator_static_cylinders_get_little_velocity_while_the_robot_drives_and_turns() -> None:
    env = CrowdNavEnv(scenario="static4")
    obs, _ = env.reset(seed=3)
    speeds = []
    for step in range(40):
        action = np.array([0.4, 0.8 if (step // 10) % 2 else -0.8], np.float32)
        obs, _reward, terminated, truncated, _info = env.step(action)
        if terminated or truncated:
            break
        batch = [torch.as_tensor(obs[key])[None] for key in ("depth_history", "action_history", "history_mask")]
        x, y, range_m, seen = remembered_points(*batch, accel=AccelerationLimits())
        _mx, _my, velocity = track_forward(x, y, range_m, seen, CONTROL_PERIOD_S, sector_width_rad(PROFILE_BINS))
        moving = seen[0, -1] > 0
        speeds.extend(torch.linalg.vector_norm(velocity[0, -1][moving], dim=-1).tolist())
    env.close()
    assert len(speeds) > 20, "the robot saw something"
    assert float(np.median(speeds)) < 0.15, "a standing cylinder is nearly still in the tracker's eyes"


def test_a_student_with_a_tracking_map_reads_both_maps() -> None:
    agent = make_agent(TrainConfig(algo="san-td3", seed=3, ego_sectors=36, ego_tracking=True), ObservationSpec())
    assert agent.encoder.san.ego_embed[0].in_features == 2 * EGO_SECTORS


@pytest.mark.parametrize("steps", [1, 4, 5, 7, EGO_STEPS, T])
def test_every_memory_length_tracks(steps: int) -> None:
    # Fewer than twice the pairing lag of frames leaves some of the oldest frames with no pair: they stay put.
    profiles = _walker((0.0, -0.4), (1.5, 0.4))
    actions, valid = torch.zeros(1, T, 2), torch.ones(1, T)
    both = egocentric_memory(profiles, actions, valid, steps=steps, tracking=True)
    assert both.shape == (1, 2 * EGO_SECTORS) and bool(torch.isfinite(both).all())


def test_a_window_that_starts_mid_episode_runs_at_its_first_command() -> None:
    actions, valid = torch.full((1, T, 2), 0.5), torch.ones(1, T)
    actions[..., 1] = 0.0
    _theta, x_limited, _ = frame_poses(actions, valid, accel=AccelerationLimits())
    _theta, x_instant, _ = frame_poses(actions, valid)
    assert torch.allclose(x_limited, x_instant), "a steady drive: no ramp at the window's start"


def test_the_memory_bench_scores_both_maps_against_the_simulator() -> None:
    from policy.memory_bench import bench_memory

    result = bench_memory("crossing8", episodes=2, seed=0, policy="scripted")
    for name in ("plain", "tracked"):
        row = result[name]
        for key in ("within_0.15_m", "within_0.3_m", "ghost_share"):
            assert 0.0 <= row[key] <= 1.0 or math.isnan(row[key])
    assert result["tracker velocity"]["points"] > 0
    assert result["tracker velocity"]["median_true_speed_mps"] > 0.1, "crossing8's cylinders walk"
