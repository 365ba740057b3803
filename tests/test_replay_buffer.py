"""Replay buffer: n-step returns, episode boundaries, timeouts vs terminals, rebuilt history windows,
depth quantisation, save/load, augmentation, speed."""

from __future__ import annotations

import time

import numpy as np
import pytest

from policy.replay_buffer import ReplayBuffer, dequantise_depth, quantise_depth
from sim.observation import PROFILE_BINS, TARGET_MEMORY_FEATURES, ObservationSpec, depth_profile

SPEC = ObservationSpec()
H = SPEC.history_len


class FakeEnvStream:
    """Observations built the way the env builds them: sliding windows over this episode, zero-padded.

    Row i of step t's histories is (target row of step t-19+i, the action taken just before it); rows
    before the episode's first step are zeros with mask 0. target[3] and target[4] tag the episode and the
    step, so a test can tell which observation came back.
    """

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.episode = -1

    def reset(self) -> dict[str, np.ndarray]:
        self.episode += 1
        self.step_index = 0
        self.target_rows: list[np.ndarray] = []
        self.action_rows: list[np.ndarray] = []
        self.profile_rows: list[np.ndarray] = []
        self.last_action = np.zeros(2, np.float32)
        return self._observe()

    def step(self, action: np.ndarray) -> dict[str, np.ndarray]:
        self.step_index += 1
        self.last_action = np.asarray(action, np.float32)
        return self._observe()

    def _observe(self) -> dict[str, np.ndarray]:
        target = self.rng.uniform(0, 1, 7).astype(np.float32)
        target[3] = self.episode / 1000.0
        target[4] = self.step_index / 1000.0
        self.target_rows.append(
            np.array([target[1] * 2 - 1, target[2] * 2 - 1, float(target[0] > 0.5)], np.float32)
        )
        self.action_rows.append(self.last_action.copy())
        target_history = np.zeros((H, 3), np.float32)
        action_history = np.zeros((H, 2), np.float32)
        mask = np.zeros(H, np.float32)
        n = min(len(self.target_rows), H)
        target_history[H - n :] = self.target_rows[-n:]
        action_history[H - n :] = self.action_rows[-n:]
        mask[H - n :] = 1.0
        depth = self.rng.uniform(0.2, SPEC.depth_max_m, (SPEC.depth_height, SPEC.depth_width)).astype(
            np.float32
        )
        depth[self.rng.random(depth.shape) < 0.1] = 0.0
        self.profile_rows.append(depth_profile(depth))
        depth_history = np.zeros((H, PROFILE_BINS), np.float32)
        depth_history[H - n :] = self.profile_rows[-n:]
        return {
            "depth": depth,
            "target": target,
            "target_history": target_history,
            "action_history": action_history,
            "history_mask": mask,
            "depth_history": depth_history,
            "target_memory": self.rng.uniform(-1, 1, TARGET_MEMORY_FEATURES).astype(np.float32),
        }


def tag(obs: dict[str, np.ndarray], i: int = 0) -> tuple[int, int]:
    """(episode, step) of the i-th observation of a batch."""
    return round(float(obs["target"][i, 3]) * 1000), round(float(obs["target"][i, 4]) * 1000)


def run_episodes(
    buffer: ReplayBuffer,
    lengths: list[int],
    ends: list[str],
    n_envs: int = 1,
    seed: int = 0,
) -> tuple[dict[tuple[int, int, int], dict[str, np.ndarray]], dict[tuple[int, int, int], float]]:
    """Feed episodes to the buffer, env by env interleaved; returns every obs and reward by (env, ep, step)."""
    rng = np.random.default_rng(seed)
    streams = [FakeEnvStream(np.random.default_rng(seed + 1 + e)) for e in range(n_envs)]
    records: dict[tuple[int, int, int], dict[str, np.ndarray]] = {}
    rewards: dict[tuple[int, int, int], float] = {}
    plans = [[(length, end) for length, end in zip(lengths, ends, strict=True)] for _ in range(n_envs)]
    state = [None] * n_envs  # (obs, steps_left, end) per env
    while any(plans) or any(s is not None for s in state):
        for e in range(n_envs):
            if state[e] is None:
                if not plans[e]:
                    continue
                length, end = plans[e].pop(0)
                obs = streams[e].reset()
                records[(e, streams[e].episode, 0)] = obs
                state[e] = (obs, length, end)
            obs, left, end = state[e]
            action = rng.uniform([0.0, -1.5], [0.55, 1.5]).astype(np.float32)
            next_obs = streams[e].step(action)
            key = (e, streams[e].episode, streams[e].step_index)
            records[key] = next_obs
            reward = float(rng.normal())
            rewards[(e, streams[e].episode, streams[e].step_index - 1)] = reward
            last = left == 1
            buffer.add(
                obs,
                action,
                reward,
                last and end == "terminated",
                last and end == "truncated",
                next_obs,
                env_id=e,
            )
            if last and end == "open":
                buffer.end_episode(e)
            state[e] = None if last else (next_obs, left - 1, end)
    return records, rewards


