"""Self-describing checkpoints: clear refusals; ONNX export agrees with torch."""

import dataclasses
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from policy.checkpoint import CheckpointError, load_agent, save_policy
from policy.export import compare_with_torch, export_onnx
from policy.networks import NetworkConfig
from policy.trainer import TrainConfig, make_agent
from sim.observation import ObservationSpec, observation_space


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    torch.set_num_threads(1)
    agent = make_agent(TrainConfig(algo="san-td3", seed=3), ObservationSpec())
    path = tmp_path_factory.mktemp("ckpt") / "policy.pt"
    save_policy(path, "san-td3", agent, {"note": "test"})
    return path, agent


def test_round_trip_gives_identical_actions(policy_file):
    path, agent = policy_file
    _algo, loaded = load_agent(path)
    obs = observation_space(ObservationSpec()).sample()
    np.testing.assert_array_equal(agent.act(obs), loaded.act(obs))


def test_mismatch_names_the_setting(policy_file):
    path, _ = policy_file
    other = dataclasses.replace(NetworkConfig.from_spec(ObservationSpec()), use_san=False)
    with pytest.raises(CheckpointError, match="use_san: checkpoint has True, expected False"):
        load_agent(path, expect_network=other)


def test_not_a_checkpoint_is_refused_by_name(tmp_path):
    bad = tmp_path / "weights.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match=f"policy {bad}: not a sanav checkpoint"):
        load_agent(bad)
    with pytest.raises(CheckpointError, match="no such file"):
        load_agent(tmp_path / "missing.pt")


def test_weights_that_do_not_fit_get_a_clear_message(policy_file, tmp_path):
    path, _ = policy_file
    data = torch.load(path, weights_only=False)
    data["weights"]["actor"] = {k: v[..., :1] for k, v in data["weights"]["actor"].items()}
    broken = tmp_path / "broken.pt"
    torch.save(data, broken)
    with pytest.raises(CheckpointError, match="weights of 'actor' do not fit"):
        load_agent(broken)


def test_onnx_export_matches_torch(policy_file, tmp_path):
    path, _ = policy_file
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        onnx_path = export_onnx(path, tmp_path / "actor.onnx")
    assert compare_with_torch(path, onnx_path) < 1e-4


