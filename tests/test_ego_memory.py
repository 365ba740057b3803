"""The egocentric memory: profile points carried into the present frame by the robot's own actions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from policy.ego_memory import EGO_SECTORS, egocentric_memory, sector_bearings
from robot.platform import CAMERA_FORWARD_M, CONTROL_PERIOD_S
from sim.observation import PROFILE_BINS, PROFILE_MAX_M

T = 20
CENTRE_LEFT = PROFILE_BINS // 2 - 1
"""The sector just left of the optical axis."""


def _histories(batch: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return torch.zeros(batch, T, PROFILE_BINS), torch.zeros(batch, T, 2), torch.ones(batch, T)


def _nearness(range_m: float) -> float:
    return 1.0 - range_m / PROFILE_MAX_M


def _sector_and_range(ego: torch.Tensor) -> tuple[int, float]:
    index = int(ego.argmax())
    return index, PROFILE_MAX_M * (1.0 - float(ego[index]))


def test_a_point_in_view_now_is_ahead_at_its_range() -> None:
    profiles, actions, valid = _histories()
    profiles[0, -1, CENTRE_LEFT] = _nearness(1.0)
    ego = egocentric_memory(profiles, actions, valid)[0]
    sector, range_m = _sector_and_range(ego)
    lateral = float(sector_bearings(PROFILE_BINS)[CENTRE_LEFT])
    assert sector == 0
    assert range_m == pytest.approx(math.hypot(1.0 + CAMERA_FORWARD_M, lateral), abs=1e-4)
    assert int((ego > 0).sum()) == 1, "one point, one sector"


def test_a_point_seen_before_a_drive_and_a_turn_is_where_it_now_stands() -> None:
    # Seen 1 m ahead, then 0.5 m forward, then a quarter turn left: it is now 0.55 m to the right.
    profiles, actions, valid = _histories()
    profiles[0, 9, CENTRE_LEFT] = _nearness(1.0)
    actions[0, 10:15, 0] = 1.0
    actions[0, 15:20, 1] = (math.pi / 2) / (5 * CONTROL_PERIOD_S)
    sector, range_m = _sector_and_range(egocentric_memory(profiles, actions, valid)[0])
    assert sector == 3 * EGO_SECTORS // 4, "to the right (270 degrees)"
    assert range_m == pytest.approx(0.55, abs=0.01)


def test_the_action_of_a_points_own_row_does_not_move_it() -> None:
    # Row k's action came before frame k: it moved the robot to where frame k was taken.
    profiles, actions, valid = _histories()
    profiles[0, -1, CENTRE_LEFT] = _nearness(1.0)
    actions[0, -1] = torch.tensor([0.5, 1.0])
    still, _ = _histories()[1:]
    assert torch.equal(egocentric_memory(profiles, actions, valid), egocentric_memory(profiles, still, valid))


def test_old_frames_padding_and_far_points_are_forgotten() -> None:
    profiles, actions, valid = _histories(3)
    profiles[0, T - 16, CENTRE_LEFT] = _nearness(1.0)  # 16 frames ago: beyond the 15 kept
    profiles[1, -2, CENTRE_LEFT] = _nearness(1.0)
    valid[1, -2] = 0.0  # a row from before the episode began
    # Seen 2.5 m ahead, then a half turn and 1 m driven away: over 3.5 m behind, beyond the map's 3 m.
    profiles[2, 5, CENTRE_LEFT] = _nearness(2.5)
    actions[2, 6:11, 1] = math.pi / (5 * CONTROL_PERIOD_S)
    actions[2, 11:16, 0] = 1.0 / (5 * CONTROL_PERIOD_S)
    assert torch.count_nonzero(egocentric_memory(profiles, actions, valid)) == 0
    profiles[2, 5, CENTRE_LEFT] = _nearness(1.5)  # the same path from 1.5 m: about 2.5 m behind, kept
    sector, range_m = _sector_and_range(egocentric_memory(profiles, actions, valid)[2])
    lateral = 1.5 * float(sector_bearings(PROFILE_BINS)[CENTRE_LEFT])
    assert sector == EGO_SECTORS // 2
    assert range_m == pytest.approx(math.hypot(1.5 + CAMERA_FORWARD_M + 1.0, lateral), abs=1e-3)


def test_the_nearest_point_of_a_direction_wins() -> None:
    profiles, actions, valid = _histories()
    profiles[0, -1, CENTRE_LEFT] = _nearness(1.5)
    profiles[0, -3, CENTRE_LEFT] = _nearness(0.7)
    _sector, range_m = _sector_and_range(egocentric_memory(profiles, actions, valid)[0])
    assert range_m == pytest.approx(math.hypot(0.7 + CAMERA_FORWARD_M, 0.7 * float(sector_bearings(PROFILE_BINS)[CENTRE_LEFT])), abs=1e-4)


def test_the_map_of_an_env_episode_matches_its_profiles_geometry() -> None:
    # Real frames: every map point of a still robot lies within the camera's view.
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario="static4")
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        obs, *_ = env.step(np.array([0.0, 0.0], np.float32))
    env.close()
    ego = egocentric_memory(torch.as_tensor(obs["depth_history"])[None], torch.as_tensor(obs["action_history"])[None],
                            torch.as_tensor(obs["history_mask"])[None])[0]
    half_view = math.degrees(math.atan(float(sector_bearings(PROFILE_BINS)[0]))) + 360 / EGO_SECTORS
    directions = torch.nonzero(ego).flatten().tolist()
    for sector in directions:
        bearing = (sector * 360 / EGO_SECTORS + 180) % 360 - 180
        assert abs(bearing) <= half_view


def test_the_recency_map_says_which_end_of_a_moving_obstacles_trail_is_now() -> None:
    # A point sweeping right to left across the view, one sector a frame, the robot still: the nearness
    # map is one flat trail; the recency rises along it to 1 where the point is now.
    profiles, actions, valid = _histories()
    for age, column in enumerate(range(PROFILE_BINS)):  # column 0 is the leftmost sector
        profiles[0, T - 1 - age, column] = _nearness(1.0)
    plain = egocentric_memory(profiles, actions, valid)
    both = egocentric_memory(profiles, actions, valid, recency=True)
    nearness, recency = both[0, :EGO_SECTORS], both[0, EGO_SECTORS:]
    assert torch.equal(nearness, plain[0]), "the first half is the plain map"
    assert torch.equal(recency > 0, nearness > 0), "a direction has a recency exactly where something was seen"
    trail = sorted(torch.nonzero(recency).flatten().tolist(), key=lambda s: (s * 360 / EGO_SECTORS + 180) % 360 - 180)
    assert len(trail) >= 3
    scores = [float(recency[s]) for s in trail]  # from right to left
    assert scores == sorted(scores), "older to the right, newer to the left"
    assert scores[-1] == pytest.approx(1.0) and scores[0] < 1.0
    sector_now, _ = _sector_and_range(recency)
    assert (sector_now * 360 / EGO_SECTORS + 180) % 360 - 180 > 0, "it is now on the left"


def test_the_recency_of_the_oldest_remembered_frame_is_one_over_steps_and_older_frames_are_gone() -> None:
    profiles, actions, valid = _histories()
    profiles[0, T - 20, CENTRE_LEFT] = _nearness(1.0)
    assert torch.count_nonzero(egocentric_memory(profiles, actions, valid, recency=True)) == 0, "15 frames kept"
    recency = egocentric_memory(profiles, actions, valid, steps=20, recency=True)[0, EGO_SECTORS:]
    assert float(recency.max()) == pytest.approx(1.0 / 20)


@pytest.mark.parametrize("seed", [2, 8])
def test_an_obstacle_beside_the_axis_is_mapped_on_its_own_side(seed: int) -> None:
    # Real frames, the robot still: static4 seed 2 has an obstacle 27 degrees left, seed 8 one 19 degrees
    # right. The map's direction of the obstacle holds its near surface; the map the shipped policy was
    # trained on (mirrored) puts it on the other side, where nothing as near stands.
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario="static4")
    obs, _ = env.reset(seed=seed)
    for _ in range(3):
        obs, *_ = env.step(np.array([0.0, 0.0], np.float32))
    state = env.privileged_state()
    radius = env.scenario.obstacles.radius_m
    env.close()
    x, y, yaw = state["robot_pose"]
    offsets = state["obstacle_xy"] - np.array([x, y])
    forward = offsets @ np.array([math.cos(yaw), math.sin(yaw)])
    left = offsets @ np.array([-math.sin(yaw), math.cos(yaw)])
    bearing = np.degrees(np.arctan2(left, forward))
    distance = np.hypot(forward, left)
    index = int(np.argmin(np.where((np.abs(bearing) > 10) & (np.abs(bearing) < 30), distance, np.inf)))
    sector = round(float(bearing[index]) / (360 / EGO_SECTORS)) % EGO_SECTORS
    histories = [torch.as_tensor(obs[k])[None] for k in ("depth_history", "action_history", "history_mask")]
    surface = _nearness(float(distance[index]) - radius)
    assert float(egocentric_memory(*histories)[0, sector]) == pytest.approx(surface, abs=0.05)
    assert float(egocentric_memory(*histories, mirrored=True)[0, sector]) < surface - 0.1


def test_a_place_a_later_frame_saw_through_is_carved_and_a_standing_or_hidden_one_is_not() -> None:
    from policy.ego_memory import seen_through

    profiles, actions, valid = _histories()
    standing, walker, hidden = 3, CENTRE_LEFT, 12
    profiles[0, :, standing] = _nearness(1.0)  # there in every frame
    profiles[0, -15, walker] = _nearness(1.5)  # seen once, then the camera reads past it: 3 m and more
    profiles[0, -15, hidden] = _nearness(2.0)  # seen once, then something nearer stands in front of it
    profiles[0, -14:, hidden] = _nearness(1.0)
    carved = seen_through(profiles, actions, valid, steps=15)[0]
    assert carved[0, walker] == 1.0
    assert carved[0, standing] == 0.0 and carved[:, standing].sum() == 0.0
    assert carved[0, hidden] == 0.0, "a nearer reading says nothing of what stands behind it"
    assert carved[-1].sum() == 0.0, "the present frame has no later frame to contradict it"


def test_carving_a_driving_robots_memory_follows_its_dead_reckoning() -> None:
    from policy.ego_memory import seen_through

    # A cylinder 2 m straight ahead while the robot drives 0.4 m towards it over 15 frames: each frame reads it
    # nearer by what the robot drove, which confirms it. Had the last frame read 2 m again, its old range, the
    # camera would have seen past where it stood.
    profiles, actions, valid = _histories()
    actions[0, :, 0] = 0.4 / (14 * CONTROL_PERIOD_S)
    for k in range(15):
        profiles[0, T - 15 + k, CENTRE_LEFT] = _nearness(2.0 - 0.4 * k / 14)
    assert seen_through(profiles, actions, valid, steps=15)[0, :, CENTRE_LEFT].sum() == 0.0
    profiles[0, -1, CENTRE_LEFT] = _nearness(2.0)
    assert seen_through(profiles, actions, valid, steps=15)[0, 0, CENTRE_LEFT] == 1.0


def test_a_carved_map_forgets_a_walkers_old_places_and_keeps_a_standing_obstacle() -> None:
    profiles, actions, valid = _histories()
    profiles[0, :, 3] = _nearness(1.0)  # standing, in every frame
    for k in range(6):  # a walker the camera followed across three sectors, then nothing there within 3 m
        profiles[0, T - 15 + k, 12 - k // 2] = _nearness(0.8)
    plain = egocentric_memory(profiles, actions, valid)[0]
    carved = egocentric_memory(profiles, actions, valid, carve=True)[0]
    standing = egocentric_memory(_only(profiles, [3]), actions, valid)[0] > 0
    trail = (egocentric_memory(_only(profiles, [10, 11, 12]), actions, valid)[0] > 0) & ~standing
    assert torch.equal(carved[standing], plain[standing])
    assert float(plain[trail].max()) > 0.0 and float(carved[trail].max()) == 0.0, "later frames read past it"
    with pytest.raises(ValueError, match="mirrored"):
        egocentric_memory(profiles, actions, valid, carve=True, mirrored=True)


def _only(profiles: torch.Tensor, sectors: list[int]) -> torch.Tensor:
    kept = torch.zeros_like(profiles)
    kept[..., sectors] = profiles[..., sectors]
    return kept


def test_carving_puts_points_into_the_sectors_of_the_camera_whose_bearings_it_was_given() -> None:
    from policy.ego_memory import remembered_points

    # A narrower camera than the D435's: its sector 1 is at a bearing the D435's profile has in another sector
    # (carving that took every camera for the D435 kept this point). Frame 0 saw a point there at 1.5 m; every later frame reads 1 m except in sectors 1 and 2, the two whose
    # centres bracket that bearing, where it reads nothing within 3 m: the point was seen past.
    narrow = sector_bearings(PROFILE_BINS, hfov_deg=60.0)
    profiles, actions, valid = _histories()
    profiles[0, -15:] = _nearness(1.0)
    profiles[0, -14:, 1:3] = 0.0
    profiles[0, -15, 1] = _nearness(1.5)
    seen = remembered_points(profiles, actions, valid, steps=15, tan_bearing=narrow, carve=True)[3][0]
    assert seen[0, 1] == 0.0, "read past in the sectors of its own camera"
    assert seen[0, 5] == 1.0 and seen[1:, 5].sum() == 14.0, "a place read at 1 m in every frame stands"