def assert_obs_matches(batch_obs: dict[str, np.ndarray], i: int, expected: dict[str, np.ndarray]) -> None:
    np.testing.assert_array_equal(batch_obs["target"][i], expected["target"])
    np.testing.assert_array_equal(batch_obs["target_history"][i], expected["target_history"])
    np.testing.assert_array_equal(batch_obs["action_history"][i], expected["action_history"])
    np.testing.assert_array_equal(batch_obs["history_mask"][i], expected["history_mask"])
    np.testing.assert_array_equal(batch_obs["depth_history"][i], expected["depth_history"])
    np.testing.assert_array_equal(batch_obs["target_memory"][i], expected["target_memory"])
    np.testing.assert_array_equal(batch_obs["depth"][i], quantise_depth(expected["depth"], SPEC.depth_max_m))


@pytest.mark.parametrize("end", ["terminated", "truncated"])
def test_n_step_sums_and_discount_by_hand(end: str) -> None:
    gamma = 0.9
    buffer = ReplayBuffer(100, SPEC, n_step=3, gamma=gamma)
    _, rewards = run_episodes(buffer, [5], [end])
    r = [rewards[(0, 0, t)] for t in range(5)]
    batch = buffer.gather(np.arange(5), np.zeros(5, np.int64))
    bootstraps = end == "truncated"
    expected_reward = [
        r[0] + gamma * r[1] + gamma**2 * r[2],
        r[1] + gamma * r[2] + gamma**2 * r[3],
        r[2] + gamma * r[3] + gamma**2 * r[4],
        r[3] + gamma * r[4],
        r[4],
    ]
    expected_steps = [3, 3, 3, 2, 1]
    expected_discount = [gamma**3, gamma**3, gamma**3 * bootstraps, gamma**2 * bootstraps, gamma * bootstraps]
    np.testing.assert_allclose(batch["reward"], expected_reward, rtol=1e-6)
    np.testing.assert_array_equal(batch["n_steps"], expected_steps)
    np.testing.assert_allclose(batch["discount"], expected_discount, rtol=1e-6)
    assert [tag(batch["next_obs"], i) for i in range(5)] == [(0, 3), (0, 4), (0, 5), (0, 5), (0, 5)]
    assert list(batch["terminated"]) == [
        False,
        False,
        end == "terminated",
        end == "terminated",
        end == "terminated",
    ]


def test_timeout_bootstraps_terminal_does_not() -> None:
    buffer = ReplayBuffer(100, SPEC, n_step=1, gamma=0.99)
    run_episodes(buffer, [2, 2], ["truncated", "terminated"])
    slots, envs = buffer.valid_slots()
    batch = buffer.gather(slots, envs)
    by_tag = {tag(batch["obs"], i): float(batch["discount"][i]) for i in range(len(slots))}
    assert by_tag == pytest.approx({(0, 0): 0.99, (0, 1): 0.99, (1, 0): 0.99, (1, 1): 0.0})