def test_eval_cli_refuses_a_bad_policy_cleanly(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"junk")
    proc = subprocess.run([sys.executable, "-m", "robot.cli", "eval", "--policy", str(bad), "--episodes", "1"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "not a sanav checkpoint" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("ego_sectors", [0, 36])
def test_a_student_grown_a_depth_memory_acts_as_before_and_exports(tmp_path, ego_sectors: int):
    from policy.distill import grow_depth_memory
    from sim.env import CrowdNavEnv

    torch.set_num_threads(1)
    agent = make_agent(TrainConfig(algo="san-td3", seed=4), ObservationSpec())
    env = CrowdNavEnv(scenario="dynamic8")
    grown = grow_depth_memory(agent, ego_sectors)
    assert grown.encoder.san.config.depth_bins == 16 and grown.encoder.san.config.ego_sectors == ego_sectors
    obs, _ = env.reset(seed=2)
    for _ in range(25):
        action = agent.act(obs)
        np.testing.assert_allclose(grown.act(obs), action, atol=1e-6)
        obs, *_ = env.step(action)
    env.close()
    path = tmp_path / "grown.pt"
    save_policy(path, "san-td3", grown)
    _algo, loaded = load_agent(path, expect_network=grown.encoder.config)
    np.testing.assert_array_equal(loaded.act(obs), grown.act(obs))
    out = export_onnx(path, tmp_path / "grown.onnx")
    assert compare_with_torch(path, out) < 1e-4
    if ego_sectors:  # the grown branch starts silent; once trained, the exported actor must carry it too
        with torch.no_grad():
            grown.encoder.san.ego_out.weight.normal_(0.0, 0.5)
        changed = tmp_path / "trained.pt"
        save_policy(changed, "san-td3", grown)
        assert not np.allclose(grown.act(obs), loaded.act(obs), atol=1e-3)
        assert compare_with_torch(changed, export_onnx(changed, tmp_path / "trained.onnx")) < 1e-4


def test_a_checkpoint_from_before_the_depth_memory_still_fits(policy_file, tmp_path):
    path, agent = policy_file
    data = torch.load(path, weights_only=False)
    del data["config"]["network"]["san"]["depth_bins"]  # as every checkpoint written before it
    old = tmp_path / "old.pt"
    torch.save(data, old)
    _algo, loaded = load_agent(old, expect_network=agent.encoder.config)
    assert loaded.encoder.san.config.depth_bins == 0


def test_an_egocentric_student_saved_before_the_maps_side_was_mended_keeps_its_mirrored_map(tmp_path):
    # The shipped policy was trained on a map with each sector on the wrong side; loaded, it must still get
    # that map, while a new or newly grown egocentric memory gets the right one.
    from policy.distill import grow_depth_memory
    from sim.env import CrowdNavEnv

    torch.set_num_threads(1)
    fresh = make_agent(TrainConfig(algo="san-td3", seed=5, ego_sectors=36), ObservationSpec())
    assert not fresh.encoder.san.config.ego_mirrored
    assert not grow_depth_memory(make_agent(TrainConfig(algo="san-td3", seed=5), ObservationSpec()), 36) \
        .encoder.san.config.ego_mirrored
    with torch.no_grad():  # the branch must count, or both maps give one action
        fresh.encoder.san.ego_out.weight.normal_(0.0, 0.5)
    path = tmp_path / "new.pt"
    save_policy(path, "san-td3", fresh)
    data = torch.load(path, weights_only=False)
    assert data["config"]["network"]["san"]["ego_mirrored"] is False
    del data["config"]["network"]["san"]["ego_mirrored"]  # as every egocentric checkpoint written before it
    old = tmp_path / "old.pt"
    torch.save(data, old)
    _algo, new_loaded = load_agent(path)
    _algo, old_loaded = load_agent(old)
    assert old_loaded.encoder.san.config.ego_mirrored and not new_loaded.encoder.san.config.ego_mirrored
    env = CrowdNavEnv(scenario="static4")
    obs, _ = env.reset(seed=2)
    for _ in range(3):
        obs, *_ = env.step(np.array([0.2, 0.5], np.float32))
    env.close()
    np.testing.assert_array_equal(new_loaded.act(obs), fresh.act(obs))
    assert not np.allclose(old_loaded.act(obs), fresh.act(obs), atol=1e-4)
    save_policy(tmp_path / "again.pt", "san-td3", old_loaded)  # re-saved, it says so and stays mirrored
    assert load_agent(tmp_path / "again.pt")[1].encoder.san.config.ego_mirrored


def test_a_recency_map_student_exports_and_agrees_with_torch(tmp_path):
    torch.set_num_threads(1)
    agent = make_agent(TrainConfig(algo="san-td3", seed=6, ego_sectors=36, ego_steps=20, ego_recency=True),
                       ObservationSpec())
    with torch.no_grad():  # make the branch count, so a wrong map in the graph would show
        agent.encoder.san.ego_out.weight.normal_(0.0, 0.5)
    path = tmp_path / "recency.pt"
    save_policy(path, "san-td3", agent)
    assert compare_with_torch(path, export_onnx(path, tmp_path / "recency.onnx")) < 1e-4


def test_a_tracking_map_student_exports_and_agrees_with_torch(tmp_path):
    torch.set_num_threads(1)
    agent = make_agent(TrainConfig(algo="san-td3", seed=7, ego_sectors=36, ego_tracking=True), ObservationSpec())
    with torch.no_grad():  # make the branch count, so a wrong tracker in the graph would show
        agent.encoder.san.ego_out.weight.normal_(0.0, 0.5)
    path = tmp_path / "tracking.pt"
    save_policy(path, "san-td3", agent)
    assert compare_with_torch(path, export_onnx(path, tmp_path / "tracking.onnx")) < 1e-4


def test_a_carved_map_student_exports_and_agrees_with_torch(tmp_path):
    torch.set_num_threads(1)
    agent = make_agent(TrainConfig(algo="san-td3", seed=8, ego_sectors=36, ego_steps=10, ego_carve=True),
                       ObservationSpec())
    assert agent.encoder.san.config.ego_carve
    with torch.no_grad():  # make the branch count, so a wrong carving in the graph would show
        agent.encoder.san.ego_out.weight.normal_(0.0, 0.5)
    path = tmp_path / "carved.pt"
    save_policy(path, "san-td3", agent)
    assert load_agent(path)[1].encoder.san.config.ego_carve, "the setting travels with the checkpoint"
    assert compare_with_torch(path, export_onnx(path, tmp_path / "carved.onnx")) < 1e-4
