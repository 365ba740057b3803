"""The collision report: where the obstacle was, who closed on whom, when the camera last had it in view."""

from __future__ import annotations

import numpy as np
import pytest

from sim.collision_geometry import collision_breakdown, describe_collision, obstacles_in_view

FACING_X = np.array([0.0, 0.0, 0.0])


def test_an_obstacle_counts_as_in_view_where_any_part_of_it_is_inside_the_fov_and_range() -> None:
    ahead, beside, edge, far = [2.0, 0.0], [0.0, 1.0], [1.0, 0.75], [9.0, 0.0]
    # `edge` is 36.9 degrees off the axis, past the 34.7 degree half-FOV, but its 0.25 m radius reaches inside.
    seen = obstacles_in_view(FACING_X, np.array([ahead, beside, edge, far]), 0.25, 69.4, 8.0)
    assert seen.tolist() == [True, False, True, False]
    assert not obstacles_in_view(FACING_X, np.array([edge]), 0.01, 69.4, 8.0)[0]
    assert obstacles_in_view(np.array([0.0, 0.0, np.pi / 2]), np.array([beside]), 0.25, 69.4, 8.0)[0]


def test_a_walker_from_the_left_that_was_never_seen_is_reported_as_such() -> None:
    # The robot drives along x at 0.5 m/s; a walker 0.3 m to its left steps into it at 0.3 m/s; a far one stands.
    report = describe_collision(FACING_X, np.array([0.5, 0.0]), np.array([[0.0, 0.3], [3.0, 3.0]]),
                                np.array([[0.0, -0.3], [0.0, 0.0]]), np.array([np.inf, 0.0]))
    assert report.bearing_deg == pytest.approx(90.0)
    assert report.robot_closing_mps == pytest.approx(0.0, abs=1e-9)
    assert report.obstacle_closing_mps == pytest.approx(0.3)
    assert report.unseen_s is None
    behind = describe_collision(np.array([0.0, 0.0, np.pi]), np.array([-0.2, 0.0]), np.array([[0.3, -0.01]]),
                                np.array([[-0.1, 0.0]]), np.array([1.5]))
    assert abs(behind.bearing_deg) > 170.0 and behind.robot_closing_mps == pytest.approx(-0.2, abs=1e-3)
    assert behind.unseen_s == 1.5
    with pytest.raises(ValueError, match="no obstacles"):
        describe_collision(FACING_X, np.zeros(2), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))


def test_the_breakdown_counts_each_kind_of_collision() -> None:
    reports = [{"bearing_deg": b, "robot_closing_mps": rc, "obstacle_closing_mps": oc, "unseen_s": u}
               for b, rc, oc, u in [(10.0, 0.5, 0.0, 0.0), (-80.0, 0.1, 0.3, 0.4), (100.0, -0.1, 0.4, None),
                                    (60.0, 0.2, 0.1, 2.5)]]
    assert collision_breakdown(reports) == {
        "obstacle_collisions": 4, "in_view_at_contact": 1, "out_of_view_up_to_1s": 1,
        "out_of_view_over_1s_or_never": 2, "median_abs_bearing_deg": 70.0, "obstacle_closing_faster": 2}
    assert collision_breakdown([])["median_abs_bearing_deg"] is None


def test_a_real_episode_driven_into_a_standing_cylinder_reports_it_ahead_and_in_view() -> None:
    from policy.evaluation import EpisodeResult, summarise
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario="static4")
    for seed in range(40):
        env.reset(seed=seed)
        while True:
            _obs, _reward, terminated, truncated, info = env.step(np.array([0.4, 0.0], np.float32))
            if terminated or truncated:
                break
        if info["outcome"] == "collision_obstacle":
            break
    else:
        pytest.fail("no straight drive of 40 static4 layouts hit a cylinder")
    report = info["episode_stats"]["collision"]
    assert abs(report["bearing_deg"]) < 60.0, "driven into head on, or nearly"
    assert report["robot_closing_mps"] > 0.1 and report["obstacle_closing_mps"] == 0.0
    assert report["unseen_s"] == 0.0, "a cylinder the robot drives into stands in its view"
    summary = summarise([EpisodeResult(0, seed, info["outcome"], info["episode_stats"])], "static4", "straight", seed)
    assert summary["obstacle_collisions"] == [{"episode": 0, **report}]
    assert summary["collision_breakdown"]["in_view_at_contact"] == 1
    env.reset(seed=seed)
    assert env.episode_summary()["collision"] is None, "a new episode starts without one"
