"""Where the target was last seen, carried into the present robot frame (`sim.observation.TargetMemory`)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from robot.platform import CAMERA_FORWARD_M, CONTROL_PERIOD_S
from sim.detection_emulation import DETECTOR_CAMERA
from sim.layout import TARGET_BASE_RADIUS_M
from sim.observation import (
    DETECTOR_HFOV_DEG,
    SEARCH_WAYPOINT_M,
    TARGET_MEMORY_AGE_S,
    TARGET_MEMORY_SCALE_M,
    TargetMemory,
)


def test_a_sighting_places_the_target_by_its_depth_and_image_position() -> None:
    memory = TargetMemory()
    np.testing.assert_allclose(memory.features(), [0.0, SEARCH_WAYPOINT_M / TARGET_MEMORY_SCALE_M, 0.0, 0.0])
    memory.update(np.zeros(2), True, 0.0, 2.0)
    np.testing.assert_allclose(memory.xy, [2.0 + TARGET_BASE_RADIUS_M + CAMERA_FORWARD_M, 0.0])
    memory.update(np.zeros(2), True, 0.5, 2.0)  # right of the image centre: to the robot's right
    lateral = -0.5 * math.tan(math.radians(DETECTOR_HFOV_DEG) / 2.0) * 2.0
    assert memory.xy[1] < 0.0 and memory.xy[1] == pytest.approx(lateral * (1 + TARGET_BASE_RADIUS_M / math.hypot(2.0, lateral)))
    np.testing.assert_allclose(memory.features()[[0, 3]], [1.0, 0.0])
    assert memory.features()[1] == pytest.approx(memory.xy[0] / TARGET_MEMORY_SCALE_M)
    assert DETECTOR_CAMERA.hfov_deg == DETECTOR_HFOV_DEG, "the env's detector and the robot's builder agree"


def test_without_depth_or_detection_the_memory_is_carried_not_replaced() -> None:
    memory = TargetMemory()
    memory.update(np.zeros(2), True, 0.0, None)
    assert not memory.known, "a detection without depth gives no position"
    memory.update(np.zeros(2), True, 0.0, 1.0)
    start = memory.xy.copy()
    # 1 s straight at 0.5 m/s: the target comes 0.5 m nearer.
    for _ in range(10):
        memory.update(np.array([0.5, 0.0]), False, 0.0, None)
    np.testing.assert_allclose(memory.xy, start - [0.5, 0.0], atol=1e-9)
    # A quarter turn to the left on the spot: what was ahead is now on the right.
    steps = 10
    for _ in range(steps):
        memory.update(np.array([0.0, math.pi / 2 / (steps * CONTROL_PERIOD_S)]), False, 0.0, None)
    np.testing.assert_allclose(memory.xy, [0.0, -(start[0] - 0.5)], atol=1e-9)
    assert memory.features()[3] == pytest.approx(2.0 / TARGET_MEMORY_AGE_S)
    for _ in range(200):
        memory.update(np.zeros(2), False, 0.0, None)
    assert memory.features()[3] == 1.0, "the age is capped"
    memory.reset()
    assert not memory.known and memory.features()[0] == 0.0 and memory.features()[3] == 0.0


def test_before_the_first_sighting_it_carries_a_search_waypoint_and_the_time_searched() -> None:
    memory = TargetMemory()
    # Half a turn on the spot, then 1 s ahead at 0.5 m/s: the waypoint (7 m ahead at the start) is behind, 7.5 m.
    for _ in range(10):
        memory.update(np.array([0.0, math.pi]), False, 0.0, None)
    for _ in range(10):
        memory.update(np.array([0.5, 0.0]), False, 0.0, None)
    np.testing.assert_allclose(memory.search_xy, [-(SEARCH_WAYPOINT_M + 0.5), 0.0], atol=1e-9)
    np.testing.assert_allclose(memory.features(), [0.0, -(SEARCH_WAYPOINT_M + 0.5) / TARGET_MEMORY_SCALE_M, 0.0,
                                                   2.0 / TARGET_MEMORY_AGE_S], atol=1e-6)
    memory.update(np.zeros(2), True, 0.0, 2.0)
    assert memory.features()[0] == 1.0 and memory.features()[3] == 0.0, "a sighting replaces the search"
    memory.update(np.array([0.5, 0.0]), False, 0.0, None)
    assert memory.search_s == pytest.approx(2.1), "the search clock stops once the target was found"


def test_an_arc_is_carried_exactly() -> None:
    # A point at the robot's start, driven away from on a left arc: it ends where the unicycle says.
    memory = TargetMemory()
    memory.known, memory.xy = True, np.zeros(2)
    v, w, steps = 0.4, 0.8, 15
    for _ in range(steps):
        memory.update(np.array([v, w]), False, 0.0, None)
    t = steps * CONTROL_PERIOD_S
    pose = np.array([v / w * math.sin(w * t), v / w * (1 - math.cos(w * t)), w * t])
    c, s = math.cos(pose[2]), math.sin(pose[2])
    np.testing.assert_allclose(memory.xy, [-(c * pose[0] + s * pose[1]), s * pose[0] - c * pose[1]], atol=1e-9)


def relative_target(env) -> np.ndarray:
    x, y, yaw = env.world.robot_pose
    d = env.world.target_xy - np.array([x, y])
    return np.array([math.cos(yaw) * d[0] + math.sin(yaw) * d[1], -math.sin(yaw) * d[0] + math.cos(yaw) * d[1]])


def test_in_the_env_the_memory_knows_where_the_target_is() -> None:
    from policy.distill import teacher_for
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario="dynamic12")
    errors, carried = [], 0
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        teacher = teacher_for(env, True)
        while True:
            features = obs["target_memory"]
            if features[0]:
                errors.append(float(np.hypot(*(features[1:3] * TARGET_MEMORY_SCALE_M - relative_target(env)))))
                carried += int(features[3] > 0)
            obs, _, terminated, truncated, _ = env.step(teacher.act(env.privileged_state()))
            if terminated or truncated:
                break
    assert len(errors) > 50 and carried > 0
    assert np.median(errors) < 0.2, "sightings and dead reckoning put it where it is, within the detector's noise"


def test_a_student_grown_a_target_memory_acts_as_before_and_exports(tmp_path) -> None:
    import io

    import onnxruntime as ort

    from policy.distill import grow_depth_memory
    from policy.export import ExportedActor, actor_onnx, example_inputs, input_names
    from policy.trainer import TrainConfig, make_agent
    from sim.env import CrowdNavEnv

    env = CrowdNavEnv(scenario="dynamic8")
    agent = make_agent(TrainConfig(algo="san-td3", ego_sectors=36), env.spec_obs)
    grown = grow_depth_memory(agent, 36, target_memory=True)
    assert input_names(grown)[-1] == "target_memory"
    obs, _ = env.reset(seed=3)
    for _ in range(15):
        np.testing.assert_array_equal(agent.act(obs), grown.act(obs))
        obs, *_ = env.step(agent.act(obs))
    with torch.no_grad():
        grown.encoder.san.memory_out.weight.normal_(0.0, 0.3)
    remembered = {**obs, "target_memory": np.float32([1.0, 0.5, -0.2, 0.1])}
    assert not np.allclose(agent.act(remembered), grown.act(remembered)), "a grown branch reads the memory"
    buffer = io.BytesIO()
    actor_onnx("san-td3", grown, buffer)
    inputs = example_inputs(grown, 3)
    with torch.no_grad():
        expected = ExportedActor(grown.encoder, grown.actor, names=input_names(grown))(*inputs).numpy()
    session = ort.InferenceSession(buffer.getvalue(), providers=["CPUExecutionProvider"])
    got = session.run(["action"], {n: t.numpy() for n, t in zip(input_names(grown), inputs, strict=True)})[0]
    np.testing.assert_allclose(got, expected, atol=1e-4)


def test_distill_keeps_the_memory_and_grows_a_student_that_lacks_it(tmp_path) -> None:
    from policy.distill import DistillConfig, Distiller

    config = DistillConfig(scenarios=("static4",), rounds=1, steps_per_round=40, updates_per_round=2,
                           batch_size=8, capacity=200, eval_episodes=1, eval_scenario="static4", num_threads=1)
    Distiller(config, tmp_path / "plain").run()
    grown = Distiller(DistillConfig(**{**config.__dict__, "init_from": str(tmp_path / "plain" / "policy.pt"),
                                       "target_memory": True}), tmp_path / "grown")
    san = grown.agent.encoder.san
    assert san.config.target_memory and san.config.depth_bins
    fast = grown.optimizer.param_groups[1]["params"]
    assert any(p is san.memory_out.weight for p in fast) and not san.memory_out.weight.any()
    grown.collect(40, beta=1.0)
    batch = grown.data.sample(np.random.default_rng(0), 8)
    assert batch.obs["target_memory"].shape == (8, 4) and batch.obs["target_memory"][:, 0].any()
    assert grown.train(1) > 0.0
    fresh = Distiller(DistillConfig(**{**config.__dict__, "target_memory": True}), tmp_path / "fresh")
    assert fresh.agent.encoder.san.config.target_memory
