"""Replay buffer for SAN-TD3: every observation stored once, windows and n-step returns built at sample time.

Layout. Like SB3's buffers, storage is (steps_per_env, n_envs, ...): each env writes its own ring, so an
episode's steps are consecutive slots and "the next step" is the next slot. One slot holds one observation
and the transition taken from it (action, reward, terminated, truncated). The last observation of an
episode (the one `terminated`/`truncated` led to, needed to bootstrap a timeout) takes a slot without a
transition. So an episode of L steps costs L + 1 slots and each depth frame is stored once, not twice as in
a (obs, next_obs) buffer.

What a slot stores: the depth frame as uint8 (quantised over [0, depth_max_m]: 255 levels, a quantum of
depth_max_m / 255 = 31.4 mm at 8 m, so the round-trip error is at most 15.7 mm; 0 stays 0 = no data;
about 3.9 kB a step at 48x80, 4.4 kB with `shift_px=2`, so 10^6 steps take ~4 GB), the
7-vector `target`, and only the *newest* row of each history (`target_history[-1]`, `action_history[-1]`,
`history_mask[-1]`, `depth_history[-1]`, 64 bytes), and `target_memory` whole (a carried state, not a window). The
20-row windows are rebuilt at sample time from the preceding slots of the same
episode; rows before the episode's start come back as zeros with mask 0. This reproduces the env's windows
exactly as long as the env's histories are a sliding window over this episode, zero-padded with mask 0 at
its start; `add` checks the part of that it can check cheaply (a first observation has no valid row except
possibly the newest).

n-step returns (n = 3 by default): from slot t, rewards r_t + g r_{t+1} + ... are summed until n steps, the
episode's end, or the newest stored step of an ongoing episode, whichever comes first (k steps, 1 <= k <= n);
the batch gives that sum, the observation k steps later, and `discount` = g^k, or 0 when a `terminated`
step was among them. A `truncated` (timeout) step bootstraps (its discount stays g^k), like SB3's
`handle_timeout_termination`. Nothing ever crosses an episode boundary: slots are checked by episode id and
step number, which also catches ring wrap-around overwriting part of an old episode.

API: `add(obs, action, reward, terminated, truncated, next_obs, env_id=0)`, one single-env step at a time
(call it per env in the trainer's loop). `obs` is stored only when it starts an episode; within an episode
it must be the previous call's `next_obs` (checked), so the per-step cost is one frame. If the trainer
abandons an episode without a terminal step (e.g. a manual reset), `end_episode(env_id)` closes it; the
last stored step then bootstraps like a timeout.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from policy.checkpoint import atomic_savez
from sim.observation import (
    PROFILE_BINS,
    TARGET_FEATURES,
    TARGET_HISTORY_FEATURES,
    TARGET_MEMORY_FEATURES,
    ObservationSpec,
)

ACTION_DIM = 2
_FORMAT_VERSION = 1


def quantise_depth(depth_m: np.ndarray, depth_max_m: float) -> np.ndarray:
    """Metres -> uint8 over [0, depth_max_m] (255 levels); holes (0) and NaN stay 0, far values saturate."""
    depth = np.nan_to_num(np.asarray(depth_m, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    return np.rint(np.clip(depth, 0.0, depth_max_m) * (255.0 / depth_max_m)).astype(np.uint8)


def dequantise_depth(depth_u8: np.ndarray, depth_max_m: float) -> np.ndarray:
    """uint8 -> metres (float32), the inverse of `quantise_depth` up to half a quantum."""
    return depth_u8.astype(np.float32) * np.float32(depth_max_m / 255.0)


class ReplayBuffer:
    """Per-env rings of observations and transitions (module docstring). Samples are dicts of numpy arrays."""

    def __init__(
        self,
        capacity: int,
        spec: ObservationSpec | None = None,
        n_envs: int = 1,
        n_step: int = 3,
        gamma: float = 0.99,
        shift_px: int = 0,
        seed: int = 0,
    ):
        if capacity < 2 * n_envs:
            raise ValueError("capacity must hold at least two steps per env")
        if n_step < 1:
            raise ValueError("n_step must be >= 1")
        spec = spec or ObservationSpec()
        self.spec = spec
        self.n_envs = n_envs
        self.n_step = n_step
        self.gamma = float(gamma)
        self.shift_px = int(shift_px)
        self.steps_per_env = capacity // n_envs
        self.rng = np.random.default_rng(seed)
        shape = (self.steps_per_env, n_envs)
        # np.zeros maps pages lazily, so a large capacity costs memory only as it fills.
        pad = self.shift_px  # frames are stored edge-padded so a random shift is just a crop (see _frames)
        self.depth = np.zeros((*shape, spec.depth_height + 2 * pad, spec.depth_width + 2 * pad), np.uint8)
        self.target = np.zeros((*shape, TARGET_FEATURES), np.float32)
        self.newest_target_row = np.zeros((*shape, TARGET_HISTORY_FEATURES), np.float32)
        self.newest_action_row = np.zeros((*shape, ACTION_DIM), np.float32)
        self.newest_mask = np.zeros(shape, np.float32)
        self.newest_profile_row = np.zeros((*shape, PROFILE_BINS), np.float32)
        self.target_memory = np.zeros((*shape, TARGET_MEMORY_FEATURES), np.float32)
        self.action = np.zeros((*shape, ACTION_DIM), np.float32)
        self.reward = np.zeros(shape, np.float32)
        self.terminated = np.zeros(shape, bool)
        self.truncated = np.zeros(shape, bool)
        self.has_transition = np.zeros(shape, bool)
        self.episode_id = np.full(shape, -1, np.int64)
        self.episode_step = np.zeros(shape, np.int32)
        # Per-env write state.
        self.pos = np.zeros(n_envs, np.int64)
        self.filled = np.zeros(n_envs, np.int64)
        self.open_episode = np.zeros(n_envs, bool)
        self.current_episode = np.full(n_envs, -1, np.int64)
        self.current_step = np.zeros(n_envs, np.int64)
        self.next_episode_id = 0
        # (steps_per_env * n_envs, ...) views of the same memory: one flat index per sample is the fastest gather.
        self._flat = {
            name: getattr(self, name).reshape(-1, *getattr(self, name).shape[2:]) for name in self._ARRAYS
        }

    _ARRAYS = (
        "depth",
        "target",
        "newest_target_row",
        "newest_action_row",
        "newest_mask",
        "newest_profile_row",
        "target_memory",
        "action",
        "reward",
        "terminated",
        "truncated",
        "has_transition",
        "episode_id",
        "episode_step",
    )
    _STATE = ("pos", "filled", "open_episode", "current_episode", "current_step")

    def __len__(self) -> int:
        """Stored observations (slots), over all envs."""
        return int(self.filled.sum())

    # ---------------------------------------------------------------- writing

    def _write_obs(self, env_id: int, obs: Mapping[str, np.ndarray], step: int) -> None:
        slot = int(self.pos[env_id])
        frame = quantise_depth(obs["depth"], self.spec.depth_max_m)
        if self.shift_px > 0:
            frame = np.pad(frame, self.shift_px, mode="edge")
        self.depth[slot, env_id] = frame
        self.target[slot, env_id] = obs["target"]
        self.newest_target_row[slot, env_id] = obs["target_history"][-1]
        self.newest_action_row[slot, env_id] = obs["action_history"][-1]
        self.newest_mask[slot, env_id] = obs["history_mask"][-1]
        if "depth_history" in obs:
            self.newest_profile_row[slot, env_id] = obs["depth_history"][-1]
        if "target_memory" in obs:
            self.target_memory[slot, env_id] = obs["target_memory"]
        self.has_transition[slot, env_id] = False
        self.terminated[slot, env_id] = False
        self.truncated[slot, env_id] = False
        self.episode_id[slot, env_id] = self.current_episode[env_id]
        self.episode_step[slot, env_id] = step
        self.current_step[env_id] = step
        self.pos[env_id] = (slot + 1) % self.steps_per_env
        self.filled[env_id] = min(self.filled[env_id] + 1, self.steps_per_env)

    def _continues_stream(self, env_id: int, obs: Mapping[str, np.ndarray]) -> bool:
        last = (int(self.pos[env_id]) - 1) % self.steps_per_env
        return bool(
            np.array_equal(np.asarray(obs["target"], np.float32), self.target[last, env_id])
            and np.float32(obs["history_mask"][-1]) == self.newest_mask[last, env_id]
        )

    def add(
        self,
        obs: Mapping[str, np.ndarray],
        action: np.ndarray,
        reward: float,
        terminated: bool,
        truncated: bool,
        next_obs: Mapping[str, np.ndarray],
        env_id: int = 0,
    ) -> None:
        """Store one single-env step. `next_obs` is the observation the step led to (the final one at an end)."""
        if not self.open_episode[env_id]:
            if np.any(np.asarray(obs["history_mask"])[:-1] > 0):
                raise ValueError(
                    "the first observation of an episode has valid history rows before its newest; the buffer "
                    "rebuilds windows from this episode only (see the module docstring)"
                )
            self.current_episode[env_id] = self.next_episode_id
            self.next_episode_id += 1
            self._write_obs(env_id, obs, step=0)
            self.open_episode[env_id] = True
        elif not self._continues_stream(env_id, obs):
            raise ValueError(
                f"obs of env {env_id} is not the previous step's next_obs; after a reset without a terminal "
                "step, call end_episode() first"
            )
        slot = (int(self.pos[env_id]) - 1) % self.steps_per_env
        self.action[slot, env_id] = action
        self.reward[slot, env_id] = reward
        self.terminated[slot, env_id] = bool(terminated)
        self.truncated[slot, env_id] = bool(truncated)
        self.has_transition[slot, env_id] = True
        self._write_obs(env_id, next_obs, step=int(self.current_step[env_id]) + 1)
        if terminated or truncated:
            self.open_episode[env_id] = False

    def end_episode(self, env_id: int = 0) -> None:
        """Close env_id's episode without a terminal step; its last step will bootstrap like a timeout."""
        self.open_episode[env_id] = False

    # ---------------------------------------------------------------- sampling

    def _complete(self, slot: np.ndarray, env: np.ndarray) -> np.ndarray:
        """Whether each (slot, env) holds a transition whose next observation is still stored."""
        ids = self._flat["episode_id"]
        steps = self._flat["episode_step"]
        here = slot * self.n_envs + env
        after = ((slot + 1) % self.steps_per_env) * self.n_envs + env
        return (
            self._flat["has_transition"][here] & (ids[after] == ids[here]) & (steps[after] == steps[here] + 1)
        )

    def valid_slots(self) -> tuple[np.ndarray, np.ndarray]:
        """Every (slot, env) that `sample` may return, for tests and inspection."""
        slot, env = np.meshgrid(np.arange(self.steps_per_env), np.arange(self.n_envs), indexing="ij")
        slot, env = slot.ravel(), env.ravel()
        stored = slot < self.filled[env]
        keep = stored & self._complete(slot, env)
        return slot[keep], env[keep]

    def _sample_slots(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """Uniform over stored steps that have a transition and whose next observation is still stored."""
        total = len(self)
        if total == 0:
            raise ValueError("the replay buffer is empty")
        bounds = np.cumsum(self.filled)
        slots = np.empty(batch_size, np.int64)
        envs = np.empty(batch_size, np.int64)
        todo = np.arange(batch_size)
        for _ in range(1000):
            drawn = self.rng.integers(0, total, size=todo.size)
            env = np.searchsorted(bounds, drawn, side="right")
            slot = drawn - (bounds[env] - self.filled[env])
            ok = self._complete(slot, env)
            slots[todo[ok]] = slot[ok]
            envs[todo[ok]] = env[ok]
            todo = todo[~ok]
            if todo.size == 0:
                return slots, envs
        raise ValueError("the replay buffer holds no complete transition yet")

    def _windows(self, slots: np.ndarray, envs: np.ndarray, augment: bool) -> dict[str, np.ndarray]:
        """The observation dict of each (slot, env), histories rebuilt from the slots before it."""
        length = self.spec.history_len
        ago = np.arange(length - 1, -1, -1)  # oldest row first, the slot itself last
        flat = slots * self.n_envs + envs
        rows = ((slots[:, None] - ago) % self.steps_per_env) * self.n_envs + envs[:, None]
        episode = self._flat["episode_id"][flat]
        step = self._flat["episode_step"][flat]
        inside = (self._flat["episode_id"][rows] == episode[:, None]) & (
            self._flat["episode_step"][rows] == step[:, None] - ago
        )
        return {
            "depth": self._frames(flat, augment),
            "target": self._flat["target"][flat],
            "target_history": self._flat["newest_target_row"][rows] * inside[..., None],
            "action_history": self._flat["newest_action_row"][rows] * inside[..., None],
            "history_mask": self._flat["newest_mask"][rows] * inside,
            "depth_history": self._flat["newest_profile_row"][rows] * inside[..., None],
            "target_memory": self._flat["target_memory"][flat],
        }

    def _frames(self, flat: np.ndarray, augment: bool) -> np.ndarray:
        """uint8 depth frames, each shifted by up to `shift_px` pixels when augmenting.

        Frames are stored already edge-padded by `shift_px`, so a shift is a crop of the stored frame: one
        gather through a sliding-window view, no per-batch padding.
        """
        pad = self.shift_px
        if pad <= 0:
            return self._flat["depth"][flat]
        if not augment:
            return self._flat["depth"][flat, pad:-pad, pad:-pad]
        views = np.lib.stride_tricks.sliding_window_view(
            self._flat["depth"], (self.spec.depth_height, self.spec.depth_width), axis=(1, 2)
        )
        dy = self.rng.integers(0, 2 * pad + 1, size=len(flat))
        dx = self.rng.integers(0, 2 * pad + 1, size=len(flat))
        return views[flat, dy, dx]

    def sample(self, batch_size: int, augment: bool = True) -> dict[str, object]:
        """A batch: obs, action (raw), n-step reward sum, discount to apply to the bootstrap, next_obs.

        Keys: "obs" and "next_obs" (observation dicts with uint8 "depth"), "action" (B, 2), "reward" (B,),
        "discount" (B,) = gamma^k or 0 after a terminal, "n_steps" (B,) = k, "terminated" (B,).
        `augment=False` turns the random shift off (the frames come back unshifted).
        """
        return self.gather(*self._sample_slots(batch_size), augment=augment)

    def gather(self, slots: np.ndarray, envs: np.ndarray, augment: bool = True) -> dict[str, object]:
        """The batch `sample` returns, for given (slot, env) pairs that hold a complete transition."""
        batch_size = len(slots)
        flat_ids = self._flat["episode_id"]
        flat_steps = self._flat["episode_step"]
        episode = flat_ids[slots * self.n_envs + envs]
        step = flat_steps[slots * self.n_envs + envs]
        reward = np.zeros(batch_size, np.float32)
        n_steps = np.zeros(batch_size, np.int64)
        alive = np.ones(batch_size, bool)
        terminal = np.zeros(batch_size, bool)
        for j in range(self.n_step):
            here = ((slots + j) % self.steps_per_env) * self.n_envs + envs
            after = ((slots + j + 1) % self.steps_per_env) * self.n_envs + envs
            take = (
                alive
                & self._flat["has_transition"][here]
                & (flat_ids[here] == episode)
                & (flat_steps[here] == step + j)
                & (flat_ids[after] == episode)
                & (flat_steps[after] == step + j + 1)
            )
            terminated_here = self._flat["terminated"][here]
            reward += np.where(take, np.float32(self.gamma**j) * self._flat["reward"][here], np.float32(0.0))
            n_steps += take
            terminal |= take & terminated_here
            alive = take & ~terminated_here & ~self._flat["truncated"][here]
        if not n_steps.all():
            raise ValueError("gather() was given a slot without a complete transition (see valid_slots())")
        discount = np.where(terminal, 0.0, self.gamma**n_steps).astype(np.float32)
        next_slots = (slots + n_steps) % self.steps_per_env
        both = self._windows(np.concatenate((slots, next_slots)), np.concatenate((envs, envs)), augment)
        return {
            "obs": {key: value[:batch_size] for key, value in both.items()},
            "action": self._flat["action"][slots * self.n_envs + envs],
            "reward": reward,
            "discount": discount,
            "n_steps": n_steps,
            "terminated": terminal,
            "next_obs": {key: value[batch_size:] for key, value in both.items()},
        }

    # ---------------------------------------------------------------- persistence

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write to `path` (npz, uncompressed) atomically: a temp file in the same folder, then a rename."""
        path = Path(path)
        rows = int(self.filled.max())
        meta = {
            "version": _FORMAT_VERSION,
            "steps_per_env": self.steps_per_env,
            "n_envs": self.n_envs,
            "n_step": self.n_step,
            "gamma": self.gamma,
            "shift_px": self.shift_px,
            "next_episode_id": self.next_episode_id,
            "spec": {
                "depth_height": self.spec.depth_height,
                "depth_width": self.spec.depth_width,
                "depth_max_m": self.spec.depth_max_m,
                "history_len": self.spec.history_len,
            },
            "rng": self.rng.bit_generator.state,
        }
        arrays = {name: getattr(self, name)[:rows] for name in self._ARRAYS}
        arrays.update({name: getattr(self, name) for name in self._STATE})
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
        atomic_savez(path, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ReplayBuffer:
        """The buffer `save` wrote, exactly (contents, write positions, sampling RNG state)."""
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(bytes(data["meta"]).decode())
            if meta["version"] != _FORMAT_VERSION:
                raise ValueError(f"replay buffer format {meta['version']} is not {_FORMAT_VERSION}")
            buffer = cls(
                capacity=meta["steps_per_env"] * meta["n_envs"],
                spec=ObservationSpec(**meta["spec"]),
                n_envs=meta["n_envs"],
                n_step=meta["n_step"],
                gamma=meta["gamma"],
                shift_px=meta["shift_px"],
            )
            for name in cls._ARRAYS:
                if name not in data.files:  # a buffer from before the depth / target memory: those stay zero
                    continue
                stored = data[name]
                getattr(buffer, name)[: len(stored)] = stored
            for name in cls._STATE:
                getattr(buffer, name)[...] = data[name]
            buffer.next_episode_id = int(meta["next_episode_id"])
            buffer.rng.bit_generator.state = meta["rng"]
        return buffer