def test_never_crosses_an_episode_boundary_and_windows_match_the_env() -> None:
    rng = np.random.default_rng(3)
    lengths = [int(n) for n in rng.integers(1, 30, 25)]
    ends = [str(e) for e in rng.choice(["terminated", "truncated", "open"], 25)]
    buffer = ReplayBuffer(4000, SPEC, n_envs=2, n_step=3, gamma=0.95)
    records, rewards = run_episodes(buffer, lengths, ends, n_envs=2)
    slots, envs = buffer.valid_slots()
    assert len(slots) == 2 * sum(lengths)  # every step is a sampleable transition, stored once
    batch = buffer.gather(slots, envs)
    for i, env in enumerate(envs):
        episode, step = tag(batch["obs"], i)
        next_episode, next_step = tag(batch["next_obs"], i)
        k = int(batch["n_steps"][i])
        length, end = lengths[episode], ends[episode]
        assert next_episode == episode
        assert next_step == step + k
        assert k == min(3, length - step)
        expected_reward = sum(0.95**j * rewards[(env, episode, step + j)] for j in range(k))
        assert batch["reward"][i] == pytest.approx(expected_reward, rel=1e-5, abs=1e-6)
        ends_here = step + k == length and end == "terminated"
        assert batch["discount"][i] == pytest.approx(0.0 if ends_here else 0.95**k)
        assert_obs_matches(batch["obs"], i, records[(env, episode, step)])
        assert_obs_matches(batch["next_obs"], i, records[(env, episode, next_step)])


def test_an_ongoing_episode_bootstraps_from_its_newest_step() -> None:
    buffer = ReplayBuffer(100, SPEC, n_step=3, gamma=0.9)
    stream = FakeEnvStream(np.random.default_rng(0))
    obs = stream.reset()
    for _ in range(4):
        next_obs = stream.step(np.zeros(2, np.float32))
        buffer.add(obs, np.zeros(2, np.float32), 1.0, False, False, next_obs)
        obs = next_obs
    batch = buffer.gather(*buffer.valid_slots())
    np.testing.assert_array_equal(batch["n_steps"], [3, 3, 2, 1])
    np.testing.assert_allclose(batch["discount"], [0.9**3, 0.9**3, 0.9**2, 0.9], rtol=1e-6)
    assert tag(batch["next_obs"], 3) == (0, 4)


def test_ring_wraparound_never_mixes_episodes() -> None:
    buffer = ReplayBuffer(37, SPEC, n_step=3, gamma=0.9)
    lengths = [7, 3, 11, 5, 9, 4, 8, 6]
    records, _ = run_episodes(buffer, lengths, ["terminated", "truncated"] * 4)
    slots, envs = buffer.valid_slots()
    assert len(slots) > 20
    batch = buffer.gather(slots, envs)
    for i in range(len(slots)):
        episode, step = tag(batch["obs"], i)
        next_episode, next_step = tag(batch["next_obs"], i)
        assert next_episode == episode and next_step == step + batch["n_steps"][i]
        assert next_step <= lengths[episode]
        # Rows overwritten by newer episodes come back as padding; every row that is there is the env's.
        expected = records[(0, episode, step)]
        kept = batch["obs"]["history_mask"][i] > 0
        assert np.all(expected["history_mask"][kept] == 1)
        np.testing.assert_array_equal(
            batch["obs"]["target_history"][i][kept], expected["target_history"][kept]
        )
    assert (buffer.sample(64)["n_steps"] >= 1).all()


def test_uint8_round_trip_error_at_most_half_a_quantum() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.0, SPEC.depth_max_m, (480, 848)).astype(np.float32)
    depth[::7, ::5] = 0.0
    back = dequantise_depth(quantise_depth(depth, SPEC.depth_max_m), SPEC.depth_max_m)
    quantum = SPEC.depth_max_m / 255.0
    assert np.abs(back - depth).max() <= quantum / 2 + 1e-6
    assert (back[::7, ::5] == 0).all()
    assert quantise_depth(np.array([20.0, np.nan, -1.0]), SPEC.depth_max_m).tolist() == [255, 0, 0]


def test_save_load_round_trip_is_exact(tmp_path) -> None:
    buffer = ReplayBuffer(500, SPEC, n_envs=2, n_step=3, gamma=0.97, shift_px=2, seed=5)
    run_episodes(buffer, [6, 9, 4], ["terminated", "open", "truncated"], n_envs=2)
    path = tmp_path / "replay.npz"
    buffer.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["replay.npz"]  # no temp file left behind
    loaded = ReplayBuffer.load(path)
    for name in ReplayBuffer._ARRAYS + ReplayBuffer._STATE:
        np.testing.assert_array_equal(getattr(loaded, name), getattr(buffer, name), err_msg=name)
    assert (loaded.gamma, loaded.n_step, loaded.shift_px, loaded.spec) == (0.97, 3, 2, SPEC)
    a, b = buffer.sample(32), loaded.sample(32)  # same RNG state -> same batch, same shifts
    for key in ("action", "reward", "discount", "n_steps"):
        np.testing.assert_array_equal(a[key], b[key])
    for key in a["obs"]:
        np.testing.assert_array_equal(a["obs"][key], b["obs"][key])
        np.testing.assert_array_equal(a["next_obs"][key], b["next_obs"][key])
    # Both go on identically, including the open episode of each env.
    stream = FakeEnvStream(np.random.default_rng(9))
    stream.episode = 100
    first = stream.reset()
    for buf in (buffer, loaded):
        buf.add(
            first, np.zeros(2, np.float32), 0.5, True, False, stream.step(np.zeros(2, np.float32)), env_id=1
        )
    assert loaded.next_episode_id == buffer.next_episode_id
    np.testing.assert_array_equal(loaded.episode_id, buffer.episode_id)


