"""The teacher's planner on the robot's own depth memory (`policy.memory_planner`, `teacher-memory`)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from static4_scenes import cylinder_ahead_states

from policy.evaluation import make_controller, run_episode
from policy.memory_planner import MemoryPlannerController, memory_obstacles, parse_memory_planner_spec
from sim.env import CrowdNavEnv


def test_the_memory_holds_the_cylinder_ahead_where_it_is() -> None:
    env = CrowdNavEnv(scenario="static4")
    for obs, local, i in cylinder_ahead_states(env, max_distance_m=1.0, max_bearing_deg=15):
        points, age, velocity = memory_obstacles(obs)
        assert len(points) == len(age) == len(velocity) and not velocity.any() and age.min() == 0.0 and age.max() <= 1.4 + 1e-9
        surface = np.hypot(*(points - local[i]).T) - env.world.obstacle_radius
        assert np.abs(surface).min() < 0.05, "a remembered point on the cylinder's surface"
        return
    pytest.fail("no static4 state with a cylinder ahead")


def test_the_memory_planner_reaches_the_target_and_plans_without_the_targets_base() -> None:
    env = CrowdNavEnv(scenario="static4")
    controller = make_controller("teacher-memory")
    assert isinstance(controller, MemoryPlannerController)
    outcomes = [run_episode(env, controller, i, seed=i).outcome for i in range(3)]
    assert outcomes.count("success") >= 2, outcomes
    obs, _ = env.reset(seed=0)
    controller.bind(env)
    for _ in range(5):
        obs, *_ = env.step(controller.act(obs))
    state = controller.plan_state(obs)
    target = env.privileged_state()["target_xy"]
    assert len(state["obstacle_xy"]) and np.hypot(*(state["obstacle_xy"] - target).T).min() > 0.08
    assert np.all(state["berth_m"] >= 0.0)


def test_its_options_are_read_and_bad_ones_refused(tmp_path) -> None:
    planner = parse_memory_planner_spec("teacher-memory:gap=0.25,steps=20,spread=0,track=1,predict=1,carve=1")
    assert (planner.steps, planner.spread, planner.planner.config.safety_gap_m) == (20, 0.0, 0.25)
    assert planner.track and planner.predict and planner.carve
    plain = parse_memory_planner_spec("teacher-memory")
    assert not plain.track and not plain.predict and not plain.carve
    for bad in ("teacher-memory:steps=0", "teacher-memory:steps=2.5", "teacher-memory:gap=0", "teacher-memory:fov=1",
                "teacher-memory:track=2", "teacher-memory:predict=1", "teacher-memory:carve=0.5"):
        with pytest.raises(ValueError):
            parse_memory_planner_spec(bad)
    proc = subprocess.run([sys.executable, "-m", "robot.cli", "eval", "--policy", "teacher-memory:steps=30",
                           "--episodes", "1"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "1 to the 20 frames" in proc.stderr and "Traceback" not in proc.stderr


def test_a_tracking_memory_plans_the_walkers_it_saw_as_moving_the_way_they_walk() -> None:
    """Standing still in dynamic4 (so dead reckoning is exact), the points near a walker the camera sees mostly
    get its direction of travel with `predict`; with `track` alone they are planned with no velocity."""
    env = CrowdNavEnv(scenario="dynamic4")
    tracking, plain = MemoryPlannerController(track=True, predict=True), MemoryPlannerController(track=True)
    agreement = []
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        tracking.bind(env)
        plain.bind(env)
        for _ in range(25):
            obs, _r, terminated, truncated, _info = env.step(np.zeros(2, np.float32))
            if terminated or truncated:
                break
            state, truth = tracking.plan_state(obs), env.privileged_state()
            assert not plain.plan_state(obs)["obstacle_vel"].any()
            for xy, vel in zip(truth["obstacle_xy"], truth["obstacle_vel"], strict=True):
                near = np.hypot(*(state["obstacle_xy"] - xy).T) < env.world.obstacle_radius + 0.1
                if near.sum() >= 2 and np.hypot(*vel) > 0.15:
                    given = state["obstacle_vel"][near].mean(axis=0)
                    agreement.append(float(given @ vel) / (np.hypot(*given) * np.hypot(*vel) + 1e-9))
    assert len(agreement) >= 10, "no walker seen near enough, long enough"
    agreement = np.array(agreement)
    # The blob tracker on 16 sectors is noisy (a blob pairs with a neighbour now and then, and a new one has no
    # velocity yet), but most walkers get their heading.
    assert (agreement > 0.5).mean() > 0.5 and (agreement > 0.5).sum() > 3 * (agreement < -0.5).sum(), agreement


def test_carving_leaves_out_the_past_places_of_crossing_cylinders_and_keeps_the_standing_ones() -> None:
    def carved_share(scenario: str) -> float:
        env = CrowdNavEnv(scenario=scenario)
        controller = make_controller("teacher-memory")
        kept = total = 0
        for seed in range(2):
            obs, _ = env.reset(seed=seed)
            controller.bind(env)
            controller.reset()
            for _ in range(30):
                obs, _reward, terminated, truncated, _info = env.step(controller.act(obs))
                if terminated or truncated:
                    break
                total += len(memory_obstacles(obs)[0])
                kept += len(memory_obstacles(obs, carve=True)[0])
        env.close()
        return 1.0 - kept / total

    standing, crossing = carved_share("static4"), carved_share("crossing8")
    assert 0.0 <= standing < 0.05, "a standing cylinder's points mostly stay"
    assert crossing > 2.0 * standing + 0.02, "a crossing cylinder leaves places the camera later reads past"