def test_add_rejects_an_observation_that_does_not_continue_the_episode() -> None:
    buffer = ReplayBuffer(100, SPEC)
    stream = FakeEnvStream(np.random.default_rng(0))
    obs = stream.reset()
    next_obs = stream.step(np.zeros(2, np.float32))
    buffer.add(obs, np.zeros(2, np.float32), 0.0, False, False, next_obs)
    fresh = stream.reset()
    with pytest.raises(ValueError, match="end_episode"):
        buffer.add(fresh, np.zeros(2, np.float32), 0.0, False, False, stream.step(np.zeros(2, np.float32)))
    buffer.end_episode()
    fresh = stream.reset()
    buffer.add(fresh, np.zeros(2, np.float32), 0.0, False, False, stream.step(np.zeros(2, np.float32)))
    assert len(buffer) == 4
    not_a_first_obs = stream.step(np.zeros(2, np.float32))
    buffer.end_episode()
    with pytest.raises(ValueError, match="first observation"):
        buffer.add(not_a_first_obs, np.zeros(2, np.float32), 0.0, False, False, not_a_first_obs)


def test_random_shift_is_a_small_edge_padded_crop() -> None:
    pad = 2
    buffer = ReplayBuffer(200, SPEC, n_step=1, shift_px=pad, seed=1)
    records, _ = run_episodes(buffer, [30], ["terminated"])
    slots, envs = buffer.valid_slots()
    plain = buffer.gather(slots, envs, augment=False)
    shifted = buffer.gather(slots, envs, augment=True)
    assert shifted["obs"]["depth"].shape == (len(slots), SPEC.depth_height, SPEC.depth_width)
    n_shifted = 0
    for i in range(len(slots)):
        original = quantise_depth(records[(0, 0, tag(plain["obs"], i)[1])]["depth"], SPEC.depth_max_m)
        np.testing.assert_array_equal(plain["obs"]["depth"][i], original)
        padded = np.pad(original, pad, mode="edge")
        crops = [
            padded[dy : dy + SPEC.depth_height, dx : dx + SPEC.depth_width]
            for dy in range(5)
            for dx in range(5)
        ]
        matches = [k for k, crop in enumerate(crops) if np.array_equal(crop, shifted["obs"]["depth"][i])]
        assert matches, "augmented frame is not a <= 2 px shift of the stored one"
        n_shifted += 12 not in matches  # index 12 is the unshifted crop
    assert n_shifted > len(slots) // 2


def test_sampling_256_from_a_full_buffer_gives_whole_batches() -> None:
    """A batch of the training size from a buffer of two envs' long episodes (the shape `sanav train` samples).
    Its speed is printed for a look, not asserted: timings belong to benchmarks on this shared machine."""
    buffer = ReplayBuffer(20_000, SPEC, n_envs=2, n_step=3, shift_px=2)
    run_episodes(buffer, [300] * 10, ["truncated"] * 10, n_envs=2)
    times = []
    for _ in range(30):
        start = time.perf_counter()
        batch = buffer.sample(256)
        times.append(time.perf_counter() - start)
        assert batch["obs"]["depth"].shape == (256, SPEC.depth_height, SPEC.depth_width)
        assert batch["next_obs"]["depth"].shape == (256, SPEC.depth_height, SPEC.depth_width)
        assert all(len(value) == 256 for key, value in batch.items() if key not in ("obs", "next_obs"))
        assert np.isfinite(batch["reward"]).all()
    print(f"sample(256): min {1e3 * min(times):.2f} ms, median {1e3 * np.median(times):.2f} ms")
